"""The three training objectives, each an ``nn.Module`` whose ``forward(batch)`` returns named losses.

Wrapping the loss computation in one module is what lets
DistributedDataParallel see every parameter use in a single forward.

Encoder pretraining (:class:`EncoderObjective`): reconstruction. The
encoder's latent must let a small decoder redraw every camera image and the
robot state::

    z = f_enc(shift(o_t), l_t)
    L = w_img * mean_c || D_img(z, c) - I_c ||^2 + w_state * || D_state(z) - r_t ||^2
        + w_obj * || D_obj(z) - o^obj_t ||^2

``o^obj_t`` are the task objects' poses (``observation.environment_state``,
normalised) where the dataset records them: privileged supervision, used in
training only, that makes the latent carry where the item is (reconstruction
alone left it at a small fraction of the latent's spread, and the action head
ignored it). ``shift`` is DrQ's random-shift augmentation of every image by a
few pixels, which stops the encoder from memorising the demonstrations' frames.

Why reconstruction: it cannot collapse (a constant latent cannot redraw
different frames), it needs neither negatives nor augmentations (a few
thousand frames of one cell are enough), the encoder's final LayerNorm
already fixes the latent scale, and the decoder turns imagined latents back
into pictures, which is how people inspect a world-model rollout
(:meth:`ObservationDecoder.images`).

PRO pretraining (:class:`PROObjective`): on latents of the frozen
pretrained encoder, value regression to telemetry progress on
``z_t, z_{t+s}, ..., z_{t+Ks}``, and binary cross-entropy of risk against
"a failure event happens in (t, t + Ks]" and of termination against the
episode's success::

    L = w_p mean_i (V(z_i) - progress_i)^2 + w_r BCE(rho, fail) + w_d BCE(d, success)

Labels that are unknown (NaN progress, success of an unlabelled episode)
are masked out, which :meth:`cortex_sdk.models.PRO.loss` does not do; the
heads themselves are PRO's.

Finetuning (:class:`FinetuneObjective`)::

    L = L_FM + lambda_wm L_WM + lambda_sub L_sub

``L_WM``: the world model's flow-matching loss towards the future latents of
the frozen *anchor* encoder (the pretrained one: PRO's input space, never
moved, so targets cannot collapse with the online encoder). ``L_FM``: the
action head's flow-matching loss on normalised relative chunks, conditioned
on the real future's latent at the chunk end (``z*``) and on
``I_t = 1[S(real) - mean_j S_j > eps(subtask_t)]``, where the frozen PRO scores
the real future against ``indicator_candidates`` world-model candidates
(j runs over the real future and the candidates). ``L_sub``: the context's
subtask cross-entropy (the backbone's own loss; unlabelled frames masked).
Stage 1 (knowledge insulation): text and encoder frozen, world-model and
policy conditioning detached, so neither loss reaches the backbone; the
context learns from ``L_sub`` only. Stage 2: everything but PRO end to end.
The reactive ablation drops ``L_WM``, the rollout token and ``I_t``.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cortex_sdk.data.format import ENV_STATE_KEY
from cortex_sdk.errors import ModelError
from cortex_sdk.models.config import ModelConfig
from cortex_sdk.models.encoder import ObservationBatch
from cortex_sdk.models.model import CortexModel
from cortex_sdk.models.pro import PRO, indicator
from cortex_sdk.training.config import EncoderObjectiveConfig, FinetuneConfig, PROObjectiveConfig
from cortex_sdk.training.data import observation_batch


class ObservationDecoder(nn.Module):
    """``D``: latent ``z`` -> each camera's image and the (padded, normalised) robot state.

    Images: ``z + e_cam`` -> linear -> ``(2c, S/16, S/16)`` -> four stride-2
    transposed 4x4 convolutions (2c, 2c, c, 3 channels, Mish between) ->
    sigmoid, resized to ``S`` when ``S`` is not a multiple of 16. State: one
    linear map to ``state_dim``.
    """

    def __init__(self, config: ModelConfig, channels: int = 0, object_dim: int = 0) -> None:
        super().__init__()
        c = channels or config.conv_channels
        self.image_size = config.image_size
        self.side = max(1, config.image_size // 16)
        self.camera_index = {name: i for i, name in enumerate(config.cameras)}
        self.camera_embedding = nn.Embedding(len(config.cameras), config.latent_dim)
        self.image_in = nn.Sequential(nn.Linear(config.latent_dim, 2 * c * self.side * self.side), nn.Mish())
        self.deconvs = nn.Sequential(
            nn.ConvTranspose2d(2 * c, 2 * c, 4, 2, 1), nn.Mish(),
            nn.ConvTranspose2d(2 * c, 2 * c, 4, 2, 1), nn.Mish(),
            nn.ConvTranspose2d(2 * c, c, 4, 2, 1), nn.Mish(),
            nn.ConvTranspose2d(c, 3, 4, 2, 1),
        )
        self.channels = c
        self.state_out = nn.Linear(config.latent_dim, config.state_dim)
        # Object poses through a small MLP: where the item is is a non-linear read-out of image features.
        self.object_out = nn.Sequential(nn.Linear(config.latent_dim, config.hidden_dim), nn.Mish(),
                                        nn.Linear(config.hidden_dim, object_dim)) if object_dim else None

    def images(self, z: Tensor, camera: str) -> Tensor:
        """``(B, d_z)`` -> ``(B, 3, S, S)`` in [0, 1] as camera ``camera`` would see it."""
        if camera not in self.camera_index:
            raise ModelError(f"decoder knows cameras {sorted(self.camera_index)}, not {camera!r}")
        cam = torch.full((z.shape[0],), self.camera_index[camera], dtype=torch.long, device=z.device)
        h = self.image_in(z + self.camera_embedding(cam)).reshape(z.shape[0], 2 * self.channels, self.side, self.side)
        x = torch.sigmoid(self.deconvs(h))
        if x.shape[-1] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        return x

    def state(self, z: Tensor) -> Tensor:
        return self.state_out(z)

    def objects(self, z: Tensor) -> Tensor:
        """``(B, d_z)`` -> the normalised object poses (``observation.environment_state``)."""
        if self.object_out is None:
            raise ModelError("this decoder has no object head (it was pretrained without object poses)")
        return self.object_out(z)


class EncoderObjective(nn.Module):
    """Reconstruction pretraining of text + encoder (see the module docstring)."""

    def __init__(self, model: CortexModel, decoder: ObservationDecoder, config: EncoderObjectiveConfig) -> None:
        super().__init__()
        self.model, self.decoder, self.config = model, decoder, config

    def forward(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        obs = observation_batch(batch, self.model.config).to(self.model.encoder.camera_embedding.weight.device)
        shift = self.config.shift_pixels if self.config.shift_pixels >= 0 else self.model.config.image_size // 48
        if self.training and shift > 0:
            obs.images = {name: random_shift(img, shift) for name, img in obs.images.items()}
        z, _ = self.model.encode(obs)
        if obs.images and self.config.image_weight > 0:
            image = torch.stack([F.mse_loss(self.decoder.images(z, name), img) for name, img in obs.images.items()]).mean()
        else:  # the state observation mode (nothing to redraw), or pose supervision alone
            image = z.sum() * 0.0
        width = obs.state.shape[1]
        state = F.mse_loss(self.decoder.state(z)[:, :width], obs.state.float())
        total = self.config.image_weight * image + self.config.state_weight * state
        out = {"image": image.detach(), "state": state.detach()}
        if self.decoder.object_out is not None:
            target = batch[ENV_STATE_KEY].to(z.device).float()
            objects = F.mse_loss(self.decoder.objects(z)[:, :target.shape[1]], target)
            total = total + self.config.object_weight * objects
            out["objects"] = objects.detach()
        out["loss"] = total
        return out


def random_shift(images: Tensor, pixels: int) -> Tensor:
    """Each image of ``(N, 3, S, S)`` translated by its own random integer offset in ``[-pixels, pixels]``
    (both axes; border pixels repeated)."""
    n, _, h, w = images.shape
    offsets = torch.randint(-pixels, pixels + 1, (n, 2), device=images.device).to(images.dtype)
    theta = torch.zeros(n, 2, 3, device=images.device, dtype=images.dtype)
    theta[:, 0, 0] = theta[:, 1, 1] = 1.0
    theta[:, 0, 2], theta[:, 1, 2] = 2.0 * offsets[:, 0] / w, 2.0 * offsets[:, 1] / h
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode="nearest", padding_mode="border", align_corners=False)


def _masked_bce(logits: Tensor, labels: Tensor) -> Tensor:
    known = torch.isfinite(labels)
    if not bool(known.any()):
        return logits.sum() * 0.0  # keeps the head in the graph (DDP) without a signal
    return F.binary_cross_entropy_with_logits(logits[known], labels[known].to(logits))


def pro_batch_terms(pro: PRO, z_t: Tensor, z_future: Tensor, batch: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor]:
    """Masked ``(progress MSE, risk BCE, termination BCE)`` of PRO on executed rollouts."""
    device = z_t.device
    progress = torch.cat([batch["progress"][:, None], batch["future.progress"]], 1).to(device)
    values = pro.value(torch.cat([z_t[:, None], z_future], 1))
    known = torch.isfinite(progress)
    value_loss = F.mse_loss(values[known], progress[known]) if bool(known.any()) else values.sum() * 0.0
    out = pro(z_t, z_future)
    risk = _masked_bce(out.risk_logit, batch["risk"].to(device).float())
    term = _masked_bce(out.termination_logit, batch["success"].to(device).float())
    return value_loss, risk, term


class PROObjective(nn.Module):
    """PRO pretraining on frozen-encoder latents (``batch["latent"]``, ``batch["future.latent"]``)."""

    def __init__(self, pro: PRO, config: PROObjectiveConfig) -> None:
        super().__init__()
        self.pro, self.config = pro, config

    def forward(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        device = self.pro.risk_head.weight.device
        z_t, z_future = batch["latent"].to(device).float(), batch["future.latent"].to(device).float()
        value, risk, term = pro_batch_terms(self.pro, z_t, z_future, batch)
        c = self.config
        total = c.progress_weight * value + c.risk_weight * risk + c.termination_weight * term
        return {"loss": total, "progress": value.detach(), "risk": risk.detach(), "termination": term.detach()}


class FrozenEncoder(nn.Module):
    """A frozen copy of text + encoder (the *anchor*): ``encode(obs) -> (z, l)`` like :class:`CortexModel`."""

    def __init__(self, model: CortexModel) -> None:
        super().__init__()
        self.config = model.config
        self.text = copy.deepcopy(model.text)
        self.encoder = copy.deepcopy(model.encoder)
        for p in self.parameters():
            p.requires_grad_(False)
        self.train(False)

    def train(self, mode: bool = True) -> "FrozenEncoder":
        return super().train(False)

    @torch.no_grad()
    def encode(self, obs: ObservationBatch) -> tuple[Tensor, Tensor]:
        instruction = self.text(obs.instruction)
        return self.encoder(obs, instruction), instruction


class FinetuneObjective(nn.Module):
    """World model + action head (+ context) training with a frozen PRO (see the module docstring).

    ``eps`` ``(n_subtasks,)`` are the task's advantage thresholds in subtask
    order; ``risk_weight``/``completion_weight`` its lambda and beta.
    Batches carry ``anchor.latent`` ``(B, d_z)``, ``anchor.future`` ``(B, K, d_z)``
    (anchor-encoder latents) and ``actions`` ``(B, H, C)`` (normalised relative chunks).
    """

    def __init__(self, model: CortexModel, config: FinetuneConfig, eps: Tensor, risk_weight: float,
                 completion_weight: float, generator: torch.Generator) -> None:
        super().__init__()
        self.model, self.config = model, config
        self.register_buffer("eps", eps.float().reshape(-1), persistent=False)
        self.risk_weight, self.completion_weight = float(risk_weight), float(completion_weight)
        self.generator = generator
        self.stage = 0
        self.set_stage(1)

    def set_stage(self, stage: int) -> None:
        """Knowledge insulation: stage 1 freezes text + encoder and detaches conditioning; 2 trains all but PRO."""
        self.model.set_stage(stage)
        for module in (self.model.text, self.model.encoder):
            for p in module.parameters():
                p.requires_grad_(stage == 2)
        self.stage = stage

    def forward(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        model, cfg = self.model, self.config
        mcfg = model.config
        device = self.eps.device
        z_anchor = batch["anchor.latent"].to(device).float()
        obs = None
        if self.stage == 1:
            # Encoder and text are frozen copies of the anchor: reuse its cached latent.
            with torch.no_grad():
                l_t = model.embed_instruction(list(batch["task"]))
            z_t = z_anchor
        else:
            obs = observation_batch(batch, mcfg).to(device)
            z_t, l_t = model.encode(obs)
        s_t, subtask_logits = model.context(z_t, l_t)
        labels = batch["subtask_index"].to(device)
        known = labels >= 0
        if bool(known.any()):
            sub_loss = F.cross_entropy(subtask_logits[known], labels[known].clamp_max(mcfg.num_subtasks - 1))
        else:
            sub_loss = subtask_logits.sum() * 0.0
        actions = batch["actions"].to(device)
        embodiment = list(batch["embodiment"])
        direct = None
        if mcfg.direct_dim:  # stage 1 batches hold latents, not images: the state columns suffice
            direct = model.encoder.direct_observation(obs if obs is not None else observation_batch(batch, mcfg))
        # Episodes of unknown outcome (NaN) count as demonstrations.
        succeeded = (batch["success"].to(device).float() != 0).float()
        out: dict[str, Tensor] = {"subtask": sub_loss.detach()}
        if mcfg.reactive:
            weight = succeeded if cfg.imitate == "success" else None
            fm = model.policy.loss(z_t, s_t, actions, embodiment, generator=self.generator, observation=direct,
                                   weight=weight)
            total = fm + cfg.lambda_subtask * sub_loss
        else:
            assert model.world_model is not None and model.pro is not None
            future = batch["anchor.future"].to(device).float()
            wm = model.world_model.loss(z_t, s_t, future, generator=self.generator)
            if cfg.indicator_labels == "pro":
                ind, adv = self.indicator(z_t, s_t, z_anchor, future, labels)
                ind = ind * succeeded
                out["advantage"] = adv.mean().detach()
            else:
                ind = succeeded
            if cfg.goal == "imagined":  # what the head will see at deployment (FinetuneConfig.goal)
                with torch.no_grad():
                    goal = model.world_model.sample(z_t.detach(), s_t.detach(), 1,
                                                    generator=self.generator)[:, 0, mcfg.goal_step - 1]
            else:
                goal = future[:, mcfg.goal_step - 1]
            if cfg.goal_dropout:  # the null token z* = 0 on a random fraction (FinetuneConfig.goal_dropout)
                gen_dev = self.generator.device if self.generator is not None else goal.device
                keep = torch.rand(goal.shape[0], generator=self.generator, device=gen_dev).to(goal.device)
                goal = goal * (keep >= cfg.goal_dropout).to(goal)[:, None]
            weight = succeeded if cfg.head_failures == "drop" else None
            fm = model.policy.loss(z_t, s_t, actions, embodiment, goal=goal, indicator=ind, generator=self.generator,
                                   observation=direct, weight=weight)
            total = fm + cfg.lambda_wm * wm + cfg.lambda_subtask * sub_loss
            out.update(wm=wm.detach(), indicator=ind.mean().detach())
        out.update(loss=total, fm=fm.detach())
        return out

    @torch.no_grad()
    def indicator(self, z_t: Tensor, s_t: Tensor, z_anchor: Tensor, future: Tensor, labels: Tensor) -> tuple[Tensor, Tensor]:
        """``I_t`` from the frozen PRO: the real future scored against the world model's own candidates."""
        model, cfg = self.model, self.config
        assert model.world_model is not None and model.pro is not None
        steps = cfg.indicator_wm_steps or model.config.wm_steps
        cands = model.world_model.sample(z_t.detach(), s_t.detach(), cfg.indicator_candidates, steps,
                                         generator=self.generator)
        rollouts = torch.cat([future[:, None], cands.to(future)], 1)
        scores, _ = model.pro.score(z_anchor, rollouts, self.risk_weight, self.completion_weight)
        adv = scores[:, 0] - scores.mean(1)
        sub = labels.clamp(0, len(self.eps) - 1)
        return indicator(adv, self.eps[sub]), adv


