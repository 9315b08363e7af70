"""The training loop shared by every verb: AdamW, warm-up + cosine, clipping, EMA, autocast, logging, saving.

One step (``n`` 0-based, global batch ``B`` split over ``P`` processes)::

    hooks.before_step(n)                       e.g. the knowledge-insulation stage switch
    batch  = sample(order.indices(n))          this process's B / P samples
    losses = objective(batch)                  under bfloat16 autocast on CUDA only
    losses["loss"].backward()                  DDP averages gradients over processes
    clip_grad_norm_(params, grad_clip)
    lr_g   = schedule(n) * lr_scale_g          per parameter group
    AdamW step; EMA update

Every ``log_every`` steps the mean train losses (averaged over processes)
go to ``metrics.jsonl``; every ``val_every`` steps (and before the first)
the fixed validation batches are evaluated with the EMA weights; every
``save_every`` steps and at the end a checkpoint is written
(:mod:`cortex_sdk.training.checkpoint`). Only rank 0 writes.

Exact resume: model, EMA, AdamW moments, the step (hence the learning
rate, a pure function of it, and the data position, see
:class:`~cortex_sdk.training.data.BatchOrder`) and every random generator
are restored, so a resumed run takes the same steps as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from cortex_sdk.errors import CheckpointError, CheckpointMismatchError, ConfigError, ModelError
from cortex_sdk.training import checkpoint as ckpt
from cortex_sdk.training.config import TrainConfig
from cortex_sdk.training.data import BatchOrder
from cortex_sdk.training.distributed import Distributed, max_parameter_difference, wrap
from cortex_sdk.training.metrics import MetricsLog, plot_curves

RESUME_IGNORED = ("steps", "save_every", "keep_every", "val_every", "log_every", "progress", "threads", "device")
"""Train settings a resumed run may change; any other difference is a mismatch."""


def learning_rate(step: int, config: TrainConfig) -> float:
    """Warm-up then cosine decay (see :class:`~cortex_sdk.training.config.TrainConfig`)."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    span = max(1, config.steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps) / span)
    m = config.min_lr_ratio
    return config.lr * (m + (1.0 - m) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def fused_adam(params: Iterable[nn.Parameter]) -> bool:
    """Whether AdamW can take its fused kernel: one pass over all parameters instead of about ten tensor ops
    each (1.18x faster steps of the 256-wide head on CPU, runs/s17_threads.log); needs floating-point
    parameters on the CPU or CUDA."""
    params = list(params)
    return bool(params) and all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)


@dataclasses.dataclass
class ParamGroup:
    """Named parameters sharing a learning-rate factor (``lr_scale`` may change between stages)."""

    name: str
    params: list[tuple[str, nn.Parameter]]
    lr_scale: float = 1.0


class EMA:
    """Exponential moving average of parameters (see :class:`TrainConfig` for the decay warm-up)."""

    def __init__(self, params: Sequence[tuple[str, nn.Parameter]], decay: float) -> None:
        self.params = list(params)
        self.decay = decay
        self.shadow = {name: p.detach().clone() for name, p in self.params}

    @torch.no_grad()
    def update(self, step: int) -> None:
        d = min(self.decay, (1.0 + step) / (10.0 + step)) if self.decay > 0 else 0.0
        for name, p in self.params:
            s = self.shadow[name]
            if d == 0.0:
                s.copy_(p)
            else:
                s.mul_(d).add_(p.detach(), alpha=1.0 - d)

    @contextlib.contextmanager
    def applied(self) -> Iterator[None]:
        """Temporarily load the EMA weights into the parameters."""
        backup = {name: p.detach().clone() for name, p in self.params}
        with torch.no_grad():
            for name, p in self.params:
                p.copy_(self.shadow[name])
        try:
            yield
        finally:
            with torch.no_grad():
                for name, p in self.params:
                    p.copy_(backup[name])


Sampler = Callable[[list[int], str], dict[str, Any]]
"""``sample(positions, split) -> batch``: ``split`` is ``"train"`` or ``"val"``."""


class Trainer:
    """Runs an objective to ``config.steps`` with checkpoints in ``out`` (see the module docstring).

    ``files`` maps a checkpoint file stem to ``{key prefix: module}``:
    ``{"model": {"": model, "decoder.": decoder}}`` saves the model's state
    unprefixed and the decoder's under ``decoder.``. ``record`` is the static
    part of ``record.json`` (kind, model, dataset, task...).
    """

    def __init__(self, *, objective: nn.Module, groups: Sequence[ParamGroup], files: dict[str, dict[str, nn.Module]],
                 config: TrainConfig, out: str | Path, record: dict[str, Any], sample: Sampler, train_size: int,
                 val_batches: Sequence[list[int]], dist: Distributed,
                 generators: dict[str, torch.Generator] | None = None,
                 before_step: Callable[[int], bool] | None = None, title: str = "") -> None:
        self.objective, self.groups, self.files, self.config = objective, list(groups), files, config
        self.out, self.record, self.sample, self.dist = Path(out), record, sample, dist
        self.val_batches = [list(b) for b in val_batches]
        self.generators = generators or {}
        self.before_step = before_step
        self.title = title
        self.order = BatchOrder(train_size, config.batch_size, config.seed, dist.rank, dist.world)
        names = self._save_names()
        self.names = {id(p): names[id(p)] for g in self.groups for _, p in g.params}
        seen: set[int] = set()
        for g in self.groups:
            for _, p in g.params:
                if id(p) in seen:
                    raise ModelError(f"parameter {self.names[id(p)]} is listed in two parameter groups")
                seen.add(id(p))
        params = [(self.names[id(p)], p) for g in self.groups for _, p in g.params]
        self.ema = EMA(params, config.ema_decay)
        self.optimizer = torch.optim.AdamW(self._optimizer_groups(), lr=config.lr, betas=config.betas,
                                           weight_decay=config.weight_decay, fused=fused_adam(p for _, p in params))
        self.step = 0
        self.log = MetricsLog(self.out, enabled=dist.is_main)
        self.results: dict[str, Any] = {}
        self.wrapped: nn.Module = objective
        self._wrapped_for: tuple[int, ...] | None = None

    # ------------------------------------------------------------------ set-up helpers
    def _save_names(self) -> dict[int, str]:
        names: dict[int, str] = {}
        for stem, modules in self.files.items():
            for prefix, module in modules.items():
                for name, p in module.named_parameters(remove_duplicate=False):
                    names.setdefault(id(p), f"{stem}:{prefix}{name}")
        return names

    def _optimizer_groups(self) -> list[dict[str, Any]]:
        out = []
        for g in self.groups:
            decay = [p for n, p in g.params if p.dim() >= 2 and "embedding" not in n and "table" not in n]
            plain = [p for n, p in g.params if not (p.dim() >= 2 and "embedding" not in n and "table" not in n)]
            for params, wd in ((decay, self.config.weight_decay), (plain, 0.0)):
                if params:
                    out.append({"params": params, "weight_decay": wd, "group": g})
        return out

    def _set_lr(self, step: int) -> float:
        lr = learning_rate(step, self.config)
        for pg in self.optimizer.param_groups:
            pg["lr"] = lr * pg["group"].lr_scale
        return lr

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.dist.device.type == "cuda" and self.config.autocast:
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _seed_generators(self, step: int) -> None:
        """Noise of step ``n`` on rank ``r`` comes from a generator seeded by (seed, r, n): resume needs no generator state."""
        for i, gen in enumerate(self.generators.values()):
            gen.manual_seed(noise_seed(self.config.seed, self.dist.rank, step, i))

    def _rewrap_if_needed(self) -> None:
        trainable = tuple(id(p) for p in self.objective.parameters() if p.requires_grad)
        if trainable != self._wrapped_for:
            self.wrapped = wrap(self.objective, self.dist)
            self._wrapped_for = trainable

    # ------------------------------------------------------------------ state
    def _state_dicts(self) -> dict[str, dict[str, Tensor]]:
        out: dict[str, dict[str, Tensor]] = {}
        for stem, modules in self.files.items():
            state: dict[str, Tensor] = {}
            for prefix, module in modules.items():
                for k, v in module.state_dict().items():
                    state[prefix + k] = v
            out[stem] = state
        out["ema"] = {name: t for name, t in self.ema.shadow.items()}
        out["optimizer"] = ckpt.optimizer_tensors(self.optimizer, self.names)
        rng_tensors, self._rng_meta = ckpt.rng_state(self.generators)
        out["rng"] = rng_tensors
        return out

    def save(self, out: Path | None = None, weights_only: bool = False) -> None:
        """The checkpoint at ``out`` (default: the run's); ``weights_only`` leaves out the optimiser and
        RNG state (a snapshot to evaluate, not to resume from)."""
        if not self.dist.is_main:
            return
        tensors = self._state_dicts()
        if weights_only:
            tensors = {stem: t for stem, t in tensors.items() if stem not in ("optimizer", "rng")}
        epoch, position = self.order.position(self.step)
        record = dict(self.record)
        record["train"] = self.config.to_dict()
        record["state"] = {"step": self.step, "epoch": epoch, "position": position, "world_size": self.dist.world,
                           "rng": self._rng_meta, "param_names": [self.names[id(p)] for g in self.groups for _, p in g.params],
                           "groups": {g.name: g.lr_scale for g in self.groups}}
        record["results"] = dict(self.record.get("results", {}), **self.results)
        ckpt.save(self.out if out is None else out, tensors, record)

    def resume(self) -> bool:
        """Load the checkpoint in ``out`` if there is one; returns whether training resumed."""
        ckpt.recover(self.out) if self.dist.is_main else None
        self.dist.barrier()
        if not (self.out / ckpt.RECORD).is_file():
            if self.dist.is_main:  # a typo in --out must not pass for a resumed run
                print(f"note: --resume: {self.out} holds no checkpoint yet, so this run starts from step 0",
                      file=sys.stderr, flush=True)
            return False
        c = ckpt.Checkpoint.open(self.out)
        c.require_complete(f"cannot resume {c.path}")
        if not isinstance(c.record.get("state"), dict) or "rng" not in c.record["state"]:
            raise CheckpointError(f"cannot resume {c.path}: {ckpt.RECORD} holds no training state (step, random "
                                  "state); it is an inference-only copy, start a new run in another --out")
        self._check_resumable(c)
        for stem, modules in self.files.items():
            state = c.tensors(stem)
            for prefix, module in modules.items():
                part = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)} if prefix else \
                    {k: v for k, v in state.items() if not any(k.startswith(p) for p in modules if p)}
                missing, unexpected = module.load_state_dict(part, strict=False)
                if missing or unexpected:
                    raise CheckpointMismatchError(f"{c.path}/{stem}.safetensors does not fit this run's {prefix or 'model'}: "
                                                  f"missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
        ema = c.tensors("ema")
        for name, t in self.ema.shadow.items():
            if name not in ema:
                raise CheckpointMismatchError(f"{c.path}/ema.safetensors lacks {name}; the checkpoint was made by another objective")
            t.copy_(ema[name])
        ckpt.load_optimizer_tensors(self.optimizer, c.tensors("optimizer"), self.names)
        state = c.record["state"]
        self.step = int(state["step"])
        for g in self.groups:
            g.lr_scale = float(state.get("groups", {}).get(g.name, g.lr_scale))
        try:
            ckpt.set_rng_state(c.tensors("rng"), state["rng"], {})
        except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"cannot resume {c.path}: its random state (state.rng in {ckpt.RECORD}, "
                                  f"rng.safetensors) is malformed ({type(exc).__name__}); start a new run in another "
                                  "--out") from None
        self.record["results"] = c.record.get("results", {})
        self.results["resumed_from_step"] = self.step
        if self.dist.is_main:
            self.log.truncate_after(self.step)
        return True

    def _check_resumable(self, c: ckpt.Checkpoint) -> None:
        rec = c.record
        for key in ("kind", "model", "objective", "task", "parents"):
            if rec.get(key) != json_roundtrip(self.record.get(key)):
                raise CheckpointMismatchError(
                    f"cannot resume {c.path}: its {key} differs from this run's ({_diff(rec.get(key), json_roundtrip(self.record.get(key)))}); "
                    "rerun with the original settings or choose a new --out")
        ckpt.check_dataset(rec, self.record["dataset"]["fingerprint"], self.record["dataset"]["root"], "resumed", c.path)
        stored = {k: v for k, v in rec.get("train", {}).items() if k not in RESUME_IGNORED}
        wanted = {k: v for k, v in json_roundtrip(self.config.to_dict()).items() if k not in RESUME_IGNORED}
        if stored != wanted:
            raise CheckpointMismatchError(f"cannot resume {c.path}: training settings differ ({_diff(stored, wanted)}); "
                                          "only steps, save/val/log intervals, progress, threads and device may change")
        world = rec["state"].get("world_size", 1)
        if not isinstance(world, int) or isinstance(world, bool) or world < 1:
            raise CheckpointError(f"cannot resume {c.path}: state.world_size = {world!r} in {ckpt.RECORD} is not a "
                                  "process count; the record is damaged, start a new run in another --out")
        if world != self.dist.world:
            raise CheckpointMismatchError(f"cannot resume {c.path}: it was trained by {world} process(es), this run has "
                                          f"{self.dist.world}; exact resume needs the same number (--nproc {world})")

    # ------------------------------------------------------------------ running
    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Mean losses over the fixed validation batches, with EMA weights and fixed noise."""
        if not self.val_batches:
            return {}
        saved = {name: g.get_state() for name, g in self.generators.items()}
        for i, g in enumerate(self.generators.values()):
            g.manual_seed(noise_seed(self.config.seed, -1, 0, i))
        totals: dict[str, float] = {}
        was_training = self.objective.training
        self.objective.eval()
        try:
            with self.ema.applied(), self._autocast():
                for idx in self.val_batches:
                    losses = self.objective(self.sample(idx, "val"))
                    for k, v in losses.items():
                        totals[k] = totals.get(k, 0.0) + float(v)
        finally:
            self.objective.train(was_training)
            for name, g in self.generators.items():
                g.set_state(saved[name])
        return {k: v / len(self.val_batches) for k, v in totals.items()}

    def run(self, finish: Callable[["Trainer"], dict[str, Any]] | None = None) -> dict[str, Any]:
        """Train from ``self.step`` to ``config.steps``; ``finish`` adds results before the final save."""
        cfg, info = self.config, self.dist
        total = cfg.steps
        if self.step > total:
            raise ConfigError(f"checkpoint in {self.out} is at step {self.step}, beyond --steps {total}; raise --steps")
        from tqdm import tqdm

        bar = tqdm(total=total, initial=self.step, disable=not (cfg.progress and info.is_main), desc=self.title,
                   dynamic_ncols=True, leave=True)
        self.objective.train()
        window: dict[str, float] = {}
        window_steps, window_start = 0, time.perf_counter()
        run_start = time.perf_counter()
        if self.step == 0 and info.is_main and cfg.val_batches and self.val_batches:
            if self.before_step is not None:
                self.before_step(0)
            self.log.write({"step": 0, "split": "val", **self.validate(), "time_s": 0.0})
        last_val: dict[str, float] = {}
        while self.step < total:
            if self.before_step is not None:
                self.before_step(self.step)
            self._rewrap_if_needed()
            self._seed_generators(self.step)
            lr = self._set_lr(self.step)
            batch = self.sample(self.order.indices(self.step), "train")
            with self._autocast():
                losses = self.wrapped(batch)
            loss = losses["loss"]
            if not torch.isfinite(loss):
                raise ModelError(f"training loss became {float(loss)} at step {self.step}; lower train.lr or check the data")
            loss.backward()
            params = [p for g in self.groups for _, p in g.params if p.grad is not None]
            grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip) if cfg.grad_clip > 0 and params else \
                torch.tensor(0.0)
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
            self.ema.update(self.step)
            self.step += 1
            window_steps += 1
            for k, v in losses.items():
                window[k] = window.get(k, 0.0) + float(v.detach())
            window["grad_norm"] = window.get("grad_norm", 0.0) + float(grad_norm)
            bar.update(1)
            if self.step % cfg.log_every == 0 or self.step == total:
                elapsed = time.perf_counter() - window_start
                means = info.mean({k: v / window_steps for k, v in window.items()})
                rate = window_steps * cfg.batch_size / max(elapsed, 1e-9)
                self.log.write({"step": self.step, "split": "train", **means, "lr": lr, "samples_per_s": rate,
                                "time_s": time.perf_counter() - run_start})
                bar.set_postfix(loss=f"{means['loss']:.4f}", samples_s=f"{rate:.0f}")
                window, window_steps, window_start = {}, 0, time.perf_counter()
            if info.is_main and cfg.val_batches and (self.step % cfg.val_every == 0 or self.step == total):
                last_val = self.validate()
                self.log.write({"step": self.step, "split": "val", **last_val, "time_s": time.perf_counter() - run_start})
            if self.step % cfg.save_every == 0 and self.step < total:
                self.save()
                self._plot()
            if cfg.keep_every and self.step % cfg.keep_every == 0 and self.step < total:
                self.save(self.out / ckpt.SNAPSHOTS / f"step_{self.step:07d}", weights_only=True)
        bar.close()
        self.results["train_seconds"] = round(time.perf_counter() - run_start, 3)
        if info.active:
            self.results["max_param_difference_across_processes"] = max_parameter_difference(self.objective, info)
            self.results["processes"] = info.world
        if last_val:
            self.results["final_val"] = last_val
        if finish is not None and info.is_main:
            self.results.update(finish(self))
        self.save()
        self._plot()
        info.barrier()
        return self.results

    def _plot(self) -> None:
        if self.dist.is_main:
            plot_curves(self.log.read(), self.out / "curves.png", self.title)


def noise_seed(seed: int, rank: int, step: int, stream: int) -> int:
    """A 63-bit seed mixing (seed, rank, step, stream) (SplitMix64-style constants; rank -1 = validation)."""
    x = (seed * 0x9E3779B97F4A7C15 + (rank + 2) * 0xBF58476D1CE4E5B9 + step * 0x94D049BB133111EB + stream * 0x2545F4914F6CDD1D)
    x &= (1 << 64) - 1
    x ^= x >> 31
    return x & ((1 << 63) - 1)


def json_roundtrip(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples become lists), for comparisons with a stored record."""
    import json

    return json.loads(json.dumps(value, default=ckpt._json_default))


def _diff(a: Any, b: Any) -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        return "; ".join(f"{k}: checkpoint {a.get(k)!r} vs this run {b.get(k)!r}" for k in keys[:3])
    return f"checkpoint {a!r} vs this run {b!r}"


def require_fresh_or_resume(out: Path, resume: bool, is_main: bool) -> None:
    """A run never silently overwrites a checkpoint: resume it or choose another directory."""
    ckpt.recover(out) if is_main and out.is_dir() else None
    if (out / ckpt.RECORD).is_file() and not resume:
        raise CheckpointError(f"{out} already holds a checkpoint; pass --resume to continue it or choose another --out")
