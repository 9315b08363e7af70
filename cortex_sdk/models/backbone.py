"""The hook for pretrained backbones loaded from a local directory (never downloaded).

A backbone directory holds two files::

    backbone.json        {"kind": "<kind>", "config": {...}}
    model.safetensors    the weights (safetensors only; nothing is unpickled)

``kind`` picks a factory registered with :func:`register_backbone`; the
factory builds the module from ``config`` and the weights are loaded into it
strictly. The built-in kinds are ``cortex_text`` (:class:`TextEncoder`),
``cortex_vision`` (:class:`~cortex_sdk.models.encoder.ImageTrunk`) and
``cortex_keypoints`` (:class:`~cortex_sdk.models.encoder.KeypointTrunk`), so a
trained model's text or image trunk can seed another model. To plug in, say,
a local vision-language model, register a factory for a new kind that
returns an ``nn.Module`` with an integer attribute ``dim`` (the embedding
width) and the same call signature as the module it replaces:
text: ``forward(instruction) -> (B, dim)``; vision: ``forward(images (N, 3, H, W) float in [0, 1]) -> (N, dim)``.
A width that differs from the model's is bridged by a learned linear map.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save_file
from torch import nn

from cortex_sdk.errors import CheckpointError, CheckpointMismatchError

BackboneFactory = Callable[[dict[str, Any]], nn.Module]
_FACTORIES: dict[str, BackboneFactory] = {}


def register_backbone(kind: str, factory: BackboneFactory) -> None:
    """Make ``kind`` loadable: ``factory(config) -> nn.Module`` (weights are loaded afterwards)."""
    _FACTORIES[kind] = factory


def save_backbone(module: nn.Module, directory: str | Path, kind: str, config: dict[str, Any]) -> Path:
    """Write ``module`` as a backbone directory of ``kind`` that :func:`load_backbone` reads back."""
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    (path / "backbone.json").write_text(json.dumps({"kind": kind, "config": config}, indent=2) + "\n")
    save_file({k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}, str(path / "model.safetensors"))
    return path


def load_backbone(directory: str | Path, expected_kinds: tuple[str, ...] | None = None) -> nn.Module:
    """Build and load the backbone stored in ``directory`` (see the module docstring)."""
    _register_builtin()
    path = Path(directory)
    meta_path, weights_path = path / "backbone.json", path / "model.safetensors"
    if not meta_path.is_file() or not weights_path.is_file():
        raise CheckpointError(f"backbone directory {path} must contain backbone.json and model.safetensors")
    try:
        meta = json.loads(meta_path.read_text())
        kind, config = meta["kind"], meta.get("config", {})
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{meta_path} is not a backbone description ({exc}); it needs a 'kind' and a 'config'") from None
    if expected_kinds is not None and kind not in expected_kinds:
        raise CheckpointMismatchError(f"backbone in {path} is of kind {kind!r}; this slot takes {list(expected_kinds)}")
    if kind not in _FACTORIES:
        raise CheckpointError(f"backbone kind {kind!r} in {path} is not registered; call register_backbone({kind!r}, factory) first")
    module = _FACTORIES[kind](config)
    state = load_file(str(weights_path))
    missing, unexpected = module.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointMismatchError(
            f"backbone weights in {weights_path} do not fit kind {kind!r} with config {config}: "
            f"missing {sorted(missing)}, unexpected {sorted(unexpected)}"
        )
    if not isinstance(getattr(module, "dim", None), int):
        raise CheckpointError(f"backbone of kind {kind!r} must expose an integer attribute 'dim' (its output width)")
    return module


def _register_builtin() -> None:
    if "cortex_text" not in _FACTORIES:
        from cortex_sdk.models.text import TextEncoder

        register_backbone("cortex_text", lambda c: TextEncoder(c["vocab"], c["dim"], c["max_tokens"], c.get("hidden_dim")))
    if "cortex_vision" not in _FACTORIES:
        from cortex_sdk.models.encoder import ImageTrunk

        register_backbone("cortex_vision", lambda c: ImageTrunk(c["image_size"], c["channels"], c["dim"]))
    if "cortex_keypoints" not in _FACTORIES:
        from cortex_sdk.models.encoder import KeypointTrunk

        register_backbone("cortex_keypoints", lambda c: KeypointTrunk(c["image_size"], c["channels"], c["dim"],
                                                                      c.get("keypoints", 32)))
