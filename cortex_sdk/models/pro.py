"""PRO, the Process-Reward Operator: scores latent rollouts for progress, risk and completion.

Input: ``z_t`` and a rollout ``tau = (z_{t+1}, ..., z_{t+H})`` (imagined by the
world model or encoded from an executed trajectory). A temporal model (a
small bidirectional transformer over ``[z_t, z_{t+1..t+H}]`` with learned
step embeddings) gives the rollout representation
``p = [h_last; mean_i h_i]``, from which::

    dp  = V(z_{t+H}) - V(z_t)            progress, V(z) = sigmoid(MLP(z)) in [0, 1]
    rho = P(fail = 1 | tau)  = sigmoid(w_r . p + b_r)
    d   = P(success = 1 | tau) = sigmoid(w_d . p + b_d)
    S   = dp - lambda * rho + beta * d   composite score (lambda, beta from the task)

Selection over k candidates: ``j* = argmax_j S_j``, advantage
``adv = S_{j*} - (1/k) sum_j S_j`` and indicator ``I_t = 1[adv > eps(s_t)]``
(k = 1 gives adv = 0, hence I_t = 0 for any eps >= 0).

PRO is pretrained alone on executed trajectories (:meth:`PRO.loss`: value
regression to telemetry progress on every latent, binary cross-entropy for
failure and success), then frozen (:meth:`PRO.freeze`): ``requires_grad``
off and eval mode, and it stays in eval mode even when a parent module's
``train()`` is called. V is a per-latent head (not read from ``p``) because
``dp`` compares two single states, and it must also score the real ``z_t``.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cortex_sdk.errors import ModelError
from cortex_sdk.models.config import ModelConfig
from cortex_sdk.models.layers import TransformerBlock, mlp


def composite_score(progress: Tensor, risk: Tensor, termination: Tensor, risk_weight: float,
                    completion_weight: float) -> Tensor:
    """``S = dp - lambda * rho + beta * d`` (elementwise)."""
    return progress - risk_weight * risk + completion_weight * termination


def advantage(scores: Tensor, chosen: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``(j*, adv)`` over the last axis: ``j* = argmax_j S_j`` unless ``chosen`` gives it,
    ``adv = S_{j*} - mean_j S_j``."""
    if chosen is None:
        chosen = scores.argmax(dim=-1)
    return chosen, scores.gather(-1, chosen[..., None])[..., 0] - scores.mean(dim=-1)


def indicator(adv: Tensor, eps: Tensor | float) -> Tensor:
    """``I_t = 1[adv > eps]`` as float 0/1 (strict inequality, as in the paper)."""
    eps_t = torch.as_tensor(eps, dtype=adv.dtype, device=adv.device)
    return (adv > eps_t).to(adv.dtype)


@dataclasses.dataclass
class PROOutput:
    """PRO's heads for each rollout; shapes ``(B,)`` or ``(B, k)``."""

    value_start: Tensor
    value_end: Tensor
    progress: Tensor
    risk: Tensor
    termination: Tensor
    risk_logit: Tensor
    termination_logit: Tensor

    def score(self, risk_weight: float, completion_weight: float) -> Tensor:
        return composite_score(self.progress, self.risk, self.termination, risk_weight, completion_weight)


@dataclasses.dataclass
class PROTargets:
    """Telemetry labels of executed rollouts (B of them, H latents after ``z_t``)."""

    progress: Tensor
    """``(B, H + 1)`` task progress in [0, 1] at ``z_t, z_{t+1}, ..., z_{t+H}``."""
    failure: Tensor
    """``(B,)`` 1 if a failure event occurs along the rollout."""
    success: Tensor
    """``(B,)`` 1 if the rollout ends in task success."""


class PRO(nn.Module):
    """Process-Reward Operator (see the module docstring)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        d = config.pro_dim
        self.value_net = mlp(config.latent_dim, d, 1, layers=2)
        self.in_proj = nn.Linear(config.latent_dim, d)
        self.step_embedding = nn.Embedding(config.wm_horizon + 1, d)
        self.blocks = nn.ModuleList(TransformerBlock(d, config.pro_heads) for _ in range(config.pro_layers))
        self.out_norm = nn.LayerNorm(d)
        self.risk_head = nn.Linear(2 * d, 1)
        self.termination_head = nn.Linear(2 * d, 1)
        self._frozen = False

    # ------------------------------------------------------------------ frozen mode
    @property
    def frozen(self) -> bool:
        return self._frozen

    def freeze(self) -> "PRO":
        """Frozen mode: no parameter requires grad and the module stays in eval mode."""
        self._frozen = True
        for p in self.parameters():
            p.requires_grad_(False)
        return super().train(False)

    def unfreeze(self) -> "PRO":
        """Back to trainable (for PRO pretraining only)."""
        self._frozen = False
        for p in self.parameters():
            p.requires_grad_(True)
        return self

    def train(self, mode: bool = True) -> "PRO":
        return super().train(False if self._frozen else mode)

    # ------------------------------------------------------------------ heads
    def value(self, z: Tensor) -> Tensor:
        """``V(z)`` in [0, 1] for latents ``(..., d_z)`` -> ``(...)``."""
        return torch.sigmoid(self.value_net(z).squeeze(-1))

    def forward(self, z_t: Tensor, z_seq: Tensor) -> PROOutput:
        """Score rollouts: ``z_t`` ``(B, d_z)``; ``z_seq`` ``(B, H, d_z)`` or ``(B, k, H, d_z)``."""
        dz = self.config.latent_dim
        if z_t.dim() != 2 or z_t.shape[1] != dz:
            raise ModelError(f"PRO z_t must be (B, {dz}), got {tuple(z_t.shape)}")
        single = z_seq.dim() == 3
        seq = z_seq[:, None] if single else z_seq
        if seq.dim() != 4 or seq.shape[0] != z_t.shape[0] or seq.shape[-1] != dz:
            raise ModelError(f"PRO z_seq must be (B, H, {dz}) or (B, k, H, {dz}) with B = {z_t.shape[0]}, "
                             f"got {tuple(z_seq.shape)}")
        b, k, horizon, _ = seq.shape
        if not 1 <= horizon <= self.config.wm_horizon:
            raise ModelError(f"PRO rollout length {horizon} must be in 1..{self.config.wm_horizon} (model.wm_horizon)")
        tokens = torch.cat([z_t[:, None, None, :].expand(b, k, 1, dz), seq], dim=2).reshape(b * k, horizon + 1, dz)
        x = self.in_proj(tokens) + self.step_embedding(torch.arange(horizon + 1, device=tokens.device))[None]
        for block in self.blocks:
            x = block(x)
        x = self.out_norm(x)
        pooled = torch.cat([x[:, -1], x.mean(1)], -1)
        risk_logit = self.risk_head(pooled).reshape(b, k)
        term_logit = self.termination_head(pooled).reshape(b, k)
        v_start = self.value(z_t)[:, None].expand(b, k)
        v_end = self.value(seq[:, :, -1])
        out = PROOutput(v_start, v_end, v_end - v_start, torch.sigmoid(risk_logit), torch.sigmoid(term_logit),
                        risk_logit, term_logit)
        if single:
            out = PROOutput(*(getattr(out, f.name)[:, 0] for f in dataclasses.fields(out)))
        return out

    def score(self, z_t: Tensor, z_seq: Tensor, risk_weight: float, completion_weight: float) -> tuple[Tensor, PROOutput]:
        """``(S, heads)`` for every rollout, vectorised over B and k."""
        out = self(z_t, z_seq)
        return out.score(risk_weight, completion_weight), out

    # ------------------------------------------------------------------ pretraining
    def loss(self, z_t: Tensor, z_seq: Tensor, targets: PROTargets) -> dict[str, Tensor]:
        """PRO pretraining terms on executed rollouts ``z_seq`` ``(B, H, d_z)``.

        ``progress``: mean squared error of ``V`` on all H + 1 latents;
        ``risk`` / ``termination``: binary cross-entropy on the rollout labels;
        ``total``: their sum.
        """
        if z_seq.dim() != 3:
            raise ModelError(f"PRO.loss takes executed rollouts (B, H, d_z), got {tuple(z_seq.shape)}")
        b, horizon, _ = z_seq.shape
        if targets.progress.shape != (b, horizon + 1):
            raise ModelError(f"PRO progress labels must be (B, H + 1) = ({b}, {horizon + 1}), "
                             f"got {tuple(targets.progress.shape)}")
        out = self(z_t, z_seq)
        values = self.value(torch.cat([z_t[:, None], z_seq], 1))
        progress = F.mse_loss(values, targets.progress.to(values))
        risk = F.binary_cross_entropy_with_logits(out.risk_logit, targets.failure.to(out.risk_logit))
        term = F.binary_cross_entropy_with_logits(out.termination_logit, targets.success.to(out.termination_logit))
        return {"progress": progress, "risk": risk, "termination": term, "total": progress + risk + term}
