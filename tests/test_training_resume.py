"""Exact resume after a real SIGKILL, and two CPU processes under torchrun ending with identical parameters."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from cortex_sdk.training import Checkpoint, TrainConfig, pretrain_encoder, pretrain_pro  # noqa: E402
from cortex_sdk.training.metrics import MetricsLog  # noqa: E402

torch.set_num_threads(1)


def collected(tmp_path_factory, name: str, episodes: int, seed: int, time_limit_s: float) -> Path:
    """A real dataset from `cortex collect`'s API, built once per session (shared with test_training_pipeline)."""
    from cortex_sdk.data.collect import CollectConfig, collect

    root = tmp_path_factory.getbasetemp() / f"training-data-{name}"
    if not (root / "meta" / "info.json").is_file():
        result = collect(CollectConfig(task="pick_place", embodiment="single_ur", episodes=episodes, out=str(root),
                                       failure_rate=0.5, camera_size=32, time_limit_s=time_limit_s, seed=seed,
                                       workers=1), progress=False)  # one worker: episode order is the seed order
        assert not result.errors, result.errors
    return root


@pytest.fixture(scope="module")
def parents(tmp_path_factory):
    data = collected(tmp_path_factory, "pp8", episodes=8, seed=64, time_limit_s=9.0)
    out = tmp_path_factory.mktemp("resume-parents")
    cfg = TrainConfig(steps=10, batch_size=16, lr=1e-3, warmup_steps=2, save_every=10, val_batches=0, progress=False,
                      val_fraction=0.25, seed=1)
    pretrain_encoder(data, out / "encoder", train=cfg)
    pretrain_pro(data, out / "encoder", out / "pro", train=cfg)
    return data, out / "encoder", out / "pro"


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cortex_cli.main", *args]


def finetune_args(data: Path, encoder: Path, pro: Path, out: Path, steps: int) -> list[str]:
    return ["finetune", "--task", "pick_place", "--data", str(data), "--encoder", str(encoder), "--pro", str(pro),
            "--out", str(out), "--steps", str(steps), "--batch-size", "16", "--lr", "1e-3", "--seed", "1",
            "--save-every", "10", "--val-every", "40", "--train", "warmup_steps=5", "--train", "val_fraction=0.25",
            "--train", "log_every=5", "--no-progress"]


def saved_step(out: Path) -> int | None:
    """The step of the last completed save (record.json is replaced atomically, last)."""
    try:
        return int(json.loads((out / "record.json").read_text())["state"]["step"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return None


def test_sigkill_then_resume_reproduces_the_uninterrupted_run(parents, tmp_path):
    from cortex_cli.main import main

    data, encoder, pro = parents
    steps = 50
    reference = tmp_path / "reference"
    assert main(finetune_args(data, encoder, pro, reference, steps)) == 0

    killed = tmp_path / "killed"
    proc = subprocess.Popen(cli(*finetune_args(data, encoder, pro, killed, steps)), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        step = saved_step(killed)
        if step is not None and step >= 10 or proc.poll() is not None:
            break
        time.sleep(0.02)
    assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    at_kill = saved_step(killed)
    assert at_kill is not None and 10 <= at_kill < steps

    resumed = subprocess.run(cli(*finetune_args(data, encoder, pro, killed, steps), "--resume"), capture_output=True,
                             text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    ref, res = Checkpoint.open(reference), Checkpoint.open(killed)
    assert res.step == ref.step == steps
    assert res.record["results"]["resumed_from_step"] >= at_kill
    for stem in ("model", "ema", "optimizer"):
        a, b = ref.tensors(stem), res.tensors(stem)
        assert a.keys() == b.keys()
        different = [k for k in a if not torch.equal(a[k], b[k])]
        assert not different, (stem, different[:5])
    # The metrics log has each step once: the lost steps were rewritten, not duplicated.
    train_steps = [r["step"] for r in MetricsLog(killed).read() if r["split"] == "train"]
    assert train_steps == sorted(set(train_steps)) and train_steps[-1] == steps


def test_two_processes_under_torchrun_end_with_identical_parameters(parents, tmp_path, capsys):
    data, encoder, pro = parents
    out = tmp_path / "ddp"
    args = finetune_args(data, encoder, pro, out, 16) + ["--nproc", "2", "--batch-size", "8"]
    run = subprocess.run(cli(*args), capture_output=True, text=True, timeout=400)
    assert run.returncode == 0, run.stderr[-3000:]
    record = Checkpoint.open(out).record
    assert record["state"]["world_size"] == 2 and record["results"]["processes"] == 2
    assert record["results"]["max_param_difference_across_processes"] == 0.0
    # Stage 1 then stage 2 (DDP re-wrapped when the encoder became trainable): the encoder moved.
    assert record["results"]["encoder_max_change"] > 0
    rows = [(r["step"], r["split"]) for r in MetricsLog(out).read()]
    assert len(rows) == len(set(rows))  # only rank 0 wrote
    # Exact resume needs the same data-parallel layout; one process is refused with the reason.
    from cortex_cli.main import main

    assert main(finetune_args(data, encoder, pro, out, 20) + ["--batch-size", "8", "--resume"]) == 2
    assert "trained by 2 process(es)" in capsys.readouterr().err
