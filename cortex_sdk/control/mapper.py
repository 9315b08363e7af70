r"""The action mapper: canonical action chunks -> limit-respecting joint commands.

One class, :class:`IKActionMapper`, serves every embodiment; an embodiment
only configures it (kinematic model, end effectors, limits). Two calls make
the 30 Hz loop:

``traj = mapper.map_chunk(q, chunk)``  (once per chunk)
    ``q``: measured joint positions ``(nq,)`` in ``embodiment.joint_names``
    order. ``chunk``: ``(H, ACTION_DIM)`` (padded, arms in
    ``embodiment.arms`` order) or ``(H, 10 * n_arms)``; row ``i`` is the
    target for control tick ``i + 1``. Per arm
    ``[dx, dy, dz, r6 (6), g]``: the target is
    :math:`p^* = p_0 + d` and :math:`R^* = R_\Delta(r_6)\,R_0`, with
    :math:`(p_0, R_0)` the end-effector pose at ``q`` (world frame).
    Returns a :class:`JointTrajectory`: one IK waypoint per tick
    ``(H, nq)``, gripper commands ``(H, n_arms)``, the (sanitised) targets,
    the poses actually reached, flags and a list of :class:`SafetyEvent`.
    Nothing in a chunk's *values* raises; see "Safety" below.

``cmd = mapper.step()``  (once per stream period ``config.stream_dt``, 2 ms by default)
    Returns a :class:`JointCommand` ``(t, tick, q, dq, ddq, gripper)``: feed
    ``cmd.q`` to the arm's position actuators and ``cmd.gripper`` (0 open ..
    1 closed) to the gripper actuators. During tick ``k`` (time
    ``[k, k+1) * control_dt`` after ``map_chunk``) the jerk-limited stream
    (:class:`~cortex_sdk.control.streaming.JointStream`) is retargeted to
    waypoint ``k``, with the path's velocity there
    (:func:`waypoint_velocities`); after the last tick it comes to rest at
    the last waypoint. The
    stream's state carries over between chunks, so motion stays continuous
    when a new chunk replaces an unfinished one. With MuJoCo at a 2 ms step,
    call ``step()`` once per physics step; ``stream()`` returns a whole chunk
    at once (tests, offline checks).

Safety (every event is recorded with its reason in ``traj.events``):

* ``rejected``: an arm's action holds NaN/inf or a degenerate 6D rotation;
  that arm keeps its previous target (the chunk-start pose at tick 0) and
  gripper command.
* ``clamped``: translation beyond ``max_translation`` per axis, or a gripper
  command outside [0, 1], is clipped.
* ``clipped``: a target outside the workspace box is moved onto the box.
* ``unreachable``: the IK (velocity-, joint-, box- and clearance-limited) did
  not bring the end effector within ``position_tolerance`` /
  ``orientation_tolerance_deg`` of the target; the waypoint is the best
  feasible motion.
* ``solver``: the QP failed; the configuration is held.
* ``clearance``: an IK step that would bring the arms closer than the
  minimum clearance plus ``ik.clearance_buffer`` is shortened; and if the
  *stream* (which lags and rounds the IK's path) would still pass within
  ``stream_clearance_margin`` of the minimum clearance, during the chunk or
  while coming to rest after it, the chunk is cut short so that it stops
  before (:meth:`IKActionMapper._guard_stream`).

Joint waypoints never leave the position limits; the stream never exceeds
the velocity, acceleration and jerk limits.

The per-tick IK runs on :class:`~cortex_sdk.control.ik.DifferentialIK`'s fast
path; ``config.ik.reference = True`` runs plain ``mink.solve_ik`` instead, with
the same waypoints (:mod:`cortex_sdk.control.ik`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import numpy as np

from cortex_sdk.config import Config, require
from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM, JointLimits, WorkspaceBox
from cortex_sdk.control.ik import DifferentialIK, IKConfig
from cortex_sdk.control.limits import clamp_joint_positions
from cortex_sdk.control.rotations import DEGENERATE_EPS, rot6d_to_matrix_checked, rotation_error
from cortex_sdk.control.streaming import JointStream
from cortex_sdk.errors import ActionShapeError, IKError

EventKind = Literal["rejected", "clamped", "clipped", "unreachable", "solver", "clearance", "resync"]


@dataclasses.dataclass
class MapperConfig(Config):
    """Rates, safety bounds and IK settings of :class:`IKActionMapper`."""

    control_dt: float = 1.0 / 30.0
    """Seconds per canonical action (30 Hz)."""
    stream_dt: float = 0.002
    """Seconds per :meth:`IKActionMapper.step` (the physics step)."""
    ik_iterations: int = 1
    """QP solves per control tick (each over ``control_dt / ik_iterations``)."""
    max_translation: float = 0.4
    """Largest |dx|, |dy|, |dz| (m) an action may ask for from the chunk-start pose."""
    position_tolerance: float = 0.005
    orientation_tolerance_deg: float = 3.0
    resync_tolerance: float = 0.3
    """If the stream's command is this far (rad) from the measured q, the stream restarts at q."""
    stream_clearance_margin: float = 0.005
    """The clearance guard keeps every streamed command this far (m) above the minimum clearance."""
    guard_rest_s: float = 0.5
    """The guard follows the stream this long (s) past the chunk while it comes to rest."""
    ik: IKConfig = dataclasses.field(default_factory=IKConfig)

    def __post_init__(self) -> None:
        require(0 < self.control_dt <= 1.0, f"mapper.control_dt = {self.control_dt} s must lie in (0, 1]")
        require(
            0 < self.stream_dt <= self.control_dt,
            f"mapper.stream_dt = {self.stream_dt} s must lie in (0, control_dt = {self.control_dt}]",
        )
        require(1 <= self.ik_iterations <= 50, f"mapper.ik_iterations = {self.ik_iterations} must lie in 1..50")
        require(self.max_translation > 0, "mapper.max_translation must be > 0")
        require(self.position_tolerance > 0 and self.orientation_tolerance_deg > 0, "mapper tolerances must be > 0")
        require(self.resync_tolerance > 0, "mapper.resync_tolerance must be > 0")
        require(self.stream_clearance_margin >= 0, "mapper.stream_clearance_margin must be >= 0")
        require(self.guard_rest_s > 0, "mapper.guard_rest_s must be > 0")


@dataclasses.dataclass(frozen=True)
class SafetyEvent:
    """Something the mapper refused, clamped or could not do, and why."""

    tick: int
    arm: str | None
    kind: EventKind
    reason: str


@dataclasses.dataclass(frozen=True)
class JointTrajectory:
    """The IK result of one chunk (see module docstring); arrays indexed ``[tick, ...]``."""

    joint_names: tuple[str, ...]
    arm_names: tuple[str, ...]
    control_dt: float
    start: np.ndarray
    """(nq,) configuration the chunk started from."""
    waypoints: np.ndarray
    """(H, nq) joint targets, one per control tick, inside the position limits."""
    gripper: np.ndarray
    """(H, n_arms) gripper commands in [0, 1]."""
    targets: np.ndarray
    """(H, n_arms, 4, 4) sanitised end-effector targets (world frame)."""
    reached: np.ndarray
    """(H, n_arms, 4, 4) end-effector poses at the waypoints."""
    rejected: np.ndarray
    clipped: np.ndarray
    unreachable: np.ndarray
    """(H, n_arms) flags."""
    events: tuple[SafetyEvent, ...]

    @property
    def horizon(self) -> int:
        return int(self.waypoints.shape[0])

    @property
    def flagged(self) -> bool:
        """True if anything was rejected, clipped, clamped or not reached."""
        return bool(self.events)

    def kinds(self) -> set[str]:
        return {e.kind for e in self.events}


@dataclasses.dataclass(frozen=True)
class JointCommand:
    """One stream step: what to send to the actuators now."""

    t: float
    """Seconds since the current chunk was mapped."""
    tick: int
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    gripper: np.ndarray


@dataclasses.dataclass(frozen=True)
class StreamedTrajectory:
    """Stacked :class:`JointCommand` samples: ``t (N,)``, ``q, dq, ddq (N, nq)``, ``gripper (N, n_arms)``."""

    dt: float
    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    gripper: np.ndarray


class IKActionMapper:
    """Canonical chunks to joint commands: IK QP per tick, then a jerk-limited stream.

    Args:
        ik: the differential IK on the embodiment's kinematic model (end effectors in arm order).
        arm_names: arm names, in canonical-action order.
        joint_limits: the embodiment's joint limits (names fix the joint order).
        workspace: the end-effector workspace box.
        config: rates and safety bounds.
    """

    def __init__(
        self,
        ik: DifferentialIK,
        arm_names: Sequence[str],
        joint_limits: JointLimits,
        workspace: WorkspaceBox,
        config: MapperConfig | None = None,
    ) -> None:
        self.config = config or MapperConfig()
        self.ik = ik
        self.arm_names = tuple(arm_names)
        if len(self.arm_names) != len(ik.ee_bodies):
            raise IKError(f"{len(self.arm_names)} arms but the IK drives {len(ik.ee_bodies)} end effectors")
        self.joint_limits = joint_limits
        self.workspace = workspace
        self.stream_ = JointStream(joint_limits, self.config.stream_dt)
        self._probe = JointStream(joint_limits, self.config.stream_dt)  # the clearance guard's copy
        self._synced = False
        self._last_clearance: tuple[np.ndarray, float] | None = None
        self._gripper = np.zeros(self.n_arms)
        self._load_plan(np.zeros((1, joint_limits.size)), np.zeros((1, joint_limits.size)))
        self._gripper_plan = np.zeros((1, self.n_arms))
        self._t = 0.0
        self._tick = -1

    @property
    def n_arms(self) -> int:
        return len(self.arm_names)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.joint_limits.names

    # ------------------------------------------------------------------ state

    def reset(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        """Restart the stream at rest at ``q`` (after a scene reset or a teleport) and hold ``q``."""
        q = self._check_q(q)
        self.stream_.reset(q)
        self._synced = True
        self._gripper = np.zeros(self.n_arms) if gripper is None else np.clip(np.asarray(gripper, float), 0, 1)
        self._load_plan(q[None].copy(), np.zeros((1, q.size)))
        self._gripper_plan = self._gripper[None].copy()
        self._t = 0.0
        self._tick = -1

    def _load_plan(self, waypoints: np.ndarray, velocities: np.ndarray) -> None:
        """The waypoints and pass velocities the stream follows, sanitised for it once per plan."""
        self._waypoints, self._waypoint_velocity = waypoints, velocities
        self._stream_targets, self._stream_velocities = self.stream_.sanitize_targets(waypoints, velocities)

    def ee_poses(self, q: np.ndarray) -> np.ndarray:
        """End-effector world poses ``(n_arms, 4, 4)`` at ``q``."""
        return self.ik.ee_poses(self._check_q(q))

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        try:
            q = np.asarray(q, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ActionShapeError(f"joint positions must be numbers, got {q!r}") from None
        if q.shape != (self.joint_limits.size,):
            raise ActionShapeError(
                f"joint positions have {q.size} entries, expected {self.joint_limits.size} ({self.joint_names})"
            )
        if not np.all(np.isfinite(q)):
            raise ActionShapeError(f"measured joint positions contain NaN or inf: {q}; check the robot state")
        return clamp_joint_positions(q, self.joint_limits)[0]

    def _parse_chunk(self, chunk: np.ndarray) -> np.ndarray:
        try:
            arr = np.asarray(chunk, dtype=float)
        except (TypeError, ValueError):
            raise ActionShapeError(f"an action chunk must be numeric, got {type(chunk).__name__}") from None
        width = ARM_ACTION_DIM * self.n_arms
        if arr.ndim == 1:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] not in (width, ACTION_DIM):
            raise ActionShapeError(
                f"action chunk has shape {np.shape(chunk)}; expected (H, {ACTION_DIM}) or (H, {width}) "
                f"with H >= 1 for {self.n_arms} arm(s)"
            )
        return arr[:, :width].reshape(arr.shape[0], self.n_arms, ARM_ACTION_DIM)

    # ------------------------------------------------------------------ mapping

    def map_chunk(self, q: np.ndarray, chunk: np.ndarray, ik_start: np.ndarray | None = None) -> JointTrajectory:
        """IK for every tick of ``chunk``; loads the result into the stream.

        ``q``: the measured joints (the stream restarts there if its command has
        drifted more than ``resync_tolerance`` from them). ``ik_start``: the
        configuration the IK chain starts from, ``q`` by default; a running
        plan's waypoint continues that plan (chunk rows are then relative to
        the poses at ``ik_start``).
        """
        cfg = self.config
        q_measured = self._check_q(q)
        q0 = q_measured if ik_start is None else self._check_q(ik_start)
        actions = self._parse_chunk(chunk)
        H = actions.shape[0]
        events: list[SafetyEvent] = []
        if not self._synced or np.max(np.abs(self.stream_.state.q - q_measured)) > cfg.resync_tolerance:
            if self._synced:
                events.append(
                    SafetyEvent(0, None, "resync", "commanded and measured joints differ; stream restarted at q")
                )
            self.stream_.reset(q_measured)
            self._synced = True

        start = self.ik.ee_poses(q0)
        targets, grip, rejected, clipped = self._decode(actions, start, events)
        waypoints, reached = self._solve_ticks(q0, targets, events)

        pos_err = np.linalg.norm(reached[..., :3, 3] - targets[..., :3, 3], axis=-1)
        rot_err = np.rad2deg(rotation_error(reached[..., :3, :3], targets[..., :3, :3]))
        unreachable = (pos_err > cfg.position_tolerance) | (rot_err > cfg.orientation_tolerance_deg)
        for a, name in enumerate(self.arm_names):
            ticks = np.flatnonzero(unreachable[:, a])
            if ticks.size:
                events.append(
                    SafetyEvent(
                        int(ticks[0]), name, "unreachable",
                        f"target not reached at {ticks.size}/{H} ticks (worst {1e3 * pos_err[ticks, a].max():.1f} mm, "
                        f"{rot_err[ticks, a].max():.1f} deg) within the joint, velocity, workspace and clearance "
                        "limits; executing the closest feasible motion",
                    )
                )

        self._load_plan(waypoints, waypoint_velocities(q0, waypoints, cfg.control_dt))
        guard = self._guard_stream(q0)
        if guard is not None:
            events.append(guard)
            waypoints = self._waypoints
        self._gripper_plan = grip
        self._gripper = grip[-1].copy()
        self._t = 0.0
        self._tick = -1
        return JointTrajectory(
            joint_names=self.joint_names, arm_names=self.arm_names, control_dt=cfg.control_dt, start=q0,
            waypoints=waypoints, gripper=grip, targets=targets, reached=reached,
            rejected=rejected, clipped=clipped, unreachable=unreachable, events=tuple(events),
        )

    def follow(self, q: np.ndarray, chunk: np.ndarray) -> np.ndarray:
        """The IK configuration after following ``chunk`` (relative to the poses at ``q``) from ``q``.

        The same per-tick IK as :meth:`map_chunk` (limits, clearance), without
        loading anything into the stream: where a chain of past ticks would
        have left the IK.
        """
        q0 = self._check_q(q)
        events: list[SafetyEvent] = []
        targets, _, _, _ = self._decode(self._parse_chunk(chunk), self.ik.ee_poses(q0), events)
        return self._solve_ticks(q0, targets, events)[0][-1]

    def _solve_ticks(self, q0: np.ndarray, targets: np.ndarray, events: list[SafetyEvent]
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Waypoints ``(H, n_joints)`` and their poses: ``ik_iterations`` IK steps per tick from the previous tick."""
        cfg = self.config
        H = targets.shape[0]
        waypoints = np.empty((H, self.joint_limits.size))
        reached = np.empty_like(targets)
        sub_dt = cfg.control_dt / cfg.ik_iterations
        q_k = q0.copy()
        poses = self.ik.wxyz_xyz(targets)  # converted once per chunk
        for i in range(H):
            self.ik.set_targets(poses[i])
            q_prev = q_k.copy()
            for _ in range(cfg.ik_iterations):
                try:
                    q_k = self.ik.solve(q_k, sub_dt)
                except IKError as exc:
                    events.append(SafetyEvent(i, None, "solver", str(exc)))
                    break
            q_k, ev = self._keep_clearance(i, q_prev, q_k)
            if ev:
                events.append(ev)
            waypoints[i] = q_k
            self.ik.ee_poses(q_k, out=reached[i])  # the kinematics the clearance step already ran at q_k
        return waypoints, reached

    def _decode(
        self, actions: np.ndarray, start: np.ndarray, events: list[SafetyEvent]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Actions ``(H, n_arms, 10)`` -> targets ``(H, n_arms, 4, 4)``, gripper, rejected and clipped flags.

        Vectorised over the chunk; a Python loop only walks the (rare) flagged entries.
        """
        cfg = self.config
        H = actions.shape[0]
        finite = np.isfinite(actions).all(axis=-1)
        safe = np.where(finite[..., None], actions, 0.0)
        R_delta, degeneracy = rot6d_to_matrix_checked(safe[..., 3:9])  # one Gram-Schmidt for both
        degenerate = degeneracy < DEGENERATE_EPS
        rejected = ~finite | degenerate
        d = safe[..., 0:3]
        d_clamped = np.clip(d, -cfg.max_translation, cfg.max_translation)
        g = safe[..., 9]
        g_clamped = np.clip(g, 0.0, 1.0)
        targets = np.zeros((H, self.n_arms, 4, 4))
        targets[..., 3, 3] = 1.0
        targets[..., :3, :3] = R_delta @ start[None, :, :3, :3]
        p = start[None, :, :3, 3] + d_clamped
        p_box = np.clip(p, self.workspace.lower, self.workspace.upper)
        clipped = np.any(p_box != p, axis=-1) & ~rejected
        targets[..., :3, 3] = p_box

        for i, a in zip(*np.nonzero(rejected | clipped | np.any(d_clamped != d, axis=-1) | (g_clamped != g))):
            arm = self.arm_names[a]
            if rejected[i, a]:
                if not finite[i, a]:
                    bad = np.flatnonzero(~np.isfinite(actions[i, a])).tolist()
                    why = f"non-finite values at action indices {bad}"
                else:
                    why = "the 6D rotation is degenerate (zero or parallel columns)"
                events.append(SafetyEvent(int(i), arm, "rejected", f"{why}; holding the previous target"))
                continue
            if np.any(d_clamped[i, a] != d[i, a]):
                events.append(SafetyEvent(
                    int(i), arm, "clamped",
                    f"translation {d[i, a].tolist()} m exceeds +-{cfg.max_translation} m per axis; clamped",
                ))
            if g_clamped[i, a] != g[i, a]:
                events.append(SafetyEvent(int(i), arm, "clamped", f"gripper command {g[i, a]} outside [0, 1]; clamped"))
            if clipped[i, a]:
                events.append(SafetyEvent(
                    int(i), arm, "clipped",
                    f"target {np.round(p[i, a], 4).tolist()} is outside the workspace box "
                    f"[{self.workspace.lower.tolist()}, {self.workspace.upper.tolist()}]; "
                    f"moved to {np.round(p_box[i, a], 4).tolist()}",
                ))
        # Rejected entries hold the previous tick's target and gripper (the chunk start before tick 0).
        if rejected.any():
            prev_T, prev_g = start.copy(), self._gripper.copy()
            for i in range(H):
                for a in range(self.n_arms):
                    if rejected[i, a]:
                        targets[i, a], g_clamped[i, a] = prev_T[a], prev_g[a]
                    prev_T[a], prev_g[a] = targets[i, a], g_clamped[i, a]
        return targets, g_clamped, rejected, clipped

    def _keep_clearance(self, tick: int, q_prev: np.ndarray, q_new: np.ndarray) -> tuple[np.ndarray, SafetyEvent | None]:
        """Shorten the step ``q_prev -> q_new`` until the arms keep the IK's clearance (exact distances).

        The IK's target is ``min_clearance + clearance_buffer``; a step may not end
        below it, or below where it started if it started inside the buffer.
        """
        if self.ik.min_clearance is None or self.ik.collision_limit is None:
            return q_new, None
        keep = self.ik.min_clearance + self.ik.config.clearance_buffer
        # Distances beyond keep never change the floor below, so queries stop there (capped at keep,
        # a clearance query measures fewer pairs), and the tries only need to know "at least floor".
        if self._last_clearance is not None and np.array_equal(self._last_clearance[0], q_prev):
            prev = self._last_clearance[1]  # the previous tick's result
        else:
            prev = self.ik.clearance(q_prev, keep)
        floor = min(keep, prev) - 1e-4
        now = self.ik.clearance(q_new, keep)
        if now >= floor:
            self._last_clearance = (q_new.copy(), now)
            return q_new, None
        for alpha in (0.5, 0.25, 0.125, 0.0625):
            q_try = q_prev + alpha * (q_new - q_prev)
            if self.ik.clearance(q_try, floor) >= floor:
                break
        else:
            q_try = q_prev
            alpha = 0.0
        self._last_clearance = None
        return q_try, SafetyEvent(
            tick, None, "clearance",
            f"IK step would bring the arms closer than {keep:.3f} m; shortened to {alpha:.3g} of it",
        )

    def _guard_stream(self, q0: np.ndarray) -> SafetyEvent | None:
        r"""Make the *streamed* commands, not only the waypoints, keep the arms' clearance.

        The stream lags and rounds the IK's joint path, so a path whose waypoints all
        keep :math:`d_{min} + b` can still pass closer. The guard runs a copy of the
        stream through the loaded chunk and on until it rests (the robot's motion if no
        further chunk arrives) and measures the clearance :math:`c` along it. A point of
        an arm moves at most :math:`\sum_j r_j |\dot q_j|` (:attr:`DifferentialIK.joint_reach`),
        so after a check the next one is due only once
        :math:`\int \sum_j r_j |\dot q_j| dt` reaches :math:`c - d_{floor}`: no
        sample in between can pass below :math:`d_{floor} = d_{min} +` ``stream_clearance_margin``.
        If the stream would cross the floor during tick :math:`k`, the chunk is cut so
        that it comes to rest at waypoint :math:`k - 1` (at the stream's current
        position for :math:`k = 0`) and checked again.
        """
        if self.ik.min_clearance is None or self.ik.collision_limit is None:
            return None
        floor = self.ik.min_clearance + self.config.stream_clearance_margin
        H = self._waypoints.shape[0]
        first = self._first_unsafe_tick(floor)
        if first is None:
            return None
        bad_tick, cut = first, first + 1
        while first is not None:
            cut = min(first, cut - 1)  # strictly earlier each time: momentum from before may be the cause
            wp = self._waypoints.copy()
            wp[cut:] = wp[cut - 1] if cut > 0 else self.stream_.state.q
            self._load_plan(wp, waypoint_velocities(q0, wp, self.config.control_dt))
            if cut == 0:
                break
            first = self._first_unsafe_tick(floor)
        where = f"waypoint {cut - 1}" if cut > 0 else "the stream's current position"
        return SafetyEvent(
            bad_tick, None, "clearance",
            f"the streamed motion would bring the arms closer than {floor:.3f} m during tick {bad_tick}; "
            f"the chunk now comes to rest at {where} (of {H} ticks)",
        )

    def _first_unsafe_tick(self, floor: float) -> int | None:
        """The first tick at which a copy of the stream, run through the loaded chunk and
        then to rest, passes below ``floor`` (``None`` if it never does).

        Per tick, Ruckig's motion towards that tick's (already sanitised) waypoint is computed
        once (:meth:`JointStream.plan`) and sampled every 5 ms for the travel bound; the (costly)
        distance query runs only when the bound says the arms may have closed the slack.
        """
        cfg = self.config
        probe = self._probe
        s = self.stream_.state
        probe.reset(s.q, s.dq, s.ddq)
        targets, velocities = self._stream_targets, self._stream_velocities
        H = targets.shape[0]
        distmax = floor + 1.0
        reach = self.ik.joint_reach
        per_tick = cfg.control_dt / cfg.stream_dt
        retarget = lambda k: int(np.ceil(k * per_tick - 1e-9))  # noqa: E731
        slack, travel = 0.0, 0.0
        for k in range(H):
            probe.set_target(targets[k], velocities[k], sanitized=True)
            last = k == H - 1
            traj = probe.plan()
            if traj is None:  # resting on its target (or refused: the live stream then holds)
                c = self.ik.clearance(probe.state.q, distmax)
                if c < floor:
                    return k
                slack, travel = c - floor, 0.0
                continue
            # step() retargets on the stream_dt grid: tick k starts at sample ceil(k control_dt / stream_dt).
            tick_span = (retarget(k + 1) - retarget(k)) * cfg.stream_dt
            span = traj.duration if last else min(tick_span, traj.duration)
            if last:
                span = min(span, cfg.control_dt + cfg.guard_rest_s)
            n = max(int(np.ceil(span / 0.005)), 1)  # |dq| is smooth (acceleration-limited): 5 ms samples
            h = span / n
            samples = [traj.at_time(h * (j + 1) if j < n - 1 else span) for j in range(n)]
            # Travel of the fastest geom point per sample, sum_j r_j |dq_j| h, for all samples at once.
            steps = (np.abs(np.array([x[1] for x in samples])) @ reach * h).tolist()
            for j, step in enumerate(steps):
                travel += step
                if travel >= slack or (last and j == n - 1):
                    c = self.ik.clearance(samples[j][0], distmax)
                    if c < floor:
                        return k
                    slack, travel = c - floor, 0.0
            if not last:
                probe.advance_along(traj, float(span))
        return None

    def solve_pose(
        self, q: np.ndarray, targets: np.ndarray, max_ticks: int = 200
    ) -> tuple[np.ndarray, bool]:
        """Iterate the limited IK towards static world ``targets`` ``(n_arms, 4, 4)``.

        Returns the final configuration and whether every end effector is within
        the mapper's tolerances. Targets outside the workspace box are clipped first.
        """
        q_k = self._check_q(q)
        targets = np.array(targets, dtype=float)
        for T in targets:
            T[:3, 3] = self.workspace.clip(T[:3, 3])
        self.ik.set_targets(targets)
        dt = self.config.control_dt / self.config.ik_iterations
        for _ in range(max_ticks * self.config.ik_iterations):
            q_next = self.ik.solve(q_k, dt)
            q_next, _ = self._keep_clearance(0, q_k, q_next)
            done = np.max(np.abs(q_next - q_k)) < 1e-7
            q_k = q_next
            if done:
                break
        reached = self.ik.ee_poses(q_k)
        pos = np.linalg.norm(reached[:, :3, 3] - targets[:, :3, 3], axis=-1)
        rot = np.rad2deg(rotation_error(reached[:, :3, :3], targets[:, :3, :3]))
        ok = bool(np.all(pos <= self.config.position_tolerance) and np.all(rot <= self.config.orientation_tolerance_deg))
        return q_k, ok

    # ------------------------------------------------------------------ streaming

    def step(self) -> JointCommand:
        """Advance the jerk-limited stream by ``stream_dt`` (see module docstring)."""
        H = self._waypoints.shape[0]
        tick = min(int(self._t / self.config.control_dt + 1e-9), H - 1)
        if tick != self._tick:
            self.stream_.set_target(self._stream_targets[tick], self._stream_velocities[tick], sanitized=True)
            self._tick = tick
        state = self.stream_.step()
        self._t += self.config.stream_dt
        return JointCommand(self._t, tick, state.q, state.dq, state.ddq, self._gripper_plan[tick].copy())

    def stream(self, duration: float | None = None) -> StreamedTrajectory:
        """Step through ``duration`` seconds (default: the rest of the current chunk)."""
        if duration is None:
            duration = self._waypoints.shape[0] * self.config.control_dt - self._t
        n = max(int(round(duration / self.config.stream_dt)), 0)
        cmds = [self.step() for _ in range(n)]
        nq = self.joint_limits.size
        stack = lambda f, w: np.array([getattr(c, f) for c in cmds]).reshape(n, w)  # noqa: E731
        return StreamedTrajectory(
            dt=self.config.stream_dt, t=np.array([c.t for c in cmds]), q=stack("q", nq), dq=stack("dq", nq),
            ddq=stack("ddq", nq), gripper=stack("gripper", self.n_arms),
        )




def waypoint_velocities(q0: np.ndarray, waypoints: np.ndarray, dt: float) -> np.ndarray:
    r"""Velocity to pass each waypoint with: the minmod of the backward and forward differences.

    :math:`v_k = \operatorname{minmod}\big((w_k - w_{k-1})/dt,\ (w_{k+1} - w_k)/dt\big)` per joint
    (the smaller magnitude when both have the same sign, else 0), with
    :math:`w_{-1} = q_0` and the last waypoint at rest. Where the path stops
    or turns back the stream arrives at rest, so it never runs past a
    waypoint the IK stopped at (a joint limit, the workspace box, the
    clearance between arms).
    """
    path = np.vstack((np.asarray(q0, dtype=float)[None], waypoints))
    back = np.diff(path, axis=0)[:-1] / dt
    fwd = np.diff(path, axis=0)[1:] / dt
    vel = np.zeros_like(waypoints)
    vel[:-1] = np.where(back * fwd > 0, np.sign(back) * np.minimum(np.abs(back), np.abs(fwd)), 0.0)
    return vel


def encode_action(start: np.ndarray, target: np.ndarray, gripper: np.ndarray | Sequence[float]) -> np.ndarray:
    r"""The canonical action ``(10 * n_arms,)`` that asks for world poses ``target`` from ``start``.

    Inverse of the mapper's decoding: :math:`d = p^* - p_0`,
    :math:`R_\Delta = R^* R_0^\top`, stored as its 6D rotation; scripted experts
    use it to act through the same interface as the policy. ``start`` and
    ``target`` are ``(n_arms, 4, 4)``; ``gripper`` is ``(n_arms,)`` in [0, 1].
    """
    from cortex_sdk.control.rotations import matrix_to_rot6d

    start = np.asarray(start, dtype=float).reshape(-1, 4, 4)
    target = np.asarray(target, dtype=float).reshape(-1, 4, 4)
    g = np.asarray(gripper, dtype=float).reshape(-1)
    if start.shape != target.shape or g.shape != (start.shape[0],):
        raise ActionShapeError(
            f"encode_action needs matching (n_arms, 4, 4) poses and (n_arms,) gripper commands, "
            f"got {start.shape}, {target.shape}, {g.shape}"
        )
    d = target[:, :3, 3] - start[:, :3, 3]
    R_delta = target[:, :3, :3] @ np.swapaxes(start[:, :3, :3], -1, -2)
    return np.concatenate((d, matrix_to_rot6d(R_delta), g[:, None]), axis=1).reshape(-1)


__all__ = [
    "MapperConfig",
    "SafetyEvent",
    "JointTrajectory",
    "JointCommand",
    "StreamedTrajectory",
    "IKActionMapper",
    "encode_action",
    "waypoint_velocities",
]
