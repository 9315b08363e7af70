"""Checkpoint selection by closed-loop success on validation seeds.

A behaviour-cloned head's validation loss says little about whether the robot
succeeds: the loss keeps falling while closed-loop success rises, peaks and
can fall again (compounding error, overfitting to the demonstrations). So the
candidates, the snapshots a finetune run kept (``TrainConfig.keep_every``,
``RUN/<head>/snapshots/step_NNNNNNN``) and its final checkpoint, each with its
EMA and its raw weights, are run in the simulation on *validation* seeds, and
the best becomes a checkpoint of its own (``RUN/<head>_best``), whose model and
EMA files both hold the chosen weights.

Seeds: training episodes reset with seeds ``0 ..`` (``cortex collect``),
evaluation trials with ``100000 ..`` (:data:`~cortex_sdk.evaluation.protocol.DEFAULT_SEED_START`),
validation with :data:`VALIDATION_SEED_START` ``50000 ..``. Selection refuses
validation seeds that reach the evaluation range, and the evaluation protocol
refuses any that were training seeds, so nothing is ever tuned on the seeds a
result is reported on.

Best (:func:`selection_key`): the most successes, then the most successes without
intervention, then the fewest interventions, then the higher mean credit, then the later step
(the run's end on a tie). A rescued trial counts as a success, and ten or twenty trials rarely
separate two heads by successes alone; how often the robot needed rescuing does. Measured on
pick_place/single_ur (state, ``runs/d8``'s reactive head, validation seeds 50000-50049): the
step-4000 EMA weights 44/50 with 17 without intervention and 153 interventions, the step-10000
ones 46/50 with 29 and 56.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
from pathlib import Path
from typing import Any

from cortex_sdk.config import Config, require
from cortex_sdk.errors import ConfigError

VALIDATION_SEED_START = 50_000
"""First validation seed: above any training seed the recipe uses, below the evaluation seeds."""


@dataclasses.dataclass
class SelectionConfig(Config):
    """What :func:`select_checkpoint` runs: ``trials`` validation seeds per candidate."""

    task: str
    embodiment: str
    checkpoint: str
    """A finetune checkpoint (``RUN/cortex`` or ``RUN/reactive``); its snapshots are candidates too."""
    out: str | None = None
    """Where the chosen checkpoint is written (default: ``<checkpoint>_best``)."""
    trials: int = 10
    seed_start: int = VALIDATION_SEED_START
    workers: int = 1
    weights: tuple[str, ...] = ("ema", "model")
    action_temperature: float = 0.0
    """As the evaluation that follows will run (the reports use 0: deterministic chunks)."""
    time_limit_s: float | None = None
    threads: int = 1

    def __post_init__(self) -> None:
        from cortex_sdk.evaluation.protocol import DEFAULT_SEED_START

        require(self.trials >= 1, f"selection.trials = {self.trials} must be >= 1")
        require(self.seed_start >= 0, f"selection.seed_start = {self.seed_start} must be >= 0")
        if self.seed_start + self.trials > DEFAULT_SEED_START:
            raise ConfigError(
                f"validation seeds {self.seed_start}..{self.seed_start + self.trials - 1} reach the evaluation seeds "
                f"({DEFAULT_SEED_START} and up): choosing a checkpoint on them would tune on the seeds results are "
                f"reported on; use --seed-start {VALIDATION_SEED_START}")
        self.weights = tuple(self.weights)
        require(bool(self.weights) and all(w in ("ema", "model") for w in self.weights),
                f"selection.weights = {self.weights} must name ema and/or model")


def candidates(checkpoint: str | Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of a finetune checkpoint's kept snapshots and of the checkpoint itself, by step."""
    from cortex_sdk.training.checkpoint import SNAPSHOTS, Checkpoint

    root = Path(checkpoint)
    found = [(Checkpoint.open(root).info.step, root)]
    for snap in sorted((root / SNAPSHOTS).glob("step_*")) if (root / SNAPSHOTS).is_dir() else []:
        found.append((Checkpoint.open(snap).info.step, snap))
    return sorted(found)


def selection_key(row: dict[str, Any]) -> tuple:
    """Order of candidates (larger is better): successes, successes without intervention, fewer
    interventions, mean credit, later step."""
    return (row["successes"], row["successes_without_intervention"], -row["interventions"],
            row["credit"] or 0.0, row["step"])


def select_checkpoint(config: SelectionConfig, progress: bool = False) -> dict[str, Any]:
    """Run every candidate on the validation seeds; write the best to ``config.out``; return the table."""
    from cortex_sdk.evaluation import EvalConfig, run_evaluation
    from cortex_sdk.training.checkpoint import Checkpoint

    source = Checkpoint.open(config.checkpoint)
    if source.info.kind != "finetune":
        raise ConfigError(f"{config.checkpoint} is a {source.info.kind!r} checkpoint; selection needs a finetune "
                          "checkpoint (RUN/cortex or RUN/reactive)")
    method = "reactive" if source.info.reactive else "cortex"
    out = Path(config.out or f"{str(config.checkpoint).rstrip('/')}_best")
    if out.resolve() == Path(config.checkpoint).resolve():
        raise ConfigError(f"--out {out} is the checkpoint itself; write the chosen one elsewhere")
    rows = []
    with tempfile.TemporaryDirectory(prefix="cortex-select-") as scratch:
        for step, path in candidates(config.checkpoint):
            for weights in config.weights:
                results = run_evaluation(EvalConfig(
                    task=config.task, embodiment=config.embodiment, out=str(Path(scratch) / f"{step}_{weights}"),
                    method=method, checkpoint=str(path), trials=config.trials, workers=config.workers,
                    seed_start=config.seed_start, time_limit_s=config.time_limit_s, videos=False,
                    action_temperature=config.action_temperature, threads=config.threads, weights=weights),
                    progress=progress)
                group = results["groups"][0]
                rows.append({"step": step, "weights": weights, "checkpoint": str(path),
                             "successes": group["successes"], "trials": group["trials"],
                             "successes_without_intervention": group["successes_without_intervention"],
                             "interventions": group["interventions"], "credit": group["credit"]["value"],
                             "trials_with_intervention": group["trials_with_intervention"]})
    best = max(rows, key=selection_key)
    selection = {"method": method, "seeds": [config.seed_start, config.seed_start + config.trials],
                 "action_temperature": config.action_temperature, "chosen": best, "candidates": rows}
    write_selected(Path(best["checkpoint"]), best["weights"], out, selection)
    return {"out": str(out), **selection}


def write_selected(source: Path, weights: str, out: Path, selection: dict[str, Any]) -> Path:
    """A checkpoint at ``out`` whose model and EMA files both hold ``weights`` of ``source`` (so either
    ``--weights`` acts with the chosen ones), its record noting the selection; no optimiser state."""
    from cortex_sdk.training import checkpoint as ckpt
    from cortex_sdk.training.loading import model_state

    c = ckpt.Checkpoint.open(source)
    chosen = model_state(c, weights)
    model = {k: chosen.get(k, v) for k, v in c.tensors("model").items()}
    ema = {}
    for key, value in c.tensors("ema").items():
        stem, _, name = key.partition(":")
        ema[key] = chosen[name] if stem == "model" and name in chosen else value
    others = {name[: -len(".safetensors")] for name in c.record["files"] if name.endswith(".safetensors")}
    tensors = {stem: c.tensors(stem) for stem in sorted(others - {"model", "ema", "optimizer", "rng"})}
    record = dict(c.record, selection=selection)
    if out.exists():
        shutil.rmtree(out)
    return ckpt.save(out, {**tensors, "model": model, "ema": ema}, record)


__all__ = ["VALIDATION_SEED_START", "SelectionConfig", "candidates", "select_checkpoint", "write_selected"]
