"""Small building blocks shared by every model (TD-MPC2 style: Linear, LayerNorm, Mish).

Nothing here mixes samples of a batch (no BatchNorm, no batch statistics), so
a candidate computed inside a batch equals the same candidate computed alone.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class NormedLinear(nn.Sequential):
    """``Mish(LayerNorm(W x + b))``: TD-MPC2's hidden layer."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.Mish())


def mlp(in_dim: int, hidden_dim: int, out_dim: int, layers: int) -> nn.Sequential:
    """``layers`` normed hidden layers of width ``hidden_dim`` then a plain linear output."""
    blocks: list[nn.Module] = []
    width = in_dim
    for _ in range(layers):
        blocks.append(NormedLinear(width, hidden_dim))
        width = hidden_dim
    blocks.append(nn.Linear(width, out_dim))
    return nn.Sequential(*blocks)


class PerEmbodimentLinear(nn.Module):
    """One affine map per embodiment, ``y_b = W[e_b] x_b + c[e_b]``, gathered per sample.

    The weights of all embodiments live in one ``(E, in, out)`` tensor (a
    fixed checkpoint shape for a fixed embodiment list); a batch may mix
    embodiments, each sample using only its own embodiment's map.
    """

    def __init__(self, num_embodiments: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_embodiments, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(num_embodiments, out_dim))
        bound = 1.0 / math.sqrt(in_dim)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: Tensor, embodiment_ids: Tensor) -> Tensor:
        # x: (B, ..., in); ids: (B,). One matmul per embodiment present in the batch (rows never mix).
        if embodiment_ids.numel() and bool((embodiment_ids == embodiment_ids[0]).all()):
            e = int(embodiment_ids[0])
            return torch.matmul(x, self.weight[e]) + self.bias[e]
        out = x.new_empty(*x.shape[:-1], self.weight.shape[-1])
        for e in torch.unique(embodiment_ids).tolist():
            rows = (embodiment_ids == e).nonzero(as_tuple=True)[0]
            out[rows] = torch.matmul(x[rows], self.weight[e]) + self.bias[e]
        return out


class TransformerBlock(nn.Module):
    """Pre-norm self-attention block, optionally modulated by a condition (adaLN-Zero, as in DiT).

    With a condition ``c`` (one vector per sequence) each sub-layer computes
    ``x + g * f((1 + s) * LN(x) + b)`` where ``(s, b, g)`` are linear in ``c``
    and initialised to zero, so the block starts as the identity.
    """

    def __init__(self, dim: int, heads: int, cond_dim: int | None = None, mlp_ratio: int = 4) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"transformer width {dim} must be divisible by heads {heads}")
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=cond_dim is None)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=cond_dim is None)
        self.ff = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(approximate="tanh"), nn.Linear(mlp_ratio * dim, dim))
        self.modulation: nn.Linear | None = None
        if cond_dim is not None:
            self.modulation = nn.Linear(cond_dim, 6 * dim)
            nn.init.zeros_(self.modulation.weight)
            nn.init.zeros_(self.modulation.bias)

    def _attend(self, x: Tensor, causal: bool) -> Tensor:
        n, length, dim = x.shape
        q, k, v = self.qkv(x).reshape(n, length, 3, self.heads, dim // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=causal)
        return self.proj(y.transpose(1, 2).reshape(n, length, dim))

    def forward(self, x: Tensor, cond: Tensor | None = None, causal: bool = False) -> Tensor:
        if self.modulation is None:
            x = x + self._attend(self.norm1(x), causal)
            return x + self.ff(self.norm2(x))
        if cond is None:
            raise ValueError("this block is conditioned; pass cond")
        s1, b1, g1, s2, b2, g2 = self.modulation(cond)[:, None, :].chunk(6, dim=-1)
        x = x + g1 * self._attend((1 + s1) * self.norm1(x) + b1, causal)
        return x + g2 * self.ff((1 + s2) * self.norm2(x) + b2)
