r"""Distances between geom pairs, each computed once per configuration and only where it can matter.

The IK's collision rows and the mapper's clearance checks ask for the same
narrow-phase distances (``mj_geomDistance``) between the same pairs, often at
the same configuration: the clearance step ends a tick at :math:`q` and the
next tick's QP starts there. :class:`PairDistances` computes each pair's
distance at most once per configuration, and only where a bounding-sphere
bound cannot settle the query:

.. math::

    d_p \;\ge\; \underline d_p = \lVert c_1 - c_2\rVert - \rho_1 - \rho_2,

with :math:`c_g` a geom's centre (``geom_xpos``) and :math:`\rho_g` the radius
of its bounding sphere (``geom_rbound``, the bound MuJoCo's own broadphase and
mink's use). Queries stay exact: a pair is measured whenever its bound does not
rule it out. ``mj_geomDistance`` returns the same distance (bit for bit,
checked on the dual_ur and humanoid models) whatever its ``distmax`` when the
pair is closer than that cap, so a distance computed under one cap answers
every query with a smaller one.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np


class PairDistances:
    """Exact distances between geom pairs of one model, each computed at most once per configuration.

    Args:
        model: the MuJoCo model.
        data: its data; queries read the forward kinematics already in it (the caller
            runs ``mj_kinematics`` whenever it changes ``qpos``, as ``mink.Configuration.update`` does).
        pairs: ``(geom1, geom2)`` id pairs (a mink ``CollisionAvoidanceLimit``'s ``geom_id_pairs``).
        cap: the distance beyond which a pair counts as far (``mj_geomDistance``'s ``distmax``
            for the per-pair results :meth:`closer_than` returns).

    Per configuration (``data.qpos``), a pair's distance is computed only when a query
    needs it and then kept: :meth:`closer_than` (the IK's collision rows) and
    :meth:`minimum` (the clearance checks) share what either computed.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, pairs: Sequence[tuple[int, int]],
                 cap: float) -> None:
        self.model, self.data, self.cap = model, data, float(cap)
        self.pairs = np.array(pairs, dtype=int).reshape(-1, 2)
        n = len(self.pairs)
        self._g1, self._g2 = self.pairs[:, 0].tolist(), self.pairs[:, 1].tolist()
        self._i1, self._i2 = self.pairs[:, 0], self.pairs[:, 1]
        self._rsum = model.geom_rbound[self._i1] + model.geom_rbound[self._i2]
        per_geom = {g: joint_reach(model, [g]) for g in np.unique(self.pairs).tolist()}
        self.reach = np.array([per_geom[a] + per_geom[b] for a, b in zip(self._g1, self._g2)]).reshape(n, model.nv)
        r"""``(P, nv)``: :math:`R_{pj} = r_{j g_1} + r_{j g_2}` (:func:`joint_reach`): a joint step
        :math:`\Delta q` changes pair :math:`p`'s distance by at most :math:`\sum_j R_{pj} |\Delta q_j|`."""
        # Python lists, not arrays: the loops below touch one pair at a time.
        self.dist = [self.cap] * n
        """Per pair, its distance at the current configuration where :attr:`known` (``cap``: at least ``cap``)."""
        self.known = [False] * n
        self.fromto = np.zeros((n, 6))
        """``(P, 6)`` the nearest points (``mj_geomDistance``'s ``fromto``) of known pairs closer than ``cap``."""
        self._rows = [self.fromto[i] for i in range(n)]  # views: mj_geomDistance writes into them
        self._key: bytes | None = None
        self._lower = np.zeros(n)
        self._low: list[float] = []
        self._order: list[int] | None = None

    def _sync(self) -> list[float]:
        """Forget the previous configuration's distances if ``qpos`` changed; the sphere bounds here."""
        # Tried and dropped: carrying each pair's last distance over the joint motion since
        # (d - R |dq|, tighter than the spheres along the guard's path) saved 8 of 37 distance
        # queries per dual_ur tick but its numpy per configuration made the tick 1.16x slower.
        key = self.data.qpos.tobytes()
        if key != self._key:
            self._key = key
            self.known = [False] * len(self.known)
            diff = self.data.geom_xpos[self._i1] - self.data.geom_xpos[self._i2]
            np.subtract(np.sqrt(np.einsum("ij,ij->i", diff, diff)), self._rsum, out=self._lower)
            self._low = self._lower.tolist()
            self._order = None
        return self._low

    def lower_bounds(self) -> np.ndarray:
        r"""``(P,)`` the sphere bounds :math:`\underline d_p` at the current configuration."""
        self._sync()
        return self._lower.copy()

    def _exact(self, i: int, distmax: float) -> float:
        """Pair ``i``'s distance (exact below ``max(distmax, cap)``), from what is known or computed once.

        Computed with ``distmax`` at least ``cap``, so the result always says what a ``cap``
        query would (the distance below ``cap``, else "at least ``cap``") and is kept.
        """
        cap = self.cap
        if self.known[i] and (self.dist[i] < cap or distmax <= cap):
            return self.dist[i]
        d = mujoco.mj_geomDistance(self.model, self.data, self._g1[i], self._g2[i],
                                   distmax if distmax > cap else cap, self._rows[i])
        self.dist[i] = d if d < cap else cap
        self.known[i] = True
        return d

    def closer_than(self, d: float | np.ndarray) -> list[int]:
        """Indices of the pairs closer than ``min(d, cap)`` (``d``: one distance, or one per pair) at the
        current configuration, their :attr:`dist` and :attr:`fromto` filled; pairs the sphere bound
        puts beyond are never measured."""
        self._sync()
        limit = np.broadcast_to(np.minimum(d, self.cap), self._lower.shape)
        return [i for i in np.flatnonzero(self._lower < limit).tolist() if self._exact(i, self.cap) < limit[i]]

    def minimum(self, distmax: float) -> float:
        """The smallest distance over the pairs at the current configuration, capped at ``distmax``.

        Branch and bound: pairs in increasing order of their sphere bound, stopping once the bound
        reaches the best distance found (no later pair can be closer); distances already
        known at this configuration are not recomputed.
        """
        low = self._sync()
        if self._order is None:
            self._order = np.argsort(self._lower).tolist()
        best = distmax
        for i in self._order:
            if low[i] >= best:
                break
            d = self._exact(i, best)
            if d < best:
                best = d
        return float(best)


def joint_reach(model: mujoco.MjModel, geoms: Sequence[int]) -> np.ndarray:
    r"""Per joint, a bound :math:`r_j` (m) on how far any point of ``geoms`` lies from joint :math:`j`'s axis.

    A point of those geoms then moves at most :math:`\sum_j r_j |\Delta q_j|` for a joint step
    :math:`\Delta q` (0 for joints that move none of them). Along the body chain from joint
    :math:`j` to geom :math:`g`, consecutive joint anchors are rigidly linked, so
    :math:`|x_g - a_j| \le \sum_i |a_{i+1} - a_i| + |x_g - a_{last}| + \rho_g`
    (:math:`\rho_g` the geom's bounding radius) holds at every configuration; slide joints
    count 1 m per m. Evaluated once at the model's reference configuration.
    """
    reach = np.zeros(model.nv)
    if len(geoms) == 0:
        return reach
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)

    def anchor(body: int) -> np.ndarray | None:
        jnts = [j for j in range(model.njnt) if model.jnt_bodyid[j] == body]
        return data.xanchor[jnts[0]].copy() if jnts else None

    for j in range(model.njnt):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
            reach[model.jnt_dofadr[j]] = 1.0
            continue
        top = model.jnt_bodyid[j]
        for g in geoms:
            chain, b = [], model.geom_bodyid[g]
            while b not in (top, 0):
                chain.append(b)
                b = model.body_parentid[b]
            if b != top:
                continue  # g does not move with joint j
            length, point = 0.0, data.xanchor[j].copy()
            for body in reversed(chain):
                a = anchor(body)
                if a is not None:
                    length += float(np.linalg.norm(a - point))
                    point = a
            length += float(np.linalg.norm(data.geom_xpos[g] - point)) + float(model.geom_rbound[g])
            reach[model.jnt_dofadr[j]] = max(reach[model.jnt_dofadr[j]], length)
    return reach


__all__ = ["PairDistances", "joint_reach"]
