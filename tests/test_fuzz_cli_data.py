"""Fuzz: generated bad flags for every verb, corrupted datasets and corrupted checkpoints.

Every case runs the real `cortex` main function in-process and must end in
a clean answer: exit 2 with one `error:` line (the last line of stderr; only
progress or `note:` lines may come before it) and no traceback, within a
time bound, with nothing already written lost. A corruption that leaves the
input usable may also end in exit 0, but never falsely: a dataset command
that succeeds leaves a dataset that verifies, and a damaged weights file is
never accepted. Examples are drawn deterministically (derandomized, no
example database) and bounded, so the file runs in well under a minute.
Malformed URDFs and `cortex serve` messages are fuzzed with the scaffold and
serve code (benchmarks/robustness.py runs all of them through subprocesses).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from datetime import timedelta
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cli_helpers import Answer, run_cli

from cortex_sdk.data import open_dataset
from cortex_sdk.data.verify import verify_dataset

from test_checkpoint_load import DEMO
from test_data_helpers import record_episodes

SETTINGS = dict(derandomize=True, database=None, deadline=timedelta(seconds=60),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
TIME_BOUND_S = 45.0
"""Longest any one command may take (the first call of a verb also imports torch and MuJoCo)."""


def assert_clean_or_ok(answer: Answer, elapsed: float) -> None:
    assert "Traceback" not in answer.err and "Traceback" not in answer.out, answer.err
    assert elapsed < TIME_BOUND_S, elapsed
    if answer.code == 0:
        return
    assert answer.code == 2, (answer.code, answer.err)
    lines = [line for line in answer.err.replace("\r", "\n").split("\n") if line.strip()]
    assert lines and lines[-1].startswith("error: "), answer.err
    assert sum(line.startswith("error: ") for line in lines) == 1, answer.err
    assert all(line.startswith(("note: ", "imported ", "error: ")) for line in lines), answer.err


def timed(*argv: str) -> tuple[Answer, float]:
    start = time.perf_counter()
    answer = run_cli(*argv)
    return answer, time.perf_counter() - start


def snapshot(root: Path, patterns: tuple[str, ...]) -> dict[str, str]:
    files = [p for pattern in patterns for p in root.glob(pattern) if p.is_file()]
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


# ---------------------------------------------------------------------- bad flags for every verb

BAD = {
    "count": ["0", "-1", "-12", "1.5", "abc", "", "inf", "nan", "1e3"],
    "seed": ["-1", "-99", "4294967296", "99999999999999999999", "1.5", "x", "", "nan"],
    "port": ["-1", "65536", "70000", "x", "", "8765.5", "1e9"],
    "seconds": ["0", "-1", "-0.5", "inf", "-inf", "nan", "1e400", "x", ""],
    "nonneg": ["-1", "-1e-9", "inf", "nan", "x", ""],
    "fraction": ["-0.1", "1.5", "nan", "inf", "x", ""],
    "choice": ["nosuch", "", "EMA", "Crossfade", "3"],
    "outdir": ["{file}", "{file}/below"],
    "outfile": ["{dir}", "{file}/x.mp4"],
    "host": ["999.1.1.1", "256.0.0.1", "1.2.3", "1.2.3.4.5", "-1"],
    "ks": ["0", "-1,2", "a,b", "", ",", "2,x"],
}
"""Values each kind of flag must refuse (none of them may start a run)."""

TRAIN = {"--steps": "count", "--batch-size": "count", "--lr": "seconds", "--seed": "seed", "--save-every": "count",
         "--val-every": "count", "--nproc": "count", "--out": "outdir"}
VERBS: list[tuple[tuple[str, ...], dict[str, str]]] = [
    (("sim", "run", "--task", "pick_place", "--embodiment", "single_ur", "--expert"),
     {"--seed": "seed", "--time-limit": "seconds", "--video": "outfile"}),
    (("collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "1", "--out", "new-data"),
     {"--episodes": "count", "--failure-rate": "fraction", "--workers": "count", "--seed": "seed",
      "--time-limit": "seconds", "--camera-size": "count", "--action-noise": "nonneg", "--out": "outdir"}),
    (("deploy", "--embodiment", "single_ur", "--task", "pick_place"),
     {"--k": "count", "--wm-steps": "count", "--seconds": "seconds", "--seed": "seed", "--lead-ticks": "count",
      "--temperature": "nonneg", "--recovery-temperature": "nonneg", "--camera-size": "count", "--threads": "count",
      "--video": "outfile", "--log": "outfile", "--backend": "choice", "--blend": "choice", "--weights": "choice"}),
    (("serve", "--checkpoint", "ckpt"),
     {"--port": "port", "--host": "host", "--k": "count", "--wm-steps": "count", "--threads": "count",
      "--seed": "seed", "--weights": "choice"}),
    (("eval", "--task", "pick_place", "--embodiment", "single_ur", "--baseline", "expert", "--out", "new-eval"),
     {"--trials": "count", "--workers": "count", "--seed-start": "seed", "--time-limit": "seconds",
      "--camera-size": "count", "--threads": "count", "--temperature": "nonneg", "--recovery-temperature": "nonneg",
      "--k": "ks", "--lead-ticks": "count",
      "--baseline": "choice", "--blend": "choice", "--weights": "choice", "--out": "outdir"}),
    (("pretrain-encoder", "--data", "data", "--out", "new-enc"), {**TRAIN, "--preset": "choice"}),
    (("pretrain-pro", "--data", "data", "--encoder", "enc", "--out", "new-pro"), TRAIN),
    (("finetune", "--data", "data", "--task", "pick_place", "--out", "new-ft"), {**TRAIN, "--stage": "choice"}),
    (("train", "--task", "pick_place", "--embodiment", "single_ur", "--out", "new-run"),
     {"--episodes": "count", "--workers": "count", "--encoder-steps": "count", "--pro-steps": "count",
      "--finetune-steps": "count", "--batch-size": "count", "--obs": "choice", "--out": "outdir"}),
    (("model", "info"), {"--preset": "choice"}),
    (("plugins", "list"), {"--kind": "choice"}),
    (("data", "import", "data", "--out", "new-import"), {"--out": "outdir"}),
    (("add-embodiment", "arm", "--urdf", "arm.urdf"), {"--arms": "choice", "--out": "outdir"}),
    (("add-task", "box_task"), {"--out": "outdir"}),
]


@st.composite
def bad_command_lines(draw) -> list[str]:
    base, flags = draw(st.sampled_from(VERBS))
    flag = draw(st.sampled_from(sorted(flags)))
    value = draw(st.sampled_from(BAD[flags[flag]]))
    argv = [*base, flag, value]
    tail = draw(st.sampled_from(["", "", "", "--no-such-flag", "dangling"]))
    if tail == "--no-such-flag":
        argv.append(tail)
    elif tail == "dangling":
        argv = [*base, flag]  # the flag without its value
    return argv


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory) -> Path:
    """A working directory with one file and one folder in it (targets for --out / --video values)."""
    root = tmp_path_factory.mktemp("flags")
    (root / "file").write_text("keep\n")
    (root / "dir").mkdir()
    return root


@settings(max_examples=70, **SETTINGS)
@given(argv=bad_command_lines())
def test_bad_flags_of_every_verb_are_one_line_errors(sandbox, argv):
    argv = [a.replace("{file}", str(sandbox / "file")).replace("{dir}", str(sandbox / "dir")) for a in argv]
    before = sorted(p.name for p in sandbox.iterdir())
    cwd = os.getcwd()
    os.chdir(sandbox)
    try:
        answer, elapsed = timed(*argv)
    finally:
        os.chdir(cwd)
    assert answer.code == 2, (argv, answer.code, answer.err)  # a bad flag never runs the verb
    assert_clean_or_ok(answer, elapsed)
    assert sorted(p.name for p in sandbox.iterdir()) == before  # nothing created
    assert (sandbox / "file").read_text() == "keep\n"


# ---------------------------------------------------------------------- corrupted datasets

PROTECTED = ("data/**/*.parquet", "videos/**/*.mp4", "meta/episodes/**/*.parquet")
"""What no command may delete or rewrite: the recorded frames and episode metadata (repair may rebuild the rest)."""
JSON_VALUES = [None, [], {}, "x", -1, 0, 1e308, True, "thirty", [1, 2], {"a": 1}]


@pytest.fixture(scope="module")
def pristine_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fuzzdata") / "ds"
    record_episodes(root, [8, 6])
    return root


def dataset_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.name != "lock")


@st.composite
def corruptions(draw, files: list[str]) -> tuple[str, str, tuple]:
    name = draw(st.sampled_from(files))
    ops = ["truncate", "flip", "garbage", "delete"] + (["json"] * 3 if name.endswith(".json") else [])
    op = draw(st.sampled_from(ops))
    if op in ("truncate", "flip"):
        arg: tuple = (draw(st.floats(0.0, 0.999)), draw(st.integers(1, 255)))
    elif op == "garbage":
        arg = (draw(st.binary(min_size=0, max_size=64)),)
    elif op == "json":
        arg = (draw(st.integers(0, 10_000)), draw(st.sampled_from(JSON_VALUES)), draw(st.booleans()))
    else:
        arg = ()
    return name, op, arg


def corrupt(path: Path, op: str, arg: tuple) -> None:
    """Damage ``path`` as a crash, a bad copy or a bad edit would (the file is replaced, never rewritten in place)."""
    data = path.read_bytes()
    path.unlink()
    if op == "delete":
        return
    if op == "truncate":
        data = data[: int(len(data) * arg[0])]
    elif op == "flip" and data:
        i = int(len(data) * arg[0])
        data = data[:i] + bytes([data[i] ^ arg[1]]) + data[i + 1:]
    elif op == "garbage":
        data = arg[0]
    elif op == "json":
        data = json.dumps(_mutate(json.loads(data), *arg)).encode()
    path.write_bytes(data)


def _mutate(value, pick: int, replacement, nested: bool):
    """Replace one key's value (a top-level key, or one level down) of a JSON object."""
    if not isinstance(value, dict) or not value:
        return replacement
    keys = sorted(value)
    key = keys[pick % len(keys)]
    inner = value[key]
    if nested and isinstance(inner, dict) and inner:
        sub = sorted(inner)
        value[key] = {**inner, sub[pick % len(sub)]: replacement}
    else:
        value[key] = replacement
    return value


@settings(max_examples=36, **SETTINGS)
@given(data=st.data())
def test_corrupted_datasets_are_refused_or_honestly_repaired(pristine_dataset, data):
    name, op, arg = data.draw(corruptions(dataset_files(pristine_dataset)))
    command = data.draw(st.sampled_from(["info", "verify", "repair", "import"]))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        shutil.copytree(pristine_dataset, root)
        corrupt(root / name, op, arg)
        before = snapshot(root, PROTECTED)
        argv = ["data", command, str(root)] + (["--out", str(Path(tmp) / "copy")] if command == "import" else [])
        answer, elapsed = timed(*argv)
        assert_clean_or_ok(answer, elapsed)
        assert snapshot(root, PROTECTED) == before, (name, op, command)  # nothing recorded was lost
        if answer.code == 0 and command != "import":
            assert verify_dataset(root).ok, (name, op, command, answer.out)  # success is never false
            open_dataset(root)
        if answer.code == 2 and command == "import":
            assert not (Path(tmp) / "copy").exists() or not any((Path(tmp) / "copy").iterdir())


# ---------------------------------------------------------------------- corrupted checkpoints

CKPT_FILES = ["record.json", "model.safetensors", "ema.safetensors"]


@pytest.fixture(scope="module")
def warm_deploy(tmp_path_factory) -> None:
    """One good deploy first: its imports and scene build are not charged to the fuzzed calls' time bound."""
    log = tmp_path_factory.mktemp("warm") / "log.jsonl"
    answer = run_cli("deploy", "--embodiment", "single_ur", "--checkpoint", str(DEMO), "--seconds", "0.1",
                     "--log", str(log), "--json")
    assert answer.code == 0, answer.err


@settings(max_examples=18, **SETTINGS)
@given(data=st.data())
def test_corrupted_checkpoints_are_refused(warm_deploy, data):
    name = data.draw(st.sampled_from(CKPT_FILES))
    ops = ["truncate", "flip", "garbage", "delete"] + (["json"] * 4 if name == "record.json" else [])
    op = data.draw(st.sampled_from(ops))
    arg: tuple = ()
    if op in ("truncate", "flip"):
        arg = (data.draw(st.floats(0.0, 0.999)), data.draw(st.integers(1, 255)))
    elif op == "garbage":
        arg = (data.draw(st.binary(max_size=64)),)
    elif op == "json":
        arg = (data.draw(st.integers(0, 10_000)), data.draw(st.sampled_from(JSON_VALUES)), data.draw(st.booleans()))
    command = data.draw(st.sampled_from(["deploy", "eval", "finetune"]))
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "ckpt"
        shutil.copytree(DEMO, ckpt)
        corrupt(ckpt / name, op, arg)
        before = snapshot(ckpt, ("*",))
        out = Path(tmp) / "out"
        argv = {
            "deploy": ["deploy", "--embodiment", "single_ur", "--checkpoint", str(ckpt), "--seconds", "0.1",
                       "--log", str(out / "log.jsonl")],
            "eval": ["eval", "--task", "pick_place", "--embodiment", "single_ur", "--checkpoint", str(ckpt),
                     "--trials", "1", "--time-limit", "0.1", "--no-videos", "--quiet", "--out", str(out)],
            "finetune": ["finetune", "--data", str(Path(tmp) / "no-data"), "--task", "pick_place", "--encoder",
                         str(ckpt), "--pro", str(ckpt), "--out", str(out)],
        }[command]
        answer, elapsed = timed(*argv)
        assert_clean_or_ok(answer, elapsed)
        assert snapshot(ckpt, ("*",)) == before  # loading never changes a checkpoint
        if name.endswith(".safetensors"):  # recorded digests: damaged weights are never accepted
            assert answer.code == 2, (name, op, command, answer.err)
        if answer.code == 2 and command == "eval":
            assert not out.exists()
