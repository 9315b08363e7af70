"""Robustness benchmark: a fixed catalogue of bad inputs through the real `cortex` CLI, each answer classified.

    python benchmarks/robustness.py [--only AREA] [--out benchmarks/results/robustness.json]

The inputs of issue 23, as a hostile but fair user gives them: bad flag
values for every verb, broken deploy logs and evaluation results, damaged
datasets (truncated, deleted, byte-flipped files, bad info.json values, a
truncated latent cache), damaged checkpoints (record.json of the wrong shape,
renamed EMA file, NaN weights), malformed URDFs for `cortex add-embodiment`
and malformed messages to a running `cortex serve`. Each runs as a
subprocess with a timeout and is classified:

* ``clean``: the expected answer. For a refusal: exit 2, exactly one line on
  stderr starting ``error:``, no traceback, and the case's own check (nothing
  written, nothing lost) holds. For an input `cortex` can repair or must just
  note (a deleted tasks.parquet, a truncated latent cache, ``--resume`` on an
  empty directory): exit 0 and the check holds (the dataset verifies, the
  note was printed). For `serve`: a JSON error reply (strict JSON, no NaN)
  and a server that still answers.
* ``traceback``: a Python traceback anywhere in the output.
* ``hang``: the timeout expired (the process is killed; memory is capped so a
  runaway case cannot take the machine down).
* ``unclear``: anything else: silent acceptance, false success, an error
  that is not one line, the wrong exit code, a check that failed.

Each area has an unmodified control case (the pristine dataset verifies, the
demo checkpoint deploys, the UR5 URDF generates), so a refusal is known to
come from the damage and not from the harness.

Fixtures are built once per run in a temporary directory: a two-episode
dataset from `cortex collect`, the demo checkpoint shipped in
scripts/demo_checkpoint, a two-step encoder checkpoint (for the latent
cache) and the UR5 URDF of example-robot-data.
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "scripts/demo_checkpoint/pick_place_single_ur_state"
MEMORY_CAP = 6 * 2**30
"""Address-space cap of every case (bytes): the URDF-loop case once grew past 2.3 GB."""
OUTCOMES = ("clean", "traceback", "hang", "unclear")


@dataclasses.dataclass
class Case:
    """One bad input: the command line (after ``cortex``), what a clean answer is, and how to set it up."""

    id: str
    area: str
    argv: list[str]
    expect: str = "error"
    """error (exit 2, one line) | ok (exit 0 and ``check`` holds) | quiet (a closed pipe: no output on stderr)."""
    setup: Callable[[Path, "Fixtures"], None] | None = None
    check: Callable[[Path, subprocess.CompletedProcess], str | None] | None = None
    """After the run: a problem to report (nothing written, nothing lost, the note printed), or None."""
    timeout: float = 180.0


@dataclasses.dataclass
class Fixtures:
    root: Path
    dataset: Path
    checkpoint: Path
    encoder: Path
    urdf: Path


# ---------------------------------------------------------------------- running and classifying


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))


def cortex(argv: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess | None:
    """``cortex ARGV`` in ``cwd``; None when it ran past ``timeout`` (then it is killed)."""
    try:
        return subprocess.run([sys.executable, "-m", "cortex_cli.main", *argv], cwd=cwd, capture_output=True,
                              text=True, timeout=timeout, preexec_fn=_limit_memory)
    except subprocess.TimeoutExpired:
        return None


def classify(case: Case, proc: subprocess.CompletedProcess | None, problem: str | None) -> str:
    if proc is None:
        return "hang"
    if "Traceback" in proc.stderr or "Traceback" in proc.stdout:
        return "traceback"
    if problem is not None:
        return "unclear"
    lines = proc.stderr.strip().splitlines()
    if case.expect == "error":
        return "clean" if proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") else "unclear"
    if case.expect == "ok":
        return "clean" if proc.returncode == 0 else "unclear"
    return "clean" if not proc.stderr.strip() else "unclear"


def run_case(case: Case, fx: Fixtures) -> dict[str, Any]:
    work = fx.root / "cases" / case.id
    work.mkdir(parents=True)
    if case.setup is not None:
        case.setup(work, fx)
    argv = [a.format(work=work, data=fx.dataset, ckpt=fx.checkpoint, enc=fx.encoder) for a in case.argv]
    start = time.perf_counter()
    proc = cortex(argv, work, case.timeout)
    seconds = time.perf_counter() - start
    problem = case.check(work, proc) if case.check is not None and proc is not None else None
    outcome = classify(case, proc, problem)
    last = (proc.stderr.strip().splitlines() or [""])[-1] if proc is not None else ""
    return {"id": case.id, "area": case.area, "argv": case.argv, "expect": case.expect, "outcome": outcome,
            "exit_code": None if proc is None else proc.returncode, "seconds": round(seconds, 2),
            "stderr_last_line": last[:400], "problem": problem}


# ---------------------------------------------------------------------- fixtures


def build_fixtures(root: Path) -> Fixtures:
    from cortex_sdk.robots.urdf import robots_dir

    dataset = root / "dataset"
    if not (dataset / "meta/info.json").is_file():
        _collect(root, dataset)
    encoder = root / "encoder"
    if not (encoder / "record.json").is_file():
        _pretrain(root, dataset, encoder)
    checkpoint = root / "checkpoint"
    shutil.rmtree(checkpoint, ignore_errors=True)
    shutil.copytree(DEMO, checkpoint)
    urdf = root / "ur5.urdf"
    shutil.copyfile(robots_dir() / "ur_description/urdf/ur5_robot.urdf", urdf)
    shutil.rmtree(root / "cases", ignore_errors=True)
    return Fixtures(root, dataset, checkpoint, encoder, urdf)


def _collect(root: Path, dataset: Path) -> None:
    proc = cortex(["collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "2",
                   "--time-limit", "2", "--camera-size", "32", "--no-progress", "--out", str(dataset)], root, 900)
    if proc is None or proc.returncode != 0:
        raise SystemExit(f"fixture dataset failed: {proc and proc.stderr[-2000:]}")


def _pretrain(root: Path, dataset: Path, encoder: Path) -> None:
    proc = cortex(["pretrain-encoder", "--data", str(dataset), "--out", str(encoder), "--steps", "2",
                   "--batch-size", "4", "--save-every", "2", "--val-every", "2", "--no-progress",
                   "--train", "val_fraction=0.0"], root, 900)
    if proc is None or proc.returncode != 0:
        raise SystemExit(f"fixture encoder failed: {proc and proc.stderr[-2000:]}")


def copy_dataset(work: Path, fx: Fixtures) -> Path:
    shutil.copytree(fx.dataset, work / "ds")
    return work / "ds"


def copy_checkpoint(work: Path, fx: Fixtures) -> Path:
    shutil.copytree(fx.checkpoint, work / "ck")
    return work / "ck"


def _replace(path: Path, data: bytes) -> None:
    path.unlink()
    path.write_bytes(data)


def truncate(path: Path, fraction: float = 0.4) -> None:
    _replace(path, path.read_bytes()[: int(path.stat().st_size * fraction)])


def flip(path: Path, at: float = 0.6) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0x5A
    _replace(path, bytes(data))


def edit_json(path: Path, change: Callable[[Any], Any]) -> None:
    path.write_text(json.dumps(change(json.loads(path.read_text()))))


DATA_FILE = "data/chunk-000/file-000.parquet"
VIDEO_GLOB = "videos/*/chunk-000/file-000.mp4"


def _video(ds: Path) -> Path:
    return sorted(ds.glob(VIDEO_GLOB))[0]


def records_kept() -> Callable[[Path, subprocess.CompletedProcess], str | None]:
    """Check: the recorded data and episodes files of ``work/ds`` still exist (nothing deleted)."""
    def check(work: Path, proc: subprocess.CompletedProcess) -> str | None:
        ds = work / "ds"
        for pattern in ("data/chunk-*/file-*.parquet", "meta/episodes/chunk-*/file-*.parquet"):
            if not list(ds.glob(pattern)):
                return f"no {pattern} left after the command"
        return None
    return check


def dataset_verifies(work: Path, proc: subprocess.CompletedProcess) -> str | None:
    from cortex_sdk.data.verify import verify_dataset

    result = verify_dataset(work / "ds")
    return None if result.ok else f"exit {proc.returncode} but the dataset does not verify: {result.problems[0]}"


def nothing_at(*names: str) -> Callable[[Path, subprocess.CompletedProcess], str | None]:
    def check(work: Path, proc: subprocess.CompletedProcess) -> str | None:
        made = [n for n in names if (work / n).exists()]
        return f"created {made} although the command was refused" if made else None
    return check


def file_kept(name: str, content: str) -> Callable[[Path, subprocess.CompletedProcess], str | None]:
    def check(work: Path, proc: subprocess.CompletedProcess) -> str | None:
        return None if (work / name).read_text() == content else f"{name} was changed"
    return check


def write(name: str, content: str | bytes) -> Callable[[Path, Fixtures], None]:
    def setup(work: Path, fx: Fixtures) -> None:
        path = work / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return setup


# ---------------------------------------------------------------------- the catalogue: CLI flags, logs, results


SIM = ["sim", "run", "--task", "pick_place", "--embodiment", "single_ur", "--expert"]
EVAL = ["eval", "--task", "pick_place", "--embodiment", "single_ur"]
COLLECT = ["collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "1", "--camera-size", "32"]


def flag_cases() -> list[Case]:
    keep = file_kept("notes.txt", "keep me\n")
    return [
        Case("add-embodiment-out-is-file", "flags", ["add-embodiment", "arm", "--urdf", "x.urdf", "--out", "notes.txt"],
             setup=write("notes.txt", "keep me\n"), check=keep),
        Case("collect-out-is-file", "flags", [*COLLECT, "--out", "notes.txt"], setup=write("notes.txt", "keep me\n"),
             check=keep),
        Case("sim-seed-negative", "flags", [*SIM, "--seed", "-1"]),
        Case("sim-time-limit-inf", "flags", [*SIM, "--time-limit", "inf"]),
        Case("serve-port-negative", "flags", ["serve", "--checkpoint", "{ckpt}", "--port", "-1"]),
        Case("serve-port-70000", "flags", ["serve", "--checkpoint", "{ckpt}", "--port", "70000"]),
        Case("serve-host-999", "flags", ["serve", "--checkpoint", "{ckpt}", "--host", "999.1.1.1"],
             check=lambda w, p: "the message blames the port" if "pick another --port" in p.stderr else None),
        Case("serve-threads-0", "flags", ["serve", "--checkpoint", "{ckpt}", "--threads", "0"]),
        Case("deploy-threads-0", "flags", ["deploy", "--embodiment", "single_ur", "--threads", "0"]),
        Case("eval-threads-0", "flags", [*EVAL, "--baseline", "expert", "--threads", "0", "--out", "ev"],
             check=nothing_at("ev")),
        Case("finetune-nproc-0", "flags", ["finetune", "--data", "{data}", "--task", "pick_place", "--nproc", "0",
                                           "--out", "ft"], check=nothing_at("ft")),
        Case("pretrain-nproc-0", "flags", ["pretrain-encoder", "--data", "{data}", "--nproc", "0", "--out", "enc"],
             check=nothing_at("enc")),
        Case("collect-time-limit-inf", "flags", [*COLLECT, "--time-limit", "inf", "--out", "ds"], check=nothing_at("ds")),
        Case("eval-time-limit-inf", "flags", [*EVAL, "--baseline", "expert", "--time-limit", "inf", "--out", "ev"],
             check=nothing_at("ev")),
        Case("eval-k-rejected", "flags", [*EVAL, "--checkpoint", "{ckpt}", "--k", "300", "--trials", "1", "--out", "ev"],
             check=nothing_at("ev")),
        Case("collect-episodes-0", "flags", [*COLLECT[:-4], "--episodes", "0", "--out", "ds"], check=nothing_at("ds")),
        Case("deploy-seconds-nan", "flags", ["deploy", "--embodiment", "single_ur", "--seconds", "nan"]),
        Case("train-lr-inf", "flags", ["pretrain-encoder", "--data", "{data}", "--lr", "inf", "--out", "enc"],
             check=nothing_at("enc")),
        Case("unknown-verb", "flags", ["nosuch"]),
        Case("data-info-broken-pipe", "flags", ["data", "info", "{data}"], expect="quiet"),
    ]


def _start(tick_s: Any = 1 / 30) -> dict[str, Any]:
    record = {"type": "start", "embodiment": "single_ur", "task": "pick_place", "k": 2}
    if tick_s is not None:
        record["tick_s"] = tick_s
    return record


def log_cases() -> list[Case]:
    return [
        Case("deploy-summary-random-bytes", "logs", ["deploy", "summary", "log.jsonl"],
             setup=write("log.jsonl", bytes(range(256)) * 8)),
        Case("deploy-summary-json-list", "logs", ["deploy", "summary", "log.jsonl"], setup=write("log.jsonl", "[1, 2]\n")),
        Case("deploy-summary-no-tick-s", "logs", ["deploy", "summary", "log.jsonl"],
             setup=write("log.jsonl", json.dumps(_start(None)) + "\n")),
        Case("deploy-summary-string-latency", "logs", ["deploy", "summary", "log.jsonl"],
             setup=write("log.jsonl", json.dumps(_start()) + "\n" + json.dumps(
                 {"type": "decision", "latency_ms": "slow"}) + "\n")),
        Case("eval-combine-broken-json", "results", ["eval", "combine", "run"],
             setup=write("run/results.json", '{"task": "pick_place", ')),
        Case("eval-combine-json-list", "results", ["eval", "combine", "run"], setup=write("run/results.json", "[]")),
        Case("eval-combine-bad-trial", "results", ["eval", "combine", "run"], setup=write("run/results.json", json.dumps(
            {"task": "pick_place", "embodiment": "single_ur", "trials": [{"method": "expert", "seed": "one"}]}))),
    ]


# ---------------------------------------------------------------------- datasets


def ds_setup(damage: Callable[[Path], None]) -> Callable[[Path, Fixtures], None]:
    def setup(work: Path, fx: Fixtures) -> None:
        damage(copy_dataset(work, fx))
    return setup


def dataset_cases() -> list[Case]:
    lost = records_kept()
    cases = []
    damages: dict[str, Callable[[Path], None]] = {
        "truncated-data-parquet": lambda ds: truncate(ds / DATA_FILE),
        "deleted-video": lambda ds: _video(ds).unlink(),
        "truncated-video": lambda ds: truncate(_video(ds), 0.5),
        "byte-flipped-video": lambda ds: flip(_video(ds), 0.6),
    }
    for name, damage in damages.items():
        cases.append(Case(f"repair-{name}", "datasets", ["data", "repair", "ds"], setup=ds_setup(damage), check=lost))
        cases.append(Case(f"info-{name}", "datasets", ["data", "info", "ds"], setup=ds_setup(damage), check=lost))
    cases += [
        Case("verify-unmodified-control", "datasets", ["data", "verify", "ds"], expect="ok",
             setup=ds_setup(lambda ds: None), check=dataset_verifies),
        Case("repair-deleted-tasks", "datasets", ["data", "repair", "ds"], expect="ok",
             setup=ds_setup(lambda ds: (ds / "meta/tasks.parquet").unlink()), check=dataset_verifies),
        Case("info-deleted-tasks", "datasets", ["data", "info", "ds"],
             setup=ds_setup(lambda ds: (ds / "meta/tasks.parquet").unlink())),
        Case("info-fps-thirty", "datasets", ["data", "info", "ds"],
             setup=ds_setup(lambda ds: edit_json(ds / "meta/info.json", lambda d: {**d, "fps": "thirty"}))),
        Case("finetune-fps-thirty", "datasets", ["finetune", "--data", "ds", "--task", "pick_place", "--encoder", "{enc}",
                                                 "--reactive", "--steps", "1", "--out", "ft"],
             setup=ds_setup(lambda ds: edit_json(ds / "meta/info.json", lambda d: {**d, "fps": "thirty"}))),
        Case("repair-features-none", "datasets", ["data", "repair", "ds"], expect="ok",
             setup=ds_setup(lambda ds: edit_json(ds / "meta/info.json", lambda d: {**d, "features": "none"})),
             check=dataset_verifies),
        Case("verify-stats-null", "datasets", ["data", "verify", "ds"],
             setup=ds_setup(lambda ds: edit_json(ds / "meta/stats.json", lambda d: {**d, "action": None}))),
        Case("import-deleted-video", "datasets", ["data", "import", "ds", "--out", "copy"],
             setup=ds_setup(lambda ds: _video(ds).unlink()), check=nothing_at("copy/meta")),
        Case("latent-cache-truncated", "datasets", ["pretrain-pro", "--data", "ds", "--encoder", "{enc}", "--steps", "1",
                                                   "--batch-size", "4", "--no-progress", "--out", "pro2",
                                                   "--train", "val_fraction=0.0"],
             expect="ok", setup=_truncated_latent_cache,
             check=lambda w, p: None if "latent cache" in p.stderr and "rebuilding" in p.stderr
             else "the damaged cache was not reported"),
        Case("collect-append-other-embodiment", "datasets", ["collect", "--task", "pick_place", "--embodiment", "dual_ur",
                                                            "--episodes", "1", "--camera-size", "32", "--out", "ds"],
             setup=ds_setup(lambda ds: None),
             check=lambda w, p: None if "feature 'observation." in p.stderr else "the differing feature is not named"),
        Case("collect-append-other-camera-size", "datasets", [*COLLECT[:-2], "--camera-size", "64", "--out", "ds"],
             setup=ds_setup(lambda ds: None),
             check=lambda w, p: None if "observation.images." in p.stderr else "the differing feature is not named"),
    ]
    return cases


def _truncated_latent_cache(work: Path, fx: Fixtures) -> None:
    """A dataset whose latent cache (made by a first pretrain-pro run) was then cut short."""
    ds = copy_dataset(work, fx)
    proc = cortex(["pretrain-pro", "--data", str(ds), "--encoder", str(fx.encoder), "--steps", "1", "--batch-size", "4",
                   "--no-progress", "--out", str(work / "pro1"), "--train", "val_fraction=0.0"], work, 900)
    caches = sorted(ds.glob(".cortex/latents/*.safetensors"))
    if proc is None or proc.returncode != 0 or not caches:
        raise RuntimeError(f"could not build the latent cache: {proc and proc.stderr[-1000:]}")
    truncate(caches[0], 0.5)


# ---------------------------------------------------------------------- checkpoints


def ck_setup(damage: Callable[[Path], None]) -> Callable[[Path, Fixtures], None]:
    def setup(work: Path, fx: Fixtures) -> None:
        damage(copy_checkpoint(work, fx))
    return setup


def _nan_weights(ck: Path) -> None:
    import torch
    from safetensors.torch import load_file, save_file

    from cortex_sdk.training.checkpoint import FORMAT, file_digest

    path = ck / "ema.safetensors"
    state = load_file(str(path))
    name = next(iter(state))
    state[name] = torch.full_like(state[name], float("nan"))
    path.unlink()
    save_file(state, str(path), metadata={"format": FORMAT})
    edit_json(ck / "record.json", lambda r: {**r, "files": {**r["files"], "ema.safetensors": file_digest(path)}})


def checkpoint_cases() -> list[Case]:
    deploy = ["deploy", "--embodiment", "single_ur", "--checkpoint", "ck", "--seconds", "0.2", "--log", "d.jsonl"]
    records: dict[str, Callable[[Path], None]] = {
        "record-list": lambda ck: (ck / "record.json").write_text("[]"),
        "record-files-list": lambda ck: edit_json(ck / "record.json", lambda r: {**r, "files": list(r["files"])}),
    }
    cases = []
    for name, damage in records.items():
        cases += [
            Case(f"deploy-{name}", "checkpoints", deploy, setup=ck_setup(damage)),
            Case(f"eval-{name}", "checkpoints", [*EVAL, "--checkpoint", "ck", "--trials", "1", "--out", "ev"],
                 setup=ck_setup(damage), check=nothing_at("ev")),
            Case(f"finetune-encoder-{name}", "checkpoints",
                 ["finetune", "--data", "{data}", "--task", "pick_place", "--encoder", "ck", "--reactive", "--out", "ft"],
                 setup=ck_setup(damage)),
            Case(f"resume-{name}", "checkpoints",
                 ["pretrain-encoder", "--data", "{data}", "--out", "ck", "--resume", "--steps", "1", "--no-progress"],
                 setup=ck_setup(damage)),
        ]
    cases += [
        Case("deploy-unmodified-control", "checkpoints", deploy, expect="ok", setup=ck_setup(lambda ck: None)),
        Case("deploy-renamed-ema", "checkpoints", deploy,
             setup=ck_setup(lambda ck: (ck / "ema.safetensors").rename(ck / "ema.old"))),
        Case("deploy-nan-weights", "checkpoints", deploy, setup=ck_setup(_nan_weights)),
        Case("deploy-flipped-weights", "checkpoints", deploy, setup=ck_setup(lambda ck: flip(ck / "model.safetensors"))),
        Case("resume-empty-out", "checkpoints",
             ["pretrain-encoder", "--data", "{data}", "--out", "fresh", "--resume", "--steps", "1", "--batch-size", "4",
              "--no-progress", "--train", "val_fraction=0.0"], expect="ok",
             check=lambda w, p: None if "holds no checkpoint yet" in p.stderr else "starting afresh was not said"),
        Case("resume-inference-only-copy", "checkpoints",
             ["pretrain-encoder", "--data", "{data}", "--out", "ck", "--resume", "--steps", "1", "--no-progress"],
             setup=ck_setup(lambda ck: None)),
    ]
    return cases


# ---------------------------------------------------------------------- URDFs (cortex add-embodiment)


def urdf_setup(change: Callable[[ET.Element, Path], None]) -> Callable[[Path, Fixtures], None]:
    def setup(work: Path, fx: Fixtures) -> None:
        tree = ET.parse(fx.urdf)
        change(tree.getroot(), work)
        tree.write(work / "robot.urdf")
    return setup


def _joints(root: ET.Element) -> list[ET.Element]:
    return [j for j in root.iter("joint") if j.get("type") in ("revolute", "continuous")]


def _loop(root: ET.Element, work: Path) -> None:
    joints = _joints(root)
    loop = ET.SubElement(root, "joint", name="loop_joint", type="revolute")
    ET.SubElement(loop, "parent", link=joints[-1].find("child").get("link"))
    ET.SubElement(loop, "child", link=joints[0].find("child").get("link"))
    ET.SubElement(loop, "axis", xyz="0 0 1")
    ET.SubElement(loop, "limit", lower="-1", upper="1", effort="1", velocity="1")


def _duplicate_names(root: ET.Element, work: Path) -> None:
    joints = _joints(root)
    joints[2].set("name", joints[1].get("name"))


def _names_the_duplicate(work: Path, proc: subprocess.CompletedProcess) -> str | None:
    """A refusal must say the names repeat (not a consequence of merging them, e.g. 'two root links')."""
    text = proc.stderr.replace(str(work), "").lower()  # the case's own folder name says "duplicate"
    return None if any(w in text for w in ("duplicate", "twice", "more than once", "must be unique")) else \
        "the error does not say that a joint name repeats"


def _notes_unknown_embodiment(work: Path, proc: subprocess.CompletedProcess) -> str | None:
    """A task may be written before its robot is installed; the scaffold must say so (and
    `cortex plugins check` then fails, tests/test_scaffold*.py)."""
    return None if "'nosuch' is not installed" in proc.stdout + proc.stderr else \
        "add-task did not say that embodiment 'nosuch' is not installed"


def _zero_axis(root: ET.Element, work: Path) -> None:
    _joints(root)[1].find("axis").set("xyz", "0 0 0")


def _limits(value: str, attribute: str) -> Callable[[ET.Element, Path], None]:
    def change(root: ET.Element, work: Path) -> None:
        for joint in _joints(root):
            limit = joint.find("limit")
            if attribute == "position":
                limit.set("lower", f"-{value}")
                limit.set("upper", value)
            else:
                limit.set("velocity", value)
    return change


def _mesh(content: bytes | None, name: str) -> Callable[[ET.Element, Path], None]:
    def change(root: ET.Element, work: Path) -> None:
        path = work / name
        if content is None:
            from cortex_sdk.robots.urdf import robots_dir

            shutil.copyfile(robots_dir() / "ur_description/meshes/ur5/collision/shoulder.stl", path)
        else:
            path.write_bytes(content)
        collision = next(root.iter("collision"))
        collision.find("geometry/mesh").set("filename", str(path))
    return change


URDF_TIMEOUT_S = 150.0
"""A good UR5 takes 10-50 s to analyse on the 2 loaded cores (the unmodified control case shows it)."""


def urdf_cases() -> list[Case]:
    add = ["add-embodiment", "fuzzarm", "--urdf", "robot.urdf", "--out", "pkgs"]
    changes = {
        "joint-loop": _loop,
        "duplicate-joint-names": _duplicate_names,
        "zero-axis": _zero_axis,
        "limits-1e300": _limits("1e300", "position"),
        "speed-1e30": _limits("1e30", "velocity"),
        "mesh-without-extension": _mesh(None, "shoulder_mesh"),
        "mesh-garbage": _mesh(b"this is not a mesh\x00\x01", "garbage.stl"),
    }
    cases = [Case("urdf-unmodified-control", "urdf", add, expect="ok", setup=urdf_setup(lambda root, work: None),
                  timeout=URDF_TIMEOUT_S)]
    named = {"duplicate-joint-names": _names_the_duplicate}
    cases += [Case(f"urdf-{name}", "urdf", add, setup=urdf_setup(change), timeout=URDF_TIMEOUT_S,
                   check=named.get(name)) for name, change in changes.items()]
    cases += [
        Case("urdf-not-xml", "urdf", add, setup=write("robot.urdf", "<robot name='x'><link"), timeout=URDF_TIMEOUT_S),
        Case("urdf-empty", "urdf", add, setup=write("robot.urdf", ""), timeout=URDF_TIMEOUT_S),
        Case("urdf-missing", "urdf", ["add-embodiment", "fuzzarm", "--urdf", "nowhere.urdf", "--out", "pkgs"]),
        Case("add-task-unknown-embodiment", "urdf", ["add-task", "fuzz_task", "--embodiment", "nosuch", "--out", "pkgs"],
             expect="ok", check=_notes_unknown_embodiment),
    ]
    return cases


# ---------------------------------------------------------------------- serve messages


def _image(shape: list[int], data: bytes | None = None) -> dict[str, Any]:
    n = shape[0] * shape[1] * shape[2]
    return {"shape": shape, "dtype": "uint8", "data": base64.b64encode(data if data is not None else bytes(n)).decode()}


def _observation(**fields: Any) -> dict[str, Any]:
    obs = {"embodiment": "single_ur", "instruction": "put the cube in the bin", "state": [0.0] * 22,
           "force": [0.0] * 6, "images": {"wrist": _image([96, 96, 3])}, "environment_state": [0.0] * 9}
    return {**obs, **fields}


def _plan(**fields: Any) -> str:
    return json.dumps({"type": "plan", "id": 1, "observation": _observation(**fields)})


SERVE_MESSAGES: dict[str, str | bytes] = {
    "not-json": "{plan please",
    "binary-frame": b"\x00\x01\x02",
    "json-list": "[1, 2, 3]",
    "no-type": json.dumps({"id": 1}),
    "unknown-type": json.dumps({"type": "dance"}),
    "plan-without-observation": json.dumps({"type": "plan", "id": 1}),
    "observation-list": json.dumps({"type": "plan", "id": 1, "observation": []}),
    "state-1e308": _plan(state=[1e308] * 22),
    "state-strings": _plan(state=["a"] * 22),
    "state-nested": _plan(state=[[0.0] * 22]),
    "state-empty": _plan(state=[]),
    "state-wrong-width": _plan(state=[0.0] * 5),
    "force-1e308": _plan(force=[1e308] * 6),
    "environment-1e308": _plan(environment_state=[1e308] * 9),
    "image-bad-base64": _plan(images={"wrist": {"shape": [96, 96, 3], "dtype": "uint8", "data": "!!!"}}),
    "image-short-data": _plan(images={"wrist": _image([96, 96, 3], b"\x00" * 10)}),
    "image-tiny": _plan(images={"wrist": _image([4, 4, 3])}),
    "image-not-rgb": _plan(images={"wrist": {"shape": [96, 96, 1], "dtype": "uint8",
                                             "data": base64.b64encode(bytes(96 * 96)).decode()}}),
    "embodiment-number": _plan(embodiment=3),
    "unknown-embodiment": _plan(embodiment="nosuch"),
    "instruction-missing": _plan(instruction=None),
    "oversized-message": "x" * (40 * 2**20),
}


def _strict_json(text: str) -> Any:
    def refuse(name: str) -> Any:
        raise ValueError(f"bare {name} is not JSON")
    return json.loads(text, parse_constant=refuse)


def serve_cases(fx: Fixtures) -> list[dict[str, Any]]:
    """Start one `cortex serve` and send each malformed message on its own connection."""
    from websockets.sync.client import connect

    work = fx.root / "cases" / "serve"
    work.mkdir(parents=True)
    proc = subprocess.Popen([sys.executable, "-m", "cortex_cli.main", "serve", "--checkpoint", str(fx.checkpoint),
                             "--port", "0"], cwd=work, stderr=subprocess.PIPE, text=True, preexec_fn=_limit_memory)
    results = []
    try:
        url, seen = _serve_url(proc)
        if url is None:
            raise SystemExit(f"cortex serve did not start: {seen}")
        for name, message in SERVE_MESSAGES.items():
            results.append(_serve_case(connect, url, name, message, proc))
        alive = _serve_case(connect, url, "health-after-fuzz", json.dumps({"type": "health"}), proc, want="health")
        results.append(alive)
    finally:
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
    if "Traceback" in (err or ""):
        for r in results:
            r["server_traceback"] = True
    return results


def _serve_url(proc: subprocess.Popen) -> tuple[str | None, str]:
    """The ws:// URL from serve's banner (lines before it, e.g. warnings, are skipped)."""
    seen = ""
    for line in proc.stderr:
        seen += line
        url = next((w.rstrip(";") for w in line.split() if w.startswith("ws://")), None)
        if url is not None:
            return url, seen
    return None, seen


def _serve_case(connect: Any, url: str, name: str, message: str | bytes, proc: subprocess.Popen,
                want: str = "error") -> dict[str, Any]:
    start = time.perf_counter()
    outcome, detail = "unclear", ""
    try:
        with connect(url, open_timeout=30, close_timeout=5, max_size=None) as ws:
            ws.send(message)
            reply = ws.recv(timeout=60)
        outcome, detail = _judge_reply(reply, want)
    except TimeoutError:
        outcome, detail = "hang", "no reply within 60 s"
    except Exception as exc:  # noqa: BLE001 - a closed connection is an answer too; judged below
        closed = type(exc).__name__
        code = getattr(getattr(exc, "rcvd", None), "code", None)
        if code == 1009 and proc.poll() is None:
            outcome, detail = "clean", "connection closed: message too big (1009)"
        else:
            outcome, detail = "unclear", f"{closed}: {exc}"
    if proc.poll() is not None:
        outcome, detail = "unclear", f"the server exited ({proc.returncode})"
    return {"id": f"serve-{name}", "area": "serve", "argv": ["serve", "--checkpoint", "CKPT", "--port", "0"],
            "expect": f"{want} reply", "outcome": outcome, "exit_code": None,
            "seconds": round(time.perf_counter() - start, 2), "stderr_last_line": detail[:400], "problem": None}


def _judge_reply(reply: str | bytes, want: str) -> tuple[str, str]:
    try:
        data = _strict_json(reply)
    except ValueError as exc:
        return "unclear", f"reply is not strict JSON ({exc})"
    kind = data.get("type") if isinstance(data, dict) else None
    text = str(data.get("error", "")) if isinstance(data, dict) else ""
    if "Traceback" in text:
        return "traceback", text[:300]
    if kind != want:
        return "unclear", f"a {kind!r} reply (the input was accepted)"
    if want == "error" and (not text or "\n" in text):
        return "unclear", f"error reply without a one-line message: {text[:200]!r}"
    return "clean", text[:300]


# ---------------------------------------------------------------------- main


def broken_pipe(case: Case, fx: Fixtures) -> dict[str, Any]:
    """``cortex data info D | head -2``: the reader leaves; the command must end without a traceback."""
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "cortex_cli.main", "data", "info", str(fx.dataset)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_limit_memory)
    proc.stdout.close()  # the reader is gone before the command writes
    try:
        err = proc.stderr.read()
        code = proc.wait(timeout=case.timeout)
        outcome = "traceback" if "Traceback" in err else "clean" if not err.strip() else "unclear"
    except subprocess.TimeoutExpired:
        proc.kill()
        err, code, outcome = "", None, "hang"
    return {"id": case.id, "area": case.area, "argv": [*case.argv, "|", "head", "-2"], "expect": case.expect,
            "outcome": outcome, "exit_code": code, "seconds": round(time.perf_counter() - start, 2),
            "stderr_last_line": (err.strip().splitlines() or [""])[-1][:400], "problem": None}


def counts(cases: list[dict[str, Any]]) -> dict[str, int]:
    return {"tried": len(cases), **{o: sum(1 for c in cases if c["outcome"] == o) for o in OUTCOMES}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("flags", "logs", "datasets", "checkpoints", "urdf", "serve"),
                        help="run one area of the catalogue")
    parser.add_argument("--work", type=Path, default=None,
                        help="keep the fixtures in this folder and reuse them on the next run (default: a temp dir)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "robustness.json")
    args = parser.parse_args()
    wall = time.perf_counter()
    root = args.work or Path(tempfile.mkdtemp(prefix="cortex_robustness_"))
    root.mkdir(parents=True, exist_ok=True)
    fx = build_fixtures(root)
    catalogue = {"flags": flag_cases, "logs": log_cases, "datasets": dataset_cases, "checkpoints": checkpoint_cases,
                 "urdf": urdf_cases}
    results: list[dict[str, Any]] = []
    for area, make in catalogue.items():
        if args.only not in (None, area):
            continue
        for case in make():
            result = broken_pipe(case, fx) if case.expect == "quiet" else run_case(case, fx)
            results.append(result)
            print(json.dumps({k: result[k] for k in ("id", "outcome", "exit_code", "seconds")}), flush=True)
    if args.only in (None, "serve"):
        for result in serve_cases(fx):
            results.append(result)
            print(json.dumps({k: result[k] for k in ("id", "outcome", "seconds")}), flush=True)
    areas = sorted({r["area"] for r in results})
    report = {
        "benchmark": "robustness",
        "command": "python benchmarks/robustness.py" + (f" --only {args.only}" if args.only else ""),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average": os.getloadavg()},
        "wall_s": round(time.perf_counter() - wall, 1),
        "counts": counts(results),
        "by_area": {area: counts([r for r in results if r["area"] == area]) for area in areas},
        "cases": results,
    }
    if args.work is None:
        shutil.rmtree(root, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report["counts"]))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
