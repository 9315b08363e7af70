"""Instructions: a built-in hashed word/bigram tokenizer and a learned embedding.

No download, no vocabulary file: a word (lower-cased run of letters and
digits) and each adjacent word pair map to ``1 + crc32(token) mod (V - 1)``
(id 0 is padding). CRC32 is stable across processes and machines, unlike
Python's salted ``hash``. The embedding is the masked mean of the token
vectors followed by a normed MLP::

    l = W_2 Mish(LN(W_1 mean_i E[id_i] + b_1)) + b_2

Why hashed words rather than bytes: task prompts are short and
compositional ("put the red cube in the bin"); word and bigram identities
carry that meaning in one lookup, where a byte model would have to learn
spelling from a handful of prompts. A pretrained language model can replace
this module through :mod:`cortex_sdk.models.backbone` (``text_backbone_dir``).
"""

from __future__ import annotations

import functools
import re
import zlib
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from cortex_sdk.errors import ModelError
from cortex_sdk.models.layers import mlp

_WORD = re.compile(r"[a-z0-9]+")

Instruction = Sequence[str] | Tensor
"""Raw strings (tokenized here) or token ids ``(B, L)`` (int64, 0 = padding)."""


def _bucket(token: str, vocab: int) -> int:
    return 1 + zlib.crc32(token.encode("utf-8")) % (vocab - 1)


def tokenize(texts: Sequence[str], vocab: int, max_tokens: int) -> Tensor:
    """Token ids ``(B, max_tokens)``: each word, then each bigram ``w_i w_{i+1}``, hashed; 0-padded."""
    if isinstance(texts, str):
        raise ModelError("instructions must be a sequence of strings, one per sample; wrap a single string in a list")
    rows = []
    for text in texts:
        if not isinstance(text, str):
            raise ModelError(f"instruction {text!r} is not a string; pass one string per sample")
        rows.append(_token_ids(text, vocab, max_tokens))
    return torch.tensor(rows, dtype=torch.long).reshape(len(rows), max_tokens)


@functools.lru_cache(maxsize=4096)
def _token_ids(text: str, vocab: int, max_tokens: int) -> list[int]:
    """One instruction's padded ids (cached: a training batch repeats a task's few prompts hundreds of times)."""
    words = _WORD.findall(text.lower())
    tokens = words + [f"{a} {b}" for a, b in zip(words, words[1:])]
    ids = [_bucket(tok, vocab) for tok in tokens][:max_tokens]
    return ids + [0] * (max_tokens - len(ids))


class TextEncoder(nn.Module):
    """Instruction -> embedding ``l_t`` of width ``dim`` (built-in tokenizer + learned table)."""

    def __init__(self, vocab: int, dim: int, max_tokens: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        self.vocab, self.dim, self.max_tokens, self.hidden_dim = vocab, dim, max_tokens, hidden_dim or dim
        self.table = nn.Embedding(vocab, dim, padding_idx=0)
        self.head = mlp(dim, self.hidden_dim, dim, layers=1)

    def tokenize(self, texts: Sequence[str]) -> Tensor:
        return tokenize(texts, self.vocab, self.max_tokens)

    def forward(self, instruction: Instruction) -> Tensor:
        device = self.table.weight.device
        ids = instruction if isinstance(instruction, Tensor) else self.tokenize(instruction)
        if ids.dtype != torch.long or ids.dim() != 2:
            raise ModelError(f"instruction token ids must be an int64 tensor (B, L), got {ids.dtype} {tuple(ids.shape)}")
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.vocab):
            raise ModelError(f"instruction token ids must lie in [0, {self.vocab}); tokenize with this model's tokenizer")
        ids = ids.to(device)
        mask = (ids != 0).unsqueeze(-1).to(self.table.weight.dtype)
        pooled = (self.table(ids) * mask).sum(1) / mask.sum(1).clamp_min(1.0)
        return self.head(pooled)
