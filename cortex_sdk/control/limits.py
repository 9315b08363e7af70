r"""Joint-limit clamping and the end-effector workspace-box limit for mink.

mink ships configuration, velocity and collision limits but no bound on
where an end effector may go. :class:`WorkspaceBoxLimit` adds one: for each
end-effector frame with world position :math:`p(q)` and positional Jacobian
:math:`J_p(q)` (world-aligned), the linearised step :math:`\Delta q` must
keep the frame inside the box :math:`[l, u]`:

.. math::

    J_p\,\Delta q \le \gamma\,\max(u - p, 0), \qquad
    -J_p\,\Delta q \le \gamma\,\max(p - l, 0),

with gain :math:`\gamma \in (0, 1]` (how much of the remaining room one step
may use). The ``max(., 0)`` keeps the QP feasible when a frame starts outside
the box: it may then not move further out, and :math:`\Delta q = 0` is always
admissible.
"""

from __future__ import annotations

from collections.abc import Sequence

import mink
import mujoco
import numpy as np
from mink.limits.limit import Constraint

from cortex_sdk.contract import JointLimits, WorkspaceBox
from cortex_sdk.errors import ConfigError


def clamp_joint_positions(
    q: np.ndarray, limits: JointLimits, margin: float = 0.0
) -> tuple[np.ndarray, list[str]]:
    """``q`` clipped into ``[lower + margin, upper - margin]``, and the names of joints that moved.

    A joint counts as clamped when it moved by more than 1e-9 (numerical
    round-off from the linearised QP limits is not worth reporting).
    """
    q = np.asarray(q, dtype=float)
    lo, hi = (limits.lower, limits.upper) if margin == 0.0 else (limits.lower + margin, limits.upper - margin)
    clamped = np.clip(q, lo, hi)
    if (clamped == q).all():  # the usual case, on every IK tick: nothing moved, no per-joint report
        return clamped, []
    moved = np.abs(clamped - q) > 1e-9
    return clamped, [n for n, m in zip(limits.names, moved) if m]


def within_joint_limits(q: np.ndarray, limits: JointLimits, tol: float = 1e-9) -> bool:
    q = np.asarray(q, dtype=float)
    return bool(np.all(q >= limits.lower - tol) and np.all(q <= limits.upper + tol))


class WorkspaceBoxLimit(mink.Limit):
    """Keep end-effector frames inside an axis-aligned world box (see module docstring).

    Args:
        model: the MuJoCo model the IK runs on.
        frames: ``(name, frame_type)`` pairs, frame_type one of ``body``, ``site``, ``geom``.
        box: the workspace box, in the model's world frame.
        gain: fraction :math:`\\gamma` of the remaining room one step may use.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        frames: Sequence[tuple[str, str]],
        box: WorkspaceBox,
        gain: float = 0.95,
    ) -> None:
        if not 0.0 < gain <= 1.0:
            raise ConfigError(f"WorkspaceBoxLimit gain {gain} must lie in (0, 1]")
        if not frames:
            raise ConfigError("WorkspaceBoxLimit needs at least one end-effector frame")
        self.model = model
        self.frames = tuple(frames)
        self.box = box
        self.gain = gain
        self._ids: list[tuple[int, str]] = []
        for name, frame_type in self.frames:
            obj = {"body": mujoco.mjtObj.mjOBJ_BODY, "site": mujoco.mjtObj.mjOBJ_SITE}.get(frame_type)
            if obj is None:
                raise ConfigError(f"WorkspaceBoxLimit frame {name!r}: frame_type {frame_type!r} must be 'body' or 'site'")
            fid = mujoco.mj_name2id(model, obj, name)
            if fid < 0:
                raise ConfigError(f"WorkspaceBoxLimit: the model has no {frame_type} named {name!r}")
            self._ids.append((fid, frame_type))
        self._jac = {"body": mujoco.mj_jacBody, "site": mujoco.mj_jacSite}
        self._G = np.zeros((6 * len(self._ids), model.nv))
        self._h = np.zeros(6 * len(self._ids))

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> Constraint:
        """The rows at the current configuration (buffers reused: copy them to keep them)."""
        del dt  # a position limit, independent of the step length
        data = configuration.data
        G, h = self._G, self._h
        for i, (fid, frame_type) in enumerate(self._ids):
            # MuJoCo's positional Jacobians are already world-aligned.
            self._jac[frame_type](self.model, data, G[6 * i : 6 * i + 3], None, fid)
            np.negative(G[6 * i : 6 * i + 3], out=G[6 * i + 3 : 6 * i + 6])
            p = data.xpos[fid] if frame_type == "body" else data.site_xpos[fid]
            h[6 * i : 6 * i + 3] = self.box.upper - p
            h[6 * i + 3 : 6 * i + 6] = p - self.box.lower
        np.maximum(h, 0.0, out=h)
        h *= self.gain
        return Constraint(G=G, h=h)


__all__ = ["clamp_joint_positions", "within_joint_limits", "WorkspaceBoxLimit"]
