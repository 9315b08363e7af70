"""Shoebox task: steps, progress and subtasks on constructed states; unrecoverable checks; the expert."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from cortex_sdk import registry
from cortex_sdk.errors import ConfigError
from cortex_sdk.sim.env import Simulation
from cortex_sdk.sim.trial import run_trial
from cortex_sdk.sim.objects import set_free_pose, yaw_quat
from cortex_sdk.sim.scene import SimConfig
from cortex_shoebox import LID_OPEN, Shoebox
from cortex_shoebox.checks import lid_angle, lid_open, paper_crease, paper_creased, paper_delivered, paper_out, steps
from cortex_shoebox.scene import PAPER_SEGMENTS, SHOES, box_frame, lay_paper


@pytest.fixture(scope="module")
def sim():
    s = Simulation(registry.load_embodiment("dual_ur"), Shoebox(), SimConfig(render=False))
    yield s
    s.close()


def settle(sim, seconds=0.5):
    for _ in range(int(seconds / sim.model.opt.timestep)):
        mujoco.mj_step(sim.model, sim.data)


def open_lid(sim):
    sim.layout.box.set_lid(sim.model, sim.data, np.deg2rad(108))
    mujoco.mj_forward(sim.model, sim.data)


PAPER_IN_BIN = {"paper_free": [0.00795, -0.00795, 0.11138, 0.82914, -0.16874, -0.4076, -0.3434],
                "paper_crease": [2.17322], "paper_fold_a": [-0.73633], "paper_fold_b": [0.38117]}
"""The sheet as the expert leaves it in the left bin on seed 1000 (its root relative to the bin's floor centre):
standing on its edges, crease up. 24 cm long and 23 cm wide unfolded, it fits the bin's 22 cm square only so;
laid in flat or as an open tent it rests on the rim, which is not out."""


def paper_to_bin(sim):
    b = sim.layout.paper_bin
    for joint, q in PAPER_IN_BIN.items():
        jid = sim.model.joint(joint).id
        adr, dof = sim.model.jnt_qposadr[jid], sim.model.jnt_dofadr[jid]
        sim.data.qpos[adr:adr + len(q)] = q
        sim.data.qvel[dof:dof + (6 if len(q) == 7 else 1)] = 0.0
        if len(q) == 7:
            sim.data.qpos[adr:adr + 3] += b.center
    mujoco.mj_forward(sim.model, sim.data)


def shoe_to_bin(sim, shoe, dx):
    b = sim.layout.shoe_bin
    set_free_pose(sim.model, sim.data, shoe, [b.center[0] + dx, b.center[1], b.center[2] + 0.002], yaw_quat(np.pi / 2))
    mujoco.mj_forward(sim.model, sim.data)


def test_reset_closes_the_box_with_paper_over_both_shoes(sim):
    sim.reset(4)
    task = sim.task
    # Shut: the paper's fold may prop the lid up by a degree or two.
    assert abs(lid_angle(sim)) < 0.05 and not lid_open(sim)
    assert paper_creased(sim)
    crease, _ = paper_crease(sim)
    for shoe in SHOES:
        p = sim.data.body(shoe).xpos
        assert crease[2] > p[2] + 0.05  # the paper lies above the shoes
    assert steps(sim) == [False] * 4 and task.outcome(sim).credit == 0.0
    assert type(task.outcome(sim).success) is bool  # JSON-ready
    assert task.unrecoverable(sim) == []


def test_seeded_randomisation_differs_between_seeds(sim):
    sim.reset(1)
    a = (sim.data.body("shoebox").xquat.copy(), paper_crease(sim)[0], sim.data.body("shoe_a").xpos.copy())
    sim.reset(2)
    b = (sim.data.body("shoebox").xquat.copy(), paper_crease(sim)[0], sim.data.body("shoe_a").xpos.copy())
    assert all(not np.allclose(x, y) for x, y in zip(a, b))


def test_steps_credit_progress_and_subtasks_follow_the_order(sim):
    sim.reset(6)
    task = sim.task
    assert task.subtask_index(sim) == 0
    p0 = task.progress(sim)
    open_lid(sim)
    assert lid_open(sim) and task.subtask_index(sim) == 1
    assert task.outcome(sim).credit == 0.25 and 0.25 <= task.progress(sim) < 0.5 and task.progress(sim) > p0
    paper_to_bin(sim)
    settle(sim)
    assert paper_out(sim) and task.subtask_index(sim) == 2
    assert task.outcome(sim).credit == 0.5
    shoe_to_bin(sim, "shoe_a", 0.05)
    settle(sim)
    assert task.subtask_index(sim) == 3 and task.outcome(sim).credit == 0.75
    assert not task.outcome(sim).success
    shoe_to_bin(sim, "shoe_b", -0.05)
    settle(sim)
    out = task.outcome(sim)
    assert out.success and out.credit == 1.0 and task.progress(sim) == 1.0
    assert out.detail == "all four steps done"


def test_a_sheet_resting_on_the_rim_is_not_out(sim):
    """Dropped in as an open tent along the bin's side, the sheet (24 cm) lands on the walls (22 cm apart) and
    rests on the rim: the old test (segment centres inside) passed it, the strict one does not."""
    from cortex_sdk.sim.success import body_bounds

    sim.reset(6)
    open_lid(sim)
    b = sim.layout.paper_bin
    lay_paper(sim, np.array([*b.center[:2], b.center[2] + 0.12]), np.eye(3), np.deg2rad(52))
    mujoco.mj_forward(sim.model, sim.data)
    settle(sim, 1.0)
    lowest = min(body_bounds(sim.model, sim.data, seg)[0][2] for seg in PAPER_SEGMENTS)
    assert lowest == pytest.approx(b.center[2] + b.wall_height, abs=0.003)  # on the rim, not in the bin
    assert paper_delivered(sim) and not paper_out(sim)
    assert sim.task.outcome(sim).credit == 0.25


def test_a_lid_short_of_vertical_is_not_open(sim):
    sim.reset(6)
    sim.layout.box.set_lid(sim.model, sim.data, LID_OPEN - 0.2)
    mujoco.mj_forward(sim.model, sim.data)
    assert not lid_open(sim)
    assert lid_angle(sim) == pytest.approx(LID_OPEN - 0.2, abs=1e-6)


def test_shoe_off_the_table_is_unrecoverable_and_put_back(sim):
    sim.reset(9)
    set_free_pose(sim.model, sim.data, "shoe_b", [sim.table.center[0], 2.0, -0.5], [1, 0, 0, 0])
    mujoco.mj_forward(sim.model, sim.data)
    reasons = sim.task.unrecoverable(sim)
    assert reasons == ["shoe_b fell out of reach"]
    assert "shoe_b" in sim.task.recover(sim, reasons, sim.rng)
    assert sim.task.unrecoverable(sim) == []
    local = box_frame(sim)[1].T @ (sim.data.body("shoe_b").xpos - box_frame(sim)[0])
    assert np.all(np.abs(local[:2]) < sim.layout.box.inner_half)  # back inside the box


def test_flattened_paper_is_unrecoverable_and_recreased(sim):
    sim.reset(10)
    task = sim.task
    crease, _ = paper_crease(sim)
    lay_paper(sim, np.array([crease[0], crease[1] - 0.5, sim.table.top_z + 0.01]), np.eye(3), 0.0)
    sim.data.qpos[sim.model.jnt_qposadr[sim.model.joint("paper_crease").id]] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    reasons = task.unrecoverable(sim)
    assert reasons == ["the packing paper lies flat with no crease to pinch"]
    task.recover(sim, reasons, sim.rng)
    assert paper_creased(sim) and task.unrecoverable(sim) == []


def test_expert_unpacks_the_box_without_a_protective_stop(sim):
    # Development seed 1002 (issue 18): the lid swung open along its hinge circle, the sheet lifted by
    # its fold, folded in the air and stood on the bin floor, the shoes released above the bin: no press
    # reaches the protective stop, and no other intervention is needed.
    result = run_trial(sim, lambda s: s.task.expert(s, s.rng), seed=1002)
    assert result.success and result.credit == 1.0, result.detail
    assert result.interventions == [], [i.detail for i in result.interventions]
    assert result.completion_time_s < Shoebox.thresholds.time_limit_s


def test_shoe_paths_go_around_the_open_lid(sim):
    # Development seed 1003 (box turned): opened to the push's end (102 degrees), the lid's right end stood
    # in the straight path from above a shoe to above the bin (``right | shoebox_lid`` 378 N, the shoe
    # dropped). The waypoints back off in front of the lid, and every leg's footprint clears it.
    from cortex_shoebox.expert import HAND_RADIUS, LID_MARGIN, SHOE_REACH, around_lid, lid_footprint, rect_gap

    sim.reset(1003)
    sim.layout.box.set_lid(sim.model, sim.data, np.deg2rad(102))
    mujoco.mj_forward(sim.model, sim.data)
    hull, _, _ = lid_footprint(sim)
    start, end = np.array([0.44, 0.0, 0.24]), np.array([0.55, -0.42, 0.24])
    ext = np.array([SHOE_REACH, HAND_RADIUS])
    path = [start, *around_lid(sim, start, end, ext), end]
    assert len(path) == 4
    for p, q in zip(path[1:-1], path[2:-1]):  # the lane's leg
        for t in np.linspace(0, 1, 20):
            assert rect_gap(hull, p + t * (q - p), ext + LID_MARGIN) > -1e-6
    assert path[1][0] < start[0] and path[2][1] == end[1]
    sim.reset(1003)  # closed: nothing in the way
    assert around_lid(sim, start, end, ext) == []


def test_wrong_side_injection_leaves_the_lid_shut_first(sim):
    sim.reset(1003)
    expert = sim.task.expert(sim, sim.rng, failure="wrong_side")
    obs = sim.observe()
    angles, labels = [], []
    # The first, wrong-side attempt: it ends when it has run through (the lifting arm parks for the
    # push), or when pressing the hinge side of the lid is stopped as a collision.
    while sim.time < 25.0 and "park clear of the lid" not in labels and not sim.interventions:
        sim.execute(expert(obs))
        obs = sim.observe()
        labels.append(expert.goal.label if expert.goal else "")
        angles.append(lid_angle(sim))
    assert any(label.startswith("lift lid to") for label in labels)
    assert max(angles) < 0.1 and not lid_open(sim)  # lifting at the hinge side opens nothing
    assert sim.task.outcome(sim).credit == 0.0


def test_unknown_failure_is_refused(sim):
    sim.reset(0)
    with pytest.raises(ConfigError, match="has no failure mode"):
        sim.task.expert(sim, sim.rng, failure="lid_melted")
