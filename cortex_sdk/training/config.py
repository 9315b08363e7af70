"""Typed configurations of training runs (saved in every checkpoint's ``record.json``).

:class:`TrainConfig` holds what every run shares (the optimisation loop);
:class:`EncoderObjectiveConfig`, :class:`PROObjectiveConfig` and
:class:`FinetuneConfig` hold what each verb adds. Horizons and stride come
from the :class:`~cortex_sdk.models.ModelConfig` (the trained maxima) and
never from planner settings: k, H_wm and H_act at inference change nothing
here.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from cortex_sdk.config import Config, require

FLAG = "flag"
"""Field metadata key: the help text of a field the ``cortex`` training verbs expose as ``--name``
(the command line reads the flags, their defaults and their help from the fields, never a copy)."""


def _flag(default: object, help: str) -> object:
    return dataclasses.field(default=default, metadata={FLAG: help})


@dataclasses.dataclass
class TrainConfig(Config):
    """The optimisation loop: AdamW, warm-up + cosine, clipping, EMA, checkpoints, logging.

    Learning rate at step ``n`` (0-based, ``W`` warm-up steps, ``N`` total)::

        lr(n) = lr * (n + 1) / W                                       n < W
        lr(n) = lr * (m + (1 - m) * (1 + cos(pi * (n - W) / (N - W))) / 2)   otherwise

    with ``m = min_lr_ratio``. It is a pure function of the step, so resuming
    restores the schedule exactly by restoring the step. EMA weights follow
    ``e <- d_n e + (1 - d_n) w`` with ``d_n = min(ema_decay, (1 + n) / (10 + n))``
    (the usual warm-up, so short runs still get a useful average).
    """

    steps: int = _flag(1000, "optimiser steps")
    batch_size: int = _flag(32, "samples per step over all processes")
    """Samples per optimiser step summed over all processes (each of P processes takes batch_size / P)."""
    lr: float = _flag(3e-4, "peak learning rate")
    weight_decay: float = 0.01
    """AdamW decoupled weight decay, applied to matrices only (not to biases, norms or embeddings)."""
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int = 50
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    """Global gradient-norm clip (0 disables)."""
    ema_decay: float = 0.9995
    """0 disables the EMA (the EMA file then equals the live weights). The warm-up caps ``d_n`` below
    0.995 until step 1790 and below 0.9991 at step 10 000, so this matters only for long runs. Why so
    long a window: in behaviour cloning the rollouts of consecutive iterates differ far more than their
    losses do (SGD noise amplified by the closed loop; Block et al. 2024, "Butterfly effects of SGD
    noise"), and averaging the iterates damps it. Measured on pick_place/single_ur (session 26,
    docs/results/pick_place.md): the recipe's Cortex head, the same raw weights with 0.9995 in place of
    0.995, succeeded in 183 against 177 of 200 paired diagnosis trials from the camera, with 393 against
    541 interventions."""
    seed: int = _flag(0, "seed of initialisation, episode split, batch order and noise")
    save_every: int = _flag(100, "steps between checkpoints")
    """Steps between checkpoints (a SIGKILL loses at most this many); the last step is always saved."""
    keep_every: int = _flag(0, "steps between snapshots kept for checkpoint selection (0: none)")
    """Every this many steps a copy of the weights (no optimiser state) is kept under
    ``OUT/snapshots/step_NNNNNNN``: the candidates of :mod:`cortex_sdk.training.selection`."""
    val_every: int = _flag(100, "steps between validations")
    val_batches: int = 4
    """Validation batches (fixed order, fixed noise) per evaluation; 0 skips validation."""
    log_every: int = 10
    val_fraction: float = 0.1
    """Episodes held out for validation (seeded split by episode)."""
    device: str = _flag("auto", "auto, cpu, cuda or cuda:N")
    """"auto" (CUDA when available, else CPU), "cpu", "cuda" or "cuda:N"."""
    autocast: bool = True
    """bfloat16 autocast on CUDA (never on CPU)."""
    progress: bool = True
    """A tqdm progress bar with loss and throughput on rank 0."""
    threads: int = 0
    """torch intra-op threads per process (0: on CPU, the cores shared out over the processes, at least 1; on CUDA
    torch's default). Two trainings side by side each want ``threads = cores // 2``: oversubscribed cores
    run several times slower."""

    def __post_init__(self) -> None:
        self.betas = tuple(float(b) for b in self.betas)
        for name in ("steps", "batch_size", "save_every", "val_every", "log_every"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1, f"train.{name} = {value!r} must be an integer >= 1")
        for name in ("warmup_steps", "val_batches", "threads", "keep_every"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 0, f"train.{name} = {value!r} must be an integer >= 0")
        require(math.isfinite(self.lr) and self.lr > 0, f"train.lr = {self.lr} must be a finite number > 0")
        require(math.isfinite(self.weight_decay) and self.weight_decay >= 0,
                f"train.weight_decay = {self.weight_decay} must be a finite number >= 0")
        require(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas), f"train.betas = {self.betas} must be two numbers in [0, 1)")
        require(0 <= self.min_lr_ratio <= 1, f"train.min_lr_ratio = {self.min_lr_ratio} must be in [0, 1]")
        require(math.isfinite(self.grad_clip) and self.grad_clip >= 0,
                f"train.grad_clip = {self.grad_clip} must be a finite number >= 0 (0 disables clipping)")
        require(0 <= self.ema_decay < 1, f"train.ema_decay = {self.ema_decay} must be in [0, 1)")
        require(0 <= self.val_fraction < 1, f"train.val_fraction = {self.val_fraction} must be in [0, 1)")
        require(self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
                f"train.device = {self.device!r} must be 'auto', 'cpu' or 'cuda[:N]'")


@dataclasses.dataclass
class EncoderObjectiveConfig(Config):
    """Weights of the encoder-pretraining reconstruction terms (see :mod:`cortex_sdk.training.objectives`)."""

    image_weight: float = 1.0
    state_weight: float = 0.1
    object_weight: float = 1.0
    """Weight of the object-pose term: the decoder predicts the (normalised) object poses of
    ``observation.environment_state`` from ``z``. For a vision model this is privileged supervision
    (training only: deployment never needs the poses); it makes the latent carry where the item is,
    which reconstruction alone leaves at a small fraction of the latent's spread."""
    object_dim: int = 0
    """Width of that target (set from the dataset by pretraining; 0: no object term)."""
    decoder_channels: int = 0
    """Channels of the image decoder (0: the model's conv_channels)."""
    shift_pixels: int = -1
    """Random-shift augmentation: each training image is translated by up to this many pixels (edges
    repeated), as in DrQ; -1 picks ``image_size // 48`` (2 px at 96 px, none at 32 px). It stops the
    encoder from memorising each demonstration's frames instead of learning where things are."""

    def __post_init__(self) -> None:
        require(self.shift_pixels >= -1, f"encoder.shift_pixels = {self.shift_pixels} must be >= -1")
        require(self.image_weight >= 0, f"encoder.image_weight = {self.image_weight} must be >= 0")
        require(self.object_weight >= 0, f"encoder.object_weight = {self.object_weight} must be >= 0")
        require(self.object_dim >= 0, f"encoder.object_dim = {self.object_dim} must be >= 0")
        require(self.state_weight >= 0, f"encoder.state_weight = {self.state_weight} must be >= 0")
        require(self.decoder_channels >= 0, f"encoder.decoder_channels = {self.decoder_channels} must be >= 0")


@dataclasses.dataclass
class PROObjectiveConfig(Config):
    """Weights of PRO's three pretraining terms."""

    progress_weight: float = 1.0
    risk_weight: float = 1.0
    termination_weight: float = 1.0

    def __post_init__(self) -> None:
        for name in ("progress_weight", "risk_weight", "termination_weight"):
            require(getattr(self, name) >= 0, f"pro.{name} = {getattr(self, name)} must be >= 0")


@dataclasses.dataclass
class FinetuneConfig(Config):
    """World model + action head training, ``L = L_FM + lambda_wm L_WM (+ lambda_sub L_sub)``.

    ``stage`` 1 keeps encoder and text frozen and detaches the world model's
    and policy's conditioning (knowledge insulation); 2 trains everything
    but PRO end to end; ``both`` runs stage 1 for ``stage1_fraction`` of the
    steps, then stage 2. ``indicator_candidates`` is how many world-model
    candidates the real future is scored against for ``I_t``; it is a
    training setting of its own, independent of the planner's k.
    """

    stage: Literal["1", "2", "both"] = "both"
    stage1_fraction: float = 0.5
    lambda_wm: float = 1.0
    lambda_subtask: float = 0.1
    """Weight of the context's subtask cross-entropy (the backbone's own loss, active in both stages)."""
    encoder_lr_scale: float = 0.1
    """Stage 2 learning-rate factor of encoder and text: keeps them near the frozen anchor PRO was trained on."""
    indicator_candidates: int = 2
    indicator_wm_steps: int = 0
    """Euler steps of the candidates scored for I_t (0: model.wm_steps)."""
    reactive: bool = False
    """Reactive ablation: no world model, no PRO, no rollout conditioning; same data, encoder, head, budget."""
    imitate: Literal["success", "all"] = "success"
    """Which episodes the reactive head clones: ``success`` leaves frames of failed episodes out of its
    loss (they demonstrate the failure: pressing into the bin, grasping beside the item); ``all`` clones
    every frame. How the Cortex head sees them is :attr:`head_failures`."""
    indicator_labels: Literal["outcome", "pro"] = "outcome"
    """Where the training ``I_t`` comes from. ``outcome``: 1 on frames of successful episodes, 0 on failed
    ones (the RECAP convention for demonstrations; computed once per frame, no world-model sampling per
    step). ``pro``: the paper's ``1[S(real) - mean_j S_j > eps]`` from the frozen PRO against
    ``indicator_candidates`` world-model candidates, forced to 0 on failed episodes."""
    head_failures: Literal["indicator", "drop"] = "drop"
    """How the Cortex head's loss sees frames of failed episodes. ``drop``: not at all, as the reactive
    head (the world model still trains on them, and PRO was trained on them). ``indicator``: with
    ``I_t = 0`` (the paper's). Measured on pick_place/single_ur in the state mode, two datasets of the
    recipe, 20 validation seeds each: drop 15/20 (9/20 without intervention) against indicator 10/20
    (4/20) on ``runs/d7``'s data; 13/20 (5/20) against 9/20 (4/20) on ``runs/d8``'s."""
    goal: Literal["real", "imagined"] = "real"
    """The rollout token ``z*`` the Cortex head is conditioned on in training. ``real``: the encoded real
    future (the paper's). ``imagined``: one world-model sample from ``z_t`` (no gradient), what the head
    acts on at deployment, so that it learns how much such a sample tells (issue 17's train/deploy
    mismatch). Measured once on pick_place (``runs/d7``'s data): 3/10 validation seeds against 4/10
    with real futures, so that mismatch alone does not explain why Cortex trails its reactive twin."""
    goal_dropout: float = 0.5
    """Fraction of the Cortex head's samples whose rollout token ``z*`` is replaced by the null token
    (zeros), so that one head learns both ``p(a | z_t, s_t, z*)`` and ``p(a | z_t, s_t)`` (classifier-free
    guidance's condition dropout). The planner then acts on
    ``v = v_null + w (v_goal - v_null)`` (:attr:`~cortex_sdk.planning.PlannerConfig.goal_guidance`):
    ``w = 1`` the goal-conditioned head, ``w = 0`` the same head reacting, between them a head that
    trusts an imagined future only as far as ``w`` says. Recorded in the model config. Measured on
    pick_place/single_ur in the state mode (``runs/d8``'s data, encoder and PRO; validation seeds
    50000-50019, k = 2, temperature 0): 0.5 and ``w = 1`` 19/20 (8/20 without intervention, 38
    interventions) against 13/20 (5/20, 107) without dropout; ``w = 0`` 16/20, ``w = 0.5`` 15/20. On
    pick_place/dual_ur (``runs/dd1``'s parts, same seeds) it did not replicate: 15/20 against 17/20.
    Dropout keeps the head from leaning on an imagined future that is off by more than the grasp's
    margins (its chunk error with the real future as ``z*`` is 0.82 cm, with the PRO-best sample 1.42).
    A reactive head has no rollout token and ignores it (its model records 0)."""
    min_action_scale: float = 0.01
    """Floor of the per-dimension scale of relative actions (a near-constant dimension is not blown up)."""

    def __post_init__(self) -> None:
        self.stage = str(self.stage)
        require(self.stage in ("1", "2", "both"), f"finetune.stage = {self.stage!r} must be 1, 2 or both")
        require(0 < self.stage1_fraction < 1, f"finetune.stage1_fraction = {self.stage1_fraction} must be in (0, 1)")
        require(self.lambda_wm >= 0, f"finetune.lambda_wm = {self.lambda_wm} must be >= 0")
        require(self.lambda_subtask >= 0, f"finetune.lambda_subtask = {self.lambda_subtask} must be >= 0")
        require(0 <= self.encoder_lr_scale <= 1, f"finetune.encoder_lr_scale = {self.encoder_lr_scale} must be in [0, 1]")
        require(isinstance(self.indicator_candidates, int) and self.indicator_candidates >= 1,
                f"finetune.indicator_candidates = {self.indicator_candidates!r} must be an integer >= 1")
        require(self.indicator_wm_steps >= 0, f"finetune.indicator_wm_steps = {self.indicator_wm_steps} must be >= 0")
        require(self.imitate in ("success", "all"), f"finetune.imitate = {self.imitate!r} must be 'success' or 'all'")
        require(self.indicator_labels in ("outcome", "pro"),
                f"finetune.indicator_labels = {self.indicator_labels!r} must be 'outcome' or 'pro'")
        require(self.head_failures in ("indicator", "drop"),
                f"finetune.head_failures = {self.head_failures!r} must be 'indicator' or 'drop'")
        require(self.goal in ("real", "imagined"), f"finetune.goal = {self.goal!r} must be 'real' or 'imagined'")
        require(0.0 <= self.goal_dropout < 1.0, f"finetune.goal_dropout = {self.goal_dropout} must lie in [0, 1)")
        require(self.min_action_scale > 0, f"finetune.min_action_scale = {self.min_action_scale} must be > 0")

    def stage_at(self, step: int, total: int) -> int:
        """Knowledge-insulation stage (1 or 2) of 0-based ``step`` in a run of ``total`` steps."""
        if self.stage != "both":
            return int(self.stage)
        return 1 if step < round(self.stage1_fraction * total) else 2
