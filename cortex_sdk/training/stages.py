"""The three training runs behind ``cortex pretrain-encoder``, ``cortex pretrain-pro`` and ``cortex finetune``.

Order of a full recipe (each writes a checkpoint directory the next one reads)::

    pretrain_encoder(data, out=E)                       text + encoder (+ decoder), reconstruction
    pretrain_pro(data, encoder=E, out=P)                PRO heads on frozen-encoder latents, then frozen
    finetune(data, task, encoder=E, pro=P, out=F)       world model + action head (+ context), stages 1/2
    finetune(..., reactive=True, out=R)                 the reactive ablation: same data, encoder, head, budget

Latents of the frozen pretrained encoder are computed once per dataset and
kept in its latent cache (:class:`~cortex_sdk.data.loaders.LatentCache`),
so PRO pretraining, stage 1 and the world model's targets never re-encode
images. Every run can resume (``resume=True``) from its own ``out``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cortex_sdk.data.features import joint_velocity_indices
from cortex_sdk.data.loaders import LatentCache, WindowDataset
from cortex_sdk.errors import CheckpointError, CheckpointMismatchError, ConfigError, DatasetError
from cortex_sdk.models.config import ModelConfig, preset
from cortex_sdk.models.model import CortexModel
from cortex_sdk.models.pro import PRO
from cortex_sdk.training import checkpoint as ckpt
from cortex_sdk.training.config import EncoderObjectiveConfig, FinetuneConfig, PROObjectiveConfig, TrainConfig
from cortex_sdk.training.data import ActionNormalizer, TrainingData, latent_encoder, observation_batch, val_indices
from cortex_sdk.training.distributed import Distributed, init_distributed, shutdown
from cortex_sdk.training.loading import model_state, record_model_config
from cortex_sdk.training.loop import ParamGroup, Trainer, require_fresh_or_resume
from cortex_sdk.training.metrics import auroc, pearson
from cortex_sdk.training.objectives import (
    EncoderObjective,
    FinetuneObjective,
    FrozenEncoder,
    ObservationDecoder,
    PROObjective,
)

PRO_FIELDS = ("latent_dim", "wm_horizon", "wm_stride", "pro_dim", "pro_layers", "pro_heads")
"""Model settings PRO's weights and inputs depend on (beyond the encoder's)."""


# ---------------------------------------------------------------------- helpers
def _setup(train: TrainConfig) -> Distributed:
    info = init_distributed(train.device)
    if train.threads:
        torch.set_num_threads(train.threads)
    elif info.device.type == "cpu":
        # Every core to the one training (runs/s17_threads.log: the 256-wide head 1.31x faster on 2 threads
        # than on 1 on the 2-core dev machine, idle); processes of one run share them out.
        cores = os.cpu_count() or 1
        torch.set_num_threads(max(1, cores // info.world))
    return info


def _named(*modules: tuple[str, nn.Module | None]) -> list[tuple[str, nn.Parameter]]:
    out = []
    for prefix, module in modules:
        if module is not None:
            out += [(prefix + n, p) for n, p in module.named_parameters()]
    return out


def encoder_digest(model: CortexModel | dict[str, torch.Tensor]) -> str:
    """Identity of the text + encoder weights (names PRO's input space and the latent cache), of a model
    or of a checkpoint's state dict."""
    state = model if isinstance(model, dict) else model.state_dict()
    return ckpt.weights_digest(state, ("text.", "encoder."))


def _model_config(name: str, data_cameras: Sequence[str], overrides: Sequence[str]) -> ModelConfig:
    base = preset(name)
    cameras = tuple(base.cameras) + tuple(c for c in data_cameras if c not in base.cameras)
    cfg = preset(name, cameras=cameras)
    return cfg.override(list(overrides)) if overrides else cfg


def _widths(reader) -> tuple[int, int]:
    """Entries of the dataset's robot state and of its force/torque feature (0 without one)."""
    fm = reader.feature_map
    state = int(np.prod(reader.features[fm.state]["shape"]))
    force = int(np.prod(reader.features[fm.force]["shape"])) if fm.force else 0
    return state, force


def velocity_entries(reader) -> dict[str, list[int]]:
    """``{robot_type: indices}`` of the joint velocities (``<joint>.vel`` names) in the dataset's robot state
    (:attr:`~cortex_sdk.models.ModelConfig.velocity_entries`)."""
    entries = joint_velocity_indices(reader.features[reader.feature_map.state].get("names") or [])
    robot = reader.info.get("robot_type")
    if not entries or not robot:
        raise DatasetError(f"dataset {reader.root} names no '<joint>.vel' entries in its robot state (or no robot_type), "
                           "so model.joint_velocity = False cannot tell which to hide; record it with `cortex collect` "
                           "or pass --set velocity_entries='{\"<embodiment>\": [indices]}'")
    return {str(robot): entries}


def relative_entries(reader, normalizer) -> dict[str, dict[str, list[list[float]]]]:
    """Where the hands' (``<arm>.ee.x/y/z`` of the robot state) and the objects' (``<object>.x/y/z`` of
    ``observation.environment_state``) positions are, with their normalisation
    (:attr:`~cortex_sdk.models.ModelConfig.relative_entries`)."""
    fm = reader.feature_map
    robot = reader.info.get("robot_type")
    state_names = list(reader.features[fm.state].get("names") or [])
    env_names = list(reader.features[fm.environment_state].get("names") or []) if fm.environment_state else []

    def positions(names: list[str], suffix: str) -> list[list[int]]:
        found = []
        for i, name in enumerate(names):
            if name.endswith(suffix + "x"):
                stem = name[: -1]
                if stem + "y" in names and stem + "z" in names:
                    found.append([i, names.index(stem + "y"), names.index(stem + "z")])
        return found

    hands, objects = positions(state_names, ".ee."), positions(env_names, ".")
    if not robot or not hands or not objects:
        raise DatasetError(f"dataset {reader.root} names no '<arm>.ee.x/y/z' robot-state entries (or no robot_type) or "
                           "no '<object>.x/y/z' environment-state entries, so model.relative_object cannot tell where "
                           "the hands and objects are; record it with `cortex collect`")

    def entry(key: str, index: list[list[int]]) -> dict[str, list[list[float]]]:
        shift, scale = normalizer.shift[key], normalizer.scale[key]
        return {"index": index, "shift": [[float(shift[i]) for i in p] for p in index],
                "scale": [[float(scale[i]) for i in p] for p in index]}

    return {"objects": entry(fm.environment_state, objects), str(robot): entry(fm.state, hands)}


def environment_width(reader) -> int:
    """Entries of the dataset's ``observation.environment_state`` (0 when it records none)."""
    key = reader.feature_map.environment_state
    return int(np.prod(reader.features[key]["shape"])) if key else 0


def fitting_overrides(data: str | Path, preset_name: str, observation: str = "vision") -> list[str]:
    """``ModelConfig`` overrides that widen the preset's ``state_dim`` / ``force_dim`` to what the
    dataset at ``data`` records (never narrower): a two-arm robot's state does not fit ``tiny``.
    ``observation = "state"`` selects the state mode, its object-state width read from the data."""
    from cortex_sdk.data.reader import DatasetReader

    reader = DatasetReader(data)
    (width, fwidth), base = _widths(reader), preset(preset_name)
    out = ([f"state_dim={width}"] if width > base.state_dim else []) + (
        [f"force_dim={fwidth}"] if fwidth > base.force_dim else [])
    if observation == "state":
        env = environment_width(reader)
        if not env:
            raise DatasetError(f"dataset {data} records no observation.environment_state, which the state "
                               "observation mode reads; collect it again with `cortex collect`")
        out += ["observation_mode=state", f"object_state_dim={env}"]
    elif observation != "vision":
        raise ConfigError(f"observation mode {observation!r} unknown; use 'vision' or 'state'")
    return out


def _check_widths(data: TrainingData, cfg: ModelConfig) -> None:
    width, fwidth = _widths(data.reader)
    if width > cfg.state_dim:
        raise ConfigError(f"dataset {data.root} has a {width}-entry robot state but model.state_dim = {cfg.state_dim}; "
                          f"pass --set state_dim={width} (or a larger preset)")
    if fwidth > cfg.force_dim:
        raise ConfigError(f"dataset {data.root} has {fwidth} force/torque entries but model.force_dim = "
                          f"{cfg.force_dim}; pass --set force_dim={fwidth}")
    missing = [c for c in data.cameras if c not in cfg.cameras]
    if missing:
        raise CheckpointMismatchError(f"dataset {data.root} has cameras {missing} that the model was not built for "
                                      f"(model.cameras: {list(cfg.cameras)}); pretrain the encoder on data with these cameras")


def _latent_cache(data: TrainingData, encoder: FrozenEncoder, digest: str, info: Distributed) -> LatentCache:
    """Frozen-encoder latents of every frame (rank 0 encodes, the others then read the file)."""
    encode = latent_encoder(encoder, encoder.config)
    if info.is_main:
        cache = LatentCache.build(data.reader, encode, f"enc-{digest}", data.loader_config, normalizer=data.normalizer)
    info.barrier()
    if not info.is_main:
        cache = LatentCache.build(data.reader, encode, f"enc-{digest}", data.loader_config, normalizer=data.normalizer)
    return cache


def _latent_windows(data: TrainingData, cache: LatentCache, split: str) -> WindowDataset | None:
    episodes = data.train_episodes if split == "train" else data.val_episodes
    if not episodes:
        return None
    return WindowDataset(data.reader, data.loader_config, episodes=episodes, latents=cache, normalizer=data.normalizer)


def _normalization(encoder: ckpt.Checkpoint) -> dict[str, Any] | None:
    """The input statistics the encoder checkpoint was pretrained with (None for records that predate them)."""
    norm = encoder.record.get("dataset", {}).get("normalization")
    return norm if norm and norm.get("features") else None


def _parent(c: ckpt.Checkpoint, digest: str) -> dict[str, Any]:
    return {"path": str(c.path.resolve()), "kind": c.kind, "step": c.step, "encoder_digest": digest}


def _base_record(kind: str, cfg: ModelConfig, objective: Any, data: TrainingData) -> dict[str, Any]:
    return {
        "kind": kind, "model": cfg.to_dict(), "objective": objective.to_dict(), "dataset": data.describe(),
        "embodiments": data.embodiments, "task": None, "parents": {},
        "horizons": {"action_horizon": cfg.action_horizon, "wm_horizon": cfg.wm_horizon, "wm_stride": cfg.wm_stride,
                     "goal_step": cfg.goal_step, "fps": data.reader.info.get("fps")},
        "wm_stride": cfg.wm_stride,
    }


def encode_frames(encoder: Any, config: ModelConfig, data: TrainingData, episodes: Sequence[int],
                  batch_size: int = 128) -> torch.Tensor:
    """Latents ``(N_frames, d_z)`` of ``encoder`` (anything with ``encode(obs)``) on the frames of ``episodes``; 0 elsewhere."""
    latents = torch.zeros(data.reader.num_frames, config.latent_dim)
    encode = latent_encoder(encoder, config)
    idx = np.concatenate([np.arange(*data.reader.bounds[e]) for e in episodes]) if episodes else np.zeros(0, np.int64)
    with torch.no_grad():
        for start in range(0, len(idx), batch_size):
            part = idx[start:start + batch_size]
            latents[torch.from_numpy(part)] = encode(data.train.obs.observation(part))
    return latents


@torch.no_grad()
def evaluate_pro(pro: PRO, latents: torch.Tensor, data: TrainingData, episodes: Sequence[int],
                 max_windows: int = 4096) -> dict[str, Any]:
    """Held-out PRO quality on ``episodes``: risk AUROC, termination AUROC, value-progress correlation.

    ``latents`` ``(N_frames, d_z)`` are the encoder latents PRO reads (rows of other episodes are ignored).

    Termination is trained against the episode's success, so a failed episode's windows before its first
    failure event can look exactly like a successful episode's: ``termination_auroc`` over all windows
    has a ceiling below 1. ``termination_auroc_decided`` ranks the windows whose outcome is visible:
    successful episodes' against failed episodes' windows whose horizon reaches the first failure event.
    """
    if not episodes:
        return {"windows": 0}
    windows = WindowDataset(data.reader, data.loader_config, episodes=episodes,
                            latents=LatentCache(latents, Path("."), "eval"), normalizer=data.normalizer)
    pos = np.unique(np.linspace(0, len(windows) - 1, min(len(windows), max_windows)).round().astype(np.int64))
    risk, term, value, labels_r, labels_s, progress, decided = [], [], [], [], [], [], []
    horizon = int(windows.future_offsets[-1]) if len(windows.future_offsets) else 0
    first_failure = np.full(data.reader.num_episodes, np.iinfo(np.int64).max)
    for e in episodes:
        lo, hi = (int(v) for v in data.reader.bounds[e])
        events = np.nonzero(windows.failure[lo:hi].numpy() > 0)[0]
        if len(events):
            first_failure[e] = lo + events[0]
    device = pro.risk_head.weight.device
    for start in range(0, len(pos), 512):
        b = windows.__getitems__(pos[start:start + 512].tolist())
        out = pro(b["latent"].to(device), b["future.latent"].to(device))
        risk.append(out.risk.cpu())
        term.append(out.termination.cpu())
        value.append(out.value_start.cpu())
        labels_r.append(b["risk"])
        labels_s.append(b["success"])
        progress.append(b["progress"])
        decided.append(torch.from_numpy(b["index"].numpy() + horizon >= first_failure[b["episode_index"].numpy()]))
    risk_t, term_t, value_t = torch.cat(risk), torch.cat(term), torch.cat(value)
    lr, ls, prog = torch.cat(labels_r), torch.cat(labels_s), torch.cat(progress)
    known_s, known_p = torch.isfinite(ls), torch.isfinite(prog)
    visible = known_s & ((ls > 0.5) | torch.cat(decided))
    return {
        "windows": int(len(pos)),
        "risk_auroc": auroc(risk_t.numpy(), lr.numpy()),
        "risk_positive_fraction": float(lr.mean()),
        "termination_auroc": auroc(term_t[known_s].numpy(), ls[known_s].numpy()),
        "termination_auroc_decided": auroc(term_t[visible].numpy(), ls[visible].numpy()),
        "success_fraction": float(ls[known_s].mean()) if bool(known_s.any()) else None,
        "value_progress_corr": pearson(value_t[known_p].numpy(), prog[known_p].numpy()),
        "value_mae": float((value_t[known_p] - prog[known_p]).abs().mean()) if bool(known_p.any()) else None,
    }


# ---------------------------------------------------------------------- encoder
def pretrain_encoder(data: str | Path, out: str | Path, *, preset_name: str = "tiny", model_overrides: Sequence[str] = (),
                     train: TrainConfig | None = None, objective: EncoderObjectiveConfig | None = None,
                     resume: bool = False) -> dict[str, Any]:
    """Reconstruction pretraining of text + encoder on every frame of ``data``; returns the run's results."""
    train, objective = train or TrainConfig(), objective or EncoderObjectiveConfig()
    info = _setup(train)
    out = Path(out)
    try:
        require_fresh_or_resume(out, resume, info.is_main)
        cfg = _model_config(preset_name, (), model_overrides)
        td = TrainingData(data, cfg, train.val_fraction, train.seed)
        cfg = _model_config(preset_name, td.cameras, model_overrides)
        if not cfg.joint_velocity and not cfg.velocity_entries:
            cfg = dataclasses.replace(cfg, velocity_entries=velocity_entries(td.reader))
        if cfg.relative_object and not cfg.relative_entries:
            cfg = dataclasses.replace(cfg, relative_entries=relative_entries(td.reader, td.normalizer))
        td.model = cfg
        _check_widths(td, cfg)
        if objective.object_weight > 0 and not objective.object_dim:
            objective = dataclasses.replace(objective, object_dim=environment_width(td.reader))
        torch.manual_seed(train.seed)
        model = CortexModel(cfg).to(info.device)
        decoder = ObservationDecoder(cfg, objective.decoder_channels, objective.object_dim).to(info.device)
        obj = EncoderObjective(model, decoder, objective)
        groups = [ParamGroup("encoder", _named(("text.", model.text), ("encoder.", model.encoder), ("decoder.", decoder)))]

        def sample(idx: list[int], split: str) -> dict[str, Any]:
            return (td.train if split == "train" else td.val).__getitems__(idx)

        trainer = Trainer(objective=obj, groups=groups, files={"model": {"": model, "decoder.": decoder}}, config=train,
                          out=out, record=_base_record("encoder", cfg, objective, td), sample=sample,
                          train_size=len(td.train), dist=info, title="pretrain-encoder",
                          val_batches=val_indices(len(td.val) if td.val else 0, train.batch_size, train.val_batches))
        if resume:
            trainer.resume()

        def finish(t: Trainer) -> dict[str, Any]:
            with t.ema.applied():
                preview = _reconstruction_preview(model, decoder, td, out / "reconstructions.png")
                digest = encoder_digest(model)
            return {"encoder_digest": digest, "reconstruction_preview": preview}

        return trainer.run(finish)
    finally:
        shutdown(info)


@torch.no_grad()
def _reconstruction_preview(model: CortexModel, decoder: ObservationDecoder, td: TrainingData, path: Path) -> str | None:
    """A PNG of a few held-out frames (top) and their reconstructions from the latent (bottom)."""
    windows = td.val or td.train
    if len(windows) == 0:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = np.linspace(0, len(windows) - 1, min(4, len(windows))).round().astype(int).tolist()
    device = model.encoder.camera_embedding.weight.device
    obs = observation_batch(windows.__getitems__(pos), model.config).to(device)
    if not obs.images:  # the state observation mode: no pictures to show
        return None
    z, _ = model.encode(obs)
    cams = list(obs.images)
    fig, axes = plt.subplots(2 * len(cams), len(pos), figsize=(1.8 * len(pos), 1.8 * 2 * len(cams)), squeeze=False)
    for c, cam in enumerate(cams):
        recon = decoder.images(z, cam)
        for i in range(len(pos)):
            for row, img in ((2 * c, obs.images[cam][i]), (2 * c + 1, recon[i])):
                axes[row, i].imshow(img.permute(1, 2, 0).clamp(0, 1).cpu().numpy())
                axes[row, i].set_xticks([])
                axes[row, i].set_yticks([])
            axes[2 * c, 0].set_ylabel(f"{cam}", fontsize=7)
            axes[2 * c + 1, 0].set_ylabel("decoded", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


# ---------------------------------------------------------------------- PRO
def _encoder_model(encoder: str | Path, data: TrainingData | None = None) -> tuple[CortexModel, ckpt.Checkpoint, str]:
    c = ckpt.Checkpoint.open(encoder, ("encoder", "pro", "finetune"))
    cfg = record_model_config(c)
    model = CortexModel(cfg)
    state = model_state(c)
    keep = {k: v for k, v in state.items() if k.startswith(("text.", "encoder."))}
    missing = [k for k in model.state_dict() if k.startswith(("text.", "encoder.")) and k not in keep]
    if missing:
        raise CheckpointMismatchError(f"encoder checkpoint {c.path} lacks {missing[:3]}; it was made by another model")
    model.load_state_dict(keep, strict=False)
    return model, c, encoder_digest(model)


def pretrain_pro(data: str | Path, encoder: str | Path, out: str | Path, *, train: TrainConfig | None = None,
                 objective: PROObjectiveConfig | None = None, resume: bool = False) -> dict[str, Any]:
    """PRO's value, risk and termination heads on frozen-encoder latents of ``data``; reports held-out AUROC."""
    train, objective = train or TrainConfig(), objective or PROObjectiveConfig()
    info = _setup(train)
    out = Path(out)
    try:
        require_fresh_or_resume(out, resume, info.is_main)
        model, enc, digest = _encoder_model(encoder)
        cfg = model.config
        td = TrainingData(data, cfg, train.val_fraction, train.seed, normalization=_normalization(enc))
        _check_widths(td, cfg)
        model.to(info.device)
        frozen = FrozenEncoder(model)
        cache = _latent_cache(td, frozen, digest, info)
        windows = {"train": _latent_windows(td, cache, "train"), "val": _latent_windows(td, cache, "val")}
        torch.manual_seed(train.seed)
        assert model.pro is not None
        model.pro.unfreeze()
        obj = PROObjective(model.pro, objective)

        def sample(idx: list[int], split: str) -> dict[str, Any]:
            return windows[split].__getitems__(idx)

        record = _base_record("pro", cfg, objective, td)
        record["parents"] = {"encoder": _parent(enc, digest)}
        record["encoder_digest"] = digest
        trainer = Trainer(objective=obj, groups=[ParamGroup("pro", _named(("pro.", model.pro)))],
                          files={"model": {"": model}}, config=train, out=out, record=record, sample=sample,
                          train_size=len(windows["train"]), dist=info, title="pretrain-pro",
                          val_batches=val_indices(len(windows["val"]) if windows["val"] else 0, train.batch_size,
                                                  train.val_batches))
        if resume:
            trainer.resume()

        def finish(t: Trainer) -> dict[str, Any]:
            with t.ema.applied():
                model.pro.eval()
                held = evaluate_pro(model.pro, cache.latents, td, td.val_episodes)
                seen = evaluate_pro(model.pro, cache.latents, td, td.train_episodes)
            return {"pro_heldout": held, "pro_train": seen}

        results = trainer.run(finish)
        model.pro.freeze()
        return results
    finally:
        shutdown(info)


# ---------------------------------------------------------------------- finetune
def finetune(data: str | Path, task: str, out: str | Path, *, encoder: str | Path | None, pro: str | Path | None = None,
             preset_name: str | None = None, embodiment: str | None = None, train: TrainConfig | None = None,
             objective: FinetuneConfig | None = None, resume: bool = False) -> dict[str, Any]:
    """World model + action head (+ context) with knowledge insulation and a frozen PRO (or the reactive ablation).

    The steps: check the parent checkpoints (:func:`_finetune_config`), read the task's subtasks and
    ``eps`` against the data (:func:`_task_eps`), build the model from the encoder and the frozen PRO
    (:func:`_finetune_model`), then train stage 1 on cached anchor latents and stage 2 on images
    (:func:`_finetune_sampler`), and measure encoder drift and PRO on the finetuned encoder at the end
    (:func:`_finetune_report`).
    """
    from cortex_sdk import registry

    train, objective = train or TrainConfig(), objective or FinetuneConfig()
    info = _setup(train)
    out = Path(out)
    try:
        require_fresh_or_resume(out, resume, info.is_main)
        model_enc, enc, digest, cfg = _finetune_config(encoder, pro, preset_name, embodiment, objective)
        task_plugin = registry.load_task(task)
        td = TrainingData(data, cfg, train.val_fraction, train.seed, embodiment=embodiment,
                          normalization=_normalization(enc))
        _check_widths(td, cfg)
        unsupported = [e for e in td.embodiments if not registry.supports(task_plugin, e)]
        if unsupported:
            raise ConfigError(f"task {task!r} does not support embodiments {unsupported} found in {td.root} "
                              f"(it supports {list(task_plugin.embodiments)}); pass --embodiment")
        thresholds = task_plugin.thresholds
        eps = _task_eps(task_plugin, td)

        torch.manual_seed(train.seed)
        model, parents = _finetune_model(cfg, model_enc, enc, digest, pro)
        model.to(info.device)
        model.set_stage(1)
        anchor = FrozenEncoder(model)
        cache = _latent_cache(td, anchor, digest, info)
        actions = td.action_normalizer(objective.min_action_scale)
        noise = torch.Generator(device=info.device)
        obj = FinetuneObjective(model, objective, eps.to(info.device), thresholds.risk_weight,
                                thresholds.completion_weight, noise)
        backbone = ParamGroup("backbone", _named(("text.", model.text), ("encoder.", model.encoder)),
                              lr_scale=objective.encoder_lr_scale)
        heads = ParamGroup("heads", _named(("context.", model.context), ("world_model.", model.world_model),
                                           ("policy.", model.policy)))

        def before_step(step: int) -> bool:
            stage = objective.stage_at(step, train.steps)
            if stage != obj.stage:
                obj.set_stage(stage)
                return True
            return False

        record = _base_record("finetune", cfg, objective, td)
        record.update(task=task, parents=parents, actions=actions.to_dict(), encoder_digest=digest,
                      thresholds=thresholds.to_dict())
        files = {"model": {"": model}, "anchor": {"": anchor}}
        n_val = len(td.val) if td.val else 0
        trainer = Trainer(objective=obj, groups=[backbone, heads], files=files, config=train, out=out, record=record,
                          sample=_finetune_sampler(obj, td, cache, actions), train_size=len(td.train), dist=info,
                          generators={"noise": noise}, before_step=before_step,
                          title="finetune" + (" (reactive)" if cfg.reactive else ""),
                          val_batches=val_indices(n_val, train.batch_size, train.val_batches))
        if resume:
            trainer.resume()
        return trainer.run(lambda t: _finetune_report(t, model, anchor, td, cache))
    finally:
        shutdown(info)


def _finetune_config(encoder: str | Path | None, pro: str | Path | None, preset_name: str | None,
                     embodiment: str | None, objective: FinetuneConfig
                     ) -> tuple[CortexModel, ckpt.Checkpoint, str, ModelConfig]:
    """The encoder model, its checkpoint and digest, and the finetune model config derived from it.

    The parents must be given (stage 1 keeps the encoder frozen; PRO scores the futures unless the
    run is the reactive ablation) and must fit what the run asks for (preset, embodiment adapters).
    """
    if encoder is None:
        raise CheckpointError("finetune needs --encoder: a checkpoint from `cortex pretrain-encoder` "
                              "(stage 1 keeps that encoder frozen)")
    if pro is None and not objective.reactive:
        raise CheckpointError("finetune needs --pro: a checkpoint from `cortex pretrain-pro` "
                              "(or pass --reactive for the ablation without world model and PRO)")
    model_enc, enc, digest = _encoder_model(encoder)
    enc_cfg = model_enc.config
    if preset_name is not None and preset_name != enc_cfg.preset:
        raise CheckpointMismatchError(f"encoder checkpoint {enc.path} differs in model.preset: it has "
                                      f"{enc_cfg.preset!r}, this run asks for {preset_name!r}; pass --preset "
                                      f"{enc_cfg.preset} or pretrain an encoder with --preset {preset_name}")
    if embodiment is not None and embodiment not in enc_cfg.embodiments:
        raise CheckpointMismatchError(f"encoder checkpoint {enc.path} differs in embodiments: it has adapters for "
                                      f"{sorted(enc_cfg.embodiments)}, this run asks for {embodiment!r}; "
                                      "pretrain an encoder whose model.embodiments include it")
    # A new action head: the current parameterization, whatever the encoder checkpoint's record says.
    cfg = dataclasses.replace(enc_cfg, reactive=objective.reactive, goal_dropout=0.0 if objective.reactive else objective.goal_dropout,
                              action_parameterization=ModelConfig.action_parameterization)
    return model_enc, enc, digest, cfg


def _task_eps(task_plugin: Any, td: TrainingData) -> torch.Tensor:
    """The advantage threshold ``eps(s)`` of each subtask, in the task's order, which the data's labels must follow."""
    names = [s.name for s in task_plugin.subtasks]
    labels = td.reader.features.get("subtask_index", {}).get("info", {}).get("labels")
    if labels is not None and list(labels) != names:
        raise DatasetError(f"dataset {td.root} labels subtasks {list(labels)} but task {task_plugin.name!r} has "
                           f"{names}; finetune on data collected for this task")
    return torch.tensor([task_plugin.thresholds.eps[n] for n in names], dtype=torch.float32)


def _finetune_model(cfg: ModelConfig, model_enc: CortexModel, enc: ckpt.Checkpoint, digest: str,
                    pro: str | Path | None) -> tuple[CortexModel, dict[str, Any]]:
    """A fresh model holding the pretrained text + encoder and (unless reactive) the frozen PRO; its parents.

    PRO must have been pretrained on latents of this very encoder (its digest), or it would score
    latents it never saw.
    """
    model = CortexModel(cfg)
    model.load_state_dict({k: v for k, v in model_enc.state_dict().items() if k.startswith(("text.", "encoder."))},
                          strict=False)
    parents = {"encoder": _parent(enc, digest)}
    if not cfg.reactive:
        pc = ckpt.Checkpoint.open(pro, "pro")
        ckpt.check_model(pc.record, cfg.to_dict(), ("preset", "embodiments") + PRO_FIELDS, "PRO", pc.path)
        if pc.record.get("encoder_digest") != digest:
            raise CheckpointMismatchError(
                f"PRO checkpoint {pc.path} was pretrained on encoder {pc.record.get('encoder_digest')} "
                f"({pc.record.get('parents', {}).get('encoder', {}).get('path')}), but --encoder {enc.path} is "
                f"encoder {digest}; the encoder differs: pretrain PRO with --encoder {enc.path}")
        pro_state = {k: v for k, v in model_state(pc).items() if k.startswith("pro.")}
        model.load_state_dict(pro_state, strict=False)
        parents["pro"] = _parent(pc, digest)
    return model, parents


def _finetune_sampler(obj: FinetuneObjective, td: TrainingData, cache: LatentCache, actions: ActionNormalizer):
    """``sample(indices, split)`` for the trainer: latent windows in stage 1, image windows in stage 2.

    Stage 1 reads the cached latents of the frozen anchor encoder (no image is encoded); stage 2 encodes
    images with the encoder being trained, and the anchor latents of the frame and of its future stay the
    world model's targets and PRO's inputs either way.
    """
    lat_windows = {"train": _latent_windows(td, cache, "train"), "val": _latent_windows(td, cache, "val")}
    img_windows = {"train": td.train, "val": td.val}

    def sample(idx: list[int], split: str) -> dict[str, Any]:
        if obj.stage == 1:
            b = lat_windows[split].__getitems__(idx)
            b["anchor.latent"], b["anchor.future"] = b.pop("latent"), b.pop("future.latent")
        else:
            b = img_windows[split].__getitems__(idx)
            b["anchor.latent"] = cache.latents[b["index"]]
            b["anchor.future"] = cache.latents[td.future_index(b["index"])]
        b["actions"] = actions.normalize(td.relative_actions(b["index"]))
        return b

    return sample


def _finetune_report(t: Trainer, model: CortexModel, anchor: FrozenEncoder, td: TrainingData,
                     cache: LatentCache) -> dict[str, Any]:
    """Encoder drift from the anchor (weights and latents) and PRO on anchor vs finetuned latents (held out)."""
    results: dict[str, Any] = {}
    enc_change = max(float((p.detach() - q).abs().max())
                     for p, q in zip(model.encoder.parameters(), anchor.encoder.parameters()))
    results["encoder_max_change"] = enc_change
    episodes = td.val_episodes or td.train_episodes
    with t.ema.applied():
        online = encode_frames(model, model.config, td, episodes)
    idx = torch.from_numpy(np.concatenate([np.arange(*td.reader.bounds[e]) for e in episodes]))
    z_ft, z_an = online[idx], cache.latents[idx]
    results["latents"] = {
        "online_std": float(z_ft.std(0).mean()), "anchor_std": float(z_an.std(0).mean()),
        "drift_mse": float((z_ft - z_an).square().mean()),
    }
    if model.pro is not None:
        results["pro_heldout_anchor_encoder"] = evaluate_pro(model.pro, cache.latents, td, episodes)
        results["pro_heldout_finetuned_encoder"] = evaluate_pro(model.pro, online, td, episodes)
    return results
