"""Training an :class:`~cortex_sdk.models.estimator.ObjectStateEstimator` on a state-mode dataset.

    cortex pretrain-estimator --data RUN/data [--data ROLLOUTS] --out RUN/estimator [--steps 6000]

The dataset must record the estimator's camera and ``observation.environment_state`` (what
``cortex collect --obs state`` and ``cortex train --obs state`` write); several datasets train as one, e.g.
the expert's demonstrations and a policy's own rollouts (``cortex collect --policy``), which show the
estimator the states that policy visits. Every frame is a sample:
estimation is not imitation, so failure episodes teach it too. Episodes split into training and
validation as the other stages split them (``split_episodes``). The checkpoint keeps the final
weights (the cosine schedule ends at a learning rate of zero) and records their validation error
(``record.json: results.validation``), split into the held object and the others by how far the
gripper is from them, the validation curve (``results.validation_curve``) and the camera check
(:func:`camera_check`). It does not resume: a cut run trains again (minutes).

Why the final weights, not the best on validation: on runs/r27's data the seed-0 run scored best on its
validation split at step 1000 (0.93 cm near the item, final weights 1.07) and that snapshot did not read
the camera: with the camera frames shuffled its error rose only to 1.31 cm. On 120 rollouts that no
estimator trained on (runs/r25/rollouts) it was 1.12 cm off, its final weights 0.58 (3.74 shuffled), and
from the camera the policy it was attached to succeeded in 4 of 100 trials. A validation split of about
fifty episodes is too small to pick among the snapshots of one run.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cortex_sdk.config import Config, require
from cortex_sdk.control.rotations import rot6d_to_matrix
from cortex_sdk.data import format as fmt
from cortex_sdk.data.loaders import split_episodes
from cortex_sdk.data.reader import open_dataset
from cortex_sdk.errors import CheckpointError, DatasetError
from cortex_sdk.models.estimator import (POSE_WIDTH, EstimatorConfig, ObjectStateEstimator, half_turned, resize_frames,
                                         symmetric_pose_loss)
from cortex_sdk.training import checkpoint as ckpt
from cortex_sdk.training.data import dataset_fingerprint
from cortex_sdk.training.loop import fused_adam
from cortex_sdk.training.objectives import random_shift

KIND = "estimator"


def regression_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The regression loss, elementwise: smooth L1 with a small knee (normalised units)."""
    return F.smooth_l1_loss(pred, target, beta=0.05, reduction="none")
DISTANCE_BINS_CM = (0.0, 5.0, 15.0, float("inf"))
"""Gripper-object xy distance bins of the validation report (objects not held): at the grasp, near, far."""
GRASP_KEY = "telemetry.grasp"


@dataclasses.dataclass
class EstimatorTrainConfig(Config):
    """How an estimator trains (defaults: what the pick_place measurements used)."""

    steps: int = 6000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    shift_pixels: int = 2
    """Random-shift augmentation in pixels of the estimator's image size."""
    val_fraction: float = 0.15
    val_every: int = 500
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "val_every"):
            require(getattr(self, name) >= 1, f"estimator_train.{name} = {getattr(self, name)} must be >= 1")
        require(0.0 < self.val_fraction < 1.0, f"estimator_train.val_fraction = {self.val_fraction} must be in (0, 1)")
        require(self.lr > 0 and self.shift_pixels >= 0, "estimator_train.lr must be > 0 and shift_pixels >= 0")


def end_effector_columns(state_names: list[str]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Columns of the first arm's end-effector position and 6D rotation in ``observation.state``."""
    for name in state_names:
        if name.endswith(".ee.x"):
            prefix = name[:-1]
            try:
                return (tuple(state_names.index(prefix + a) for a in "xyz"),
                        tuple(state_names.index(prefix + r) for r in ("r11", "r21", "r31", "r12", "r22", "r32")))
            except ValueError:
                break
    raise DatasetError("observation.state has no end-effector pose columns ('<arm>.ee.x' ... '<arm>.ee.r32'); "
                       "record it with `cortex collect` (the simulation writes them)")


@dataclasses.dataclass
class EstimatorData:
    """One camera's frames at the estimator's size, the raw state and environment state, per-frame episode."""

    images: torch.Tensor
    state: torch.Tensor
    environment_state: torch.Tensor
    episode: np.ndarray
    grasp: torch.Tensor | None
    """Per frame, whether the gripper holds an object (``telemetry.grasp``; None when not recorded)."""
    config: EstimatorConfig
    fingerprint: str
    roots: tuple[str, ...]
    """The datasets' directories, resolved, in order."""

    @classmethod
    def load(cls, root: str | Path | Sequence[str | Path], config: EstimatorConfig) -> "EstimatorData":
        """One dataset, or several recorded alike (e.g. expert demonstrations and a policy's rollouts,
        ``cortex collect --policy``), concatenated with their episodes numbered on."""
        roots = [root] if isinstance(root, (str, Path)) else list(root)
        if not roots:
            raise DatasetError("no dataset given; pass --data with a --obs state dataset")
        parts = [cls._load_one(r, config) for r in roots]
        first = parts[0]
        for other in parts[1:]:
            if (other.config.camera, other.config.state_dim, other.config.objects, other.config.ee_position) != (
                    first.config.camera, first.config.state_dim, first.config.objects, first.config.ee_position):
                raise DatasetError(f"dataset {other.roots[0]} does not record what {first.roots[0]} records (camera, state "
                                   "and objects differ); train on datasets of the same task and embodiment")
        if len(parts) == 1:
            return first
        offsets = np.cumsum([0] + [int(p.episode.max()) + 1 for p in parts[:-1]])
        grasp = None if any(p.grasp is None for p in parts) else torch.cat([p.grasp for p in parts])
        return cls(torch.cat([p.images for p in parts]), torch.cat([p.state for p in parts]),
                   torch.cat([p.environment_state for p in parts]),
                   np.concatenate([p.episode + o for p, o in zip(parts, offsets)]), grasp, first.config,
                   "+".join(p.fingerprint for p in parts), tuple(r for p in parts for r in p.roots))

    @classmethod
    def _load_one(cls, root: str | Path, config: EstimatorConfig) -> "EstimatorData":
        reader = open_dataset(root)
        cameras = [k.removeprefix("observation.images.") for k in reader.camera_keys]
        if not cameras:
            raise DatasetError(f"dataset {root} records no camera; collect it with cameras (cortex collect does)")
        camera = config.camera or next((c for c in cameras if "wrist" in c), cameras[0])
        key = f"observation.images.{camera}"
        if key not in reader.features:
            raise DatasetError(f"dataset {root} records no camera {camera!r} (it has {sorted(cameras)}); "
                               "pass --camera with one of them")
        if fmt.ENV_STATE_KEY not in reader.features:
            raise DatasetError(f"dataset {root} records no {fmt.ENV_STATE_KEY}; collect it with `--obs state`")
        names = list(reader.features[fmt.STATE_KEY].get("names") or [])
        position, rotation = end_effector_columns(names)
        env = torch.from_numpy(reader.column(fmt.ENV_STATE_KEY)).float()
        if env.shape[1] % POSE_WIDTH:
            raise DatasetError(f"{fmt.ENV_STATE_KEY} has {env.shape[1]} values, not {POSE_WIDTH} per object")
        frames = [resize_frames(torch.from_numpy(reader.episode_frames(key, e)).permute(0, 3, 1, 2), config.image_size)
                  for e in range(reader.num_episodes)]
        state = torch.from_numpy(reader.column(fmt.STATE_KEY)).float()
        config = dataclasses.replace(config, camera=camera, state_dim=state.shape[1], objects=env.shape[1] // POSE_WIDTH,
                                     ee_position=position, ee_rotation=rotation)
        grasp = (torch.from_numpy(reader.column(GRASP_KEY).reshape(-1) > 0.5) if GRASP_KEY in reader.features
                 else None)
        return cls(torch.cat(frames), state, env, reader.column("episode_index").reshape(-1).astype(np.int64),
                   grasp, config, dataset_fingerprint(reader), (str(Path(root).resolve()),))


def rotation_error_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (degrees) between 6D rotations ``a`` and ``b``: ``arccos((tr(R_a^T R_b) - 1) / 2)``."""
    relative = rot6d_to_matrix(a).transpose(-1, -2) @ rot6d_to_matrix(b)
    return torch.rad2deg(torch.arccos(((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))


def gripper_distance_bins(distance_cm: torch.Tensor, held: torch.Tensor) -> dict[str, torch.Tensor]:
    """The report's split, as masks over ``distance_cm`` (gripper-object xy): ``held``, then the objects not
    held by :data:`DISTANCE_BINS_CM` (``"0-5"``, ``"5-15"``, ``"15-inf"``); empty bins left out."""
    bins = {"held": held}
    for low, high in zip(DISTANCE_BINS_CM[:-1], DISTANCE_BINS_CM[1:]):
        bins[f"{low:g}-{high:g}"] = ~held & (distance_cm >= low) & (distance_cm < high)
    return {name: mask for name, mask in bins.items() if mask.any()}


def validation_report(net: ObjectStateEstimator, data: EstimatorData, rows: np.ndarray) -> dict[str, Any]:
    """Object-xy RMS error (cm) and mean rotation error (degrees) over ``rows``: overall, for the object in
    the gripper (``held``: the nearest object while ``telemetry.grasp`` is set) and for the rest by their
    xy distance from the gripper (what a grasp needs is the nearest bin)."""
    net.eval()
    with torch.no_grad():
        pred = torch.cat([net(data.images[rows[i:i + 512]], data.state[rows[i:i + 512]])
                          for i in range(0, len(rows), 512)])
    net.train()
    n = len(rows)
    pred, truth = pred.reshape(n, -1, POSE_WIDTH), data.environment_state[rows].reshape(n, -1, POSE_WIDTH)
    error = (pred - truth)[..., :2].norm(dim=-1) * 100
    degrees = rotation_error_deg(pred[..., 3:], truth[..., 3:])
    if net.config.half_turn_symmetric:  # the half-turned twin is the same pose
        degrees = torch.minimum(degrees, rotation_error_deg(pred[..., 3:], -truth[..., 3:]))
    ee = net.end_effector(data.state[rows])[0]
    distance = (truth[..., :3] - ee[:, None])[..., :2].norm(dim=-1) * 100
    held = torch.zeros_like(distance, dtype=torch.bool)
    if data.grasp is not None:
        nearest = distance.argmin(1)
        held[torch.arange(n), nearest] = data.grasp[rows]

    def summary(mask: torch.Tensor) -> dict[str, Any]:
        return {"samples": int(mask.sum()), "object_xy_rms_cm": round(float(error[mask].pow(2).mean().sqrt()), 3),
                "rotation_mean_deg": round(float(degrees[mask].mean()), 2)}

    everything = torch.ones_like(held)
    report = {k: v for k, v in summary(everything).items() if k != "samples"}
    report["by_gripper_distance_cm"] = {name: summary(mask) for name, mask in gripper_distance_bins(distance, held).items()}
    return report


def near_error(report: dict[str, Any]) -> float:
    """The error that decides a grasp: the xy error of objects not held within 5 cm of the gripper, else the
    overall error. The overall error is dominated by the few failure episodes that throw the item out of view
    (on runs/r13's data 2.7 cm overall, 0.34 cm on its clean episodes)."""
    near = report["by_gripper_distance_cm"].get("0-5")
    return float(near["object_xy_rms_cm"] if near else report["object_xy_rms_cm"])


CAMERA_RATIO_MIN = 2.0
""":func:`camera_check` passes when shuffling the camera frames multiplies the near-item error at least this
much. Measured on runs/r27's data (near-item cm on its own validation split, true / shuffled): estimators that
read the camera 0.43 / 2.46 (5.8x); the snapshot that did not 0.93 / 1.31 (1.4x)."""


def camera_check(net: ObjectStateEstimator, data: EstimatorData, rows: np.ndarray, seed: int = 0) -> dict[str, Any]:
    """Does ``net`` read its camera? Its :func:`near_error` on ``rows``, and again with the camera frames
    permuted among those rows (each frame's robot state and truth kept). A net that predicts the item from the
    arm's state alone (near the item the expert's hand is over it) loses little when its frames are
    shuffled, and in closed loop its estimate follows the hand, so nothing corrects the hand's error.
    ``reads_camera``: the ratio is at least :data:`CAMERA_RATIO_MIN`."""
    rows_t = torch.from_numpy(rows)
    subset = dataclasses.replace(data, images=data.images[rows_t], state=data.state[rows_t],
                                 environment_state=data.environment_state[rows_t], episode=data.episode[rows],
                                 grasp=None if data.grasp is None else data.grasp[rows_t])
    every = np.arange(len(rows))
    true = near_error(validation_report(net, subset, every))
    order = torch.randperm(len(rows), generator=torch.Generator().manual_seed(seed))
    moved = near_error(validation_report(net, dataclasses.replace(subset, images=subset.images[order]), every))
    ratio = moved / max(true, 1e-6)
    return {"near_cm": round(true, 3), "near_images_shuffled_cm": round(moved, 3), "ratio": round(ratio, 2),
            "reads_camera": bool(ratio >= CAMERA_RATIO_MIN)}


def camera_warning(results: dict[str, Any], where: str) -> str | None:
    """The line to print when the estimator at ``where`` failed its :func:`camera_check` (its record's
    ``results``); None when it passed or was not checked (trained before the check existed)."""
    check = results.get("camera_check")
    if not check or check["reads_camera"]:
        return None
    return (f"warning: the estimator {where} hardly reads its camera: near-item error {check['near_cm']} cm, "
            f"{check['near_images_shuffled_cm']} cm with its camera frames shuffled (x{check['ratio']}, under "
            f"x{CAMERA_RATIO_MIN}); in closed loop its estimate follows the hand. Retrain it with more data or "
            "another seed (cortex pretrain-estimator --train seed=1) and attach it (cortex attach-estimator)")


def train_estimator(data: str | Path | Sequence[str | Path], out: str | Path, config: EstimatorConfig | None = None,
                    train: EstimatorTrainConfig | None = None,
                    log: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Train an estimator on ``data`` (one dataset or several, :meth:`EstimatorData.load`) and save it to
    ``out``; returns the checkpoint record."""
    train = train or EstimatorTrainConfig()
    torch.manual_seed(train.seed)
    rng = np.random.default_rng(train.seed)
    d = EstimatorData.load(data, config or EstimatorConfig())
    episodes = int(d.episode.max()) + 1
    train_eps, val_eps = split_episodes(episodes, train.val_fraction, train.seed)
    train_rows = np.flatnonzero(np.isin(d.episode, train_eps))
    val_rows = np.flatnonzero(np.isin(d.episode, val_eps))
    val_rows = val_rows[:: max(1, len(val_rows) // 3000)]
    net = ObjectStateEstimator(d.config)
    target = net.to_gripper(d.environment_state, d.state)
    fit = torch.from_numpy(train_rows)
    net.state_shift.copy_(d.state[fit].mean(0))
    net.state_scale.copy_(d.state[fit].std(0) + 1e-3)
    net.target_shift.copy_(target[fit].mean(0))
    net.target_scale.copy_(target[fit].std(0) + 1e-4)
    twin = (half_turned(target) - net.target_shift) / net.target_scale  # the same pose, half turned
    target = (target - net.target_shift) / net.target_scale
    opt = torch.optim.AdamW(net.parameters(), lr=train.lr, weight_decay=train.weight_decay,
                            fused=fused_adam(net.parameters()))
    warmup = max(1, train.steps // 20)  # 5 % linear warm-up, then a cosine decay to zero
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: min((i + 1) / warmup, 0.5 * (1 + math.cos(
        math.pi * min(1.0, max(0, i + 1 - warmup) / max(1, train.steps - warmup))))))
    curve: list[dict[str, float]] = []
    start = time.perf_counter()
    for step in range(1, train.steps + 1):
        rows = torch.from_numpy(rng.choice(train_rows, train.batch_size))
        images = d.images[rows]
        if train.shift_pixels:
            images = random_shift(images.float(), train.shift_pixels).to(torch.uint8)
        pred = net.normalised(images, d.state[rows])
        if d.config.half_turn_symmetric:
            loss = symmetric_pose_loss(pred, target[rows], twin[rows], regression_loss)
        else:
            loss = regression_loss(pred, target[rows]).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        schedule.step()
        if step % train.val_every == 0 or step == train.steps:
            report = validation_report(net, d, val_rows)
            entry = {"step": step, "seconds": round(time.perf_counter() - start, 1), "loss": round(loss.item(), 5),
                     **report}
            if log is not None:
                log(entry)
            curve.append({"step": step, "near_cm": near_error(report), "object_xy_rms_cm": report["object_xy_rms_cm"]})
    camera = camera_check(net, d, val_rows, train.seed)
    mean_xy = d.environment_state[train_rows].reshape(len(train_rows), -1, POSE_WIDTH)[..., :2].mean(0)
    mean_error = (d.environment_state[val_rows].reshape(len(val_rows), -1, POSE_WIDTH)[..., :2] - mean_xy).norm(dim=-1)
    record = {"kind": KIND, "estimator": d.config.to_dict(), "train": train.to_dict(),
              "dataset": {"root": d.roots[0], "roots": list(d.roots), "fingerprint": d.fingerprint, "episodes": episodes,
                          "frames": int(len(d.episode)), "train_episodes": train_eps, "val_episodes": val_eps,
                          "cameras": [d.config.camera]},
              "results": {"validation": {**report, "step": train.steps}, "validation_curve": curve,
                          "camera_check": camera,
                          "mean_predictor_xy_rms_cm": round(float(mean_error.pow(2).mean().sqrt()) * 100, 3)},
              "state": {"step": train.steps},
              "seconds": round(time.perf_counter() - start, 1)}
    ckpt.save(out, {"estimator": net.state_dict()}, record)
    return record


def load_estimator(path: str | Path) -> ObjectStateEstimator:
    """An estimator checkpoint's module (eval mode); anything else at ``path`` is refused by name."""
    c = ckpt.Checkpoint.open(path, KIND)
    try:
        config = EstimatorConfig.from_dict(c.record["estimator"])
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{c.path}/{ckpt.RECORD} has no estimator settings ({exc}); retrain it with "
                              "`cortex pretrain-estimator`") from None
    net = ObjectStateEstimator(config)
    missing, unexpected = net.load_state_dict(c.tensors("estimator"), strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{c.path}/estimator.safetensors does not fit its own settings: missing "
                              f"{sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
    return net.eval()


ATTACHED = "estimator"
"""Folder inside a policy checkpoint that holds the estimator it deploys with (an estimator checkpoint of its
own). A ``state``-mode policy with one plans from the camera wherever the checkpoint is copied
(:func:`~cortex_sdk.runtime.policy.resolve_estimator`)."""


def attached_estimator(policy: str | Path) -> Path | None:
    """The estimator attached to the policy checkpoint at ``policy`` (None: none is)."""
    path = Path(policy) / ATTACHED
    return path if (path / ckpt.RECORD).is_file() else None


def attach_estimator(policy: str | Path, estimator: str | Path) -> Path:
    """Copy the estimator checkpoint ``estimator`` into ``policy/estimator`` and return that path.

    Refused (:class:`~cortex_sdk.errors.ModelError`, nothing changed) unless the estimator loads and predicts
    the object state the policy was trained on. An estimator already attached is replaced only once the new
    copy is complete, so a crash leaves one of the two, never a mix."""
    import os
    import shutil

    from cortex_sdk.runtime.policy import check_policy_checkpoint

    check_policy_checkpoint(policy, estimator=estimator)
    source = ckpt.Checkpoint.open(estimator, KIND)
    target = Path(policy) / ATTACHED
    staging, old = target.with_name(f".{ATTACHED}.incoming"), target.with_name(f".{ATTACHED}.old")
    for leftover in (staging, old):
        shutil.rmtree(leftover, ignore_errors=True)
    staging.mkdir()
    for name in (*source.record["files"], ckpt.RECORD):
        shutil.copy2(source._file(name), staging / name)
    if target.exists():
        os.replace(target, old)
    os.replace(staging, target)
    shutil.rmtree(old, ignore_errors=True)
    return target
