"""Checkpoints are verified where they are loaded: files present, digests, finite weights, the record's shape,
and an explicit, stated choice between EMA and raw weights."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from cli_helpers import run_cli

from cortex_sdk.errors import CheckpointError
from cortex_sdk.training.checkpoint import FORMAT, Checkpoint, file_digest

DEMO = Path(__file__).resolve().parents[1] / "scripts/demo_checkpoint/pick_place_single_ur_state"


@pytest.fixture
def ckpt(tmp_path) -> Path:
    out = tmp_path / "ckpt"
    shutil.copytree(DEMO, out)
    return out


def policy(path: Path, **kwargs):
    from cortex_sdk import registry
    from cortex_sdk.runtime import LocalPolicy

    return LocalPolicy.from_checkpoint(path, registry.load_task("pick_place"), **kwargs)


def set_nan(path: Path, record: Path) -> None:
    """One NaN in the first tensor of ``path``, with the record's digest updated (a diverged run saves like this)."""
    state = load_file(str(path))
    name = next(iter(state))
    state[name] = state[name].clone()
    state[name].view(-1)[0] = float("nan")
    path.unlink()
    save_file(state, str(path), metadata={"format": FORMAT})
    data = json.loads(record.read_text())
    data["files"][path.name] = file_digest(path)
    record.write_text(json.dumps(data))


def test_the_choice_of_weights_is_explicit_and_said(ckpt):
    assert policy(ckpt).description["weights"] == "ema"
    raw = policy(ckpt, weights="model")
    assert raw.description["weights"] == "model"
    (ckpt / "ema.safetensors").rename(ckpt / "ema.old")
    with pytest.raises(CheckpointError, match=r"no ema.safetensors \(record.json names it.*--weights model"):
        policy(ckpt)  # never a silent fall back to model.safetensors
    assert policy(ckpt, weights="model").description["weights"] == "model"


def test_deploy_refuses_a_renamed_ema_file_and_says_which_weights_it_uses(ckpt, tmp_path):
    (ckpt / "ema.safetensors").rename(ckpt / "ema.old")
    run_cli("deploy", "--embodiment", "single_ur", "--checkpoint", str(ckpt), "--seconds", "0.2",
            "--log", str(tmp_path / "a.jsonl")).assert_clean("ema.safetensors", "--weights model")
    answer = run_cli("deploy", "--embodiment", "single_ur", "--checkpoint", str(ckpt), "--seconds", "0.2",
                     "--weights", "model", "--log", str(tmp_path / "b.jsonl"), "--json")
    assert answer.code == 0, answer.err
    assert "raw weights (model.safetensors" in answer.err
    start = json.loads((tmp_path / "b.jsonl").read_text().splitlines()[0])
    assert start["policy"]["weights"] == "model"


@pytest.mark.parametrize("stem", ["model", "ema"])
def test_nan_weights_are_refused(ckpt, stem):
    set_nan(ckpt / f"{stem}.safetensors", ckpt / "record.json")
    with pytest.raises(CheckpointError, match="NaN or infinite"):
        policy(ckpt)
    run_cli("serve", "--checkpoint", str(ckpt), "--port", "0").assert_clean(f"{stem}.safetensors", "NaN")


def test_a_changed_weights_file_fails_its_digest(ckpt):
    data = bytearray((ckpt / "model.safetensors").read_bytes())
    data[-100] ^= 0x01
    (ckpt / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="digest"):
        policy(ckpt)


BAD_RECORDS = {
    "list": lambda r: [],
    "files-list": lambda r: {**r, "files": list(r["files"])},
    "kind-number": lambda r: {**r, "kind": 3},
    "model-string": lambda r: {**r, "model": "tiny"},
    "model-field": lambda r: {**r, "model": {**r["model"], "latent_dim": "wide"}},
    "step": lambda r: {**r, "state": {**r["state"], "step": "ten"}},
    "actions": lambda r: {**r, "actions": {**r["actions"], "shift": "zero"}},
    "normalization": lambda r: {**r, "dataset": {**r["dataset"], "normalization": {"features": {
        "observation.state": {"shift": [0.0], "scale": "one"}}}}},
}


@pytest.mark.parametrize("name", sorted(BAD_RECORDS))
def test_a_malformed_record_is_one_line_everywhere_it_is_read(ckpt, tmp_path, name):
    record = ckpt / "record.json"
    record.write_text(json.dumps(BAD_RECORDS[name](json.loads(record.read_text()))))
    snapshot = record.read_text()
    with pytest.raises(CheckpointError):
        policy(ckpt)
    run_cli("deploy", "--embodiment", "single_ur", "--checkpoint", str(ckpt), "--seconds", "0.2",
            "--log", str(tmp_path / "d.jsonl")).assert_clean()
    run_cli("serve", "--checkpoint", str(ckpt), "--port", "0").assert_clean()
    if name in ("list", "files-list", "kind-number", "model-string", "model-field"):
        out = tmp_path / "eval"
        run_cli("eval", "--task", "pick_place", "--embodiment", "single_ur", "--checkpoint", str(ckpt),
                "--trials", "1", "--out", str(out)).assert_clean()
        assert not out.exists()
        run_cli("finetune", "--data", str(tmp_path / "none"), "--task", "pick_place", "--encoder", str(ckpt),
                "--pro", str(ckpt), "--out", str(tmp_path / "ft")).assert_clean(str(ckpt))
    assert record.read_text() == snapshot


def test_checkpoint_open_names_missing_files(ckpt):
    c = Checkpoint.open(ckpt)
    assert c.missing() == ["anchor.safetensors", "optimizer.safetensors", "rng.safetensors"]  # inference-only copy
    with pytest.raises(CheckpointError, match="lacks anchor.safetensors, optimizer.safetensors, rng.safetensors"):
        c.require_complete("cannot resume")


@pytest.fixture(scope="module")
def small_data(tmp_path_factory) -> Path:
    from test_data_helpers import record_episodes

    root = tmp_path_factory.mktemp("ckdata") / "ds"
    record_episodes(root, [20, 20, 20])
    return root


def test_resume_says_when_there_is_nothing_to_resume(small_data, tmp_path):
    out = tmp_path / "fresh"
    answer = run_cli("pretrain-encoder", "--data", str(small_data), "--out", str(out), "--resume", "--steps", "1",
                     "--batch-size", "2", "--save-every", "1", "--val-every", "1", "--no-progress",
                     "--set", "state_dim=8")
    assert answer.code == 0, answer.err
    assert f"note: --resume: {out} holds no checkpoint yet" in answer.err


def test_resume_refuses_an_incomplete_checkpoint(small_data, ckpt):
    run_cli("pretrain-encoder", "--data", str(small_data), "--out", str(ckpt), "--resume", "--steps", "1",
            "--no-progress").assert_clean("cannot resume", "optimizer.safetensors")
    assert (ckpt / "model.safetensors").exists()
