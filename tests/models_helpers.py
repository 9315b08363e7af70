"""Shared builders for the model and planning tests (real tiny models, real tensors)."""

from __future__ import annotations

import torch

from cortex_sdk.models import CortexModel, ObservationBatch, preset


def tiny_model(seed: int = 0, **overrides) -> CortexModel:
    torch.manual_seed(seed)
    return CortexModel(preset("tiny", **overrides))


def observations(model: CortexModel, batch: int = 2, seed: int = 0, embodiment="dual_ur",
                 cameras=("scene", "wrist_left")) -> ObservationBatch:
    g = torch.Generator().manual_seed(seed)
    size = model.config.image_size
    images = {name: torch.randint(0, 256, (batch, 3, size, size), generator=g, dtype=torch.uint8) for name in cameras}
    prompts = ["pick up the red cube", "put the screw in the tray", "sort the trash"]
    return ObservationBatch(images=images, state=torch.randn(batch, 14, generator=g), embodiment=embodiment,
                            instruction=[prompts[i % 3] for i in range(batch)], force=torch.randn(batch, 12, generator=g))
