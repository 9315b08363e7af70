r"""Strict success: when an object counts as placed in a container, and how long success must hold.

Every task's check is built from these pieces, so "placed" means one thing
in every task and its thresholds live here once.

An object is **placed** in a container (:func:`placed`) when all of these hold:

* **Wholly inside the walls.** The world-aligned bounding box of the
  object's collision geoms (exact for boxes, cylinders, capsules, spheres
  and ellipsoids, from the geom's rotation ``R`` and size: a box's half
  extent along world axis ``k`` is ``sum_i |R_ki| s_i``, a cylinder's
  ``|R_k2| h + r sqrt(1 - R_k2^2)``, a capsule's ``|R_k2| h + r``) lies
  within the container's inner walls, ``|x - c_x| <= a_x + CONTACT_TOLERANCE``
  at both ends, and the same along y. An object resting on the rim, or
  leaning over it, reaches over a wall and is not placed (the centre-in-volume
  test it replaces passed such objects).
* **Above the floor.** Its lowest point is no deeper than
  :data:`CONTACT_TOLERANCE` below the floor's top surface. An object sunk
  into the floor, or fallen through it, is not placed.
* **At rest.** Its linear speed is below :data:`REST_SPEED` and its turn rate
  below :data:`REST_SPIN` (:func:`at_rest`): an object still sliding,
  tumbling or falling into the container is not placed yet.
* **Released.** No gripper holds it: an object held inside the container,
  or above it, is not placed.

A task's :meth:`~cortex_sdk.contract.Task.outcome` says whether the scene
satisfies the task *now*. The trial declares success only once that has
held without a break for :data:`HOLD_S` of simulated time
(:class:`SuccessHold`, updated by the simulation every control tick), so a
state that is true for one tick while an object bounces through it does not
end the trial.

Why these numbers: 3 mm is the deepest contact the simulation accepts as
sound (the integrity limit of issue 18), so an object the check passes is
also not embedded; a resting object's speed in this simulation is below
1 mm/s, an object released a centimetre up lands at about 0.5 m/s, so
2 cm/s separates the two with room either way; 0.5 s at 30 Hz is 15
consecutive ticks, longer than a bounce or a slide out of a bin takes to
show.
"""

from __future__ import annotations

import dataclasses
import mujoco
import numpy as np

from cortex_sdk.contract import Outcome

REST_SPEED = 0.02
"""An object moving slower than this (m/s, its body origin's linear speed) may count as at rest."""
REST_SPIN = 0.5
"""... and turning slower than this (rad/s)."""
CONTACT_TOLERANCE = 0.003
"""How far (m) an object may reach past a container's floor surface or inner wall faces: soft-contact depth."""
HOLD_S = 0.5
"""Simulated seconds a task's success must hold without a break before a trial declares it."""

_GEOM = mujoco.mjtGeom


def geom_half_extents(model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> np.ndarray:
    """Half extents (x, y, z) of geom ``geom``'s world-aligned bounding box, about its centre ``data.geom_xpos``.

    Exact for the primitive shapes (module docstring); for a mesh or other
    shape, the rotated local bounding box (conservative).
    """
    R = data.geom_xmat[geom].reshape(3, 3)
    size = model.geom_size[geom]
    kind = model.geom_type[geom]
    if kind == _GEOM.mjGEOM_SPHERE:
        return np.full(3, size[0])
    if kind == _GEOM.mjGEOM_BOX:
        return np.abs(R) @ size
    if kind == _GEOM.mjGEOM_CAPSULE:
        return np.abs(R[:, 2]) * size[1] + size[0]
    if kind == _GEOM.mjGEOM_CYLINDER:
        axis = R[:, 2]
        return np.abs(axis) * size[1] + size[0] * np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
    if kind == _GEOM.mjGEOM_ELLIPSOID:
        return np.sqrt((R**2) @ (size**2))
    return np.abs(R) @ model.geom_aabb[geom][3:]


def _geom_center(model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> np.ndarray:
    if model.geom_type[geom] in (_GEOM.mjGEOM_SPHERE, _GEOM.mjGEOM_BOX, _GEOM.mjGEOM_CAPSULE,
                                 _GEOM.mjGEOM_CYLINDER, _GEOM.mjGEOM_ELLIPSOID):
        return data.geom_xpos[geom]
    return data.geom_xpos[geom] + data.geom_xmat[geom].reshape(3, 3) @ model.geom_aabb[geom][:3]


def body_bounds(model: mujoco.MjModel, data: mujoco.MjData, body: str) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) world corners of the bounding box of ``body``'s collision geoms (after ``mj_forward``)."""
    b = model.body(body).id
    geoms = [g for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b])
             if model.geom_contype[g] or model.geom_conaffinity[g]]
    if not geoms:
        p = data.xpos[b]
        return p.copy(), p.copy()
    lows, highs = [], []
    for g in geoms:
        c, h = _geom_center(model, data, g), geom_half_extents(model, data, g)
        lows.append(c - h)
        highs.append(c + h)
    return np.min(lows, axis=0), np.max(highs, axis=0)


def body_speed(model: mujoco.MjModel, data: mujoco.MjData, body: str) -> tuple[float, float]:
    """(linear m/s, angular rad/s) speed of ``body``'s frame origin, in the world frame."""
    v = np.zeros(6)
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, model.body(body).id, v, 0)
    return float(np.linalg.norm(v[3:])), float(np.linalg.norm(v[:3]))


def at_rest(model: mujoco.MjModel, data: mujoco.MjData, body: str) -> bool:
    """Whether ``body`` moves slower than :data:`REST_SPEED` and turns slower than :data:`REST_SPIN`."""
    linear, angular = body_speed(model, data, body)
    return linear < REST_SPEED and angular < REST_SPIN


def inside(model: mujoco.MjModel, data: mujoco.MjData, body: str, container) -> bool:
    """Whether ``body`` lies wholly within ``container``'s inner walls and not below its floor (module docstring).

    ``container`` is a :class:`~cortex_sdk.sim.objects.Bin` (or a compartment
    of a :class:`~cortex_sdk.sim.objects.CompartmentBox`): ``center`` the
    centre of its floor's top surface, ``inner_half`` its inner half extents.
    """
    lower, upper = body_bounds(model, data, body)
    c, half = np.asarray(container.center, dtype=float), np.asarray(container.inner_half, dtype=float)
    reach = half + CONTACT_TOLERANCE
    within_walls = bool(np.all(lower[:2] >= c[:2] - reach) and np.all(upper[:2] <= c[:2] + reach))
    return within_walls and bool(lower[2] >= c[2] - CONTACT_TOLERANCE)


def placed(scene, body: str, container) -> bool:
    """``body`` wholly inside ``container``, above its floor, at rest and held by no gripper (module docstring).

    ``scene`` is the :class:`~cortex_sdk.contract.SceneHandle` (a
    :class:`~cortex_sdk.sim.env.Simulation`): its ``model``, ``data`` and ``held``.
    """
    return (inside(scene.model, scene.data, body, container) and at_rest(scene.model, scene.data, body)
            and not scene.held(body))


@dataclasses.dataclass
class SuccessHold:
    """Declares a task's success only after it has held for ``hold_s`` without a break (module docstring).

    :meth:`update` takes the task's outcome *now* every control tick and
    returns the outcome to report: the same, except that ``success`` stays
    False (and the detail says how long it has held) until the success has
    been true on every tick since ``hold_s`` ago. Credit is never held back.
    """

    hold_s: float = HOLD_S
    since: float | None = None
    """Simulated time of the first tick of the current unbroken success, or None."""

    def reset(self) -> None:
        self.since = None

    def update(self, time_s: float, now: Outcome) -> Outcome:
        if not now.success:
            self.since = None
            return now
        if self.since is None:
            self.since = time_s
        held = time_s - self.since
        if held >= self.hold_s - 1e-9:
            return now
        return Outcome(success=False, credit=now.credit,
                       detail=f"{now.detail}; held {held:.2f} s of the {self.hold_s:g} s before success")
