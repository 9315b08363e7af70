r"""Jerk-limited joint streaming with Ruckig.

A chunk of IK waypoints arrives at the control rate (30 Hz); the robot's
position actuators want a smooth command at the physics / servo rate (the
stream period ``dt``, 2 ms by default). :class:`JointStream` holds the
commanded state :math:`(q, \dot q, \ddot q)` and, every ``dt``, asks Ruckig
for the time-optimal jerk-limited motion from that state to the *current*
waypoint, then advances one ``dt`` along it. Retargeting to the next
waypoint each control tick streams the whole chunk without Ruckig's
(cloud-only) intermediate waypoints. Intermediate waypoints are passed with
the path's velocity there (:func:`waypoint_velocities`), the last at rest:
with zero target velocity everywhere the stream would brake towards every
waypoint and trail the path by about :math:`v^2 / 2a`. :class:`ChunkStream`
does this for one chunk: during control tick :math:`k` it retargets to
waypoint :math:`k` and returns a :class:`JointCommand` per ``dt``.

Guarantees (per degree of freedom, at every sample):

* :math:`|\dot q| \le v_{max}`, :math:`|\ddot q| \le a_{max}`, and the
  finite-difference jerk :math:`|\ddot q_{k+1} - \ddot q_k|/dt \le j_{max}`
  (Ruckig's profiles are piecewise constant in jerk);
* :math:`q_{min} \le q \le q_{max}`: Ruckig's community version has no
  position limits, so targets are clipped into the limits and the stream
  relies on Ruckig's profiles towards a target at rest inside them; every
  sample is still checked and, should one ever cross a limit, clamped and
  counted in :attr:`JointStream.fault_count` (the property tests assert it
  stays 0).

The DoFs are phase-synchronised (time-synchronised where a phase profile is
impossible) so the commanded path stays close to the IK's straight joint
steps; the mapper checks the streamed path of a two-arm chunk against the arms' clearance
(:mod:`cortex_sdk.control.guard`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import ruckig

from cortex_sdk.contract import JointLimits
from cortex_sdk.errors import ConfigError, SafetyError


@dataclasses.dataclass(frozen=True)
class StreamState:
    """The commanded joint state after one stream step."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray


class JointStream:
    """Jerk-limited streaming towards a retargetable joint waypoint.

    Args:
        limits: joint limits; the velocity, acceleration and jerk bounds are
            those Ruckig plans with.
        dt: stream period in seconds (one Ruckig update per call of :meth:`step`).
    """

    def __init__(self, limits: JointLimits, dt: float = 0.002) -> None:
        if not 0 < dt <= 0.1:
            raise ConfigError(f"stream period dt = {dt} s must lie in (0, 0.1]")
        self.limits = limits
        self.dt = float(dt)
        n = limits.size
        self._otg = ruckig.Ruckig(n, self.dt)
        self._inp = ruckig.InputParameter(n)
        self._out = ruckig.OutputParameter(n)
        self._inp.max_velocity = limits.velocity.tolist()
        self._inp.max_acceleration = limits.acceleration.tolist()
        self._inp.max_jerk = limits.jerk.tolist()
        self._inp.synchronization = ruckig.Synchronization.Phase
        self._target = None  # type: np.ndarray | None
        self._traj = ruckig.Trajectory(n)  # plan()'s, reused
        self._v_pass = 0.95 * limits.velocity  # sanitize_targets' constants
        self._two_a = 2 * limits.acceleration
        self.fault_count = 0
        self.reset(np.clip(np.zeros(n), limits.lower, limits.upper))

    @property
    def size(self) -> int:
        return self.limits.size

    def reset(self, q: np.ndarray, dq: np.ndarray | None = None, ddq: np.ndarray | None = None) -> None:
        """Start from state ``(q, dq, ddq)`` (velocity and acceleration default to rest)."""
        n = self.size
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (n,) or not np.all(np.isfinite(q)):
            raise SafetyError(f"stream reset needs {n} finite joint positions, got {q}")
        dq = np.zeros(n) if dq is None else np.asarray(dq, dtype=float)
        ddq = np.zeros(n) if ddq is None else np.asarray(ddq, dtype=float)
        q = np.clip(q, self.limits.lower, self.limits.upper)
        self._inp.current_position = q.tolist()
        self._inp.current_velocity = dq.tolist()
        self._inp.current_acceleration = ddq.tolist()
        self._state = StreamState(q.copy(), dq.copy(), ddq.copy())
        self.set_target(q)

    def advance_along(self, traj: "ruckig.Trajectory", t: float) -> None:
        """Move the commanded state to ``traj.at_time(t)`` of a :meth:`plan`, keeping the target
        (how a preview follows its own plan without stepping every ``dt``)."""
        q, dq, ddq = traj.at_time(t)  # lists, as Ruckig's input takes them
        self._inp.current_position = q
        self._inp.current_velocity = dq
        self._inp.current_acceleration = ddq
        self._state = StreamState(np.array(q), np.array(dq), np.array(ddq))
        self._at_rest_on_target = False

    @property
    def state(self) -> StreamState:
        return self._state

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    def sanitize_targets(self, q_targets: np.ndarray, dq_targets: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        r"""Targets ``(..., n)`` and target velocities as :meth:`set_target` loads them, for any leading shape.

        Positions are clipped into the limits, velocities to :math:`0.95\,v_{max}`; a velocity
        component is zeroed when braking from it, :math:`\dot q^2 / 2a + \dot q\,a / j`, would
        not fit between the target and the limit it heads for, and below 1e-6 rad/s (round-off
        velocities of 1e-15 rad/s make Ruckig return NaN; they mean rest). Vectorised, so a
        whole chunk of waypoints is sanitised at once.
        """
        lim = self.limits
        q = np.asarray(q_targets, dtype=float)
        if q.shape[-1:] != (self.size,) or not np.all(np.isfinite(q)):
            raise SafetyError(f"stream targets must be {self.size} finite joint positions, got {q_targets}")
        target = np.clip(q, lim.lower, lim.upper)
        v = np.zeros_like(target) if dq_targets is None else np.asarray(dq_targets, dtype=float)
        if v.shape != target.shape or not np.all(np.isfinite(v)):
            raise SafetyError(f"stream target velocities must be {target.shape} finite numbers, got {dq_targets}")
        v = np.clip(v, -self._v_pass, self._v_pass)
        room = np.where(v > 0, lim.upper - target, target - lim.lower)
        speed = np.abs(v)
        brake = v**2 / self._two_a + speed * lim.acceleration / lim.jerk
        return target, np.where((brake < room) & (speed > 1e-6), v, 0.0)

    def set_target(self, q_target: np.ndarray, dq_target: np.ndarray | None = None, *,
                   sanitized: bool = False) -> None:
        r"""Retarget to ``q_target`` (clipped into the position limits), passed with velocity ``dq_target``.

        The target velocity (default 0: arrive at rest) lets the stream follow a moving
        waypoint without stopping at each one; see :meth:`sanitize_targets` for what is
        clipped or zeroed. ``sanitized=True``: the pair is a row of :meth:`sanitize_targets`'
        output (a chunk sanitised once), loaded as it is.
        """
        if sanitized:
            target, v = q_target, dq_target
        else:
            target, v = self.sanitize_targets(np.reshape(q_target, -1),
                                              None if dq_target is None else np.reshape(dq_target, -1))
        self._target = target
        self._inp.target_position = target.tolist()
        self._inp.target_velocity = v.tolist()
        self._inp.target_acceleration = [0.0] * self.size
        self._target_at_rest = not v.any()
        s = self._state
        self._at_rest_on_target = bool(
            self._target_at_rest
            and np.abs(s.q - target).max() < 1e-10
            and np.abs(s.dq).max() < 1e-9
            and np.abs(s.ddq).max() < 1e-9
        )

    def _update(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """One Ruckig update: the new ``(q, dq, ddq)`` if finite, else ``None``. A phase-synchronised
        problem Ruckig fails on (numerically degenerate ones do) is retried unsynchronised."""
        ok = (ruckig.Result.Working, ruckig.Result.Finished)
        out = self._out
        for unsynchronised in (False, True):
            if unsynchronised:
                self._inp.synchronization = ruckig.Synchronization.No
            try:
                result = self._otg.update(self._inp, out)
            except ruckig.RuckigError:
                result = None
            finally:
                if unsynchronised:
                    self._inp.synchronization = ruckig.Synchronization.Phase
            if result in ok:
                q, dq, ddq = np.array(out.new_position), np.array(out.new_velocity), np.array(out.new_acceleration)
                if np.isfinite(q).all() and np.isfinite(dq).all() and np.isfinite(ddq).all():
                    return q, dq, ddq
        return None

    def plan(self) -> "ruckig.Trajectory | None":
        """Ruckig's whole motion from the current state to the current target, without moving.

        ``traj.at_time(t)`` gives ``(q, dq, ddq)`` at ``t`` seconds from now, as :meth:`step`
        would reach them (up to the ``dt`` grid), and ``traj.duration`` when it arrives;
        ``None`` when the stream already rests on its target or Ruckig refuses the problem.
        Checks of the commanded path (the mapper's clearance guard) sample it instead of stepping.
        The trajectory object is reused: the next call overwrites it.
        """
        if self._at_rest_on_target:
            return None
        traj = self._traj
        ok = (ruckig.Result.Working, ruckig.Result.Finished)
        try:  # phase-synchronised first (the common case: one call), unsynchronised if Ruckig refuses
            if self._otg.calculate(self._inp, traj) in ok and np.isfinite(traj.duration):
                return traj
        except ruckig.RuckigError:
            pass
        self._inp.synchronization = ruckig.Synchronization.No
        try:
            if self._otg.calculate(self._inp, traj) in ok and np.isfinite(traj.duration):
                return traj
        except ruckig.RuckigError:
            pass
        finally:
            self._inp.synchronization = ruckig.Synchronization.Phase
        return None

    def step(self) -> StreamState:
        """Advance one period ``dt`` towards the target; returns the new commanded state."""
        s = self._state
        if self._at_rest_on_target:
            return s  # holding exactly (Ruckig can fail on problems this small)
        new = self._update()
        if new is None:
            # Ruckig refused (it should not for valid limits): hold the current position at rest.
            self.fault_count += 1
            self.reset(s.q)
            return self._state
        q, dq, ddq = new
        self._out.pass_to_input(self._inp)
        lim = self.limits
        if (q < lim.lower).any() or (q > lim.upper).any():
            self.fault_count += 1
            q = np.clip(q, lim.lower, lim.upper)
            self._inp.current_position = q.tolist()
        self._state = StreamState(q, dq, ddq)
        if self._target_at_rest and np.abs(q - self._target).max() < 1e-10 and np.abs(dq).max() < 1e-9 and np.abs(ddq).max() < 1e-9:
            self._at_rest_on_target = True
        return self._state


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


def reachable_velocities(q: np.ndarray, dq: np.ndarray, targets: np.ndarray, velocities: np.ndarray,
                         limits: JointLimits) -> np.ndarray:
    r"""Pass velocities ``(H, n)`` capped to what the stream can reach on the way to each waypoint.

    From the commanded state ``(q, dq)`` (acceleration taken as 0), waypoint :math:`k` lies
    :math:`d = |w_k - w_{k-1}|` beyond the last one, passed at :math:`u` (its capped speed in
    the same direction, else 0). Speeding up from :math:`u` to :math:`v` with zero acceleration
    at both ends takes :math:`d = \tfrac{u + v}{2}\,T`, :math:`T = (v - u)/a + a/j` once
    :math:`v - u \ge c = a^2/j`, else :math:`T = 2\sqrt{(v - u)/j}`. The largest speed that
    fits is :math:`v = \tfrac12\big(\sqrt{(c - 2u)^2 + 8ad} - c\big)` in the first case and
    :math:`v = u + y^2` with :math:`y^3 + 2uy = d\sqrt j` (one real root, Cardano) in the
    second; each :math:`|v_k|` is cut to it. Why: asked to pass a waypoint faster than it can
    accelerate to within the distance, Ruckig's time-optimal profile first runs *away* from it
    to gain the run-up. A lift that starts at rest from a grasp then drives the gripper down
    into what it holds (a Unitree Z1 pressed the item into the bin floor with 192 N before
    rising). Capped, the stream starts towards every waypoint and trails the path by the run-up.
    """
    a, j = limits.acceleration, limits.jerk
    c = a * a / j
    out = np.array(velocities, dtype=float, copy=True)
    prev_q, prev_v = np.asarray(q, dtype=float), np.asarray(dq, dtype=float)
    for k in range(out.shape[0]):
        speed, sign = np.abs(out[k]), np.sign(out[k])
        d = np.abs(targets[k] - prev_q)
        u = np.minimum(np.maximum(prev_v * sign, 0.0), speed)
        trapezoid = 0.5 * (np.sqrt((c - 2 * u) ** 2 + 8 * a * d) - c)
        half_q = 0.5 * d * np.sqrt(j)
        root = np.sqrt(half_q**2 + (2 * u / 3) ** 3)
        y = np.cbrt(half_q + root) + np.cbrt(half_q - root)
        reachable = np.where(trapezoid - u >= c, trapezoid, u + y * y)
        out[k] = sign * np.minimum(speed, reachable)
        prev_q, prev_v = targets[k], out[k]
    return out


class ChunkStream:
    """A :class:`JointStream` that follows one chunk's waypoints, one per control tick.

    :meth:`load` takes the waypoints ``(H, n)``, the velocities to pass them with
    (:func:`waypoint_velocities`) and the gripper commands ``(H, n_arms)``, and sanitises
    the waypoints for the stream once, the pass velocities capped to what the stream can reach
    from its state (:func:`reachable_velocities`). During tick ``k`` (time ``[k, k+1) * control_dt``
    after :meth:`load`) :meth:`step` retargets the stream to waypoint ``k``; after the
    last tick it comes to rest at the last waypoint. The stream's state carries over
    between loads, so motion stays continuous when a new chunk replaces an unfinished one.

    Args:
        limits: joint limits of the stream.
        control_dt: seconds per waypoint.
        stream_dt: seconds per :meth:`step`.
        n_arms: gripper commands per step.
    """

    def __init__(self, limits: JointLimits, control_dt: float, stream_dt: float, n_arms: int) -> None:
        self.joints = JointStream(limits, stream_dt)
        self.control_dt = control_dt
        n = limits.size
        self.load(np.zeros((1, n)), np.zeros((1, n)), np.zeros((1, n_arms)))

    def load(self, waypoints: np.ndarray, velocities: np.ndarray, gripper: np.ndarray) -> None:
        """Follow ``waypoints`` from now on (tick 0 starts at the next :meth:`step`)."""
        self.waypoints, self.velocities, self.gripper = waypoints, velocities, gripper
        self.targets, self.target_velocities = self.joints.sanitize_targets(waypoints, velocities)
        state = self.joints.state
        self.target_velocities = reachable_velocities(state.q, state.dq, self.targets, self.target_velocities,
                                                      self.joints.limits)
        self._t = 0.0
        self._tick = -1

    @property
    def horizon(self) -> int:
        return int(self.waypoints.shape[0])

    def step(self) -> JointCommand:
        """Advance the stream by one ``stream_dt`` towards the current tick's waypoint."""
        tick = min(int(self._t / self.control_dt + 1e-9), self.horizon - 1)
        if tick != self._tick:
            self.joints.set_target(self.targets[tick], self.target_velocities[tick], sanitized=True)
            self._tick = tick
        state = self.joints.step()
        self._t += self.joints.dt
        return JointCommand(self._t, tick, state.q, state.dq, state.ddq, self.gripper[tick].copy())

    def run(self, duration: float | None = None) -> StreamedTrajectory:
        """Step through ``duration`` seconds (default: the rest of the loaded chunk)."""
        dt = self.joints.dt
        if duration is None:
            duration = self.horizon * self.control_dt - self._t
        n = max(int(round(duration / dt)), 0)
        cmds = [self.step() for _ in range(n)]
        stack = lambda f, w: np.array([getattr(c, f) for c in cmds]).reshape(n, w)  # noqa: E731
        nq, n_arms = self.joints.size, self.gripper.shape[1]
        return StreamedTrajectory(
            dt=dt, t=np.array([c.t for c in cmds]), q=stack("q", nq), dq=stack("dq", nq),
            ddq=stack("ddq", nq), gripper=stack("gripper", n_arms),
        )


__all__ = [
    "StreamState",
    "JointStream",
    "JointCommand",
    "StreamedTrajectory",
    "ChunkStream",
    "waypoint_velocities",
    "reachable_velocities",
]
