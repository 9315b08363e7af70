"""Checkpoints: a directory of safetensors files and one ``record.json``; nothing is ever unpickled.

Layout of a checkpoint directory ``C``::

    record.json            kind, model config, training/objective config, dataset identity and
                           normalisation, embodiments, task, horizons and stride, training state
                           (step, epoch, position, Python/NumPy RNG), parents, metrics, file digests
    model.safetensors      the live weights of the whole CortexModel (+ ``decoder.*`` for encoders)
    ema.safetensors        EMA copies of the trained parameters (what inference loads by default)
    optimizer.safetensors  AdamW moments and step counts, keyed by parameter name
    rng.safetensors        torch CPU (and CUDA) generator states and the loss-noise generator
    anchor.safetensors     finetune only: the frozen pretrained text + encoder (PRO inputs, WM targets)

Crash safety (a redo log). A save writes every file into ``C/.incoming/``,
fsyncs it, then writes ``C/.incoming/COMPLETE``; only then are the files
moved over the old ones (``os.replace``, ``record.json`` last) and the
staging directory removed. The writer runs :func:`recover` before it trains
on or saves into ``C``: a staging directory with ``COMPLETE`` is rolled
forward (the crash hit while moving), one without is discarded (the crash
hit while writing, and the previous checkpoint is intact). Readers
(:meth:`Checkpoint.open`) never modify the directory: with a complete
staging directory present they read the staged files, which are the newest
consistent checkpoint. A SIGKILL therefore loses at most the steps since the
last save.

Verified at load. :meth:`Checkpoint.open` refuses a ``record.json`` that is
not an object of the expected shape (``[]``, ``"files"`` as a list...) with a
:class:`~cortex_sdk.errors.CheckpointError`; :meth:`Checkpoint.tensors`
refuses a file the record names but that is missing, whose sha256 differs
from the recorded one, that safetensors cannot read, or that holds NaN or
infinite values (a diverged run: every decision would be held).
:meth:`Checkpoint.require_complete` (resuming) needs every named file;
inference needs only the weights, so an inference-only copy without
``optimizer``/``rng`` still loads.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from cortex_sdk.errors import CheckpointError, CheckpointMismatchError

FORMAT = "cortex-checkpoint/1"
RECORD = "record.json"
STAGING = ".incoming"
COMPLETE = "COMPLETE"
SNAPSHOTS = "snapshots"
"""Folder inside a checkpoint holding the weight snapshots ``TrainConfig.keep_every`` kept (each a
checkpoint of its own, without optimiser or RNG state): the candidates of checkpoint selection."""


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def file_digest(path: Path) -> str:
    """SHA-256 of a file, the one the datasets record too (:func:`cortex_sdk.data.format.file_sha256`)."""
    from cortex_sdk.data.format import file_sha256

    return file_sha256(path)


def weights_digest(state: dict[str, torch.Tensor], prefixes: tuple[str, ...] = ("",)) -> str:
    """A short sha256 of the tensors whose names start with one of ``prefixes`` (names and bytes)."""
    h = hashlib.sha256()
    for name in sorted(state):
        if name.startswith(prefixes):
            t = state[name].detach().cpu().contiguous()
            h.update(name.encode())
            h.update(str(t.dtype).encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


def recover(directory: str | Path) -> None:
    """Finish or discard an interrupted save in ``directory`` (see the module docstring)."""
    root = Path(directory)
    staging = root / STAGING
    if not staging.is_dir():
        return
    if (staging / COMPLETE).is_file():
        names = [p.name for p in staging.iterdir() if p.name not in (COMPLETE, RECORD)]
        for name in sorted(names):
            os.replace(staging / name, root / name)
        if (staging / RECORD).is_file():
            os.replace(staging / RECORD, root / RECORD)
    shutil.rmtree(staging, ignore_errors=True)


def save(directory: str | Path, tensors: dict[str, dict[str, torch.Tensor]], record: dict[str, Any]) -> Path:
    """Write a checkpoint: ``tensors`` maps a file stem (``"model"``) to a flat state dict."""
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    recover(root)
    staging = root / STAGING
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    digests = {}
    for stem, state in tensors.items():
        path = staging / f"{stem}.safetensors"
        save_file({k: v.detach().contiguous().cpu() for k, v in state.items()}, str(path), metadata={"format": FORMAT})
        _fsync(path)
        digests[path.name] = file_digest(path)
    record = dict(record, format=FORMAT, files=digests)
    (staging / RECORD).write_text(json.dumps(record, indent=2, sort_keys=True, default=_json_default) + "\n")
    _fsync(staging / RECORD)
    (staging / COMPLETE).write_text("ok\n")
    _fsync(staging / COMPLETE)
    _fsync(staging)
    recover(root)
    return root


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


@dataclasses.dataclass(frozen=True)
class DatasetRecord:
    """What a checkpoint's ``record.json`` says about the dataset it was trained on."""

    root: str | None = None
    episodes: int = 0
    """Episodes of the dataset; the collector reset episode ``i`` with ``seed + i``."""
    fingerprint: str | None = None
    cameras: tuple[str, ...] = ()
    embodiments: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class CheckpointRecord:
    """The typed face of ``record.json``: the fields read outside training, parsed once.

    :func:`check_record` has already checked the JSON types, so parsing here
    cannot fail; training keeps reading the raw dict (:attr:`Checkpoint.record`),
    whose blocks it passes on whole (model config, normalisation, RNG state).
    """

    kind: str
    step: int = 0
    task: str | None = None
    reactive: bool = False
    """A finetune checkpoint of the reactive ablation (no world model, no PRO)."""
    embodiments: tuple[str, ...] = ()
    """The embodiments the model was trained on (the record's, else its dataset's)."""
    encoder_digest: str | None = None
    dataset: DatasetRecord = DatasetRecord()

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> "CheckpointRecord":
        data = record.get("dataset") or {}
        dataset = DatasetRecord(root=data.get("root"), episodes=int(data.get("episodes") or 0),
                                fingerprint=data.get("fingerprint"), cameras=tuple(data.get("cameras") or ()),
                                embodiments=tuple(data.get("embodiments") or ()))
        return cls(kind=str(record["kind"]), step=int(record.get("state", {}).get("step", 0)), task=record.get("task"),
                   reactive=bool(record.get("model", {}).get("reactive", False)),
                   embodiments=tuple(record.get("embodiments") or dataset.embodiments),
                   encoder_digest=record.get("encoder_digest"), dataset=dataset)


MADE_BY = {"encoder": "pretrain-encoder", "pro": "pretrain-pro", "finetune": "finetune", "estimator": "pretrain-estimator"}
"""The ``cortex`` verb that writes each checkpoint kind (what a mismatch error tells the user to run)."""


@dataclasses.dataclass
class Checkpoint:
    """A checkpoint directory opened for reading (its record parsed, its files verified on access)."""

    path: Path
    record: dict[str, Any]
    source: Path | None = None
    """Where the files are read from: ``path``, or its complete staging directory after a cut save."""

    @functools.cached_property
    def info(self) -> CheckpointRecord:
        """The record's typed fields (:class:`CheckpointRecord`), parsed on first use."""
        return CheckpointRecord.from_dict(self.record)

    @classmethod
    def open(cls, directory: str | Path, kind: str | tuple[str, ...] | None = None) -> "Checkpoint":
        root = Path(directory)
        if not root.is_dir():
            raise CheckpointError(f"checkpoint {root} does not exist; pass the --out directory of a training run")
        source = root
        staged = root / STAGING
        if (staged / COMPLETE).is_file() and (staged / RECORD).is_file():
            source = staged  # a save was cut while moving files: the staged set is complete and newest
        record_path = source / RECORD
        if not record_path.is_file():
            raise CheckpointError(f"{root} holds no {RECORD}; it is not a Cortex checkpoint (or its first save never finished)")
        try:
            record = json.loads(record_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
            raise CheckpointError(f"{record_path} is not valid JSON ({str(exc).splitlines()[0]}); the checkpoint is "
                                  "corrupt, retrain or restore it") from None
        check_record(record, record_path)
        if record.get("format") != FORMAT:
            raise CheckpointError(f"{root} has format {record.get('format')!r}; this SDK reads {FORMAT!r}")
        ckpt = cls(root, record, source)
        kinds = (kind,) if isinstance(kind, str) else kind
        if kinds is not None and record.get("kind") not in kinds:
            raise CheckpointMismatchError(
                f"checkpoint {root} is a {record.get('kind')!r} checkpoint; this slot takes {' or '.join(map(repr, kinds))} "
                f"(made by `cortex {MADE_BY.get(kinds[0], 'finetune')}`)"
            )
        return ckpt

    @property
    def kind(self) -> str:
        return str(self.record["kind"])

    @property
    def step(self) -> int:
        return int(self.record.get("state", {}).get("step", 0))

    def _file(self, name: str) -> Path:
        # Inside a staging directory a file may already have been moved up one level.
        source = self.source or self.path
        path = source / name
        if not path.is_file() and source != self.path:
            return self.path / name
        return path

    def has(self, stem: str) -> bool:
        return self._file(f"{stem}.safetensors").is_file()

    def names(self, stem: str) -> bool:
        """Whether ``record.json`` lists ``<stem>.safetensors`` among the checkpoint's files."""
        return f"{stem}.safetensors" in self.record["files"]

    def missing(self) -> list[str]:
        """Files ``record.json`` names that are not on disk."""
        return sorted(name for name in self.record["files"] if not self._file(name).is_file())

    def require_complete(self, why: str) -> None:
        """Raise :class:`CheckpointError` unless every file the record names is present (resuming needs all)."""
        missing = self.missing()
        if missing:
            raise CheckpointError(f"{why}: checkpoint {self.path} lacks {', '.join(missing)}, which {RECORD} names "
                                  "(renamed or deleted?); restore them or start a new run in another --out")

    def tensors(self, stem: str) -> dict[str, torch.Tensor]:
        """The state dict stored in ``<stem>.safetensors``: present, its digest as recorded, readable, finite."""
        path = self._file(f"{stem}.safetensors")
        if not path.is_file():
            named = " (record.json names it: renamed or deleted?)" if self.names(stem) else ""
            raise CheckpointError(f"checkpoint {self.path} lacks {path.name}{named}; it is incomplete, retrain or "
                                  "restore it")
        expected = self.record["files"].get(path.name)
        if expected is not None and file_digest(path) != expected:
            raise CheckpointError(f"{path} does not match the digest in {RECORD}; the file is corrupt or was replaced")
        try:
            state = load_file(str(path))
        except Exception as exc:  # safetensors raises its own error types
            raise CheckpointError(f"{path} is not a readable safetensors file ({str(exc).splitlines()[0]}); "
                                  "restore it or retrain") from None
        check_finite(state, path)
        return state


def check_finite(state: dict[str, torch.Tensor], path: Path) -> None:
    """Refuse NaN/inf weights: a model with them holds at every decision, which looks like a policy that waits."""
    bad = [name for name, t in state.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise CheckpointError(f"{path} holds NaN or infinite values in {len(bad)} tensor(s) (e.g. {bad[0]}); the "
                              "training run diverged or the file was damaged: use an earlier checkpoint or retrain")


_RECORD_FIELDS: dict[str, tuple[type, ...]] = {
    "kind": (str,), "files": (dict,), "model": (dict,), "state": (dict,), "dataset": (dict,), "parents": (dict,),
    "task": (str, type(None)), "actions": (dict,), "embodiments": (list,), "train": (dict,), "objective": (dict,),
    "results": (dict,), "horizons": (dict,), "thresholds": (dict,), "encoder_digest": (str,),
}
"""Top-level fields of record.json and their JSON types (kind and files are required)."""
_DATASET_FIELDS: dict[str, tuple[type, ...]] = {
    "root": (str, type(None)), "episodes": (int, type(None)), "fingerprint": (str, type(None)),
    "normalization": (dict, type(None)), "cameras": (list, type(None)), "embodiments": (list, type(None)),
}


def _type_problem(value: Any, kinds: tuple[type, ...]) -> bool:
    return not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds)


def check_record(record: Any, path: Path) -> None:
    """Raise :class:`CheckpointError` unless ``record`` has the shape :func:`save` writes.

    Only the structure is checked here (objects, lists, strings, the step);
    values are checked where they are used (``ModelConfig.from_dict`` and
    friends raise :class:`~cortex_sdk.errors.ConfigError` naming the field).
    """
    fix = "the checkpoint is corrupt or not a Cortex checkpoint; restore it or retrain"
    if not isinstance(record, dict):
        raise CheckpointError(f"{path} holds a JSON {type(record).__name__}, not an object; {fix}")
    for key in ("kind", "files"):
        if key not in record:
            raise CheckpointError(f"{path} lacks {key!r}; {fix}")
    for key, kinds in _RECORD_FIELDS.items():
        if key in record and _type_problem(record[key], kinds):
            raise CheckpointError(f"{path}: {key!r} is a {type(record[key]).__name__}, expected "
                                  f"{' or '.join(k.__name__ for k in kinds)}; {fix}")
    for name, digest in record["files"].items():
        if not name.endswith(".safetensors") or "/" in name or not isinstance(digest, str):
            raise CheckpointError(f"{path}: files entry {name!r}: {digest!r} is not 'NAME.safetensors': sha256; {fix}")
    step = record.get("state", {}).get("step", 0)
    if _type_problem(step, (int,)) or step < 0:
        raise CheckpointError(f"{path}: state.step = {step!r} is not an integer >= 0; {fix}")
    for key, kinds in _DATASET_FIELDS.items():
        value = record.get("dataset", {}).get(key)
        if _type_problem(value, kinds):
            raise CheckpointError(f"{path}: dataset.{key} = {value!r} has the wrong type; {fix}")


# ---------------------------------------------------------------------- compatibility checks

ENCODER_FIELDS = ("preset", "cameras", "image_size", "state_dim", "force_dim", "object_state_dim", "embodiments",
                  "text_vocab", "text_max_tokens", "text_dim", "text_backbone_dir", "vision_backbone_dir",
                  "conv_channels", "latent_dim", "hidden_dim", "vision_features", "keypoints", "observation_mode")
"""Model settings that shape text + encoder: a checkpoint reused for them must agree on all of these."""


def check_model(record: dict[str, Any], model: dict[str, Any], fields: tuple[str, ...], what: str, path: Path) -> None:
    """Raise :class:`CheckpointMismatchError` naming the first differing model setting (preset and embodiments first)."""
    stored = record.get("model", {})
    for field in fields:
        a, b = stored.get(field), model.get(field)
        if isinstance(a, list):
            a = tuple(a)
        if isinstance(b, list):
            b = tuple(b)
        if a != b:
            if field == "preset":
                fix = f"pass --preset {a} or retrain the {what} with --preset {b}"
            elif field == "embodiments":
                fix = "train on the same embodiments (model.embodiments) or retrain the " + what
            else:
                fix = f"use the same model.{field} or retrain the {what}"
            raise CheckpointMismatchError(f"{what} checkpoint {path} differs in model.{field}: it has {a!r}, "
                                          f"this run asks for {b!r}; {fix}")


def check_dataset(record: dict[str, Any], fingerprint: str, root: str, what: str, path: Path) -> None:
    stored = record.get("dataset", {})
    if stored.get("fingerprint") != fingerprint:
        raise CheckpointMismatchError(
            f"{what} checkpoint {path} was trained on dataset {stored.get('root')!r} (fingerprint "
            f"{stored.get('fingerprint')}), this run reads {root!r} (fingerprint {fingerprint}); the dataset differs: "
            "pass the same --data or start a new run in another --out directory"
        )


# ---------------------------------------------------------------------- optimizer and RNG state

def optimizer_tensors(optimizer: torch.optim.Optimizer, names: dict[int, str]) -> dict[str, torch.Tensor]:
    """AdamW state as flat tensors ``<slot>/<parameter name>`` (``names``: id(param) -> name)."""
    out: dict[str, torch.Tensor] = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            state = optimizer.state.get(p)
            if not state:
                continue
            name = names[id(p)]
            for slot, value in state.items():
                out[f"{slot}/{name}"] = value if isinstance(value, torch.Tensor) else torch.tensor(value)
    return out


def load_optimizer_tensors(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor],
                           names: dict[int, str]) -> None:
    """Inverse of :func:`optimizer_tensors` (state tensors moved to each parameter's device)."""
    by_name: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        slot, _, name = key.partition("/")
        by_name.setdefault(name, {})[slot] = value
    known = set(names.values())
    unknown = sorted(set(by_name) - known)
    if unknown:
        raise CheckpointMismatchError(f"optimizer state names parameters this model lacks: {unknown[:5]}; "
                                      "the checkpoint was made by a different model or objective")
    for group in optimizer.param_groups:
        on_device = bool(group.get("fused") or group.get("capturable"))  # these keep the step beside the parameter
        for p in group["params"]:
            slots = by_name.get(names[id(p)])
            if slots:
                optimizer.state[p] = {k: (v.to(p.device) if k != "step" or on_device else v) for k, v in slots.items()}


def rng_state(generators: dict[str, torch.Generator]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Random state of torch (CPU, CUDA), the given generators, NumPy and Python: (tensors, JSON)."""
    tensors = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda_{i}"] = s
    for name, gen in generators.items():
        tensors[f"gen_{name}"] = gen.get_state()
    np_state = np.random.get_state()
    py_state = random.getstate()
    meta = {
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }
    return tensors, meta


def set_rng_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any], generators: dict[str, torch.Generator]) -> None:
    torch.set_rng_state(tensors["torch_cpu"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(tensors) if k.startswith("torch_cuda_")]
        if len(states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states)
    for name, gen in generators.items():
        key = f"gen_{name}"
        if key in tensors:
            gen.set_state(tensors[key])
    n = meta["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    p = meta["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))
