"""Training end to end on a small collected dataset: every loss falls, insulation and PRO freezing hold,
checkpoints round-trip and mismatches fail with the differing part named.

One real dataset (12 scripted-expert pick-and-place episodes on single_ur, 32 px cameras, two with a
drop event) is collected once per session; the encoder, PRO and finetune runs are shared by the tests
of this module (tiny preset, a few dozen steps each).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from cortex_sdk.errors import CheckpointError, CheckpointMismatchError, ConfigError, DatasetError  # noqa: E402
from cortex_sdk.training import (  # noqa: E402
    Checkpoint,
    FinetuneConfig,
    TrainConfig,
    finetune,
    load_action_normalizer,
    load_decoder,
    load_model,
    pretrain_encoder,
    pretrain_pro,
)
from cortex_sdk.training.metrics import MetricsLog  # noqa: E402
from cortex_sdk.training.loading import model_state  # noqa: E402

torch.set_num_threads(1)


def collected(tmp_path_factory, name: str, episodes: int, seed: int, time_limit_s: float) -> Path:
    """A real dataset from `cortex collect`'s API, built once per session."""
    from cortex_sdk.data.collect import CollectConfig, collect

    root = tmp_path_factory.getbasetemp() / f"training-data-{name}"
    if not (root / "meta" / "info.json").is_file():
        result = collect(CollectConfig(task="pick_place", embodiment="single_ur", episodes=episodes, out=str(root),
                                       failure_rate=0.5, camera_size=32, time_limit_s=time_limit_s, seed=seed,
                                       workers=1), progress=False)  # one worker: episode order is the seed order
        assert not result.errors, result.errors
    return root


def fast(steps: int, **kw) -> TrainConfig:
    values = dict(steps=steps, batch_size=16, lr=1e-3, warmup_steps=5, save_every=steps, val_every=max(1, steps // 2),
                  val_batches=2, log_every=5, progress=False, val_fraction=0.25, seed=2)
    values.update(kw)
    return TrainConfig(**values)


def val_curve(path: Path, key: str) -> list[float]:
    return [r[key] for r in MetricsLog(path).read() if r["split"] == "val" and r.get(key) is not None]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    # Seed 64 puts drops (early_release) in episodes 0 and 1; split seed 2 holds out episodes 0, 2 and 9
    # (one drop-and-fail, two successes), so held-out risk and termination AUROC are defined. With 8
    # episodes (6 to train on) the termination head overfit: its held-out loss rose while training's fell.
    data = collected(tmp_path_factory, "pp12", episodes=12, seed=64, time_limit_s=9.0)
    out = tmp_path_factory.mktemp("runs")
    r = {"data": data, "out": out}
    r["encoder"] = out / "encoder"
    r["encoder_results"] = pretrain_encoder(data, r["encoder"], train=fast(60))
    r["pro"] = out / "pro"
    r["pro_results"] = pretrain_pro(data, r["encoder"], r["pro"], train=fast(80, batch_size=32))
    r["both"] = out / "both"
    r["both_results"] = finetune(data, "pick_place", r["both"], encoder=r["encoder"], pro=r["pro"],
                                 train=fast(60), objective=FinetuneConfig(stage="both"))
    return r


def test_encoder_reconstruction_loss_falls(runs):
    curve = val_curve(runs["encoder"], "loss")
    assert curve[-1] < 0.7 * curve[0], curve
    assert val_curve(runs["encoder"], "image")[-1] < val_curve(runs["encoder"], "image")[0]
    assert Path(runs["encoder_results"]["reconstruction_preview"]).is_file()
    assert (runs["encoder"] / "curves.png").stat().st_size > 1000
    decoder = load_decoder(runs["encoder"])
    model, _ = load_model(runs["encoder"])
    z = torch.randn(2, model.config.latent_dim)
    assert decoder.images(z, "scene").shape == (2, 3, 32, 32)


def test_pro_losses_fall_and_heldout_scores_are_reported(runs):
    # Nine training episodes and three held out: what PRO learns is asserted on the episodes it trains on (its
    # losses fall, its scores rank them), and the held-out scores are only asserted to be reported. On three
    # held-out episodes they are noise: the held-out value-progress correlation was 0.42 at c44a06a, before the
    # stream's reachable-velocity cap and 0.17 after it (the collected episodes moved by a few frames), and the
    # held-out progress loss rose. Held-out generalisation is measured where it has the episodes to mean
    # something, on the recipe's runs (0.74 held out on docs/results/pick_place_humanoid.md's run).
    curve = val_curve(runs["pro"], "risk")
    assert min(curve[1:]) < 0.8 * curve[0], curve
    rows = [r for r in MetricsLog(runs["pro"]).read() if r["split"] == "train"]
    for key in ("progress", "risk", "termination"):
        train = [r[key] for r in rows]
        assert np.mean(train[-3:]) < 0.7 * np.mean(train[:3]), (key, train)
    seen = runs["pro_results"]["pro_train"]
    assert seen["value_progress_corr"] > 0.8 and seen["risk_auroc"] > 0.9 and seen["termination_auroc"] > 0.9, seen
    held = runs["pro_results"]["pro_heldout"]
    assert held["risk_positive_fraction"] > 0
    for key in ("risk_auroc", "termination_auroc", "termination_auroc_decided", "value_progress_corr"):
        assert held[key] is not None and np.isfinite(held[key]), held
    record = Checkpoint.open(runs["pro"]).record
    assert record["results"]["pro_heldout"] == held
    assert record["wm_stride"] == record["model"]["wm_stride"] == 12


def test_finetune_losses_fall_with_pro_frozen_and_stride_recorded(runs):
    for key in ("fm", "wm", "subtask"):
        curve = val_curve(runs["both"], key)
        assert curve[-1] < curve[0], (key, curve)
    ft = Checkpoint.open(runs["both"], "finetune")
    pro_before = {k: v for k, v in model_state(Checkpoint.open(runs["pro"])).items() if k.startswith("pro.")}
    pro_after = {k: v for k, v in ft.tensors("model").items() if k.startswith("pro.")}
    assert pro_before.keys() == pro_after.keys() and pro_before
    assert all(torch.equal(pro_before[k], pro_after[k]) for k in pro_before)
    assert not any(k.startswith("model:pro.") for k in ft.tensors("ema"))  # PRO was never an optimised parameter
    # Stage 2 moved the encoder a little; PRO's held-out scores are measured on both encoders' latents.
    results = ft.record["results"]
    assert results["encoder_max_change"] > 0
    assert results["pro_heldout_finetuned_encoder"]["risk_auroc"] is not None
    assert results["latents"]["online_std"] > 0.5  # no latent collapse
    assert ft.record["horizons"] == {"action_horizon": 12, "wm_horizon": 5, "wm_stride": 12, "goal_step": 1, "fps": 30}
    normalizer = load_action_normalizer(ft)
    assert normalizer.scale.shape == (20,) and bool((normalizer.scale[10:] == 1).all())


def test_stage1_insulation_leaves_encoder_and_text_unchanged(runs):
    out = runs["out"] / "stage1"
    finetune(runs["data"], "pick_place", out, encoder=runs["encoder"], pro=runs["pro"], train=fast(20, val_batches=0),
             objective=FinetuneConfig(stage="1"))
    before = model_state(Checkpoint.open(runs["encoder"]))
    after = Checkpoint.open(out).tensors("model")
    backbone = [k for k in before if k.startswith(("encoder.", "text."))]
    assert backbone and all(torch.equal(before[k], after[k]) for k in backbone)
    heads = [k for k in after if k.startswith(("world_model.", "policy.", "context."))]
    fresh = load_model(runs["encoder"])[0].state_dict()
    assert any(not torch.equal(after[k], fresh[k]) for k in heads)  # the heads did train
    assert Checkpoint.open(out).record["results"]["encoder_max_change"] == 0.0


def test_a_head_trained_on_imagined_futures_learns_and_records_it(runs):
    """FinetuneConfig.goal = "imagined" (z* a world-model sample in training, as at deployment),
    head_failures = "indicator" (failed episodes' frames in the head's loss with I_t = 0, the paper's; the
    default drops them) and goal_dropout = 0 (never the null z*; the default drops half): the head still
    learns, the model config records what it saw, and only a head that saw the null token plans with
    goal guidance."""
    from cortex_sdk.planning import Planner, PlannerConfig

    out = runs["out"] / "imagined"
    finetune(runs["data"], "pick_place", out, encoder=runs["encoder"], pro=runs["pro"], train=fast(60),
             objective=FinetuneConfig(stage="1", goal="imagined", head_failures="indicator", goal_dropout=0.0))
    curve = val_curve(out, "fm")
    assert curve[-1] < curve[0], curve
    record = Checkpoint.open(out).record
    assert record["objective"]["goal"] == "imagined" and record["objective"]["head_failures"] == "indicator"
    assert record["model"]["goal_dropout"] == 0.0
    with pytest.raises(ConfigError, match="goal_dropout"):
        Planner(load_model(out)[0], PlannerConfig(device="cpu", goal_guidance=0.5))
    assert Checkpoint.open(runs["both"]).record["model"]["goal_dropout"] == FinetuneConfig.goal_dropout > 0
    Planner(load_model(runs["both"])[0], PlannerConfig(device="cpu", goal_guidance=0.5))
    with pytest.raises(ConfigError, match="goal_dropout"):
        FinetuneConfig(goal_dropout=1.0)


def test_reactive_ablation_same_budget_no_world_model(runs):
    out = runs["out"] / "reactive"
    results = finetune(runs["data"], "pick_place", out, encoder=runs["encoder"], train=fast(60),
                       objective=FinetuneConfig(stage="both", reactive=True))
    curve = val_curve(out, "fm")
    assert curve[-1] < curve[0], curve
    rec, planning = Checkpoint.open(out).record, Checkpoint.open(runs["both"]).record
    assert rec["model"]["reactive"] is True and rec["model"]["goal_dropout"] == 0.0  # no rollout token to drop
    assert planning["model"]["goal_dropout"] == FinetuneConfig.goal_dropout
    assert rec["train"] == planning["train"] and rec["dataset"] == planning["dataset"]
    assert not any(k.startswith(("world_model.", "pro.")) for k in Checkpoint.open(out).tensors("model"))
    assert "pro_heldout_anchor_encoder" not in results


def test_trained_model_loads_and_plans(runs):
    from cortex_sdk.models import ObservationBatch
    from cortex_sdk.planning import Planner, PlannerConfig

    model, ckpt = load_model(runs["both"])
    ema = ckpt.tensors("ema")
    assert torch.equal(model.state_dict()["policy.velocity.in_proj.weight"], ema["model:policy.velocity.in_proj.weight"])
    obs = ObservationBatch(images={"scene": torch.rand(1, 3, 32, 32)}, state=torch.zeros(1, 22), embodiment="single_ur",
                           instruction=["pick up the item and place it in the target bin"])
    decision = Planner(model, PlannerConfig(k=3, device="cpu")).decide(obs, generator=torch.Generator().manual_seed(0))
    assert decision.candidates.shape == (1, 3, 5, model.config.latent_dim)
    assert torch.isfinite(load_action_normalizer(ckpt).unnormalize(decision.chunk)).all()


def test_mismatched_checkpoints_name_the_differing_part(runs, tmp_path, tmp_path_factory):
    data = runs["data"]
    with pytest.raises(CheckpointMismatchError, match="preset"):
        finetune(data, "pick_place", tmp_path / "a", encoder=runs["encoder"], pro=runs["pro"], preset_name="small",
                 train=fast(2))
    single = tmp_path / "single_only"
    pretrain_encoder(data, single, model_overrides=['embodiments={"single_ur": 1}'], train=fast(2, val_batches=0))
    with pytest.raises(CheckpointMismatchError, match="embodiments"):
        finetune(data, "pick_place", tmp_path / "b", encoder=single, pro=runs["pro"], embodiment="dual_ur", train=fast(2))
    with pytest.raises(CheckpointMismatchError, match="embodiments"):  # PRO built for other adapters
        finetune(data, "pick_place", tmp_path / "c", encoder=single, pro=runs["pro"], train=fast(2))
    with pytest.raises(CheckpointMismatchError, match="a 'pro' checkpoint|'encoder' checkpoint"):
        finetune(data, "pick_place", tmp_path / "d", encoder=runs["encoder"], pro=runs["encoder"], train=fast(2))
    other = pretrain_encoder(data, tmp_path / "other_encoder", train=fast(2, val_batches=0, seed=5))
    assert other["encoder_digest"] != runs["encoder_results"]["encoder_digest"]
    with pytest.raises(CheckpointMismatchError, match="encoder differs"):
        finetune(data, "pick_place", tmp_path / "e", encoder=tmp_path / "other_encoder", pro=runs["pro"], train=fast(2))
    small_data = collected(tmp_path_factory, "pp2", episodes=2, seed=3, time_limit_s=3.0)
    with pytest.raises(CheckpointMismatchError, match="dataset differs"):
        finetune(small_data, "pick_place", runs["both"], encoder=runs["encoder"], pro=runs["pro"], train=fast(60),
                 resume=True)
    with pytest.raises(CheckpointError, match="--resume"):
        finetune(data, "pick_place", runs["both"], encoder=runs["encoder"], pro=runs["pro"], train=fast(60))
    with pytest.raises(DatasetError, match="dual_ur"):
        finetune(data, "pick_place", tmp_path / "f", encoder=runs["encoder"], pro=runs["pro"], embodiment="dual_ur",
                 train=fast(2))


def test_an_encoder_without_joint_velocity_records_where_they_are(runs, tmp_path):
    """``joint_velocity=false``: pretrain-encoder finds the '<joint>.vel' entries by the dataset's state names, records
    them, and the loaded model hides exactly those."""
    from cortex_sdk.data.reader import DatasetReader
    from cortex_sdk.training import load_model

    names = DatasetReader(runs["data"]).features["observation.state"]["names"]
    pretrain_encoder(runs["data"], tmp_path / "enc", model_overrides=["joint_velocity=false"], train=fast(2, val_batches=0))
    entries = Checkpoint.open(tmp_path / "enc").record["model"]["velocity_entries"]
    assert entries == {"single_ur": [i for i, n in enumerate(names) if n.endswith(".vel")]} and len(entries["single_ur"]) == 6
    model, _ = load_model(tmp_path / "enc")
    mask = model.encoder.state_mask[model.encoder.embodiment_index["single_ur"]]
    assert mask[entries["single_ur"]].sum() == 0 and mask.sum() == model.config.state_dim - 6


def test_an_encoder_with_relative_object_records_where_hands_and_objects_are(runs, tmp_path):
    """``relative_object=true``: pretrain-encoder finds the hand ('<arm>.ee.x/y/z') and object ('<object>.x/y/z')
    positions by the dataset's names and records them with their normalisation, and the loaded model's direct
    observation carries the hand-to-item offset of a real frame."""
    from cortex_sdk.data.reader import DatasetReader
    from cortex_sdk.models.config import RELATIVE_SCALE_M
    from cortex_sdk.training import load_model
    from cortex_sdk.training.data import TrainingData, observation_batch

    reader = DatasetReader(runs["data"])
    names = reader.features["observation.state"]["names"]
    env_names = reader.features["observation.environment_state"]["names"]
    pretrain_encoder(runs["data"], tmp_path / "enc", model_overrides=["relative_object=true", "object_state_dim=9",
                                                                      "observation_mode=state"],
                     train=fast(2, val_batches=0))
    entries = Checkpoint.open(tmp_path / "enc").record["model"]["relative_entries"]
    assert entries["single_ur"]["index"] == [[names.index(f"arm.ee.{a}") for a in "xyz"]]
    assert entries["objects"]["index"] == [[env_names.index(f"item.{a}") for a in "xyz"]]
    model, _ = load_model(tmp_path / "enc")
    data = TrainingData(runs["data"], model.config, 0.1, 0)
    batch = data.train.__getitems__([0, 40])
    direct = model.encoder.direct_observation(observation_batch(batch, model.config))
    raw_state = torch.as_tensor(reader.column("observation.state")[batch["index"].numpy()])
    raw_env = torch.as_tensor(reader.column("observation.environment_state")[batch["index"].numpy()])
    delta = (raw_env[:, :3] - raw_state[:, entries["single_ur"]["index"][0]]).float()
    torch.testing.assert_close(direct[:, -model.config.relative_dim:][:, :3],
                               delta / torch.sqrt(delta ** 2 + RELATIVE_SCALE_M ** 2), atol=1e-4, rtol=1e-3)


def test_cli_reports_mismatch_as_error(runs, tmp_path, capsys):
    from cortex_cli.main import main

    code = main(["finetune", "--task", "pick_place", "--data", str(runs["data"]), "--encoder", str(runs["encoder"]),
                 "--pro", str(runs["pro"]), "--preset", "base", "--out", str(tmp_path / "x"), "--steps", "2"])
    assert code == 2
    err = capsys.readouterr().err
    assert "error:" in err and "model.preset" in err and "'tiny'" in err


def test_recipe_runs_every_part_and_a_rerun_skips_them(runs, tmp_path):
    import shutil

    from cortex_sdk.training.recipe import RecipeConfig, run_recipe

    run = tmp_path / "recipe"
    shutil.copytree(runs["data"], run / "data")  # the recipe collects only when RUN/data is empty
    config = RecipeConfig(task="pick_place", embodiment="single_ur", out=str(run), preset="tiny", observation="vision",
                          episodes=12, encoder_steps=6, pro_steps=6, finetune_steps=6, batch_size=8,
                          finetune_batch_size=8, goal_dropout=0.25, model=(), reactive=True, progress=False)
    summary = run_recipe(config)
    assert set(summary["seconds"]) == {"encoder", "pro", "cortex", "reactive"}
    peaks = [summary["peak_rss_mb"][p] for p in ("encoder", "pro", "cortex", "reactive")]
    assert peaks == sorted(peaks) and 50 < peaks[0] < 24_000  # a process's peak, in MB, never falls
    for part in ("encoder", "pro", "cortex", "reactive"):
        assert Checkpoint.open(run / part).step == 6
    assert Checkpoint.open(run / "reactive").record["model"]["reactive"] is True
    assert Checkpoint.open(run / "cortex").record["model"]["goal_dropout"] == 0.25  # passed through to the head
    again = run_recipe(config)
    assert again["seconds"] == summary["seconds"]  # nothing re-ran


def test_recipe_refuses_a_dataset_in_place_it_would_not_have_collected(runs, tmp_path):
    """RUN/data found in place is trained on as it is: another episode count or embodiment is refused before any
    training, with the fix named, and nothing in the folder is touched."""
    import shutil

    from cortex_sdk.training.recipe import RecipeConfig, run_recipe

    run = tmp_path / "recipe_reuse"
    shutil.copytree(runs["data"], run / "data")  # 12 episodes on single_ur
    for embodiment, episodes, match in (("single_ur", 200, "holds 12 episodes.*--set episodes=12"),
                                        ("dual_ur", 12, "recorded on 'single_ur', not 'dual_ur'")):
        with pytest.raises(DatasetError, match=match):
            run_recipe(RecipeConfig(task="pick_place", embodiment=embodiment, out=str(run), episodes=episodes,
                                    progress=False))
    assert sorted(p.name for p in run.iterdir()) == ["data"]


def test_recipe_in_the_state_mode_also_trains_the_object_state_estimator(runs, tmp_path):
    import shutil

    from cortex_sdk.training.estimator import load_estimator
    from cortex_sdk.training.recipe import RecipeConfig, run_recipe

    run = tmp_path / "recipe_state"
    shutil.copytree(runs["data"], run / "data")
    config = RecipeConfig(task="pick_place", embodiment="single_ur", out=str(run), preset="tiny", observation="state",
                          episodes=12, encoder_steps=6, pro_steps=6, finetune_steps=6, batch_size=8,
                          finetune_batch_size=8, reactive=False, estimator_steps=20, rollout_episodes=1, time_limit_s=2.0,
                          model=(),
                          progress=False)
    summary = run_recipe(config)
    assert set(summary["seconds"]) == {"encoder", "pro", "cortex", "rollouts", "estimator"}
    # The final estimator trained on the demonstrations and on the head's own rollout, recorded on its seed.
    from cortex_sdk.data.reader import open_dataset
    from cortex_sdk.training.recipe import ROLLOUT_SEED_START

    roots = Checkpoint.open(run / "estimator").record["dataset"]["roots"]
    assert roots == [str((run / "data").resolve()), str((run / "rollouts").resolve())]
    assert [e["cortex/seed"] for e in open_dataset(run / "rollouts").episodes] == [ROLLOUT_SEED_START]
    assert Checkpoint.open(run / "cortex").record["model"]["observation_mode"] == "state"
    estimator = load_estimator(run / "estimator")
    assert estimator.config.camera in Checkpoint.open(run / "estimator").record["dataset"]["cameras"]
    # Attached to the head, so that it plans from the camera wherever it is copied.
    assert summary["attached_estimator"] == ["cortex"]
    assert Checkpoint.open(run / "cortex" / "estimator").record["dataset"] == Checkpoint.open(
        run / "estimator").record["dataset"]
    assert summary["results"]["estimator_val"]["object_xy_rms_cm"] > 0
    assert run_recipe(config)["seconds"] == summary["seconds"]  # a rerun skips the finished estimator too


def test_recipe_runs_a_second_dagger_round_from_the_camera(runs, tmp_path):
    """camera_rollout_episodes: round 1's estimator (demonstrations + rollouts on the simulation's poses) plans
    the head's next rollouts from the camera; the attached estimator trains on all three datasets."""
    import shutil

    from cortex_sdk.data.reader import open_dataset
    from cortex_sdk.training.recipe import ROLLOUT_SEED_START, RecipeConfig, run_recipe

    run = tmp_path / "recipe_dagger"
    shutil.copytree(runs["data"], run / "data")
    config = RecipeConfig(task="pick_place", embodiment="single_ur", out=str(run), preset="tiny", observation="state",
                          episodes=12, encoder_steps=6, pro_steps=6, finetune_steps=6, batch_size=8,
                          finetune_batch_size=8, reactive=False, estimator_steps=20, rollout_episodes=1,
                          camera_rollout_episodes=1,
                          time_limit_s=2.0, model=(), progress=False)
    summary = run_recipe(config)
    assert set(summary["seconds"]) == {"encoder", "pro", "cortex", "rollouts", "estimator_round1", "rollouts_camera",
                                       "estimator"}
    roots = lambda name: Checkpoint.open(run / name).record["dataset"]["roots"]  # noqa: E731
    assert roots("estimator_round1") == [str((run / d).resolve()) for d in ("data", "rollouts")]
    assert roots("estimator") == [str((run / d).resolve()) for d in ("data", "rollouts", "rollouts_camera")]
    # The camera round's seeds follow round 1's, so no rollout seed is used twice.
    assert [e["cortex/seed"] for e in open_dataset(run / "rollouts_camera").episodes] == [ROLLOUT_SEED_START + 1]
    assert Checkpoint.open(run / "cortex" / "estimator").record["dataset"]["roots"] == roots("estimator")
    with pytest.raises(ConfigError, match="camera_rollout_episodes needs rollout_episodes"):
        RecipeConfig(task="pick_place", embodiment="single_ur", out=str(run), rollout_episodes=0,
                     camera_rollout_episodes=1)


def _cortex_train(monkeypatch, argv):
    """The RecipeConfig that ``cortex train ARGV`` would run (the recipe itself replaced by a recorder)."""
    seen = {}

    def run_recipe(config):
        seen["config"] = config
        return {"results": {}, "seconds": {}, "total_seconds": 0.0}

    monkeypatch.setattr("cortex_sdk.training.recipe.run_recipe", run_recipe)
    from cortex_cli.main import main

    assert main(["train", *argv]) == 0
    return seen["config"]


def test_recipe_head_follows_the_embodiment_and_explicit_flags_win(tmp_path, monkeypatch):
    """The recipe's 256 x 3 head, unless the embodiment names its own (the humanoid: 64 x 2); a run's own
    ``model`` replaces both, and ``cortex train --model`` appends to them, so the flag wins."""
    from cortex_sdk.models.config import ModelConfig
    from cortex_sdk.training.recipe import RecipeConfig, default_model, recipe_model

    def head(overrides):
        cfg = ModelConfig().override(list(overrides))
        return cfg.policy_dim, cfg.policy_layers

    assert head(default_model("single_ur")) == head(default_model("dual_ur")) == (256, 3)
    assert head(default_model("humanoid")) == (64, 2)
    assert recipe_model(RecipeConfig(task="pick_place", embodiment="humanoid", out=str(tmp_path), model=())) == []
    trained = _cortex_train(monkeypatch, ["--task", "pick_place", "--embodiment", "humanoid", "--out",
                                          str(tmp_path / "r"), "--model", "policy_dim=128"])
    assert head(recipe_model(trained)) == (128, 2)  # the flag over the humanoid's 64, its 2 layers kept

    from cortex_sdk import registry
    from cortex_sdk.errors import PluginValidationError

    monkeypatch.setattr(type(registry.load_embodiment("humanoid")), "recipe_model", ("policy_width=64",))
    with pytest.raises(PluginValidationError, match="humanoid.*recipe_model.*policy_width"):
        default_model("humanoid")  # a plugin's bad setting is named before any training


def test_recipe_collects_the_embodiments_demonstration_count_and_explicit_counts_win(tmp_path, monkeypatch):
    """200 demonstrations unless the embodiment names its own (the humanoid: 400); an explicit count, from the
    Python API or ``cortex train --episodes``, replaces it; a plugin's bad count is refused naming the plugin."""
    from cortex_sdk import registry
    from cortex_sdk.errors import PluginValidationError
    from cortex_sdk.training.recipe import RECIPE_EPISODES, RecipeConfig

    def config(embodiment, **kw):
        return RecipeConfig(task="pick_place", embodiment=embodiment, out=str(tmp_path), **kw)

    assert config("single_ur").episodes == config("dual_ur").episodes == RECIPE_EPISODES == 200
    assert config("humanoid").episodes == 400
    assert config("humanoid", episodes=12).episodes == 12
    assert config("humanoid").to_dict()["episodes"] == 400  # recipe.json records the count that ran
    for argv, episodes in (([], 400), (["--episodes", "30"], 30), (["--set", "episodes=20"], 20)):
        trained = _cortex_train(monkeypatch, ["--task", "pick_place", "--embodiment", "humanoid", "--out",
                                              str(tmp_path / "r"), *argv])
        assert trained.episodes == episodes
    for bad in (0, 2.5, "400"):
        monkeypatch.setattr(type(registry.load_embodiment("humanoid")), "recipe_episodes", bad)
        with pytest.raises(PluginValidationError, match="humanoid.*recipe_episodes"):
            config("humanoid")


def test_recipe_widens_the_state_to_a_two_arm_dataset(tmp_path):
    """dual_ur records a 44-entry robot state; the tiny preset's state_dim is 32."""
    from cortex_sdk.data.collect import CollectConfig, collect
    from cortex_sdk.models.config import preset
    from cortex_sdk.training.stages import fitting_overrides

    data = tmp_path / "dual"
    result = collect(CollectConfig(task="pick_place", embodiment="dual_ur", episodes=1, out=str(data),
                                   failure_rate=0.0, camera_size=32, time_limit_s=0.5, workers=1), progress=False)
    assert not result.errors, result.errors
    overrides = fitting_overrides(data, "tiny")
    assert overrides == ["state_dim=44"] and preset("tiny").state_dim == 32
    assert fitting_overrides(data, "small") == []  # small's 64 already fits
    record = pretrain_encoder(data, tmp_path / "enc", preset_name="tiny", model_overrides=overrides,
                              train=TrainConfig(steps=2, batch_size=4, progress=False))
    assert Checkpoint.open(tmp_path / "enc").record["model"]["state_dim"] == 44, record


def test_later_stages_read_inputs_with_the_encoders_statistics(runs):
    """Normalisation is fixed at encoder pretraining: PRO and finetune reuse it, whatever the dataset's own stats."""
    import copy

    from cortex_sdk.models.config import preset
    from cortex_sdk.training.data import TrainingData

    encoder = Checkpoint.open(runs["encoder"]).record["dataset"]["normalization"]
    assert Checkpoint.open(runs["both"]).record["dataset"]["normalization"] == encoder
    assert Checkpoint.open(runs["pro"]).record["dataset"]["normalization"] == encoder
    moved = copy.deepcopy(encoder)
    state = moved["features"]["observation.state"]
    state["shift"] = [v + 1.0 for v in state["shift"]]  # as if the dataset had grown since pretraining
    td = TrainingData(runs["data"], preset("tiny"), 0.25, 2, normalization=moved)
    raw = np.asarray(td.reader.column("observation.state"), dtype=np.float32)
    expected = (raw - np.asarray(state["shift"], np.float32)) / np.asarray(state["scale"], np.float32)
    assert np.allclose(td.train.obs.state.numpy(), expected, atol=1e-5)
