r"""Robot backends: what the deploy loop drives, one 30 Hz control tick at a time.

A backend owns the robot (simulated or real) and its safety layer, the
embodiment's :class:`~cortex_sdk.control.mapper.IKActionMapper`. The loop
calls::

    obs  = backend.reset(seed)          # robot at home, holding
    traj = backend.command(chunk)       # relative chunk from the CURRENT end-effector poses -> IK -> stream
    traj = backend.hold()               # stop where it is (jerk-limited), gripper unchanged
    tick = backend.step()               # advance one control tick along the stream
    obs  = backend.observe(render=True)

Backends:

* :class:`SimBackend` (``sim``, the default): the embedded MuJoCo
  :class:`~cortex_sdk.sim.env.Simulation`, with its intervention detectors.
* :class:`URBackend` (``ur``): Universal Robots arms through ``ur_rtde``
  (``pip install 'cortex-sdk[ur]'``), streaming the mapper's joint targets
  with ``servoJ``. :meth:`URBackend.dry_run` validates the configuration
  against the embodiment's limits and streams a hold through the same safety
  layer without any robot, sending nothing. Driving real arms needs
  cameras wired into observations, which no plugin provides yet, so
  ``cortex deploy --backend ur`` runs the dry run only.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
from typing import Any, Protocol

import numpy as np

from cortex_sdk.config import Config, require
from cortex_sdk.contract import Embodiment, Intervention, JointLimits, Outcome, Task
from cortex_sdk.control.actions import hold_chunk
from cortex_sdk.control.mapper import IKActionMapper, JointTrajectory
from cortex_sdk.errors import ConfigError, LimitViolationError


@dataclasses.dataclass
class Tick:
    """What one control tick did."""

    time_s: float
    joint_command: np.ndarray
    intervention: Intervention | None = None
    progress: float = 0.0


class Backend(Protocol):
    name: str
    embodiment: Embodiment
    control_dt: float

    def reset(self, seed: int) -> Any: ...
    def observe(self, render: bool = True) -> Any: ...
    def ee_poses(self) -> np.ndarray: ...
    def command(self, chunk: np.ndarray, skip: int = 0) -> JointTrajectory: ...
    def hold(self) -> JointTrajectory: ...
    def step(self) -> Tick: ...
    def outcome(self) -> Outcome: ...
    def close(self) -> None: ...


class SimBackend:
    """The embedded MuJoCo simulation as a backend (module docstring)."""

    name = "sim"

    def __init__(self, embodiment: Embodiment, task: Task, camera_size: int = 96) -> None:
        from cortex_sdk.sim.env import Simulation
        from cortex_sdk.sim.scene import SimConfig

        self.embodiment = embodiment
        self.task = task
        # Policy frames are rendered on demand (once per decision), not every tick.
        # The object poses ride along in every observation (cheap); only a state-mode checkpoint reads them.
        self.sim = Simulation(embodiment, task, SimConfig(render=False, camera_width=camera_size,
                                                           camera_height=camera_size, observation_mode="state"))
        self.control_dt = self.sim.config.control_dt
        self.mapper = self.sim.mapper

    @property
    def max_translation(self) -> float:
        return float(getattr(self.mapper.config, "max_translation", math.inf))

    def reset(self, seed: int):
        return self.sim.reset(seed)

    def observe(self, render: bool = True):
        return self.sim.observe(render=render)

    def ee_poses(self) -> np.ndarray:
        return self.sim.ee_poses()

    def command(self, chunk: np.ndarray, skip: int = 0) -> JointTrajectory:
        """Map a chunk relative to the CURRENT end-effector poses, its first ``skip`` rows past.

        The IK continues the running plan (:meth:`Simulation.load` says how and why).
        """
        return self.sim.load(chunk, skip)

    def hold(self) -> JointTrajectory:
        return self.sim.hold()

    def step(self) -> Tick:
        record = self.sim.step()
        return Tick(time_s=record.time_s, joint_command=record.joint_command, intervention=record.intervention,
                    progress=record.progress)

    def outcome(self) -> Outcome:
        return self.task.outcome(self.sim)

    def render(self, camera: str, width: int, height: int) -> np.ndarray:
        return self.sim.render(camera, width, height)

    def close(self) -> None:
        self.sim.close()


# --------------------------------------------------------------------------- Universal Robots

UR_HARDWARE_MAX_SPEED = math.pi
"""rad/s: the e-Series joint speed limit (180 deg/s) the controller enforces on every joint."""


@dataclasses.dataclass
class URConfig(Config):
    """How to drive UR arms with ``ur_rtde``; one host per arm, in the embodiment's arm order."""

    hosts: tuple[str, ...] = ("192.168.1.10",)
    servo_hz: float = 500.0
    """servoJ rate (e-Series 500 Hz, CB3 125 Hz); the mapper's stream steps at this rate."""
    lookahead_time: float = 0.1
    """servoJ look-ahead (s), ur_rtde accepts 0.03..0.2."""
    gain: float = 300.0
    """servoJ proportional gain, ur_rtde accepts 100..2000."""
    max_joint_velocity: float = 1.0
    """rad/s cap on every joint; must not exceed the embodiment's velocity limits or the hardware's."""
    max_joint_acceleration: float = 2.0
    """rad/s^2 cap on every joint; must not exceed the embodiment's acceleration limits."""
    joint_lower: tuple[float, ...] | None = None
    """Optional software position limits (rad), one per joint; must lie inside the embodiment's."""
    joint_upper: tuple[float, ...] | None = None
    dry_run: bool = True
    """Validate and stream through the safety layer without sending anything."""

    def __post_init__(self) -> None:
        self.hosts = tuple(self.hosts)
        require(len(self.hosts) >= 1, "ur.hosts must name one robot controller per arm")
        for host in self.hosts:
            try:
                ipaddress.ip_address(host)
            except ValueError:
                raise ConfigError(f"ur.hosts entry {host!r} is not an IP address; give the controller's IP, "
                                  "e.g. 192.168.1.10") from None
        require(self.servo_hz in (125.0, 500.0), f"ur.servo_hz = {self.servo_hz} must be 125 (CB3) or 500 (e-Series)")
        require(0.03 <= self.lookahead_time <= 0.2, f"ur.lookahead_time = {self.lookahead_time} must lie in 0.03..0.2 s")
        require(100 <= self.gain <= 2000, f"ur.gain = {self.gain} must lie in 100..2000")
        require(self.max_joint_velocity > 0, "ur.max_joint_velocity must be > 0")
        require(self.max_joint_acceleration > 0, "ur.max_joint_acceleration must be > 0")
        require((self.joint_lower is None) == (self.joint_upper is None),
                "ur.joint_lower and ur.joint_upper must be given together")


@dataclasses.dataclass
class DryRunReport:
    """What a dry run checked; nothing was sent to any robot."""

    embodiment: str
    hosts: tuple[str, ...]
    ur_rtde_installed: bool
    commands_checked: int
    commands_sent: int
    max_velocity: float
    max_acceleration: float
    checks: list[str]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _ur_rtde_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("rtde_control") is not None and importlib.util.find_spec("rtde_receive") is not None


class URBackend:
    """UR arms through ``ur_rtde`` behind the embodiment's mapper (module docstring).

    Construction validates ``config`` against ``embodiment`` and raises
    :class:`~cortex_sdk.errors.LimitViolationError` for anything beyond its limits.
    """

    name = "ur"

    def __init__(self, embodiment: Embodiment, config: URConfig | None = None) -> None:
        self.embodiment = embodiment
        self.config = config or URConfig()
        self.checks = validate_ur_config(self.config, embodiment)
        self.control_dt = 1.0 / 30.0
        mapper = embodiment.action_mapper()
        if not isinstance(mapper, IKActionMapper):
            raise ConfigError(f"embodiment {embodiment.name!r} has no IK action mapper; the UR backend streams its joints")
        rates = dataclasses.replace(mapper.config, control_dt=self.control_dt, stream_dt=1.0 / self.config.servo_hz)
        # The stream itself obeys the caps: the jerk-limited stream never plans past them.
        joints = mapper.joint_limits
        lower, upper = _position_limits(self.config, joints)
        capped = JointLimits(names=joints.names, lower=lower, upper=upper,
                             velocity=np.minimum(joints.velocity, self.config.max_joint_velocity),
                             acceleration=np.minimum(joints.acceleration, self.config.max_joint_acceleration),
                             jerk=joints.jerk)
        self.mapper = IKActionMapper(mapper.ik, mapper.arm_names, capped, mapper.workspace, rates)

    @property
    def max_translation(self) -> float:
        return float(self.mapper.config.max_translation)

    def dry_run(self, seconds: float = 1.0, chunk: np.ndarray | None = None) -> DryRunReport:
        """Stream a hold at home (then ``chunk``, if given) through the mapper and check every command.

        Each streamed command must stay inside the position limits (the
        stricter of the embodiment's and ``joint_lower/upper``) and under
        ``max_joint_velocity`` / ``max_joint_acceleration``; the first breach
        raises :class:`LimitViolationError`. Nothing is sent.
        """
        cfg, limits = self.config, self.embodiment.limits.joints
        home = np.asarray(self.embodiment.home_configuration, dtype=float)
        self.mapper.reset(home)
        lower, upper = _position_limits(cfg, limits)
        self.mapper.map_chunk(home, hold_chunk(np.zeros(len(self.embodiment.arms)), len(self.embodiment.arms)))
        streams = [self.mapper.stream(seconds)]
        if chunk is not None:
            self.mapper.map_chunk(streams[-1].q[-1] if len(streams[-1].q) else home, chunk)
            streams.append(self.mapper.stream())
        count, vmax, amax = 0, 0.0, 0.0
        for s in streams:
            for q, dq, ddq in zip(s.q, s.dq, s.ddq):
                count += 1
                if np.any(q < lower - 1e-9) or np.any(q > upper + 1e-9):
                    bad = [n for n, v, lo, hi in zip(limits.names, q, lower, upper) if not lo - 1e-9 <= v <= hi + 1e-9]
                    raise LimitViolationError(f"dry run: command {count} puts joints {bad} outside the position limits; "
                                              "the chunk or ur.joint_lower/upper must change")
                vmax, amax = max(vmax, float(np.abs(dq).max())), max(amax, float(np.abs(ddq).max()))
                if vmax > cfg.max_joint_velocity + 1e-6:
                    raise LimitViolationError(f"dry run: command {count} moves a joint at {vmax:.3f} rad/s > "
                                              f"ur.max_joint_velocity = {cfg.max_joint_velocity}; lower the "
                                              "embodiment's velocity limits or raise the cap")
                if amax > cfg.max_joint_acceleration + 1e-6:
                    raise LimitViolationError(f"dry run: command {count} accelerates a joint at {amax:.3f} rad/s^2 > "
                                              f"ur.max_joint_acceleration = {cfg.max_joint_acceleration}")
        return DryRunReport(embodiment=self.embodiment.name, hosts=cfg.hosts, ur_rtde_installed=_ur_rtde_available(),
                            commands_checked=count, commands_sent=0, max_velocity=vmax, max_acceleration=amax,
                            checks=self.checks + [f"streamed {count} commands at {cfg.servo_hz:.0f} Hz inside every limit"])


def _position_limits(cfg: URConfig, limits) -> tuple[np.ndarray, np.ndarray]:
    if cfg.joint_lower is None:
        return limits.lower, limits.upper
    return np.maximum(limits.lower, cfg.joint_lower), np.minimum(limits.upper, cfg.joint_upper)


def validate_ur_config(cfg: URConfig, embodiment: Embodiment) -> list[str]:
    """Check ``cfg`` against ``embodiment``'s limits; returns what was checked, raises on the first breach."""
    limits = embodiment.limits.joints
    n_arms = len(embodiment.arms)
    if len(cfg.hosts) != n_arms:
        raise ConfigError(f"ur.hosts names {len(cfg.hosts)} controller(s) but embodiment {embodiment.name!r} "
                          f"has {n_arms} arm(s); give one IP per arm in arm order")
    if len(set(cfg.hosts)) != len(cfg.hosts):
        raise ConfigError(f"ur.hosts {cfg.hosts} names a controller twice; each arm needs its own")
    checks = [f"{n_arms} controller(s): {', '.join(cfg.hosts)}"]
    if cfg.max_joint_velocity > UR_HARDWARE_MAX_SPEED:
        raise LimitViolationError(f"ur.max_joint_velocity = {cfg.max_joint_velocity} rad/s exceeds the UR hardware "
                                  f"limit {UR_HARDWARE_MAX_SPEED:.3f} rad/s; lower it")
    too_fast = [n for n, v in zip(limits.names, limits.velocity) if cfg.max_joint_velocity > v + 1e-9]
    if too_fast:
        raise LimitViolationError(f"ur.max_joint_velocity = {cfg.max_joint_velocity} rad/s exceeds the velocity limit "
                                  f"of joints {too_fast} (min {limits.velocity.min():.3f} rad/s); lower it")
    too_hard = [n for n, a in zip(limits.names, limits.acceleration) if cfg.max_joint_acceleration > a + 1e-9]
    if too_hard:
        raise LimitViolationError(f"ur.max_joint_acceleration = {cfg.max_joint_acceleration} rad/s^2 exceeds the "
                                  f"acceleration limit of joints {too_hard}; lower it")
    checks.append(f"velocity cap {cfg.max_joint_velocity} rad/s and acceleration cap "
                  f"{cfg.max_joint_acceleration} rad/s^2 within the embodiment's limits")
    if cfg.joint_lower is not None:
        lo, hi = np.asarray(cfg.joint_lower, float), np.asarray(cfg.joint_upper, float)
        if lo.shape != limits.lower.shape or hi.shape != limits.upper.shape:
            raise ConfigError(f"ur.joint_lower/upper must give {limits.size} values ({limits.names})")
        outside = [n for n, a, b, la, ub in zip(limits.names, lo, hi, limits.lower, limits.upper)
                   if a < la - 1e-9 or b > ub + 1e-9 or not a < b]
        if outside:
            raise LimitViolationError(f"ur.joint_lower/upper for joints {outside} are not an interval inside the "
                                      "embodiment's position limits; tighten them")
        checks.append("software position limits inside the embodiment's")
    lower, upper = _position_limits(cfg, limits)
    home = np.asarray(embodiment.home_configuration, dtype=float)
    outside = [n for n, q, lo, hi in zip(limits.names, home, lower, upper) if not lo <= q <= hi]
    if outside:
        raise LimitViolationError(f"the home configuration puts joints {outside} outside the position limits; "
                                  "widen ur.joint_lower/upper or fix the embodiment's home")
    checks.append("home configuration inside the position limits")
    return checks
