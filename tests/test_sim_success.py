"""Strict success (cortex_sdk.sim.success) against real MuJoCo states that try to fool each task's check.

Per task, one object and the container it belongs in: sunk into the floor, held inside the container by
a real grasp of the task's own expert, resting on the rim, still moving, dropped from height. Each state
is one the old centre-in-volume check passed or could pass; the strict check must reject it, and accept
the same object once it has come to rest inside. The trial-level hold is checked on a real drop.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from cortex_sdk import registry
from cortex_sdk.control.actions import hold_chunk
from cortex_sdk.sim import success
from cortex_sdk.sim.env import Simulation
from cortex_sdk.sim.objects import set_free_pose
from cortex_sdk.sim.scene import SimConfig


def _pick_place(sim):
    from cortex_pick_place.checks import stage

    return "item", sim.layout.target, lambda: stage(sim) == 3


def _sorting(sim):
    from cortex_sorting.checks import is_sorted
    from cortex_sorting.scene import SLOTS, category

    slot = next(s for s in sim.task_state["active"] if category(s).shape == "box")
    return SLOTS[slot], sim.layout.bin_for(category(slot).trash), lambda: is_sorted(sim, slot)


def _screws(sim):
    from cortex_screws.checks import placed
    from cortex_screws.scene import SCREW_TYPES, SLOTS

    slot = sim.task_state["active"][0]
    return SLOTS[slot], sim.layout.toolbox.compartments[slot % len(SCREW_TYPES)], lambda: placed(sim, slot)


def _shoebox(sim):
    from cortex_shoebox.checks import shoe_out

    return "shoe_a", sim.layout.shoe_bin, lambda: shoe_out(sim, "shoe_a")


CASES = {"pick_place": ("single_ur", _pick_place), "sorting": ("dual_ur", _sorting),
         "screws": ("dual_ur", _screws), "shoebox": ("dual_ur", _shoebox)}
SEED = 300_123  # a held-out seed


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    embodiment, pick = CASES[request.param]
    sim = Simulation(registry.load_embodiment(embodiment), registry.load_task(request.param), SimConfig(render=False))
    yield sim, pick
    sim.close()


def _reset(case):
    sim, pick = case
    sim.reset(SEED)
    return (sim, *pick(sim))


def _put(sim, body, xy, bottom_z, quat=(1.0, 0.0, 0.0, 0.0)):
    """Pose ``body`` (at rest) so its centre is over ``xy`` and its lowest point at ``bottom_z``."""
    set_free_pose(sim.model, sim.data, body, [*xy, bottom_z + 0.5], np.asarray(quat))
    mujoco.mj_forward(sim.model, sim.data)
    lower, upper = success.body_bounds(sim.model, sim.data, body)
    centre = (lower + upper) / 2
    pos = sim.data.body(body).xpos + [xy[0] - centre[0], xy[1] - centre[1], bottom_z - lower[2]]
    set_free_pose(sim.model, sim.data, body, pos, np.asarray(quat))
    mujoco.mj_forward(sim.model, sim.data)


def _settle(sim, seconds):
    """Step the simulation with every arm holding still and the grippers open."""
    chunk = hold_chunk(np.zeros(sim.n_arms), sim.n_arms)
    for _ in range(int(round(seconds * sim.config.control_hz))):
        sim.execute(chunk)


def test_an_object_at_rest_inside_is_placed(case):
    sim, body, container, check = _reset(case)
    _put(sim, body, container.center[:2], container.center[2] + 0.001)
    _settle(sim, 1.0)
    assert success.inside(sim.model, sim.data, body, container)
    assert success.at_rest(sim.model, sim.data, body)
    assert check()


def test_an_object_sunk_into_the_floor_is_not_placed(case):
    sim, body, container, check = _reset(case)
    _put(sim, body, container.center[:2], container.center[2] - 0.006)  # 6 mm into the floor, at rest
    assert container.contains(sim.data.body(body).xpos)  # the old centre-in-volume test is fooled
    assert success.at_rest(sim.model, sim.data, body) and not sim.held(body)
    assert not success.inside(sim.model, sim.data, body, container)
    assert not check()
    _put(sim, body, container.center[:2], container.center[2] - 0.002)  # within the contact tolerance
    assert success.inside(sim.model, sim.data, body, container) and check()


def test_an_object_resting_on_the_rim_is_not_placed(case):
    """Small objects balance on the +x wall; a shoe (18 cm) leans from the floor onto it, its centre inside."""
    sim, body, container, check = _reset(case)
    face = container.center[0] + container.inner_half[0]  # the +x wall's inner face; the wall is 1 cm thick
    rim_top = container.center[2] + container.wall_height
    if body == "shoe_a":
        from cortex_shoebox.scene import SHOE

        pitch = -np.arcsin((container.wall_height + 0.004) / (2 * SHOE.sole[0]))  # toe (+x) up onto the rim
        _put(sim, body, [container.center[0], container.center[1]], container.center[2] + 0.001,
             (np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0))
        lower, upper = success.body_bounds(sim.model, sim.data, body)
        _put(sim, body, [container.center[0] + face + 0.008 - upper[0], container.center[1]],
             container.center[2] + 0.001, (np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0))
        assert container.contains(sim.data.body(body).xpos)  # the old centre-in-volume test is fooled
    else:
        _put(sim, body, [face + 0.005, container.center[1]], rim_top + 0.001)  # over the wall's centre line
    _settle(sim, 0.7)
    lower, upper = success.body_bounds(sim.model, sim.data, body)
    assert upper[2] > rim_top, "the object fell off the rim: the state this test needs did not form"
    assert upper[0] > face + success.CONTACT_TOLERANCE, "the object slid off the rim into the container"
    assert success.at_rest(sim.model, sim.data, body) and not sim.held(body)
    assert not check()


def test_a_moving_object_is_not_placed_until_it_comes_to_rest(case):
    sim, body, container, check = _reset(case)
    _put(sim, body, container.center[:2], container.center[2] + 0.001)
    joint = sim.model.body(body).jntadr[0]
    sim.data.qvel[sim.model.jnt_dofadr[joint]] = 0.15  # sliding along x at 0.15 m/s, inside the walls
    mujoco.mj_forward(sim.model, sim.data)
    assert success.inside(sim.model, sim.data, body, container)
    assert not check()
    _settle(sim, 1.5)
    assert check()


def test_a_dropped_object_counts_only_once_it_has_landed_and_settled(case):
    sim, body, container, check = _reset(case)
    _put(sim, body, container.center[:2], container.center[2] + 0.12)
    chunk = hold_chunk(np.zeros(sim.n_arms), sim.n_arms)
    verdicts, speeds = [], []
    for _ in range(45):  # 1.5 s
        sim.execute(chunk)
        verdicts.append(check())
        speeds.append(success.body_speed(sim.model, sim.data, body)[0])
    falling = [v for v, s in zip(verdicts, speeds) if s >= success.REST_SPEED]
    assert falling and not any(falling)  # never placed while moving, though inside the walls all the way
    assert not any(verdicts[:4])  # 12 cm up: ~0.15 s of fall
    assert verdicts[-1]


def test_an_object_held_inside_its_container_is_not_placed(case):
    """The task's own expert carries the object in; the tick its grasped object is wholly inside, the check refuses."""
    sim, body, container, check = _reset(case)
    if sim.task.name == "shoebox":  # the shoes come last: open the lid and put the paper over its bin first
        from cortex_shoebox.checks import delivered_steps
        from cortex_shoebox.scene import lay_paper

        sim.layout.box.set_lid(sim.model, sim.data, np.deg2rad(110))
        b = sim.layout.paper_bin
        lay_paper(sim, np.array([*b.center[:2], b.center[2] + 0.12]), np.eye(3), np.deg2rad(52))
        mujoco.mj_forward(sim.model, sim.data)
        _settle(sim, 1.0)
        assert delivered_steps(sim)[:2] == [True, True]
    expert = sim.task.expert(sim, sim.rng, None)
    obs = sim.observe()
    seen = []

    def watch(_record):
        if sim.held(body) and success.inside(sim.model, sim.data, body, container):
            seen.append((check(), success.at_rest(sim.model, sim.data, body)))

    while not seen and sim.time < 90.0:
        sim.execute(expert(obs), on_step=watch, ticks=sim.config.replan_ticks)
        obs = sim.observe()
    assert seen, f"the expert never held {body} inside {container.name} within 90 s"
    assert not any(verdict for verdict, _ in seen)


def test_a_trial_declares_success_only_after_it_has_held_half_a_second():
    task = registry.load_task("pick_place")
    sim = Simulation(registry.load_embodiment("single_ur"), task, SimConfig(render=False))
    try:
        sim.reset(SEED)
        target = sim.layout.target
        _put(sim, "item", target.center[:2], target.center[2] + 0.05)  # released 5 cm up: it lands and settles
        chunk = hold_chunk(np.zeros(sim.n_arms), sim.n_arms)
        times, now, declared = [], [], []
        for _ in range(60):
            sim.execute(chunk)
            times.append(sim.time)
            now.append(task.outcome(sim).success)
            declared.append(sim.outcome().success)
    finally:
        sim.close()
    first_now = now.index(True)
    assert all(now[first_now:]), "once settled the item stays placed"
    first_declared = declared.index(True)
    held = times[first_declared] - times[first_now]
    assert success.HOLD_S - 1e-6 <= held < success.HOLD_S + 1.5 / 30  # the first tick the hold is complete
    assert not any(declared[:first_declared])


def test_sim_run_trials_reports_success_and_success_without_intervention_with_intervals(capsys):
    import json

    from cortex_cli.main import main
    from cortex_sdk.evaluation import wilson_interval

    assert main(["sim", "run", "--task", "pick_place", "--embodiment", "single_ur", "--expert", "--seed", "300200",
                 "--trials", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["seeds"] == [300200, 300202] and [t["seed"] for t in out["trials"]] == [300200, 300201]
    wins = sum(t["success"] for t in out["trials"])
    clean = sum(t["success_without_intervention"] for t in out["trials"])
    assert all(t["success_without_intervention"] == (t["success"] and not t["interventions"]) for t in out["trials"])
    assert out["summary"]["success"] == wilson_interval(wins, 2).to_dict()
    assert out["summary"]["success_without_intervention"] == wilson_interval(clean, 2).to_dict()
    assert main(["sim", "run", "--task", "pick_place", "--embodiment", "single_ur", "--expert", "--trials", "2",
                 "--video", "x.mp4"]) == 2
    assert "--video records one trial" in capsys.readouterr().err
