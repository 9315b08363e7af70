r"""Jerk-limited joint streaming with Ruckig.

A chunk of IK waypoints arrives at the control rate (30 Hz); the robot's
position actuators want a smooth command at the physics / servo rate (the
stream period ``dt``, 2 ms by default). :class:`JointStream` holds the
commanded state :math:`(q, \dot q, \ddot q)` and, every ``dt``, asks Ruckig
for the time-optimal jerk-limited motion from that state to the *current*
waypoint with zero target velocity, then advances one ``dt`` along it.
Retargeting to the next waypoint each control tick streams the whole chunk
without Ruckig's (cloud-only) intermediate waypoints.

Guarantees (per degree of freedom, at every sample):

* :math:`|\dot q| \le v_{max}`, :math:`|\ddot q| \le a_{max}`, and the
  finite-difference jerk :math:`|\ddot q_{k+1} - \ddot q_k|/dt \le j_{max}`
  (Ruckig's profiles are piecewise constant in jerk);
* :math:`q_{min} \le q \le q_{max}`: Ruckig's community version has no
  position limits, so the stream keeps the invariant that it can always brake
  to rest inside the limits. Targets are clipped into the limits, and each
  DoF is planned on its own (no time synchronisation), so a time-optimal
  profile towards a target inside the limits never runs past the target
  unless it was already committed further; the limits are then checked every
  sample and, should round-off ever cross them, the sample is clamped and
  counted in :attr:`JointStream.clamp_count`.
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
        self._inp.synchronization = ruckig.Synchronization.No
        self._target = None  # type: np.ndarray | None
        self.clamp_count = 0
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

    @property
    def state(self) -> StreamState:
        return self._state

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    def set_target(self, q_target: np.ndarray) -> None:
        """Retarget to ``q_target`` (clipped into the position limits), to be reached at rest."""
        q_target = np.asarray(q_target, dtype=float).reshape(-1)
        if q_target.shape != (self.size,) or not np.all(np.isfinite(q_target)):
            raise SafetyError(f"stream target must be {self.size} finite joint positions, got {q_target}")
        self._target = np.clip(q_target, self.limits.lower, self.limits.upper)
        self._inp.target_position = self._target.tolist()
        self._inp.target_velocity = [0.0] * self.size
        self._inp.target_acceleration = [0.0] * self.size

    def step(self) -> StreamState:
        """Advance one period ``dt`` towards the target; returns the new commanded state."""
        result = self._otg.update(self._inp, self._out)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            # Ruckig refused (it should not for valid limits): hold the current position at rest.
            self.clamp_count += 1
            self.reset(self._state.q)
            return self._state
        q = np.asarray(self._out.new_position)
        dq = np.asarray(self._out.new_velocity)
        ddq = np.asarray(self._out.new_acceleration)
        self._out.pass_to_input(self._inp)
        if np.any(q < self.limits.lower) or np.any(q > self.limits.upper):
            self.clamp_count += 1
            q = np.clip(q, self.limits.lower, self.limits.upper)
            self._inp.current_position = q.tolist()
        self._state = StreamState(q, dq, ddq)
        return self._state


__all__ = ["StreamState", "JointStream"]
