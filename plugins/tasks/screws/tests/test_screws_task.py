"""Screws task: success, progress and subtasks on constructed states; unrecoverable checks; the expert."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from cortex_sdk import registry
from cortex_sdk.contract import InterventionCause
from cortex_sdk.errors import ConfigError
from cortex_sdk.sim.env import Simulation
from cortex_sdk.sim.trial import run_trial
from cortex_sdk.sim.objects import set_free_pose
from cortex_sdk.sim.scene import SimConfig
from cortex_screws import SCREW_TYPES, SLOTS, Screws
from cortex_screws.checks import compartment, upright


@pytest.fixture(scope="module")
def sim():
    s = Simulation(registry.load_embodiment("dual_ur"), Screws(), SimConfig(render=False))
    yield s
    s.close()


def put_in_compartment(sim, slot: int, compartment: int) -> None:
    cell = sim.layout.toolbox.compartments[compartment]
    set_free_pose(sim.model, sim.data, SLOTS[slot], [*cell.center[:2], cell.center[2] + 0.0005],
                  [1, 0, 0, 0])
    mujoco.mj_forward(sim.model, sim.data)


def test_reset_stands_every_type_apart_in_reach(sim):
    sim.reset(3)
    active = sim.task_state["active"]
    assert 5 <= len(active) <= 7
    assert {s % len(SCREW_TYPES) for s in active} == set(range(len(SCREW_TYPES)))
    xy = np.array([sim.data.body(SLOTS[s]).xpos[:2] for s in active])
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(active))
    assert gaps.min() >= 0.07 - 1e-9
    box = sim.embodiment.limits.workspace
    assert np.all(xy >= box.lower[:2]) and np.all(xy <= box.upper[:2])
    assert all(upright(sim, s) for s in active)  # settled standing on their heads
    assert sim.task.outcome(sim).credit == 0.0 and sim.task.unrecoverable(sim) == []


def test_credit_progress_and_subtask_count_placements(sim):
    sim.reset(5)
    task, active = sim.task, sim.task_state["active"]
    assert task.progress(sim) == 0.0 and task.subtask_index(sim) == 0
    for slot in active[:2]:
        put_in_compartment(sim, slot, slot % len(SCREW_TYPES))
    out = task.outcome(sim)
    assert not out.success and out.credit == pytest.approx(2 / len(active))
    assert out.detail == f"2/{len(active)} screws placed"
    assert task.progress(sim) == pytest.approx(2 / len(active))
    for slot in active[2:]:
        put_in_compartment(sim, slot, slot % len(SCREW_TYPES))
    out = task.outcome(sim)
    assert out.success and out.credit == 1.0 and task.progress(sim) == 1.0


def test_wrong_compartment_is_unrecoverable_and_the_fix_takes_it_out(sim):
    sim.reset(7)
    slot = sim.task_state["active"][0]
    put_in_compartment(sim, slot, (slot + 1) % len(SCREW_TYPES))
    reasons = sim.task.unrecoverable(sim)
    assert len(reasons) == 1 and "wrong compartment" in reasons[0] and SLOTS[slot] in reasons[0]
    assert sim.task.outcome(sim).credit == 0.0  # a wrong placement earns nothing
    remedy = sim.task.recover(sim, reasons, sim.rng)
    assert SLOTS[slot] in remedy
    assert compartment(sim, slot) == -1 and sim.task.unrecoverable(sim) == []


def test_out_of_reach_and_lying_screws_are_unrecoverable(sim):
    sim.reset(8)
    a, b = sim.task_state["active"][:2]
    set_free_pose(sim.model, sim.data, SLOTS[a], [sim.table.center[0], 2.0, 0.01], [1, 0, 0, 0])
    lying = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # axis turned 90 degrees onto the table
    xy = sim.data.body(SLOTS[b]).xpos[:2].copy()
    set_free_pose(sim.model, sim.data, SLOTS[b], [*xy, 0.01], lying)
    mujoco.mj_forward(sim.model, sim.data)
    reasons = sim.task.unrecoverable(sim)
    assert any("out of reach" in r and SLOTS[a] in r for r in reasons)
    assert any("on its side" in r and SLOTS[b] in r for r in reasons)
    sim.task.recover(sim, reasons, sim.rng)
    assert sim.task.unrecoverable(sim) == []
    assert upright(sim, a) and upright(sim, b)


def test_expert_places_every_screw(sim):
    result = run_trial(sim, lambda s: s.task.expert(s, s.rng), seed=1000)
    assert result.success and result.credit == 1.0, result.detail
    assert result.interventions == []
    assert result.completion_time_s < Screws.thresholds.time_limit_s


def test_wrong_compartment_injection_is_a_labelled_intervention(sim):
    sim.reset(1001)
    expert = sim.task.expert(sim, sim.rng, failure="wrong_compartment")
    obs = sim.observe()
    while sim.time < 20.0 and not sim.interventions:
        sim.execute(expert(obs))
        obs = sim.observe()
    assert sim.interventions, "the injected wrong placement was never flagged"
    event = sim.interventions[0]
    assert event.cause is InterventionCause.UNRECOVERABLE and "wrong compartment" in event.detail


def test_unknown_failure_is_refused(sim):
    sim.reset(0)
    with pytest.raises(ConfigError, match="has no failure mode"):
        sim.task.expert(sim, sim.rng, failure="melted_screw")
