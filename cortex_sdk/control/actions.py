r"""Canonical actions: relative chunks (what the policy emits) and absolute targets (what datasets store).

A relative action for one arm is ``[d (3), r6 (6), g]`` with the target
pose :math:`p^* = p_0 + d`, :math:`R^* = R_\Delta(r_6)\,R_0` from the
end-effector pose :math:`(p_0, R_0)` at the start of the chunk (see
:mod:`cortex_sdk.contract`). An absolute action is ``[p* (3), r6(R*) (6), g]``
in the world frame. Datasets store absolute actions, so a training window
starting at any frame ``t`` can be made relative to the pose at ``t``:

    relative = to_relative(absolute_chunk, ee_poses_at_t)
    absolute = to_absolute(relative_chunk, ee_poses_at_t)

Both work on NumPy arrays or torch tensors with any leading batch shape:
``chunk (..., H, n_arms * 10)`` or ``(..., H, ACTION_DIM)`` (padded slots
pass through unchanged) and ``ee_poses (..., n_arms, 4, 4)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM
from cortex_sdk.control.rotations import matrix_to_rot6d, rot6d_to_matrix


IDENTITY_ROT6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
"""``matrix_to_rot6d(I)``: the relative rotation that keeps an arm's orientation."""


def hold_chunk(gripper: np.ndarray, n_arms: int) -> np.ndarray:
    """A one-tick relative chunk ``(1, ACTION_DIM)``: every arm stays where it is, gripper commands ``gripper``."""
    chunk = np.zeros((1, ACTION_DIM))
    for a in range(n_arms):
        s = a * ARM_ACTION_DIM
        chunk[0, s + 3:s + 9] = IDENTITY_ROT6D
        chunk[0, s + 9] = float(gripper[a])
    return chunk


def _convert(chunk: Any, ee_poses: Any, to_rel: bool) -> Any:
    torch_mode = type(chunk).__module__.startswith("torch")
    out = chunk.clone() if torch_mode else np.array(chunk, dtype=float, copy=True)
    n_arms = ee_poses.shape[-3]
    for a in range(n_arms):
        s = a * ARM_ACTION_DIM
        p0 = ee_poses[..., a, :3, 3][..., None, :]  # (..., 1, 3)
        R0 = ee_poses[..., a, :3, :3][..., None, :, :]  # (..., 1, 3, 3)
        R = rot6d_to_matrix(chunk[..., s + 3 : s + 9])  # (..., H, 3, 3)
        R0T = R0.transpose(-1, -2) if torch_mode else np.swapaxes(R0, -1, -2)
        if to_rel:
            out[..., s : s + 3] = chunk[..., s : s + 3] - p0
            out[..., s + 3 : s + 9] = matrix_to_rot6d(R @ R0T)
        else:
            out[..., s : s + 3] = chunk[..., s : s + 3] + p0
            out[..., s + 3 : s + 9] = matrix_to_rot6d(R @ R0)
    return out


def to_relative(absolute_chunk: Any, ee_poses: Any) -> Any:
    """Absolute targets -> relative actions from ``ee_poses`` (the chunk-start end-effector poses)."""
    return _convert(absolute_chunk, ee_poses, to_rel=True)


def to_absolute(relative_chunk: Any, ee_poses: Any) -> Any:
    """Relative actions -> absolute targets, given the chunk-start end-effector poses."""
    return _convert(relative_chunk, ee_poses, to_rel=False)


def absolute_targets(targets: np.ndarray, gripper: np.ndarray, width: int) -> np.ndarray:
    """Absolute actions ``(H, width)`` from target poses ``(H, n_arms, 4, 4)`` and gripper ``(H, n_arms)``."""
    H, n_arms = gripper.shape
    out = np.zeros((H, width), dtype=np.float32)
    for a in range(n_arms):
        s = a * ARM_ACTION_DIM
        out[:, s : s + 3] = targets[:, a, :3, 3]
        out[:, s + 3 : s + 9] = matrix_to_rot6d(targets[:, a, :3, :3])
        out[:, s + 9] = gripper[:, a]
    return out


def crossfade(old: np.ndarray, new: np.ndarray, n_arms: int) -> np.ndarray:
    """Absolute chunks ``(n, width)`` of the same ticks, ``old`` handing over to ``new`` linearly.

    Row ``i`` of ``n`` takes ``w_i = (i + 1) / (n + 1)`` of ``new``: positions and 6D rotations
    are interpolated (``rot6d_to_matrix`` re-orthonormalises; two chunks a few ticks apart differ by
    degrees, far from the antipodal case where a 6D blend degenerates), and each gripper command
    switches to the new chunk's at ``w >= 1/2`` (it is discrete: a blend would half-close it).
    Why: a fresh chunk replacing the running one mid-motion puts a step into the target stream.
    """
    old, new = np.asarray(old, dtype=float), np.asarray(new, dtype=float)
    if old.shape != new.shape:
        raise ValueError(f"crossfade needs chunks of one shape, got {old.shape} and {new.shape}")
    n = old.shape[0]
    w = (np.arange(1, n + 1) / (n + 1))[:, None]
    out = (1.0 - w) * old + w * new
    for a in range(n_arms):
        g = a * ARM_ACTION_DIM + ARM_ACTION_DIM - 1
        out[:, g] = np.where(w[:, 0] >= 0.5, new[:, g], old[:, g])
    return out
