"""Human-intervention detectors of the paper's evaluation protocol.

Three conditions count as an intervention (DESIGN.md section 4):

1. **Safety-critical collision**: a robot link (not its gripper) touches the
   environment, the two arms touch, an arm hits the robot's own body, or
   the UR-style protective stop trips: a pair's summed normal force
   (robot-environment, robot-object, object-environment) or a saturated
   joint torque beyond the task's :class:`~cortex_sdk.contract.ProtectiveStop`.
2. **Persistent deadlock**: over the task's ``deadlock_s`` window the end
   effectors keep moving (path length above ``motion_m``) while task
   progress rises by less than ``progress_eps``; or, over half that window,
   they oscillate (path length more than ``oscillation_ratio`` times the net
   displacement) without progress.
3. **Unrecoverable scene state**: the task's own check
   (:meth:`~cortex_sdk.contract.Task.unrecoverable`), e.g. an item off the
   table.

Detectors only decide; the simulator applies the minimum remedy (re-home the
arms; the task returns the item into reach) and logs an
:class:`~cortex_sdk.contract.Intervention`.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from cortex_sdk.config import Config, require
from cortex_sdk.contract import InterventionCause, ProtectiveStop
from cortex_sdk.sim.telemetry import StepTelemetry


@dataclasses.dataclass
class InterventionConfig(Config):
    """Detector settings of the harness; the force and torque limits are the task's
    (``Thresholds.protective_stop``)."""

    arm_arm_force: float = 0.5
    """Any contact between two arms above this force (N) is safety-critical."""
    progress_eps: float = 0.02
    motion_m: float = 0.25
    oscillation_ratio: float = 4.0
    enabled: bool = True

    def __post_init__(self) -> None:
        require(self.progress_eps >= 0, "interventions.progress_eps must be >= 0")
        require(self.motion_m > 0, "interventions.motion_m must be > 0")
        require(self.oscillation_ratio > 1, "interventions.oscillation_ratio must be > 1")


def collision_reason(t: StepTelemetry, config: InterventionConfig, stop: ProtectiveStop | None = None) -> str | None:
    """Why this step's contacts are a safety-critical collision, or None (``stop``: the task's limits,
    :class:`~cortex_sdk.contract.ProtectiveStop`'s defaults if None)."""
    stop = stop or ProtectiveStop()
    if t.arm_arm_force > config.arm_arm_force:
        return f"arm-arm contact ({t.arm_arm_force:.1f} N)"
    if t.self_force > config.arm_arm_force:
        return f"self-collision ({t.self_force:.1f} N)"
    if t.link_env_contact:
        return f"robot link hit the environment ({t.robot_env_force:.1f} N)"
    for kind, value in (("robot_env", t.robot_env_pair_force), ("robot_object", t.robot_object_pair_force),
                        ("object_env", t.object_env_pair_force)):
        if value > stop.force_n:
            pair = t.pressing.get(kind, kind.replace("_", "-"))
            return f"protective stop: {pair} pressed with {value:.0f} N > {stop.force_n:.0f} N"
    if t.torque_saturated_s >= stop.torque_hold_s:
        return (f"protective stop: joint {t.saturated_joint} at its torque limit for {t.torque_saturated_s:.2f} s "
                f">= {stop.torque_hold_s:.2f} s")
    return None


class DeadlockDetector:
    """Motion without progress over a window, or oscillation, from (time, progress, ee) samples."""

    def __init__(self, window_s: float, config: InterventionConfig):
        require(window_s > 0, "deadlock window must be > 0 s")
        self.window_s = window_s
        self.config = config
        self.samples: collections.deque[tuple[float, float, np.ndarray]] = collections.deque()

    def reset(self) -> None:
        self.samples.clear()

    def update(self, time_s: float, progress: float, ee_positions: np.ndarray) -> str | None:
        self.samples.append((time_s, progress, np.asarray(ee_positions, dtype=float).reshape(-1, 3).copy()))
        while self.samples and time_s - self.samples[0][0] > self.window_s:
            self.samples.popleft()
        if time_s - self.samples[0][0] < self.window_s * 0.98:
            return None  # not a full window of history yet
        reason = self._judge(list(self.samples), self.window_s)
        if reason:
            return reason
        half = [s for s in self.samples if time_s - s[0] <= self.window_s / 2]
        return self._judge(half, self.window_s / 2, oscillation_only=True)

    def _judge(self, samples, window: float, oscillation_only: bool = False) -> str | None:
        progress = np.array([s[1] for s in samples])
        if progress.max() - progress[0] >= self.config.progress_eps:
            return None
        ee = np.stack([s[2] for s in samples])  # (T, arms, 3)
        path = float(np.linalg.norm(np.diff(ee, axis=0), axis=-1).sum(axis=0).max())
        net = float(np.linalg.norm(ee[-1] - ee[0], axis=-1).max())
        if path > self.config.motion_m * 0.5 and path > self.config.oscillation_ratio * max(net, 1e-3):
            return f"oscillation: {path:.2f} m of motion, {net:.2f} m net, no progress in {window:.0f} s"
        if not oscillation_only and path > self.config.motion_m:
            return f"deadlock: {path:.2f} m of motion without progress for {window:.0f} s"
        return None


__all__ = ["InterventionCause", "InterventionConfig", "DeadlockDetector", "collision_reason"]
