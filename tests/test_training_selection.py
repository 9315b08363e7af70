"""Checkpoint selection by closed-loop success: a finetune run keeps weight snapshots, each candidate
(snapshots and final, EMA and raw weights) is run in the simulation on validation seeds, and the best is
written as a checkpoint whose model and EMA files both hold its weights. Evaluation seeds are refused."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from cortex_cli.main import main  # noqa: E402
from cortex_sdk.data.collect import CollectConfig, collect  # noqa: E402
from cortex_sdk.errors import ConfigError  # noqa: E402
from cortex_sdk.training import FinetuneConfig, TrainConfig, finetune, pretrain_encoder  # noqa: E402
from cortex_sdk.training.checkpoint import SNAPSHOTS, Checkpoint  # noqa: E402
from cortex_sdk.training.loading import model_state  # noqa: E402
from cortex_sdk.training.selection import (  # noqa: E402
    VALIDATION_SEED_START,
    SelectionConfig,
    candidates,
    select_checkpoint,
    selection_key,
)
from cortex_sdk.training.stages import fitting_overrides  # noqa: E402


@pytest.fixture(scope="module")
def reactive(tmp_path_factory):
    """A small state-mode reactive head, 300 steps with a snapshot kept every 100."""
    root = tmp_path_factory.mktemp("select")
    data = root / "data"
    collect(CollectConfig(task="pick_place", embodiment="single_ur", episodes=2, out=str(data), failure_rate=0.0,
                          workers=1, time_limit_s=10.0, camera_size=32), progress=False)
    pretrain_encoder(data, root / "encoder", preset_name="tiny", model_overrides=fitting_overrides(data, "tiny", "state"),
                     train=TrainConfig(steps=30, batch_size=32, val_fraction=0.0, val_batches=0, save_every=30,
                                       progress=False))
    finetune(data, "pick_place", root / "reactive", encoder=root / "encoder",
             train=TrainConfig(steps=300, batch_size=64, lr=1e-3, warmup_steps=10, val_fraction=0.0, val_batches=0,
                               save_every=300, keep_every=100, progress=False),
             objective=FinetuneConfig(stage="1", reactive=True))
    return root / "reactive"


def test_a_run_keeps_weight_snapshots_without_optimiser_state(reactive):
    assert [step for step, _ in candidates(reactive)] == [100, 200, 300]
    snap = Checkpoint.open(reactive / SNAPSHOTS / "step_0000200")
    assert snap.info.step == 200 and snap.info.reactive
    assert not (snap.path / "optimizer.safetensors").exists() and (reactive / "optimizer.safetensors").exists()
    final = model_state(Checkpoint.open(reactive), "model")
    early = model_state(snap, "model")
    assert any(not torch.equal(final[k], early[k]) for k in final)  # the snapshot is the step-200 weights


def test_the_best_candidate_on_validation_seeds_becomes_a_checkpoint(reactive, tmp_path):
    out = tmp_path / "best"
    result = select_checkpoint(SelectionConfig(task="pick_place", embodiment="single_ur", checkpoint=str(reactive),
                                               out=str(out), trials=1, time_limit_s=2.0))
    rows = result["candidates"]
    assert {(r["step"], r["weights"]) for r in rows} == {(s, w) for s in (100, 200, 300) for w in ("ema", "model")}
    assert result["seeds"] == [VALIDATION_SEED_START, VALIDATION_SEED_START + 1]
    best = result["chosen"]
    assert best == max(rows, key=selection_key)
    written = Checkpoint.open(out)
    assert written.record["selection"]["chosen"] == best and written.info.reactive
    chosen = model_state(Checkpoint.open(best["checkpoint"]), best["weights"])
    for weights in ("ema", "model"):  # either --weights acts with the chosen weights
        state = model_state(written, weights)
        assert all(torch.equal(state[k], chosen[k]) for k in chosen)


def test_selection_refuses_the_evaluation_seeds_and_its_own_checkpoint(reactive, capsys):
    with pytest.raises(ConfigError, match="reach the evaluation seeds"):
        SelectionConfig(task="pick_place", embodiment="single_ur", checkpoint=str(reactive), seed_start=99_995)
    with pytest.raises(ConfigError, match="the checkpoint itself"):
        select_checkpoint(SelectionConfig(task="pick_place", embodiment="single_ur", checkpoint=str(reactive),
                                          out=str(reactive)))
    assert main(["eval", "select", "--task", "pick_place", "--embodiment", "single_ur", "--checkpoint",
                 str(reactive), "--seed-start", "100000"]) == 2
    assert "reach the evaluation seeds" in capsys.readouterr().err


def test_the_recipe_keeps_the_snapshots_it_is_asked_for():
    from cortex_sdk.training.recipe import RecipeConfig, _train

    config = RecipeConfig(task="pick_place", embodiment="single_ur", out="unused", select_trials=5)
    for steps, keep in ((6000, 4), (40, 2), (7, 3)):
        every = _train(config, steps, keep=keep).keep_every
        kept = [s for s in range(every, steps, every)]
        assert len(kept) == min(keep, steps - 1), (steps, keep, kept)
    assert _train(config, 6000).keep_every == 0  # no selection, no snapshots


def test_selection_prefers_fewer_rescues_when_successes_tie():
    """Two heads with the same successes: the one that needed fewer interventions wins, before credit;
    a full tie goes to the later step."""
    def row(step, successes, clean, interventions, credit):
        return {"step": step, "successes": successes, "successes_without_intervention": clean,
                "interventions": interventions, "credit": credit}
    rescued = row(4000, 9, 3, 15, 0.95)
    clean = row(2000, 9, 6, 5, 0.90)
    assert max([rescued, clean], key=selection_key) is clean
    assert max([clean, row(2000, 9, 5, 2, 0.99)], key=selection_key) is clean  # clean successes first
    assert max([row(8000, 10, 0, 40, 0.5), clean], key=selection_key)["step"] == 8000  # successes first
    late = row(6000, 9, 6, 5, 0.90)
    assert max([clean, late], key=selection_key) is late
