"""Bad flag values are refused where they enter: exit 2, one `error:` line naming the flag, nothing written."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from cli_helpers import run_cli

from cortex_sdk.errors import ConfigError

EXPERT_SIM = ("sim", "run", "--task", "pick_place", "--embodiment", "single_ur", "--expert")


def test_out_pointing_at_a_file_is_refused_and_the_file_kept(tmp_path):
    target = tmp_path / "notes.txt"
    target.write_text("keep me\n")
    run_cli("collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "1",
            "--out", str(target)).assert_clean("--out", "existing file")
    run_cli("add-embodiment", "arm", "--urdf", "x.urdf", "--out", str(target)).assert_clean("--out", "existing file")
    run_cli("add-task", "box", "--out", str(target / "below")).assert_clean("--out", "is a file")
    assert target.read_text() == "keep me\n"


def test_dataset_writer_refuses_a_root_that_is_a_file(tmp_path):
    from cortex_sdk.data import DatasetWriter
    from cortex_sdk.errors import DatasetError

    from test_data_helpers import small_spec

    target = tmp_path / "file"
    target.write_text("x")
    with pytest.raises(DatasetError, match="existing file"):
        DatasetWriter(target, small_spec())
    with pytest.raises(DatasetError, match="existing file"):
        DatasetWriter(target / "sub", small_spec())
    assert target.read_text() == "x"


@pytest.mark.parametrize("argv, flag", [
    ((*EXPERT_SIM, "--seed", "-1"), "--seed"),
    ((*EXPERT_SIM, "--time-limit", "inf"), "--time-limit"),
    ((*EXPERT_SIM, "--time-limit", "nan"), "--time-limit"),
    (("serve", "--checkpoint", "c", "--port", "-1"), "--port"),
    (("serve", "--checkpoint", "c", "--port", "70000"), "--port"),
    (("serve", "--checkpoint", "c", "--threads", "0"), "--threads"),
    (("deploy", "--embodiment", "single_ur", "--threads", "0"), "--threads"),
    (("deploy", "--embodiment", "single_ur", "--task", "pick_place", "--goal-guidance", "0.5", "--seconds", "1"),
     "--goal-guidance"),
    (("eval", "--task", "pick_place", "--embodiment", "single_ur", "--baseline", "expert", "--goal-guidance", "0.5",
      "--out", "x"), "goal_guidance"),
    (("eval", "--task", "pick_place", "--embodiment", "single_ur", "--threads", "0", "--out", "x"), "--threads"),
    (("eval", "--task", "pick_place", "--embodiment", "single_ur", "--time-limit", "inf", "--out", "x"), "--time-limit"),
    (("eval", "--task", "pick_place", "--embodiment", "single_ur", "--k", "0,2", "--out", "x"), "--k"),
    (("collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "1", "--out", "x",
      "--time-limit", "inf"), "--time-limit"),
    (("collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "0", "--out", "x"), "--episodes"),
    (("finetune", "--data", "d", "--task", "pick_place", "--out", "o", "--nproc", "0"), "--nproc"),
    (("pretrain-encoder", "--data", "d", "--out", "o", "--nproc", "0"), "--nproc"),
    (("pretrain-encoder", "--data", "d", "--out", "o", "--lr", "inf"), "--lr"),
])
def test_bad_flag_values_are_one_line_errors(argv, flag, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_cli(*argv).assert_clean(flag)
    assert not any(tmp_path.iterdir())  # nothing was created


def test_serve_names_an_invalid_host_as_the_problem():
    line = run_cli("serve", "--checkpoint", "c", "--host", "999.1.1.1").assert_clean("--host", "999.1.1.1")
    assert "port" not in line.split("--host", 1)[1].split("(see")[0]


def test_non_finite_time_limits_are_refused_by_the_sdk_too():
    from cortex_sdk.data.collect import CollectConfig
    from cortex_sdk.evaluation import EvalConfig
    from cortex_sdk.runtime import DeployConfig
    from cortex_sdk.sim.trial import check_trial_settings

    with pytest.raises(ConfigError, match="finite"):
        CollectConfig(task="t", embodiment="e", episodes=1, out="x", time_limit_s=math.inf)
    with pytest.raises(ConfigError, match="finite"):
        EvalConfig(task="t", embodiment="e", out="x", method="expert", time_limit_s=math.inf)
    with pytest.raises(ConfigError, match="finite"):
        DeployConfig(seconds=math.inf)
    with pytest.raises(ConfigError, match="seed"):
        check_trial_settings(-1, None)
    with pytest.raises(ConfigError, match="finite"):
        check_trial_settings(0, math.inf)


def test_eval_rejects_k_before_creating_out(tmp_path):
    from test_checkpoint_load import DEMO

    out = tmp_path / "eval-out"
    run_cli("eval", "--task", "pick_place", "--embodiment", "single_ur", "--checkpoint", str(DEMO),
            "--k", "300", "--trials", "1", "--out", str(out)).assert_clean("planner.k")
    assert not out.exists()


def test_hold_reason_prints_huge_numbers_compactly():
    from cortex_sdk.runtime.loop import chunk_problem

    chunk = np.zeros((4, 10))
    chunk[:, 3:9] = [1, 0, 0, 0, 1, 0]
    chunk[0, 0] = 1e308
    problem = chunk_problem(chunk, 1, 0.05)
    assert "1e+308" in problem and len(problem) < 120


def test_appending_a_different_spec_names_the_feature(tmp_path):
    from cortex_sdk.data import DatasetWriter
    from cortex_sdk.errors import DatasetError

    from test_data_helpers import small_spec

    DatasetWriter(tmp_path / "ds", small_spec())
    with pytest.raises(DatasetError, match=r"observation.images.wrist.*\[32, 32, 3\].*\[64, 64, 3\]"):
        DatasetWriter(tmp_path / "ds", small_spec(cameras={"wrist": [64, 64]}))
    with pytest.raises(DatasetError, match=r"observation.state.*shape \[6\].*shape \[12\]"):
        DatasetWriter(tmp_path / "ds", small_spec(state_names=[f"j{i}" for i in range(12)]))


def test_a_reader_that_leaves_early_ends_the_command_quietly():
    """`cortex ... | head -1`: the pipe closes before the command writes; no BrokenPipeError traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "cortex_cli.main", "model", "info", "--preset", "tiny"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=120) == 1
    assert err == ""


def _train_flags(verb: str) -> list[tuple[str, str, str]]:
    from cortex_cli.main import build_parser

    return build_parser(verb).parse_args([verb, "--data", "d", "--out", "o"] + (
        ["--task", "t"] if verb == "finetune" else ["--encoder", "e"] if verb == "pretrain-pro" else [])).train_flags


@pytest.mark.parametrize("verb", ["pretrain-encoder", "pretrain-pro", "finetune"])
def test_building_the_training_parser_twice_gives_the_same_flags(verb):
    first, second = _train_flags(verb), _train_flags(verb)
    assert first == second
    flags = [f for f, _, _ in first]
    assert len(flags) == len(set(flags)), "a flag is listed twice (the --nproc command line would repeat it)"


def test_training_flag_defaults_shown_are_the_dataclass_defaults():
    import argparse
    import dataclasses

    from cortex_cli.main import build_parser
    from cortex_sdk.training.config import FLAG, TrainConfig

    parser = build_parser("finetune")
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["finetune"]
    shown = {a.dest: a.help for a in sub._actions}
    flagged = [f for f in dataclasses.fields(TrainConfig) if FLAG in f.metadata]
    assert {f.name for f in flagged} >= {"steps", "batch_size", "lr", "seed", "save_every", "val_every", "device"}
    for field in flagged:
        assert shown[field.name].endswith(f"(default {field.default})"), (field.name, shown[field.name])


def test_the_nproc_command_line_repeats_no_flag():
    from cortex_cli.main import build_parser
    from cortex_cli.train_cmd import _argv

    build_parser("finetune")  # a parser built before must not leak flags into the next
    args = build_parser("finetune").parse_args(["finetune", "--data", "d", "--out", "o", "--task", "t", "--steps", "5",
                                                "--train", "warmup_steps=2", "--nproc", "2", "--json"])
    assert _argv(args) == ["finetune", "--data", "d", "--out", "o", "--steps", "5", "--train", "warmup_steps=2",
                           "--json", "--task", "t"]
