r"""The differential-IK QP of one tick, allocated once and updated in place.

:func:`mink.build_ik` assembles each tick's QP

.. math::

    \min_{\Delta q}\ \tfrac12\,\Delta q^\top H\,\Delta q + c^\top \Delta q
    \quad\text{s.t.}\quad G\,\Delta q \le h

from fresh arrays, with the joint position and velocity limits as :math:`4n` rows
of :math:`G`, and :func:`mink.solve_ik` hands it to the solver through
``qpsolvers``. :class:`TickQP` poses the same problem from buffers allocated once:

* **Objective.** :math:`H = W^\top W + \mu I`, :math:`c = -W^\top e`, the rows of
  :math:`(W, e)` being the tasks' weighted residuals in task order
  (``task.compute_qp_residual``, exactly what ``mink.build_ik`` stacks). A
  ``PostureTask``'s block, :math:`\operatorname{diag}(w)` and
  :math:`-w \odot (q - q^*)`, is written directly: its Jacobian is the identity.
* **Simple bounds, not rows.** mink's ``ConfigurationLimit`` and ``VelocityLimit``,
  :math:`-\gamma (q - q_{min}) \le \Delta q \le \gamma (q_{max} - q)` and
  :math:`|\Delta q| \le v_{max}\,dt`, are together the box

  .. math::

      l = \max\big(-\gamma (q - q_{min}),\ -v_{max}\,dt\big) \;\le\; \Delta q \;\le\;
      u = \min\big(\gamma (q_{max} - q),\ v_{max}\,dt\big),

  the same feasible set, which the solver takes as bounds.
* **Collision rows that can bind.** mink's ``CollisionAvoidanceLimit`` row for a pair
  closer than its detection distance is
  :math:`-n^\top (J_2 - J_1)\,\Delta q \le \gamma\,(d - d_{min}) / dt + r`
  (:math:`n` the unit vector between the nearest points, :math:`J_{1,2}` their
  Jacobians; bound :math:`r` once :math:`d \le d_{min}`). The left side is the
  approach of a point of each geom, at most
  :math:`A = \sum_j (\rho_{j,1} + \rho_{j,2})\, v_{max,j}\, dt` inside the velocity box
  (:math:`\rho_{j,g}`: :func:`~cortex_sdk.control.distances.joint_reach` of joint
  :math:`j` over geom :math:`g`, ``PairDistances.reach``), so a row whose bound is
  at least :math:`A` cannot bind and is left out; as the bound grows with
  :math:`d`, a pair whose sphere bound :math:`\underline d` already gives one at
  least :math:`A` is not even measured. The distances come from
  :class:`~cortex_sdk.control.distances.PairDistances`, once per configuration,
  shared with the mapper's clearance checks.
* **Any other limit** (the workspace box) contributes its own rows.

Moving rows to bounds and leaving out rows that cannot bind keep the feasible
set, and the objective is strictly convex, so the minimiser is mink's: the
fast and the reference path give the same waypoints to solver precision
(``tests/test_control_fast_path.py``). daqp is called directly (no
``qpsolvers`` wrapper); another solver gets the same problem through
``qpsolvers.solve_qp`` with the box as ``lb``, ``ub``.
"""

from __future__ import annotations

from collections.abc import Sequence

import daqp
import mink
import mujoco
import numpy as np
import qpsolvers
from mink.limits.collision_avoidance_limit import compute_contact_normal_jacobian

from cortex_sdk.control.distances import PairDistances

_INF = 1e30
"""daqp's infinity."""


class TickQP:
    """The IK QP of :func:`mink.build_ik` for fixed tasks and limits, solved in place (module docstring).

    Args:
        configuration: the mink configuration the tasks and limits refer to; :meth:`solve`
            reads its current state (forward kinematics already run at ``q``).
        tasks: mink tasks with a weighted residual (``FrameTask``, ``PostureTask``, ...).
        limits: mink limits; ``ConfigurationLimit`` and ``VelocityLimit`` become bounds,
            ``CollisionAvoidanceLimit`` rows come from :attr:`distances`, others give their rows.
        damping: Levenberg-Marquardt damping on every joint (``mink.build_ik``'s ``damping``).
        solver: a ``qpsolvers`` solver name; ``"daqp"`` is called directly.

    Raises:
        ValueError: the model has ball or free joints (their limits are not a box), or a
            task has no weighted residual.
    """

    def __init__(self, configuration: mink.Configuration, tasks: Sequence[mink.tasks.BaseTask],
                 limits: Sequence[mink.Limit], damping: float = 1e-12, solver: str = "daqp") -> None:
        model = configuration.model
        plain = {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}
        if any(int(t) not in plain for t in model.jnt_type):
            raise ValueError("TickQP needs hinge and slide joints only (their limits are a box)")
        nv = model.nv
        self.configuration, self.damping, self.solver = configuration, float(damping), solver
        self.tasks = list(tasks)
        self._blocks: list[tuple[mink.tasks.BaseTask, slice]] = []
        k = 0
        for task in self.tasks:
            size = getattr(task, "k", None)
            if size is None:
                raise ValueError(f"{type(task).__name__} has no residual size k; TickQP stacks residual tasks only")
            self._blocks.append((task, slice(k, k + size)))
            k += size
        self._W = np.zeros((k, nv))
        self._e = np.zeros(k)
        self.H = np.zeros((nv, nv))
        self.c = np.zeros(nv)
        self._err = np.zeros(nv)
        # Bounds from joint position and velocity limits; rows from everything else.
        self._position = [lim for lim in limits if isinstance(lim, mink.ConfigurationLimit)]
        self._velocity = [lim for lim in limits if isinstance(lim, mink.VelocityLimit)]
        self._collision = [lim for lim in limits if isinstance(lim, mink.CollisionAvoidanceLimit)]
        self._other = [lim for lim in limits if not isinstance(
            lim, (mink.ConfigurationLimit, mink.VelocityLimit, mink.CollisionAvoidanceLimit))]
        self.distances = {
            id(lim): PairDistances(model, configuration.data, lim.geom_id_pairs, lim.collision_detection_distance)
            for lim in self._collision
        }
        """Per collision limit (keyed by ``id(limit)``): its pairs' distances, once per configuration."""
        # Box: gain * (q_lim - q) per joint (gain 1 and infinite limits where no limit applies), then
        # the velocity bound, cached per dt.
        self._gain, self._lo, self._hi = np.ones(nv), np.full(nv, -np.inf), np.full(nv, np.inf)
        for lim in self._position:  # hinge and slide joints: dof index = qpos index
            i = lim.indices
            if np.any(np.isfinite(self._lo[i])):
                raise ValueError("TickQP takes one ConfigurationLimit per joint")
            self._gain[i], self._lo[i], self._hi[i] = lim.gain, lim.lower[i], lim.upper[i]
        self._vmax = np.full(nv, np.inf)
        for lim in self._velocity:
            self._vmax[lim.indices] = np.minimum(self._vmax[lim.indices], lim.limit)
        self._dt: float | None = None
        self._bind: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}
        self._v_lo, self._v_hi = np.zeros(nv), np.zeros(nv)
        rows = sum(len(lim.geom_id_pairs) for lim in self._collision) + 64
        self._A = np.zeros((rows, nv))
        self._bu = np.zeros(nv + rows)  # [ub; h]: daqp's simple bounds come first
        self._bl = np.full(nv + rows, -_INF)  # [lb; -inf]
        self._sense = np.zeros(nv + rows, dtype=np.intc)
        self.lb, self.ub = self._bl[:nv], self._bu[:nv]
        self._normal, self._jac1, self._jac2 = np.zeros(3), np.zeros((3, nv)), np.zeros((3, nv))
        self.rows = 0
        """Inequality rows of the last solve (after leaving out those that cannot bind)."""

    # ------------------------------------------------------------------ assembly

    def _objective(self) -> None:
        cfg = self.configuration
        W, e, mu = self._W, self._e, 0.0
        for task, rows in self._blocks:
            if isinstance(task, mink.PostureTask):
                np.fill_diagonal(W[rows], task.cost)  # cost * I: the posture Jacobian is the identity
                err = np.subtract(cfg.data.qpos, task.target_q, out=self._err)  # q - q* (hinge, slide)
                err *= -task.gain
                np.multiply(task.cost, err, out=e[rows])  # mink's cost * (-gain * error), same operations
                if task.lm_damping:
                    mu += task.lm_damping * float(e[rows] @ e[rows])
                continue
            residual = task.compute_qp_residual(cfg)
            if residual is None:
                raise ValueError(f"{type(task).__name__} has no weighted residual; TickQP stacks residual tasks only")
            W[rows], e[rows], mu_task = residual
            mu += mu_task
        np.matmul(W.T, W, out=self.H)
        self.H.flat[:: self.H.shape[0] + 1] += self.damping + mu
        np.matmul(e, W, out=self.c)
        np.negative(self.c, out=self.c)

    def _bounds(self, dt: float) -> None:
        q = self.configuration.data.qpos
        lb, ub = self.lb, self.ub
        if dt != self._dt:
            np.multiply(self._vmax, dt, out=self._v_hi)
            np.negative(self._v_hi, out=self._v_lo)
            self._dt = dt
        # gamma (q_min - q) is mink's -gamma (q - q_min) to the bit (IEEE negation is exact).
        np.subtract(self._lo, q, out=lb)
        lb *= self._gain
        np.maximum(lb, self._v_lo, out=lb)
        np.subtract(self._hi, q, out=ub)
        ub *= self._gain
        np.minimum(ub, self._v_hi, out=ub)
        np.clip(lb, -_INF, _INF, out=lb)  # joints without any limit: daqp's infinity
        np.clip(ub, -_INF, _INF, out=ub)

    def _rows(self, dt: float) -> int:
        cfg = self.configuration
        m = 0
        for lim in self._other:
            con = lim.compute_qp_inequalities(cfg, dt)
            if con.inactive:
                continue
            m = self._append(m, con.G, con.h)
        for lim in self._collision:
            pairs = self.distances[id(lim)]
            approach, d_bind = self._binding(lim, dt)
            gain, d_min, relax = lim.gain, lim.minimum_distance_from_collisions, lim.bound_relaxation
            for i in pairs.closer_than(d_bind):
                d = pairs.dist[i]
                if abs(d - lim.collision_detection_distance) < 1e-12:
                    continue  # mink's test for "beyond the detection distance"
                h = gain * (d - d_min) / dt + relax if d > d_min else relax  # mink's bound, same operations
                if h >= approach[i]:
                    continue
                g1, g2 = pairs.pairs[i].tolist()
                row = compute_contact_normal_jacobian(cfg.model, cfg.data, g1, g2, pairs.fromto[i], self._normal,
                                                      self._jac1, self._jac2)
                m = self._append(m, (-1.0 if d >= 0 else 1.0) * row[None], np.array([h]))
        return m

    def _binding(self, lim: mink.CollisionAvoidanceLimit, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Per pair of ``lim``: the largest approach one step of length ``dt`` allows, and the distance
        below which its row can bind (cached per ``dt``: the velocity box bounds every step)."""
        key = (id(lim), dt)
        if key not in self._bind:
            pairs = self.distances[id(lim)]
            approach = pairs.reach @ np.minimum(self._vmax * dt, _INF)
            relax, d_min = lim.bound_relaxation, lim.minimum_distance_from_collisions
            # h(d) = gain (d - d_min) / dt + relax grows with d: the row can bind only below d_bind.
            d_bind = np.where(approach > relax, d_min + (approach - relax) * dt / lim.gain, -np.inf)
            self._bind[key] = (approach, d_bind)
        return self._bind[key]

    def _append(self, m: int, G: np.ndarray, h: np.ndarray) -> int:
        n = G.shape[0]
        if m + n > self._A.shape[0]:  # grow (a limit with more rows than foreseen)
            grow = max(n, self._A.shape[0])
            nv = self.lb.size
            self._A = np.vstack((self._A, np.zeros((grow, nv))))
            self._bu = np.concatenate((self._bu, np.zeros(grow)))
            self._bl = np.concatenate((self._bl, np.full(grow, -_INF)))
            self._sense = np.zeros(self._bu.size, dtype=np.intc)
            self.lb, self.ub = self._bl[:nv], self._bu[:nv]
        nv = self.lb.size
        self._A[m : m + n] = G
        self._bu[nv + m : nv + m + n] = h
        return m + n

    # ------------------------------------------------------------------ solve

    def solve(self, dt: float) -> np.ndarray | None:
        r"""The step :math:`\Delta q` of one tick of length ``dt`` at the configuration's current state,
        or ``None`` if the solver finds no solution."""
        self._objective()
        self._bounds(dt)
        m = self.rows = self._rows(dt)
        nv = self.lb.size
        if self.solver == "daqp":
            x, _, exitflag, _ = daqp.solve(self.H, self.c, self._A[:m], self._bu[: nv + m], self._bl[: nv + m],
                                           self._sense[: nv + m])
            return x if exitflag > 0 else None
        G, h = (self._A[:m], self._bu[nv : nv + m]) if m else (None, None)
        lb = np.where(self.lb <= -_INF, -np.inf, self.lb)
        ub = np.where(self.ub >= _INF, np.inf, self.ub)
        return qpsolvers.solve_qp(self.H, self.c, G, h, lb=lb, ub=ub, solver=self.solver)


__all__ = ["TickQP"]
