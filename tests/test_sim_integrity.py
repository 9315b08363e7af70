"""The integrity monitor on real MuJoCo physics: provoked penetrations, speeds and energy are caught as
simulation faults that end the trial apart from the policy's failures; a sound expert trial raises none."""

from __future__ import annotations

import numpy as np
import pytest

from cortex_sdk import registry
from cortex_sdk.errors import ConfigError
from cortex_sdk.sim import SimConfig, Simulation, run_trial
from cortex_sdk.sim.expert import Move, WaypointExpert
from cortex_sdk.sim.integrity import OBJECT, IntegrityConfig
from cortex_sdk.sim.objects import set_free_pose


@pytest.fixture(scope="module")
def sim():
    s = Simulation(registry.load_embodiment("single_ur"), registry.load_task("pick_place"), SimConfig(render=False))
    yield s
    s.close()


def _hold(sim):
    """A controller that keeps the arm where it is."""
    def plan():
        yield Move([None], [None], [0.0], dwell_s=60.0)
    return WaypointExpert(plan, n_arms=1, control_dt=sim.config.control_dt)


def _item_half_height(sim) -> float:
    return float(sim.model.geom("item_geom").size[2])  # the pick_place item is a box


def test_a_sound_expert_trial_has_no_fault_and_shallow_contacts(sim):
    record = run_trial(sim, lambda s: s.task.expert(s, s.rng, None), seed=300000)
    assert record.success and record.fault is None
    deepest, pair = sim.integrity.deepest[OBJECT]
    assert 0.0 < deepest <= sim.integrity.config.max_penetration_m, pair


def test_an_item_sunk_into_a_floor_ends_the_trial_as_a_penetration_fault(sim):
    half = _item_half_height(sim)

    def factory(s):
        floor = s.layout.target
        # The item's bottom 8 mm below the target bin's floor top.
        set_free_pose(s.model, s.data, "item", np.array([*floor.center[:2], floor.center[2] + half - 0.008]),
                      np.array([1.0, 0, 0, 0]))
        return _hold(s)

    record = run_trial(sim, factory, seed=3)
    assert record.fault is not None and record.fault.startswith("penetration"), record.fault
    assert "item" in record.fault and "target_bin" in record.fault
    assert not record.success and record.interventions == []  # a fault is neither success nor intervention
    assert record.completion_time_s < 0.1  # ended at once, not at the time limit
    assert sim.fault is not None and sim.fault.kind == "penetration"


def test_a_flung_item_is_a_velocity_fault_and_a_sudden_energy_gain_an_energy_fault():
    task, arm = registry.load_task("pick_place"), registry.load_embodiment("single_ur")
    fast = Simulation(arm, task, SimConfig(render=False))
    fast.reset(4)
    vadr = fast.model.jnt_dofadr[fast.model.body("item").jntadr[0]]
    fast.data.qvel[vadr : vadr + 3] = [0.0, 0.0, 12.0]  # 12 m/s up, twice what anything here reaches
    fast.load(_hold(fast)(fast.observe()))
    record = fast.step()
    assert record.fault is not None and record.fault.kind == "velocity" and "item" in record.fault.detail

    # A gain of 0.05 J in one step against a limit of 0.01 J: 0.6 m/s given to the item out of nothing.
    gentle = Simulation(arm, task, SimConfig(render=False), integrity=IntegrityConfig(max_energy_step_j=0.01))
    gentle.reset(4)
    mass = float(gentle.model.body("item").mass[0])
    vadr = gentle.model.jnt_dofadr[gentle.model.body("item").jntadr[0]]
    gentle.data.qvel[vadr : vadr + 3] = [0.0, 0.0, np.sqrt(2 * 0.05 / mass)]
    gentle.load(_hold(gentle)(gentle.observe()))
    record = gentle.step()
    assert record.fault is not None and record.fault.kind == "energy", record.fault


def test_a_fault_stops_the_chunk(sim):
    sim.reset(5)
    half = _item_half_height(sim)
    floor = sim.layout.target
    set_free_pose(sim.model, sim.data, "item", np.array([*floor.center[:2], floor.center[2] + half - 0.008]),
                  np.array([1.0, 0, 0, 0]))
    result = sim.execute(_hold(sim)(sim.observe()))
    assert result.interrupted and len(result.steps) == 1 and result.steps[-1].fault is not None


@pytest.mark.parametrize("field", ["max_penetration_m", "max_object_speed", "max_object_spin", "max_energy_step_j"])
def test_limits_must_be_positive(field):
    with pytest.raises(ConfigError, match=f"integrity.{field}"):
        IntegrityConfig(**{field: 0.0})
