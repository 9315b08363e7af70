"""The UR-style protective stop on real MuJoCo physics: the closed gripper driven through the real control
path into a bin floor, and into the shoebox's lid (an object, not a fixture), is stopped; a task's own limits
are the ones applied."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cortex_sdk import registry
from cortex_sdk.contract import InterventionCause, ProtectiveStop, Thresholds
from cortex_sdk.errors import ConfigError
from cortex_sdk.sim import SimConfig, Simulation
from cortex_sdk.sim.expert import Move, WaypointExpert, top_down_rotation
from cortex_sdk.sim.interventions import InterventionConfig, collision_reason
from cortex_sdk.sim.telemetry import StepTelemetry


def press(sim: Simulation, arm: int, target_xy: np.ndarray, surface_z: float, seconds: float = 8.0):
    """Drive ``arm``'s closed gripper from 12 cm above ``surface_z`` to 6 cm below it, through the canonical
    chunks and the IK/stream path every controller uses; the step records until the first intervention."""
    n = sim.n_arms
    R = top_down_rotation(0.0)

    def goal(z, speed):
        positions, rotations = [None] * n, [None] * n
        positions[arm], rotations[arm] = np.array([*target_xy, z]), R
        return Move(positions, rotations, [1.0 if a == arm else 0.0 for a in range(n)], speed=speed, tolerance=0.01)

    def plan():
        yield goal(surface_z + 0.12, 0.3)
        yield goal(surface_z - 0.06, 0.05)
        yield Move([None] * n, [None] * n, [1.0] * n, dwell_s=30.0)

    controller = WaypointExpert(plan, n_arms=n, control_dt=sim.config.control_dt)
    obs, steps = sim.observe(), []
    while sim.time < seconds:
        result = sim.execute(controller(obs), ticks=sim.config.replan_ticks)
        steps += result.steps
        if steps and steps[-1].intervention is not None:
            break
        obs = sim.observe()
    return steps


def test_the_closed_gripper_pushed_into_a_bin_floor_raises_the_protective_stop():
    sim = Simulation(registry.load_embodiment("single_ur"), registry.load_task("pick_place"), SimConfig(render=False))
    sim.reset(7)
    floor = sim.layout.target
    steps = press(sim, 0, floor.center[:2] + [0.02, -0.02], floor.center[2])
    event = steps[-1].intervention
    assert event is not None and event.cause is InterventionCause.COLLISION, [s.intervention for s in steps[-3:]]
    assert event.detail.startswith("protective stop"), event.detail
    t = steps[-1].telemetry
    limit = sim.task.thresholds.protective_stop
    # Tripped by the pair's summed force (or the saturated joints) against the floor, never by chance:
    # until then no step crossed a limit.
    assert t.robot_env_pair_force > limit.force_n or t.torque_saturated_s >= limit.torque_hold_s
    if t.robot_env_pair_force > limit.force_n:
        assert "target_bin" in event.detail and t.robot_env_pair_force >= t.robot_env_force
    assert all(s.intervention is None and s.telemetry.robot_env_pair_force <= limit.force_n for s in steps[:-1])
    assert event.remedy.startswith("re-homed")
    sim.close()


def test_the_closed_gripper_pushed_into_the_shoebox_lid_raises_the_protective_stop():
    sim = Simulation(registry.load_embodiment("dual_ur"), registry.load_task("shoebox"), SimConfig(render=False))
    sim.reset(11)
    box = sim.layout.box
    plate = sim.model.geom(f"{box.lid}_plate")
    lid_centre = sim.data.geom_xpos[plate.id].copy()
    top = lid_centre[2] + plate.size[2]
    arm = int(np.argmin([np.linalg.norm(T[:2, 3] - lid_centre[:2]) for T in sim.ee_poses()]))
    steps = press(sim, arm, lid_centre[:2], top)
    event = steps[-1].intervention
    assert event is not None and event.cause is InterventionCause.COLLISION, [s.intervention for s in steps[-3:]]
    assert event.detail.startswith("protective stop"), event.detail
    t = steps[-1].telemetry
    limit = sim.task.thresholds.protective_stop
    # The lid is a free body: the press shows as a robot-object or lid-box pair force (or saturated joints).
    assert (max(t.robot_object_pair_force, t.object_env_pair_force) > limit.force_n
            or t.torque_saturated_s >= limit.torque_hold_s), t
    assert "lid" in event.detail or "joint" in event.detail, event.detail
    sim.close()


def test_a_task_sets_its_own_limits():
    t = StepTelemetry(robot_object_pair_force=120.0, pressing={"robot_object": "left | shoebox_lid"})
    assert collision_reason(t, InterventionConfig()) is None  # under the 150 N default
    strict = ProtectiveStop(force_n=100.0)
    assert "left | shoebox_lid pressed with 120 N > 100 N" in collision_reason(t, InterventionConfig(), strict)
    held = StepTelemetry(torque_saturated_s=0.2, saturated_joint="shoulder_lift_joint")
    assert "shoulder_lift_joint" in collision_reason(held, InterventionConfig())
    assert collision_reason(held, InterventionConfig(), ProtectiveStop(torque_hold_s=0.5)) is None

    task = registry.load_task("pick_place")
    custom = dataclasses.replace(task.thresholds, protective_stop=strict)
    assert Thresholds.from_dict(custom.to_dict()).protective_stop == strict  # round trip through JSON


@pytest.mark.parametrize("kwargs, field", [({"force_n": 0.0}, "force_n"), ({"torque_fraction": 1.5}, "torque_fraction"),
                                           ({"torque_hold_s": float("nan")}, "torque_hold_s")])
def test_bad_limits_are_refused(kwargs, field):
    with pytest.raises(ConfigError, match=f"protective_stop.{field}"):
        ProtectiveStop(**kwargs)
