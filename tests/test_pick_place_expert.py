"""The pick_place expert's grasp near the source bin's walls (single_ur, the project gripper).

The item may lie 4.5 cm from a wall (``reset``'s margin) with the closing direction pointing at it. Opened
by the default 2.5 cm margin and centred on the item, a finger then lands on the wall's top: a protective
stop (seed 50000, 610 N). The expert shifts the grasp centre away from the wall instead
(:func:`~cortex_sdk.sim.expert.wall_safe_offset`).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import cortex_pick_place.expert as pick_place_expert
from cortex_pick_place.scene import ITEM
from cortex_sdk import registry
from cortex_sdk.control.rotations import yaw_quat
from cortex_sdk.sim.env import Simulation
from cortex_sdk.sim.expert import FINGER_HALF_WIDTH, FINGER_THICKNESS, closing_direction, wall_safe_offset
from cortex_sdk.sim.objects import set_free_pose
from cortex_sdk.sim.scene import SimConfig
from cortex_sdk.sim.trial import run_trial

WALL_MARGIN = 0.045
"""The item's closest approach to a source-bin wall (cortex_pick_place.scene.reset)."""


@pytest.fixture(scope="module")
def sim():
    task = registry.load_task("pick_place")
    s = Simulation(registry.load_embodiment("single_ur"), task, SimConfig(render=False))
    yield s
    s.close()


def _clearances(box, xy, yaw, delta, margin=0.025):
    """(wall, item) clearance (m) of the open fingers of a grasp centred ``delta`` along the closing direction."""
    d = closing_direction(yaw)
    n = np.array([-d[1], d[0]])
    c = np.asarray(xy) + delta * d
    outer = (ITEM.grasp_width + margin) / 2 + FINGER_THICKNESS
    corners = np.array([c + s * outer * d + b * FINGER_HALF_WIDTH * n for s in (1, -1) for b in (1, -1)])
    wall = float((box.inner_half - np.abs(corners - box.center[:2])).min())
    return wall, margin / 2 - abs(delta)


def test_open_fingers_clear_the_walls_and_the_item_wherever_the_item_lies(sim):
    sim.reset(0)
    box = sim.layout.source
    rng = np.random.default_rng(0)
    shifted = 0
    for _ in range(500):
        xy = box.random_xy(rng, WALL_MARGIN)
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        delta = wall_safe_offset(box, xy, yaw, ITEM.grasp_width)
        wall, item = _clearances(box, xy, yaw, delta)
        # Both clear by more than the 3.5 mm per pad that the narrowed opening left (3.6 mm at worst sampled).
        assert min(wall, item) >= 0.0035, (xy, yaw, delta, wall, item)
        centred_wall, centred_item = _clearances(box, xy, yaw, 0.0)
        if centred_wall >= centred_item:  # the walls do not bind: the grasp stays centred on the item
            assert delta == 0.0, (xy, yaw, delta)
        else:
            shifted += 1
            assert min(wall, item) > centred_wall - 1e-9  # the shift only ever gains clearance
    assert 0 < shifted < 250  # near the walls only


def _trial_at_the_wall(sim):
    """The item 4.5 cm from the -y wall, closing direction along y (yaw 0): the worst case of reset."""
    task = sim.task
    box = sim.layout.source

    def expert_at_the_wall(s):
        xy = [box.center[0], box.center[1] - box.inner_half[1] + WALL_MARGIN]
        set_free_pose(s.model, s.data, ITEM.name, [*xy, box.center[2] + ITEM.half_height + 0.002], yaw_quat(0.0))
        mujoco.mj_forward(s.model, s.data)
        return task.expert(s, s.rng, None)

    return run_trial(sim, expert_at_the_wall, seed=0, method="expert", time_limit_s=20.0)


def test_expert_grasps_beside_a_wall_without_a_protective_stop(sim):
    record = _trial_at_the_wall(sim)
    assert record.success and record.interventions == [], record.interventions


def test_a_centred_grasp_beside_a_wall_trips_the_protective_stop(sim, monkeypatch):
    """The fault the shift removes is real: centred on the item, a finger lands on the wall."""
    monkeypatch.setattr(pick_place_expert, "wall_safe_offset", lambda *a, **k: 0.0)
    record = _trial_at_the_wall(sim)
    details = [i.detail for i in record.interventions]
    assert any("protective stop" in d and "source_bin" in d for d in details), details


def test_grasp_point_is_the_item_centre_in_the_middle_and_shifted_away_from_a_near_wall(sim):
    """``grasp_point`` (what the expert closes on, and what benchmarks/policy.py's grasp_error measures
    against) is the item's centre away from the walls, and beside the -y wall lies on the item's far side."""
    sim.reset(0)
    box = sim.layout.source
    for xy, away_from_wall in (([box.center[0], box.center[1]], False),
                               ([box.center[0], box.center[1] - box.inner_half[1] + WALL_MARGIN], True)):
        set_free_pose(sim.model, sim.data, ITEM.name, [*xy, box.center[2] + ITEM.half_height], yaw_quat(0.0))
        mujoco.mj_forward(sim.model, sim.data)
        grasp = pick_place_expert.grasp_point(sim)
        shift = grasp[:2] - np.asarray(xy)
        if away_from_wall:
            assert shift[1] > 0.003 and abs(shift[0]) < 1e-9, shift  # along the closing direction (y at yaw 0)
            wall, item = _clearances(box, xy, 0.0, shift[1])
            assert min(wall, item) >= 0.0035
        else:
            np.testing.assert_allclose(shift, 0.0, atol=1e-9)
