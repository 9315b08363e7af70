"""The whole Cortex model: text, encoder, context, world model, PRO and policy in one module.

Pinocchio-style split: a :class:`CortexModel` holds parameters only; a decision
is computed by :class:`cortex_sdk.planning.Planner`, training losses by the
training code calling the components directly::

    l      = model.embed_instruction(obs.instruction)      # once per batch
    z      = model.encoder(obs, l)
    s, sub = model.context(z, l)
    L_WM   = model.world_model.loss(z, s, z_future)        # z_future: encoded later frames
    L_FM   = model.policy.loss(z, s, actions, obs.embodiment, goal=z_future[:, g - 1], indicator=I)

Why the instruction embedding lives at the top rather than inside the
encoder: both ``f_enc`` and ``f_hl`` read ``l_t``; computing it once keeps one
text pass per decision and one copy of its weights (safetensors refuses
tensors shared between two keys).

Knowledge insulation is one switch, :meth:`CortexModel.set_stage`: stage 1
detaches the world model's and policy's conditioning (their losses do not
reach encoder, text or context); stage 2 lets gradients through. PRO is
frozen in both (stage 1 is the default at construction; PRO pretraining calls
``model.pro.unfreeze()``). The world model's targets are always detached.

Latent collapse and PRO drift (DESIGN "Traps"): targets ``z_{t+h}`` and the
policy's ``z*`` are gradient-stopped inside the losses, so no loss can pull
the targets toward the prediction. There is one encoder, not a frozen copy
for targets and PRO: a copy would cost a second encoder pass per decision
(PRO must score ``z_t`` in the space the world model predicts in). The price
is that stage 2 must keep the encoder's learning rate small and re-measure
PRO's held-out AUROC afterwards; that belongs to the training code.
"""

from __future__ import annotations

from torch import Tensor, nn

from cortex_sdk.errors import ConfigError
from cortex_sdk.models.backbone import load_backbone
from cortex_sdk.models.config import ModelConfig, preset
from cortex_sdk.models.context import TaskContext
from cortex_sdk.models.encoder import ObservationBatch, ObservationEncoder, vision_trunk
from cortex_sdk.models.policy import FlowPolicy
from cortex_sdk.models.pro import PRO
from cortex_sdk.models.text import Instruction, TextEncoder
from cortex_sdk.models.world_model import WorldModel


class CortexModel(nn.Module):
    """All learned parts of Cortex; ``world_model`` and ``pro`` are None in the reactive ablation."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.text = self._text_backbone(config)
        vision = None
        if config.vision_backbone_dir is not None:
            vision = load_backbone(config.vision_backbone_dir)
        else:
            vision = vision_trunk(config)
        self.encoder = ObservationEncoder(config, vision)
        self.context = TaskContext(config)
        self.world_model: WorldModel | None = None if config.reactive else WorldModel(config)
        self.pro: PRO | None = None if config.reactive else PRO(config)
        self.policy = FlowPolicy(config)
        self.stage = 1
        self.set_stage(1)

    @classmethod
    def from_preset(cls, name: str, **overrides) -> "CortexModel":
        return cls(preset(name, **overrides))

    @staticmethod
    def _text_backbone(config: ModelConfig) -> nn.Module:
        if config.text_backbone_dir is None:
            return TextEncoder(config.text_vocab, config.text_dim, config.text_max_tokens, config.hidden_dim)
        backbone = load_backbone(config.text_backbone_dir)
        if backbone.dim == config.text_dim:
            return backbone
        return nn.Sequential(backbone, nn.Linear(backbone.dim, config.text_dim))

    # ------------------------------------------------------------------ forward pieces
    def embed_instruction(self, instruction: Instruction) -> Tensor:
        """``l_t`` ``(B, text_dim)`` from strings or token ids."""
        return self.text(instruction)

    def encode(self, obs: ObservationBatch) -> tuple[Tensor, Tensor]:
        """``(z_t, l_t)``: one text pass and one encoder pass."""
        instruction = self.embed_instruction(obs.instruction)
        return self.encoder(obs, instruction), instruction

    # ------------------------------------------------------------------ training switches
    def set_stage(self, stage: int) -> "CortexModel":
        """Knowledge insulation stage: 1 blocks world-model/policy gradients into encoder and context; 2 lets them through.

        PRO is frozen (no grad, eval mode) in both stages.
        """
        if stage not in (1, 2):
            raise ConfigError(f"knowledge-insulation stage {stage!r} must be 1 (insulated) or 2 (end to end)")
        self.stage = stage
        self.policy.insulated = stage == 1
        if self.world_model is not None:
            self.world_model.insulated = stage == 1
        if self.pro is not None:
            self.pro.freeze()
        return self

    # ------------------------------------------------------------------ reporting
    def parameter_counts(self) -> dict[str, int]:
        """Parameters per component and in total (frozen ones included)."""
        parts = {"text": self.text, "encoder": self.encoder, "context": self.context,
                 "world_model": self.world_model, "pro": self.pro, "policy": self.policy}
        counts = {name: sum(p.numel() for p in m.parameters()) if m is not None else 0 for name, m in parts.items()}
        adapters = self.policy.velocity.adapter
        counts["policy_adapters_per_embodiment"] = sum(p.numel() for p in adapters.parameters()) // len(self.config.embodiments)
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts
