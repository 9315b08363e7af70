r"""Rotation maths, once for the whole SDK.

Conventions
-----------
* Rotation matrices act on column vectors: :math:`p_{world} = R\,p_{local}`.
* The **6D rotation** (Zhou et al., CVPR 2019) is the first two columns of
  :math:`R`, flattened column by column:
  :math:`r = [R_{11}, R_{21}, R_{31}, R_{12}, R_{22}, R_{32}]`.
  It maps back to :math:`SO(3)` by Gram-Schmidt:

  .. math::

      b_1 = \frac{a_1}{\lVert a_1\rVert},\quad
      b_2 = \frac{a_2 - (b_1^\top a_2)\,b_1}{\lVert a_2 - (b_1^\top a_2)\,b_1\rVert},\quad
      b_3 = b_1 \times b_2,\quad R = [b_1\; b_2\; b_3],

  which is continuous and defined for every input except the degenerate set
  where :math:`a_1 = 0` or :math:`a_2 \parallel a_1` (:func:`rot6d_degeneracy`).
* Quaternions are scalar-first ``(w, x, y, z)``, as in MuJoCo and mink.
* URDF ``rpy`` is :math:`R = R_z(y)\,R_y(p)\,R_x(r)`.

Functions accept any leading batch shape. :func:`rot6d_to_matrix` and
:func:`matrix_to_rot6d` also accept ``torch.Tensor`` (models use them on
batches of actions); everything else is NumPy.
"""

from __future__ import annotations

from typing import Any

import numpy as np

DEGENERATE_EPS = 1e-6
"""Below this norm a 6D rotation column (or its orthogonal part) carries no direction."""


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def rot6d_to_matrix(r6: Any) -> Any:
    """Gram-Schmidt map from ``(..., 6)`` 6D rotations to ``(..., 3, 3)`` matrices.

    Degenerate inputs (see :func:`rot6d_degeneracy`) give a finite but
    arbitrary matrix; callers that must refuse them check first.
    """
    if _is_torch(r6):
        import torch

        a1, a2 = r6[..., 0:3], r6[..., 3:6]
        b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        u2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
        b2 = u2 / u2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        b3 = torch.cross(b1, b2, dim=-1)
        return torch.stack((b1, b2, b3), dim=-1)
    return rot6d_to_matrix_checked(r6)[0]


def rot6d_to_matrix_checked(r6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`rot6d_to_matrix` and :func:`rot6d_degeneracy` from one Gram-Schmidt pass (NumPy).

    Returns ``(R (..., 3, 3), degeneracy (...,))``: the lengths Gram-Schmidt divides by are
    the degeneracy measure, so a caller that checks and converts (the action mapper) pays once.
    """
    r6 = np.asarray(r6, dtype=float)
    a1, a2 = r6[..., 0:3], r6[..., 3:6]
    n1 = np.sqrt(np.sum(a1 * a1, axis=-1, keepdims=True))
    b1 = a1 / np.maximum(n1, 1e-12)
    u2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.sqrt(np.sum(u2 * u2, axis=-1, keepdims=True))
    b2 = u2 / np.maximum(n2, 1e-12)
    R = np.empty(r6.shape[:-1] + (3, 3))
    R[..., :, 0], R[..., :, 1] = b1, b2
    # b3 = b1 x b2, written out (np.cross's axis handling costs more than the product on small batches)
    x1, y1, z1 = b1[..., 0], b1[..., 1], b1[..., 2]
    x2, y2, z2 = b2[..., 0], b2[..., 1], b2[..., 2]
    R[..., 0, 2], R[..., 1, 2], R[..., 2, 2] = y1 * z2 - z1 * y2, z1 * x2 - x1 * z2, x1 * y2 - y1 * x2
    return R, np.minimum(n1, n2)[..., 0]


def matrix_to_rot6d(R: Any) -> Any:
    """``(..., 3, 3)`` rotation matrices to ``(..., 6)``: first column, then second."""
    if _is_torch(R):
        import torch

        return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)
    R = np.asarray(R, dtype=float)
    return np.concatenate((R[..., :, 0], R[..., :, 1]), axis=-1)


def rot6d_degeneracy(r6: np.ndarray) -> np.ndarray:
    r"""How far ``(..., 6)`` inputs are from the degenerate set, as ``(...,)``.

    :math:`\min(\lVert a_1\rVert,\ \lVert a_2 - (\hat a_1^\top a_2)\hat a_1\rVert)`: the lengths
    Gram-Schmidt divides by (:func:`rot6d_to_matrix_checked`). Values below :data:`DEGENERATE_EPS`
    mean the input names no rotation (a zero column, or parallel columns).
    """
    return rot6d_to_matrix_checked(r6)[1]


def identity_rot6d() -> np.ndarray:
    return np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


def rotation_angle(R: np.ndarray) -> np.ndarray:
    r"""Geodesic angle (rad) of ``(..., 3, 3)`` rotations: :math:`\arccos((\mathrm{tr}R - 1)/2)`.

    Computed through :math:`\operatorname{atan2}(\lVert\mathrm{vee}(R - R^\top)\rVert / 2, (\mathrm{tr}R-1)/2)`,
    which stays accurate near 0 and :math:`\pi`.
    """
    R = np.asarray(R, dtype=float)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), axis=-1)
    return np.arctan2(np.linalg.norm(w, axis=-1) / 2.0, cos)


def rotation_error(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle (rad) of :math:`R_a^\\top R_b`, the rotation that takes ``R_a`` to ``R_b``."""
    return rotation_angle(np.swapaxes(np.asarray(R_a, dtype=float), -1, -2) @ np.asarray(R_b, dtype=float))


def axis_angle_to_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    r"""Rodrigues: :math:`R = I + \sin\theta\,[k]_\times + (1-\cos\theta)[k]_\times^2`."""
    k = np.asarray(axis, dtype=float)
    n = np.linalg.norm(k)
    if n < 1e-12:
        return np.eye(3)
    k = k / n
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def matrix_to_axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit axis and angle in [0, pi] of a rotation matrix (axis z for the identity)."""
    q = matrix_to_quat(R)
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return q[1:] / s, 2.0 * float(np.arctan2(s, q[0]))


def wrap_angle(angle: Any, period: float = 2 * np.pi) -> Any:
    """``angle`` (rad, scalar or array) folded into ``[-period/2, period/2)``. With ``period = pi`` it is the yaw of
    a body that looks the same after a half turn (the SDK's boxes and cylinders), or the nearer of two such yaws'
    differences."""
    return (angle + period / 2) % period - period / 2


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about the world z axis."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw to a matrix: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix`: roll-pitch-yaw with pitch in ``[-pi/2, pi/2]`` (at
    ``|pitch| = pi/2`` roll and yaw share one angle; roll is set to 0)."""
    R = np.asarray(R, dtype=float)
    pitch = float(np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])))
    if np.hypot(R[0, 0], R[1, 0]) < 1e-9:  # gimbal lock
        return np.array([0.0, pitch, float(np.arctan2(-R[0, 1], R[1, 1]))])
    return np.array([float(np.arctan2(R[2, 1], R[2, 2])), pitch, float(np.arctan2(R[1, 0], R[0, 0]))])


def quat_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """``(..., 4)`` unit quaternions ``(w, x, y, z)`` to ``(..., 3, 3)`` matrices (normalised first)."""
    q = np.asarray(quat_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        axis=-2,
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """A ``(3, 3)`` rotation matrix to the unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Shepperd's method: branch on the largest of ``tr R`` and the diagonal so the
    square root is never taken of a small number.
    """
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``(w, x, y, z)`` quaternions (rotation ``b`` first, then ``a``)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def pose_matrix(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a position (3,) and a rotation matrix (3, 3)."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = position
    return T


__all__ = [
    "DEGENERATE_EPS",
    "matrix_to_axis_angle",
    "wrap_angle",
    "yaw_quat",
    "rot6d_to_matrix",
    "rot6d_to_matrix_checked",
    "matrix_to_rot6d",
    "rot6d_degeneracy",
    "identity_rot6d",
    "rotation_angle",
    "rotation_error",
    "axis_angle_to_matrix",
    "rpy_to_matrix",
    "matrix_to_rpy",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "pose_matrix",
]
