"""Intervention detectors on constructed telemetry: they fire on the condition, and only then."""

from __future__ import annotations

import numpy as np

from cortex_sdk.sim.interventions import DeadlockDetector, InterventionConfig, collision_reason
from cortex_sdk.sim.telemetry import StepTelemetry

CFG = InterventionConfig()


def test_collision_reasons():
    assert collision_reason(StepTelemetry(), CFG) is None
    assert collision_reason(StepTelemetry(robot_env_force=20.0, robot_env_pair_force=20.0), CFG) is None  # a touch
    # The protective stop reads the pair's summed force: two 100 N contacts are a 200 N press.
    pressed = StepTelemetry(robot_env_force=100.0, robot_env_pair_force=200.0, pressing={"robot_env": "arm | bin"})
    assert "protective stop: arm | bin pressed with 200 N" in collision_reason(pressed, CFG)
    for channel in ("robot_object_pair_force", "object_env_pair_force"):
        assert "protective stop" in collision_reason(StepTelemetry(**{channel: 400.0}), CFG)
    assert "link hit" in collision_reason(StepTelemetry(link_env_contact=True, robot_env_force=5.0), CFG)
    assert "arm-arm" in collision_reason(StepTelemetry(arm_arm_force=3.0), CFG)


def _feed(detector, times, progress, ee):
    reasons = [detector.update(t, p, e) for t, p, e in zip(times, progress, ee)]
    return [r for r in reasons if r]


def test_motion_without_progress_is_a_deadlock():
    det = DeadlockDetector(window_s=5.0, config=CFG)
    t = np.arange(0, 8, 1 / 30)
    ee = np.stack([0.3 + 0.05 * t, np.zeros_like(t), 0.2 + np.zeros_like(t)], axis=1)  # steady drift, 5 cm/s
    reasons = _feed(det, t, np.zeros_like(t), ee)
    assert reasons and reasons[0].startswith("deadlock")


def test_oscillation_without_progress():
    det = DeadlockDetector(window_s=6.0, config=CFG)
    t = np.arange(0, 8, 1 / 30)
    ee = np.stack([0.4 + 0.05 * np.sin(2 * np.pi * 1.0 * t), np.zeros_like(t), 0.2 + np.zeros_like(t)], axis=1)
    reasons = _feed(det, t, np.full_like(t, 0.3), ee)
    assert reasons and reasons[0].startswith("oscillation")


def test_progress_or_stillness_is_not_a_deadlock():
    det = DeadlockDetector(window_s=5.0, config=CFG)
    t = np.arange(0, 12, 1 / 30)
    ee = np.stack([0.3 + 0.05 * t, np.zeros_like(t), 0.2 + np.zeros_like(t)], axis=1)
    assert _feed(det, t, t / 12, ee) == []  # moving and progressing
    det.reset()
    still = np.tile([0.4, 0.0, 0.2], (len(t), 1))
    assert _feed(det, t, np.zeros_like(t), still) == []  # idle: the time limit handles it
