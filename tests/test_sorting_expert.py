"""The sorting task's scripted expert on dual_ur: wall-aware grasps, bin placement, the nudge."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from cortex_sdk import registry
from cortex_sdk.contract import InterventionCause
from cortex_sdk.sim.env import Simulation
from cortex_sdk.sim.expert import (
    FINGER_HALF_THICKNESS,
    FINGER_HALF_WIDTH,
    closing_direction,
    pile_top,
    pregrasp_command,
    top_down_rotation,
)
from cortex_sdk.sim.objects import set_free_pose
from cortex_sdk.sim.scene import SimConfig
from cortex_sdk.sim.trial import run_trial
from cortex_sorting.expert import (
    CENTRING_MARGIN,
    CLEARANCE_Z,
    GRASP_WORKSPACE_MARGIN,
    PUSH_TOUCH_LOAD,
    REACH_TOL,
    RELEASE_MARGIN,
    best_grasp,
    centring_max,
    grasp_centre,
    ik_chain,
    into_workspace,
    opening_width,
    place_point,
    reachable_grasp,
    reachable_pick,
    wall_clearance,
)
from cortex_sorting.scene import SLOTS, category, item_spec, storage

BOTTLE = 0  # slot 0 is a bottle (an item: the right bin)


@pytest.fixture(scope="module")
def sim():
    s = Simulation(registry.load_embodiment("dual_ur"), registry.load_task("sorting"), SimConfig(render=False))
    yield s
    s.close()


def only(sim, slot: int, pos, quat) -> None:
    """Reset, then leave one active object at ``pos``; the others go back to storage."""
    sim.reset(0)
    for s in sim.task_state["active"]:
        set_free_pose(sim.model, sim.data, SLOTS[s], storage(sim.table, s), [1, 0, 0, 0])
    sim.task_state["active"] = [slot]
    set_free_pose(sim.model, sim.data, SLOTS[slot], pos, quat)
    mujoco.mj_forward(sim.model, sim.data)


def test_fingers_closing_through_a_wall_have_no_clearance(sim):
    sim.reset(0)
    tote = sim.layout.tote
    floor = float(tote.center[2])
    against_wall = tote.center[:2] + [0.0, tote.inner_half[1] - 0.027]
    width = 0.048
    # Closing across the wall (yaw 0 closes along y): a finger would land on or sweep through the wall.
    assert wall_clearance(sim.layout, against_wall, 0.0, width, floor + 0.024) < 0
    # Closing along the wall: free.
    assert wall_clearance(sim.layout, against_wall, np.pi / 2, width, floor + 0.024) > 0
    # An object lying on the table just outside the tote: the inner finger would sit under the tote floor.
    outside = tote.center[:2] + [0.0, tote.inner_half[1] + 0.01 + 0.026]
    assert wall_clearance(sim.layout, outside, 0.0, width, sim.table.top_z + 0.024) < 0
    # High above every wall nothing is in the way.
    assert wall_clearance(sim.layout, against_wall, 0.0, width, floor + 0.2) == np.inf


def test_items_placed_one_after_another_stand_on_the_bin_floor_while_it_has_room(sim):
    sim.reset(0)
    items = [s for s in range(len(SLOTS)) if not category(s).trash]  # the eight item slots
    sim.task_state["active"] = []
    for s in range(len(SLOTS)):
        set_free_pose(sim.model, sim.data, SLOTS[s], storage(sim.table, s), [1, 0, 0, 0])
    target = sim.layout.item_bin
    floor = float(target.center[2])
    rng = np.random.default_rng(0)
    on_floor = []
    for s in items:
        sim.task_state["active"].append(s)
        spec = item_spec(s)
        yaw = np.pi / 2  # closing along x, as most grasps in the tote
        width = 2 * min(category(s).size[:2])
        release = place_point(sim, target, s, width, yaw, 0.02, rng)
        assert np.all(np.abs(release[:2] - target.center[:2]) <= target.inner_half - 0.02)
        # Released just above the floor, not on top of an earlier item.
        on_floor.append(bool(release[2] <= floor + spec.half_height + 0.011 + 1e-9))
        # Never with a finger pressing on what lies beside it: the finger tips (0.02 below the TCP) clear
        # everything under the open fingers.
        fingers = release[:2] + np.array([[1.0], [-1.0]]) * ((width + RELEASE_MARGIN) / 2 + FINGER_HALF_THICKNESS) \
            * closing_direction(yaw)
        held = sim.object_names.index(SLOTS[s])
        assert all(release[2] - 0.02 > pile_top(sim, f, FINGER_HALF_WIDTH, floor, exclude=(held,)) for f in fingers)
        set_free_pose(sim.model, sim.data, SLOTS[s], [*release[:2], floor + spec.half_height], [1, 0, 0, 0])
        mujoco.mj_forward(sim.model, sim.data)
    # A trial's 10 to 15 objects hold 3 to 8 items, 5 on average: five stand on the floor with room for the
    # open fingers beside them; later ones go on top rather than with a finger on a standing neighbour.
    assert all(on_floor[:5]), on_floor


def test_expert_frees_a_bottle_lying_against_the_tote_wall_and_sorts_it(sim):
    task = sim.task
    tote = sim.layout.tote
    r = category(BOTTLE).size[0]
    lying_along_x = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]
    pos = [tote.center[0], tote.center[1] + tote.inner_half[1] - r - 0.004, tote.center[2] + r + 0.001]
    only(sim, BOTTLE, pos, lying_along_x)
    _, _, _, clearance = best_grasp(sim, BOTTLE)
    assert clearance < 0  # no grasp reaches it where it lies
    expert = task.expert(sim, sim.rng, None)
    obs = sim.observe()
    labels = set()
    while not task.outcome(sim).success and sim.time < 40.0:
        chunk = expert(obs)
        labels.add(expert.goal.label if expert.goal else None)
        sim.execute(chunk)
        obs = sim.observe()
    assert "push" in labels
    assert task.outcome(sim).success
    assert not [i for i in sim.interventions if i.cause == InterventionCause.COLLISION]


CUP = 5  # slot 5 is a cup (trash), 2.8 cm in radius, 7 cm tall


def test_a_standing_cup_under_a_slanted_housing_footprint_counts(sim):
    """pile_top with a rectangle footprint at a slant: a cup whose rim reaches 3 mm under the housing's side.

    The footprint test once took the absolute value of the projected half extents, which cancel at a
    slant: at 26 degrees the cup reached 1.3 cm across the rectangle instead of its 2.8 cm, the grasp was
    not raised for it, and the housing came down on its rim (seed 1002: ``right | object_01`` 379 N).
    """
    tote = sim.layout.tote
    floor = float(tote.center[2])
    angle = np.deg2rad(26.0)
    across = np.array([-np.sin(angle), np.cos(angle)])
    r, h = category(CUP).size
    centre = tote.center[:2] - 0.05 * across
    only(sim, CUP, [*(centre + 0.055 * across), floor + h + 0.001], [1, 0, 0, 0])
    top = pile_top(sim, centre, 0.0, floor, box=(0.0625, 0.03, float(angle)))
    assert top == pytest.approx(floor + 2 * h + 0.001, abs=2e-3)
    # Beyond the rectangle and the cup's reach, nothing.
    assert pile_top(sim, centre - 0.05 * across, 0.0, floor, box=(0.0625, 0.03, float(angle))) == floor


@pytest.mark.slow
def test_expert_sorts_a_development_seed_without_a_protective_stop(sim):
    # Development seed 1006 (issue 18), 13 objects, 7 of them items: before, the housing came down on a standing
    # neighbour of a slanted grasp (pile_top's footprint test, ``right | object_04`` 353-395 N, five times), a
    # held item was pressed into the bin floor on lower (169 N), the left wrist ran into its limit on the way to
    # the trash bin, and a bottle released on a pile toppled off the table. Now every object is sorted and no
    # intervention is needed.
    result = run_trial(sim, lambda s: s.task.expert(s, s.rng), seed=1006)
    assert result.success and result.credit == 1.0, result.detail
    assert result.interventions == [], [i.detail for i in result.interventions]


@pytest.fixture(scope="module")
def humanoid():
    s = Simulation(registry.load_embodiment("humanoid"), registry.load_task("sorting"), SimConfig(render=False))
    yield s
    s.close()


def test_humanoid_item_across_the_body_is_reached_by_the_near_arm_only(humanoid):
    # An item (a bottle lying along y: its one grasp closes along x) in the tote's near corner on the trash side
    # (+y): the item bin's arm (right) ends centimetres short of it, the left arm reaches it.
    tote = humanoid.layout.tote
    along_y = [np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0]
    only(humanoid, BOTTLE, [tote.center[0] - 0.11, tote.center[1] + 0.12, tote.center[2] + 0.025], along_y)
    right, left = 1, 0
    assert humanoid.layout.item_bin.center[1] < 0  # the item bin on the right arm's side
    _, yaw, width, clearance = best_grasp(humanoid, BOTTLE)
    assert reachable_grasp(humanoid, right, BOTTLE, yaw, width, clearance)[3] > REACH_TOL
    assert reachable_grasp(humanoid, left, BOTTLE, yaw, width, clearance)[3] <= REACH_TOL


def test_humanoid_release_in_the_item_bin_is_reached(humanoid):
    # The release the expert plans for an item reaches: the IK takes the arm above it and down to it within
    # REACH_TOL (the bins reach past the humanoid's workspace box).
    tote = humanoid.layout.tote
    only(humanoid, BOTTLE, [tote.center[0], tote.center[1] - 0.07, tote.center[2] + 0.046], [1, 0, 0, 0])
    arm, target = 1, humanoid.layout.item_bin
    _, yaw, width, clearance = best_grasp(humanoid, BOTTLE)
    yaw, width, _, error = reachable_grasp(humanoid, arm, BOTTLE, yaw, width, clearance)
    assert error <= REACH_TOL
    p = np.array(humanoid.data.body(SLOTS[BOTTLE]).xpos)
    grasp = np.array([*p[:2], p[2]])
    rng = np.random.default_rng(0)
    # A release yaw a quarter turn off the grasp's half turn: the left-handed wrist winding the expert had chosen.
    yaw, place, place_yaw = reachable_pick(humanoid, arm, BOTTLE, target, grasp, yaw, target.center + [0, 0, 0.06],
                                           yaw + np.pi, width, 0.02, rng, 0.0)
    assert np.all(np.abs(place[:2] - target.center[:2]) <= target.inner_half)
    up = np.array([place[0], place[1], humanoid.table.top_z + CLEARANCE_Z])
    errors, _ = ik_chain(humanoid, arm, [(up, top_down_rotation(place_yaw)), (place, top_down_rotation(place_yaw))])
    assert max(errors) <= REACH_TOL


def test_humanoid_grasp_beyond_the_workspace_box_moves_in_along_the_fingers(humanoid):
    box = humanoid.embodiment.limits.workspace
    outside = np.array([box.upper[0] + 0.002, 0.0])
    # Closing along y (yaw 0): the fingers' width lies along x, the centre moves inside by 5 mm.
    moved = into_workspace(humanoid, outside, 0.0)
    assert box.lower[0] < moved[0] <= box.upper[0] - GRASP_WORKSPACE_MARGIN + 1e-9 and moved[1] == 0.0
    # Closing along x: moving along the fingers' width does not help; the grasp stays.
    assert np.allclose(into_workspace(humanoid, outside, np.pi / 2), outside)
    inside = np.array([0.2, 0.1])
    assert np.allclose(into_workspace(humanoid, inside, 0.0), inside)


def test_humanoid_grasp_beyond_the_box_along_the_closing_direction_is_a_centring_grasp(humanoid):
    # A bottle standing 9 mm beyond the box's far end (development seed 1000 left a box at x = 0.309 m for the
    # rest of the trial): closing along x, the grasp centre comes inside the box, as far off the bottle's centre
    # as the fully open jaws allow with the far pad beyond it; the jaws then open fully.
    box = humanoid.embodiment.limits.workspace
    tote = humanoid.layout.tote
    x = box.upper[0] + 0.009
    only(humanoid, BOTTLE, [x, tote.center[1], tote.center[2] + 0.046], [1, 0, 0, 0])
    width = 2 * category(BOTTLE).size[0]
    xy = grasp_centre(humanoid, BOTTLE, np.pi / 2, width)
    assert xy[0] <= box.upper[0] - GRASP_WORKSPACE_MARGIN + 1e-9
    assert abs(xy[0] - x) <= centring_max(humanoid, width) + 1e-9
    stroke = humanoid.embodiment.arms[0].gripper.stroke
    opening = opening_width(humanoid, BOTTLE, np.pi / 2, width, xy)
    assert opening == pytest.approx(stroke - 0.025) and pregrasp_command(opening, stroke) == 0.0
    # The far pad, fully open, clears the bottle's far side.
    assert xy[0] + stroke / 2 >= x + width / 2 + CENTRING_MARGIN - 1e-9
    # Closing along y, a move along the closing direction does not bring it in: the grasp stays.
    assert np.allclose(grasp_centre(humanoid, BOTTLE, 0.0, width)[0], x)
    # Inside the box nothing changes: the object's own width.
    only(humanoid, BOTTLE, [0.2, tote.center[1], tote.center[2] + 0.046], [1, 0, 0, 0])
    xy = grasp_centre(humanoid, BOTTLE, np.pi / 2, width)
    assert np.allclose(xy, [0.2, tote.center[1]]) and opening_width(humanoid, BOTTLE, np.pi / 2, width, xy) == width


def test_joint_load_reads_the_arms_torque_fraction(sim, humanoid):
    # At rest after a reset the arms carry little; the humanoid's wrist limits (5 N m) are part of the reading.
    for s in (sim, humanoid):
        s.reset(0)
        assert 0.0 <= s.joint_load(0) < PUSH_TOUCH_LOAD


def test_humanoid_object_off_the_table_is_returned_into_reach_and_clear_of_the_others(humanoid):
    # Two objects knocked off the table at once: each comes back upright into the tote, its centre inside the
    # workspace box (the tote reaches 3.5 cm past the humanoid's near and far ends), and no two footprints overlap
    # (a spot drawn over the whole tote dropped one object onto another: a simulation fault). With half the
    # objects off the table at once there is no room left inside the box: still no overlap.
    from cortex_sorting.failures import RETURN_WALL_MARGIN
    from cortex_sorting.scene import footprint

    box, tote = humanoid.layout.workspace, humanoid.layout.tote
    for seed, half in ((0, False), (1, False), (2, False), (0, True)):
        humanoid.reset(seed)
        active = humanoid.task_state["active"]
        fallen = active[: len(active) // 2] if half else active[3:5]
        for s in fallen:
            set_free_pose(humanoid.model, humanoid.data, SLOTS[s], storage(humanoid.table, s), [1, 0, 0, 0])
        mujoco.mj_forward(humanoid.model, humanoid.data)
        record = humanoid.step()
        assert record.intervention is not None and record.intervention.cause == InterventionCause.UNRECOVERABLE
        xy = {s: humanoid.data.body(SLOTS[s]).xpos[:2].copy() for s in active}
        for s in fallen:
            assert half or (np.all(xy[s] >= box.lower[:2]) and np.all(xy[s] <= box.upper[:2])), (seed, s, xy[s])
            assert np.all(np.abs(xy[s] - tote.center[:2]) <= tote.inner_half - RETURN_WALL_MARGIN + 1e-9)
            for o in active:
                if o != s:
                    gap = np.linalg.norm(xy[s] - xy[o]) - footprint(humanoid, s) - footprint(humanoid, o)
                    assert gap > 0.0, (seed, s, o, gap)


TOY = 3  # slot 3 is a toy (a cube)


def test_humanoid_lowering_an_object_lost_on_the_way_sends_the_arm_nowhere(humanoid):
    # The object is not in the gripper (it lies in the tote) when the carry reaches the bin: no lowering move
    # (measured as if held, the TCP went to z = 0.30 m, above the box); the release is where the TCP is.
    from cortex_sdk.sim.expert import Move
    from cortex_sorting.expert import lower_moves

    tote = humanoid.layout.tote
    only(humanoid, TOY, [0.2, tote.center[1], tote.center[2] + 0.023], [1, 0, 0, 0])
    bin_ = humanoid.layout.item_bin
    lower = Move([None, np.array([*bin_.center[:2], bin_.center[2] + 0.04])], [None, None], [0.0, 0.5], label="lower")
    gen = lower_moves(humanoid, 1, lower, TOY, float(bin_.center[2]), 0.02)
    with pytest.raises(StopIteration) as done:
        next(gen)
    assert np.allclose(done.value.value, humanoid.ee_poses()[1][:3, 3])
