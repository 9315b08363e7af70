"""Robustness variation (``--randomize``): seeded, recorded, nothing at ``none``, measurable at ``full``."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from cli_helpers import run_cli  # noqa: E402

from cortex_sdk import registry  # noqa: E402
from cortex_sdk.errors import ConfigError  # noqa: E402
from cortex_sdk.sim.env import Simulation  # noqa: E402
from cortex_sdk.sim.randomize import LEVELS, RANGES, SceneRandomizer  # noqa: E402
from cortex_sdk.sim.scene import SCENE_CAMERA, SimConfig  # noqa: E402
from cortex_sdk.sim.trial import run_trial  # noqa: E402

FIELDS = SceneRandomizer._FIELDS


def pick_sim(level: str, render: bool = False) -> Simulation:
    return Simulation(registry.load_embodiment("single_ur"), registry.load_task("pick_place"),
                      SimConfig(render=render, camera_width=48, camera_height=48, randomize=level))


def model_arrays(sim: Simulation) -> dict[str, np.ndarray]:
    return {name: getattr(sim.model, name).copy() for name in FIELDS}


@pytest.fixture(scope="module")
def full_sim():
    sim = pick_sim("full", render=True)
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def nominal_sim():
    sim = pick_sim("none", render=True)
    yield sim
    sim.close()


def test_the_same_seed_draws_the_same_variation_and_another_seed_another(full_sim):
    full_sim.reset(11)
    first, arrays = full_sim.variation.to_dict(), model_arrays(full_sim)
    full_sim.reset(12)
    other, other_arrays = full_sim.variation.to_dict(), model_arrays(full_sim)
    full_sim.reset(11)  # after another draw: the nominal values were restored, not drawn on top of
    assert full_sim.variation.to_dict() == first and first["seed"] == 11
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(full_sim.model, name), arrays[name], err_msg=name)
    assert other != first
    assert any(not np.array_equal(arrays[n], other_arrays[n]) for n in ("geom_friction", "body_mass", "cam_pos"))
    # A fresh simulation draws the same from the same seed: the draw depends on the seed alone.
    fresh = pick_sim("full")
    fresh.reset(11)
    assert fresh.variation.to_dict() == first


def test_none_touches_nothing(nominal_sim):
    """Level none: the compiled model stays as built, and the first frames and state are those of the
    default configuration, bit for bit (the option's default keeps every earlier result comparable)."""
    built = model_arrays(nominal_sim)
    obs = nominal_sim.reset(4)
    assert nominal_sim.variation is None
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(nominal_sim.model, name), built[name], err_msg=name)
    default = Simulation(registry.load_embodiment("single_ur"), registry.load_task("pick_place"),
                         SimConfig(render=True, camera_width=48, camera_height=48))
    assert default.config.randomize == "none"
    ref = default.reset(4)
    np.testing.assert_array_equal(nominal_sim.data.qpos, default.data.qpos)
    np.testing.assert_array_equal(nominal_sim.data.qvel, default.data.qvel)
    for cam in nominal_sim.cameras:
        np.testing.assert_array_equal(obs.images[cam], ref.images[cam])
    default.close()
    record = run_trial(nominal_sim, lambda s: s.task.expert(s, s.rng), seed=4, time_limit_s=0.5)
    assert record.randomization is None and record.to_dict()["randomization"] is None


def test_full_changes_friction_mass_colour_and_camera_measurably(full_sim, nominal_sim):
    seed = 3
    nominal_obs = nominal_sim.reset(seed)
    obs = full_sim.reset(seed)
    v, r = full_sim.variation, RANGES["full"]
    nominal, m = nominal_sim.model, full_sim.model
    item = full_sim.model.body("item").id
    item_geoms = np.flatnonzero(full_sim.index.object_of_geom == 0)
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
    # The model holds exactly what the record says was drawn, within the level's ranges.
    np.testing.assert_allclose(m.geom_friction[item_geoms, 0],
                               nominal.geom_friction[item_geoms, 0] * v.friction["item"])
    np.testing.assert_allclose(m.geom_friction[table, 0], nominal.geom_friction[table, 0] * v.friction["environment"])
    np.testing.assert_allclose(m.body_mass[item], nominal.body_mass[item] * v.mass["item"])
    np.testing.assert_allclose(m.body_inertia[item], nominal.body_inertia[item] * v.mass["item"])
    for factor in (*v.friction.values(), *v.mass.values()):
        assert 1 - r.friction <= factor <= 1 + r.friction
    # The solver's constants follow the new mass (mj_setConst ran).
    np.testing.assert_allclose(m.body_subtreemass[item], m.body_mass[item])
    assert not np.isclose(m.body_invweight0[item, 0], nominal.body_invweight0[item, 0])
    # Colour: the item's geoms carry the drawn offset.
    np.testing.assert_allclose(m.geom_rgba[item_geoms, :3],
                               np.clip(nominal.geom_rgba[item_geoms, :3] + v.colour["item"], 0, 1), atol=1e-6)
    # Camera pose: the scene camera moved by the drawn shift and turned by the drawn tilt.
    cam = m.camera(SCENE_CAMERA).id
    shift = np.linalg.norm(full_sim.data.cam_xpos[cam] - nominal_sim.data.cam_xpos[cam])
    np.testing.assert_allclose(shift, np.linalg.norm(v.cameras[SCENE_CAMERA]["shift_m"]), rtol=1e-6)
    turn = np.degrees(np.arccos(np.clip((np.trace(full_sim.data.cam_xmat[cam].reshape(3, 3).T
                                                  @ nominal_sim.data.cam_xmat[cam].reshape(3, 3)) - 1) / 2, -1, 1)))
    np.testing.assert_allclose(turn, np.linalg.norm(v.cameras[SCENE_CAMERA]["tilt_deg"]), rtol=1e-3)
    # Measurably, over seeds: factors spread, and the policy's pictures change.
    draws = []
    for s in range(6):
        full_sim.reset(s)
        draws.append([full_sim.variation.friction["item"], full_sim.variation.mass["item"]])
    assert np.ptp(np.array(draws), axis=0).min() > 0.1
    full_sim.reset(seed)
    diff = np.abs(obs.images[SCENE_CAMERA].astype(int) - nominal_obs.images[SCENE_CAMERA].astype(int)).mean()
    assert diff > 5.0, diff  # grey levels per pixel: lighting, colours and the viewpoint moved
    # The task's own draw is untouched: the same prompt and (up to settling) the same layout.
    assert full_sim.instruction == nominal_sim.instruction
    np.testing.assert_allclose(full_sim.data.body("item").xpos[:2], nominal_sim.data.body("item").xpos[:2], atol=5e-3)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_expert_still_succeeds_under_light_variation(seed):
    sim = pick_sim("light")
    record = run_trial(sim, lambda s: s.task.expert(s, s.rng), seed=seed, method="expert")
    assert record.success, record.detail
    assert record.randomization is not None and record.randomization["level"] == "light"
    assert record.randomization == sim.variation.to_dict()
    assert record.to_dict()["randomization"]["seed"] == seed
    sim.close()


def test_a_bad_level_is_a_config_error_naming_the_levels(tmp_path):
    from cortex_sdk.data.collect import CollectConfig
    from cortex_sdk.evaluation import EvalConfig

    for build in (lambda: SimConfig(randomize="heavy"),
                  lambda: CollectConfig(task="pick_place", embodiment="single_ur", episodes=1, out="x",
                                        randomize="heavy"),
                  lambda: EvalConfig(task="pick_place", embodiment="single_ur", out="x", method="expert",
                                     randomize="heavy")):
        with pytest.raises(ConfigError, match="none, light, full"):
            build()
    assert LEVELS == ("none", "light", "full")
    for verb in (("sim", "run", "--task", "pick_place", "--embodiment", "single_ur", "--expert"),
                 ("collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "1",
                  "--out", str(tmp_path / "ds")),
                 ("eval", "--task", "pick_place", "--embodiment", "single_ur", "--baseline", "expert",
                  "--out", str(tmp_path / "ev"))):
        run_cli(*verb, "--randomize", "heavy").assert_clean("--randomize", "none, light, full")
    assert not (tmp_path / "ds").exists() and not (tmp_path / "ev").exists()


def test_sim_run_reports_the_draw_and_collection_records_it(tmp_path):
    answer = run_cli("sim", "run", "--task", "pick_place", "--embodiment", "single_ur", "--expert", "--seed", "2",
                     "--time-limit", "0.5", "--randomize", "full", "--json")
    assert answer.code == 0, answer.err
    reported = json.loads(answer.out)["randomization"]
    sim = pick_sim("full")
    sim.reset(2)
    assert reported == sim.variation.to_dict()

    from cortex_sdk.data import open_dataset
    from cortex_sdk.data.collect import CollectConfig, collect

    out = tmp_path / "ds"
    collect(CollectConfig(task="pick_place", embodiment="single_ur", episodes=1, out=str(out), seed=2,
                          time_limit_s=0.3, camera_size=16, randomize="full"), progress=False)
    episode = open_dataset(out).episodes[0]
    assert episode["cortex/seed"] == 2
    assert json.loads(episode["cortex/randomization"]) == reported


def test_eval_records_each_trials_draw_and_combine_keeps_levels_apart(tmp_path):
    from cortex_sdk.evaluation import EvalConfig, combine, run_evaluation

    runs = {}
    for level in ("none", "light"):
        out = tmp_path / level
        run_evaluation(EvalConfig(task="pick_place", embodiment="single_ur", out=str(out), method="expert",
                                  trials=2, time_limit_s=0.3, videos=False, randomize=level), progress=False)
        runs[level] = json.loads((out / "results.json").read_text())
    assert runs["none"]["config"]["randomize"] == "none"
    assert [t["randomization"] for t in runs["none"]["trials"]] == [None, None]
    light = runs["light"]["trials"]
    assert [t["randomization"]["seed"] for t in light] == [t["seed"] for t in light]
    assert light[0]["randomization"] != light[1]["randomization"]
    with pytest.raises(ConfigError, match="different --randomize levels"):
        combine([tmp_path / "none", tmp_path / "light"])
    assert combine([tmp_path / "light", tmp_path / "light"])["randomize"] == "light"


def test_a_draw_does_not_depend_on_the_previous_trial():
    """The shoebox moves its static box between trials and hangs the lid on it by two connect constraints,
    whose anchors mj_setConst would recompute where the previous trial's box stood: the lid and the paper on
    it were torn away at the next reset ('the packing paper fell out of reach' at t = 0.03 s, 4 of 5 trials)."""
    from cortex_shoebox.failures import problems

    task, arm = registry.load_task("shoebox"), registry.load_embodiment("dual_ur")
    fresh = Simulation(arm, task, SimConfig(render=False, randomize="light"))
    fresh.reset(6)
    after = Simulation(arm, task, SimConfig(render=False, randomize="light"))
    after.reset(7)
    after.reset(6)
    assert problems(after) == [] and problems(fresh) == []
    np.testing.assert_array_equal(after.data.qpos, fresh.data.qpos)
    np.testing.assert_array_equal(after.model.eq_data, fresh.model.eq_data)
