"""Task context ``s_t = f_hl(z_t, l_t)`` with an auxiliary subtask head.

The paper's high-level VLM turns the latent into "a learned task-conditioned
embedding that encodes a subgoal-level decomposition of the task". Here a
normed MLP reads ``[z_t; l_t]``; the subtask head ``W_sub s_t + b`` is
supervised with the task's subtask labels (cross-entropy), which is what
makes ``s_t`` carry the subgoal, and its argmax picks the advantage
threshold ``eps(s_t)`` at planning time::

    s_t = MLP([z_t; l_t]),    p(subtask | o_t) = softmax(W_sub s_t + b)
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cortex_sdk.errors import ModelError
from cortex_sdk.models.config import ModelConfig
from cortex_sdk.models.layers import mlp


class TaskContextOutput(NamedTuple):
    context: Tensor
    """``s_t``, ``(B, context_dim)``."""
    subtask_logits: Tensor
    """``(B, num_subtasks)``."""


class TaskContext(nn.Module):
    """``f_hl``: ``(z_t, l_t) -> (s_t, subtask logits)``."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.net = mlp(config.latent_dim + config.text_dim, config.hidden_dim, config.context_dim, layers=2)
        self.subtask_head = nn.Linear(config.context_dim, config.num_subtasks)

    def forward(self, z: Tensor, instruction_embedding: Tensor) -> TaskContextOutput:
        if z.dim() != 2 or instruction_embedding.dim() != 2 or z.shape[0] != instruction_embedding.shape[0]:
            raise ModelError(f"context takes z (B, {self.config.latent_dim}) and l (B, {self.config.text_dim}); "
                             f"got {tuple(z.shape)} and {tuple(instruction_embedding.shape)}")
        s = self.net(torch.cat([z, instruction_embedding], -1))
        return TaskContextOutput(s, self.subtask_head(s))

    def subtask_loss(self, subtask_logits: Tensor, subtask_labels: Tensor) -> Tensor:
        """Cross-entropy of the subtask head against integer labels ``(B,)``."""
        if int(subtask_labels.max()) >= self.config.num_subtasks or int(subtask_labels.min()) < 0:
            raise ModelError(f"subtask labels must lie in [0, {self.config.num_subtasks}); raise model.num_subtasks")
        return F.cross_entropy(subtask_logits, subtask_labels.long())
