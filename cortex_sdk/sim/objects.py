"""Building blocks tasks put on the table: open bins and free rigid items.

Only geometry and physical properties live here; what an item means for a
task (its category, its target bin) lives in the task plugin. Items are
plain free bodies: grasps hold by contact and friction alone.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import mujoco
import numpy as np

from cortex_sdk.control.rotations import yaw_quat  # noqa: F401  (re-exported for task plugins)
from cortex_sdk.errors import SimulationError

GEOM = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE}

CONTACT_SOLREF = (0.004, 1.0)
"""Contact time constant and damping ratio of the scene's geoms (s, -)."""
CONTACT_SOLIMP = (0.995, 0.999, 0.001, 0.5, 2.0)
"""Contact impedance of the scene's geoms: ``d`` from 0.995 at first touch to 0.999 at 1 mm overlap."""
MUJOCO_DEFAULT_SOLREF = (0.02, 1.0)
MUJOCO_DEFAULT_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
FIXTURE_FLOOR_DEPTH = 0.03
"""How far (m) a fixture's floor plate reaches down from its top surface (into the table beneath)."""


def harden_contacts(spec: mujoco.MjSpec) -> int:
    r"""Give every geom of ``spec`` still at MuJoCo's default ``solref`` and ``solimp`` the scene's hard ones.

    Why: MuJoCo solves a contact as a soft constraint. At rest under a push
    ``F`` its overlap is

    .. math:: r = \frac{1 - d}{d} \, \frac{F}{m_\mathrm{eff} \, k}, \qquad
              k = \frac{1}{d_\max^2 \, \tau^2 \, \zeta^2}

    with ``d`` the impedance (``solimp``), ``tau, zeta`` the time constant and
    damping ratio (``solref``) and ``m_eff`` the contact's effective mass.
    The force per metre of overlap, ``m_eff k d / (1 - d)``, therefore falls
    with the item's mass: the screws' former ``d = 0.95 .. 0.99`` and
    ``tau = 4 ms``, averaged (MuJoCo averages both geoms' ``solref`` and
    ``solimp``) with a toolbox floor's MuJoCo defaults (``d = 0.9 .. 0.95``,
    ``tau = 20 ms``), gave an 8 g screw 0.7 to 1.9 N/mm, and the 150 N a
    gripper can drive it with sank it up to 12.7 mm into a 10 mm floor
    (issue 18). ``k`` cannot rise to make up for a small mass: ``tau`` must
    stay above about two physics steps (3.3 ms at 600 Hz) or the contact
    rings and explodes, so ``tau = 4 ms`` is kept and the mass-free factor is
    the one raised: ``d = 0.995 .. 0.999`` makes ``(1 - d) / d`` 50 to 250
    times smaller than MuJoCo's default, about 100 N/mm for the lightest
    screw (0.3 mm at 30 N) and proportionally more for heavier items. An
    impact, whose overlap is set by ``tau`` (about ``0.37 v tau``: 0.7 mm at
    0.5 m/s), is mass-independent already. Both geoms of a contact need
    these values (the average of hard and soft is soft), so the table,
    fixtures and robot links get them too; geoms that chose their own (the
    finger pads) keep them. Returns how many geoms changed.
    """
    changed = 0
    for geom in spec.geoms:
        if np.allclose(geom.solref, MUJOCO_DEFAULT_SOLREF) and np.allclose(geom.solimp, MUJOCO_DEFAULT_SOLIMP):
            geom.solref, geom.solimp = list(CONTACT_SOLREF), list(CONTACT_SOLIMP)
            changed += 1
    return changed


@dataclasses.dataclass(frozen=True)
class Bin:
    """An open box on the table: ``center`` is the centre of its floor's top surface."""

    name: str
    center: np.ndarray
    inner_half: np.ndarray
    """Inner half extents (x, y) of the floor."""
    wall_height: float

    def contains(self, point: np.ndarray, margin: float = 0.0) -> bool:
        p = np.asarray(point, dtype=float)
        inside_xy = np.all(np.abs(p[:2] - self.center[:2]) <= self.inner_half - margin)
        return bool(inside_xy and self.center[2] - 0.01 <= p[2] <= self.center[2] + self.wall_height + 0.05)

    def random_xy(self, rng: np.random.Generator, margin: float) -> np.ndarray:
        span = np.maximum(self.inner_half - margin, 0.0)
        return self.center[:2] + rng.uniform(-1, 1, 2) * span


def add_floor(body: mujoco.MjsBody, name: str, half_xy: tuple[float, float], thickness: float, rgba) -> None:
    """A fixture's floor plate: its top ``thickness`` above the body origin, its bottom
    :data:`FIXTURE_FLOOR_DEPTH` below that top.

    Why deeper than the visible ``thickness``: a box-shaped contact resolves
    an overlap along the nearest face, so an item pressed more than half a
    plate's depth into it is pushed out of the bottom (a screw sank through
    10 mm floors to 4 mm below the table top). The part below the body origin
    lies inside the table, where nothing moves: static geoms never collide
    with each other, and the floor's top, walls and footprint are where they
    were.
    """
    depth = max(FIXTURE_FLOOR_DEPTH, thickness)
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=[half_xy[0], half_xy[1], depth / 2],
                  pos=[0, 0, thickness - depth / 2], rgba=list(rgba))


def add_bin(
    spec: mujoco.MjSpec,
    name: str,
    center_xy: np.ndarray,
    top_z: float,
    inner_half: tuple[float, float],
    wall_height: float = 0.06,
    thickness: float = 0.01,
    rgba: tuple[float, float, float, float] = (0.3, 0.4, 0.6, 1.0),
) -> Bin:
    """A static open bin standing on the table at ``top_z`` (five box geoms, one body)."""
    hx, hy = inner_half
    t = thickness
    body = spec.worldbody.add_body(name=name, pos=[center_xy[0], center_xy[1], top_z])
    box = mujoco.mjtGeom.mjGEOM_BOX
    add_floor(body, f"{name}_floor", (hx + t, hy + t), t, rgba)
    h = wall_height / 2
    for side, (px, py, sx, sy) in {
        "xp": (hx + t / 2, 0, t / 2, hy + t),
        "xn": (-hx - t / 2, 0, t / 2, hy + t),
        "yp": (0, hy + t / 2, hx, t / 2),
        "yn": (0, -hy - t / 2, hx, t / 2),
    }.items():
        body.add_geom(name=f"{name}_wall_{side}", type=box, size=[sx, sy, h], pos=[px, py, t + h], rgba=rgba)
    return Bin(name=name, center=np.array([center_xy[0], center_xy[1], top_z + t]),
               inner_half=np.array([hx, hy]), wall_height=wall_height)


@dataclasses.dataclass(frozen=True)
class ItemSpec:
    """A free rigid item. ``size`` follows MuJoCo's geom size convention for ``shape``."""

    name: str
    shape: Literal["box", "cylinder", "capsule", "sphere"]
    size: tuple[float, ...]
    mass: float
    rgba: tuple[float, float, float, float]
    friction: float = 1.0

    def __post_init__(self) -> None:
        if self.shape not in GEOM:
            raise SimulationError(f"item {self.name!r}: unknown shape {self.shape!r}; use one of {sorted(GEOM)}")
        if self.mass <= 0 or any(s <= 0 for s in self.size):
            raise SimulationError(f"item {self.name!r}: mass and size must be positive")

    @property
    def half_height(self) -> float:
        """Half its height when resting upright (box: z half size; cylinder: half length)."""
        if self.shape == "box":
            return self.size[2]
        if self.shape in ("cylinder", "capsule"):
            return self.size[1] + (self.size[0] if self.shape == "capsule" else 0.0)
        return self.size[0]

    @property
    def grasp_width(self) -> float:
        """Width across the gripper's closing direction for a top-down grasp along local y."""
        if self.shape == "box":
            return 2 * self.size[1]
        return 2 * self.size[0]


def add_item(spec: mujoco.MjSpec, item: ItemSpec, pos: np.ndarray) -> None:
    """Add ``item`` as a free body at ``pos`` (re-posed by the task's reset)."""
    body = spec.worldbody.add_body(name=item.name, pos=list(pos))
    body.add_freejoint(name=f"{item.name}_free")
    size = list(item.size) + [0.0] * (3 - len(item.size))
    body.add_geom(
        name=f"{item.name}_geom", type=GEOM[item.shape], size=size, mass=item.mass, rgba=list(item.rgba),
        friction=[item.friction, 0.01, 0.0005], condim=4,
    )


def set_free_pose(model: mujoco.MjModel, data: mujoco.MjData, body: str, pos: np.ndarray, quat_wxyz: np.ndarray) -> None:
    """Place a free body and zero its velocity."""
    joint = model.body(body).jntadr[0]
    qadr, vadr = model.jnt_qposadr[joint], model.jnt_dofadr[joint]
    data.qpos[qadr : qadr + 3] = pos
    data.qpos[qadr + 3 : qadr + 7] = quat_wxyz
    data.qvel[vadr : vadr + 6] = 0.0


@dataclasses.dataclass(frozen=True)
class CompartmentBox:
    """A static open box divided into a row of compartments along its local y axis.

    ``compartments[i]`` is a :class:`Bin` (floor centre, inner half extents) for
    compartment ``i``; :meth:`compartment_of` says which one holds a point.
    """

    name: str
    compartments: tuple[Bin, ...]

    def compartment_of(self, point: np.ndarray, margin: float = 0.0) -> int:
        """Index of the compartment whose volume holds ``point``, or -1."""
        for i, c in enumerate(self.compartments):
            if c.contains(point, margin=margin):
                return i
        return -1


def add_compartment_box(
    spec: mujoco.MjSpec,
    name: str,
    center_xy: np.ndarray,
    top_z: float,
    n_compartments: int,
    compartment_half: tuple[float, float],
    wall_height: float = 0.04,
    thickness: float = 0.01,
    rgba: tuple[float, float, float, float] = (0.75, 0.2, 0.15, 1.0),
) -> CompartmentBox:
    """A static toolbox: ``n_compartments`` cells of inner half size ``compartment_half`` in a row along y.

    One body, one floor, two long walls and ``n + 1`` cross walls (the
    dividers); cell ``i`` runs from the -y end (``i = 0``) to the +y end.
    """
    if n_compartments < 1:
        raise SimulationError(f"compartment box {name!r}: n_compartments must be >= 1, got {n_compartments}")
    hx, hy = compartment_half
    t = thickness
    total_y = n_compartments * 2 * hy + (n_compartments + 1) * t
    body = spec.worldbody.add_body(name=name, pos=[center_xy[0], center_xy[1], top_z])
    box = mujoco.mjtGeom.mjGEOM_BOX
    h = wall_height / 2
    add_floor(body, f"{name}_floor", (hx + t, total_y / 2), t, rgba)
    for side, px in (("xp", hx + t / 2), ("xn", -hx - t / 2)):
        body.add_geom(name=f"{name}_wall_{side}", type=box, size=[t / 2, total_y / 2, h], pos=[px, 0, t + h],
                      rgba=rgba)
    cells = []
    y = -total_y / 2
    for i in range(n_compartments + 1):
        body.add_geom(name=f"{name}_divider_{i}", type=box, size=[hx, t / 2, h], pos=[0, y + t / 2, t + h],
                      rgba=rgba)
        if i < n_compartments:
            cy = y + t + hy
            cells.append(Bin(name=f"{name}_{i}", center=np.array([center_xy[0], center_xy[1] + cy, top_z + t]),
                             inner_half=np.array([hx, hy]), wall_height=wall_height))
        y += t + 2 * hy
    return CompartmentBox(name=name, compartments=tuple(cells))


@dataclasses.dataclass(frozen=True)
class LiddedBox:
    """A box whose lid turns on a hinge along the top of its back wall (local +x side).

    Box frame: origin at the centre of the floor's underside, local x from the
    front wall (the lid's free edge, -x) to the back wall (the hinge, +x),
    local y along the hinge. The lid is a free body held on the hinge line by
    two ``connect`` equality constraints (so grippers handle it as an object,
    not as a fixture); its angle ``theta`` is 0 when closed and grows as the
    free edge rises: a lid point ``p`` turns to ``h + R_y(theta) (p - h)``
    about the hinge line through ``h``. A stop bar behind the hinge catches
    the lid once it falls open past vertical. The box itself is static;
    :func:`set_static_pose` moves it between trials, then :meth:`set_lid`.
    """

    name: str
    lid: str
    """Lid body name (a free body)."""
    inner_half: np.ndarray
    """Inner half extents (x, y) of the floor."""
    wall_height: float
    thickness: float
    lid_length: float
    """Hinge to free edge (m)."""
    handle_local: np.ndarray | None = None
    """Foot of the handle on the closed lid's top, in the box frame (None: no handle)."""

    @property
    def hinge_local(self) -> np.ndarray:
        """A point of the hinge line, in the box frame (the lid body's origin)."""
        return np.array([self.inner_half[0] + self.thickness, 0.0, self.thickness + self.wall_height])

    @property
    def floor_z(self) -> float:
        """Height of the floor's top surface above the box origin."""
        return self.thickness

    def lid_angle(self, data: mujoco.MjData) -> float:
        """theta (rad): the lid's turn about the hinge relative to the box, from the lid's x axis."""
        R_box = data.body(self.name).xmat.reshape(3, 3)
        x = R_box.T @ data.body(self.lid).xmat.reshape(3, 3)[:, 0]  # lid x in the box frame: (cos, ., -sin)
        return float(np.arctan2(-x[2], x[0]))

    def set_lid(self, model: mujoco.MjModel, data: mujoco.MjData, theta: float = 0.0) -> None:
        """Put the lid on its hinge at angle ``theta`` (0 closed), at rest."""
        box = data.body(self.name)
        R_box = box.xmat.reshape(3, 3)
        c, s = np.cos(theta), np.sin(theta)
        R_y = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        R = R_box @ R_y
        w = np.sqrt(max(1e-12, 1 + np.trace(R))) / 2
        quat = np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])
        set_free_pose(model, data, self.lid, box.xpos + R_box @ self.hinge_local, quat)


def add_lidded_box(
    spec: mujoco.MjSpec,
    name: str,
    inner_half: tuple[float, float],
    wall_height: float,
    thickness: float = 0.01,
    overhang: float = 0.015,
    lid_mass: float = 0.2,
    handle: tuple[float, float, float] | None = (0.02, 0.006, 0.015),
    handle_inset: float = 0.035,
    handle_y: float = 0.0,
    hinge_friction: float = 0.0,
    rgba: tuple[float, float, float, float] = (0.85, 0.8, 0.7, 1.0),
) -> LiddedBox:
    """A static box with a hinged lid (a shoebox), built at the world origin until posed.

    The lid plate overhangs the front wall by ``overhang``; ``handle`` (half
    sizes) is an upright tab on the lid top, ``handle_inset`` from the free
    edge and ``handle_y`` along it: the place to pinch it. The hinge is two ``connect`` constraints at
    the ends of the hinge line; past vertical the lid falls open onto a stop
    bar behind the back wall (at about 110 degrees). ``hinge_friction`` (N m,
    dry friction on the lid's motion) makes a stiff hinge: above the lid's
    largest gravity torque, the lid stays at whatever angle it is left.
    """
    hx, hy = inner_half
    t = thickness
    box = mujoco.mjtGeom.mjGEOM_BOX
    body = spec.worldbody.add_body(name=name, pos=[0, 0, 0])
    add_floor(body, f"{name}_floor", (hx + t, hy + t), t, rgba)
    h = wall_height / 2
    for side, (px, py, sx, sy) in {
        "front": (-hx - t / 2, 0, t / 2, hy + t), "back": (hx + t / 2, 0, t / 2, hy + t),
        "left": (0, hy + t / 2, hx, t / 2), "right": (0, -hy - t / 2, hx, t / 2),
    }.items():
        body.add_geom(name=f"{name}_wall_{side}", type=box, size=[sx, sy, h], pos=[px, py, t + h], rgba=rgba)
    hinge = np.array([hx + t, 0.0, t + wall_height])
    # Stop bar: the open lid's outer face meets it 9 cm up from the hinge, at about 110 degrees.
    body.add_geom(name=f"{name}_stop", type=box, size=[0.006, hy * 0.6, 0.006],
                  pos=(hinge + [0.006 + 0.09 * np.cos(np.deg2rad(70)) + 0.006, 0, 0.09 * np.sin(np.deg2rad(70))]).tolist(),
                  rgba=[0.4, 0.35, 0.3, 1])
    for side, sy in (("left", 1.0), ("right", -1.0)):  # posts carrying the stop bar
        body.add_geom(name=f"{name}_stop_post_{side}", type=box, size=[0.006, 0.006, 0.05],
                      pos=(hinge + [0.018 + 0.09 * np.cos(np.deg2rad(70)), sy * hy * 0.6, 0.04]).tolist(),
                      rgba=[0.4, 0.35, 0.3, 1])
    length = 2 * (hx + t) + overhang
    lid_name = f"{name}_lid"
    lid = spec.worldbody.add_body(name=lid_name, pos=hinge.tolist())
    free = lid.add_freejoint(name=f"{lid_name}_free")
    free.frictionloss = hinge_friction
    # Stiff, hard friction: the default soft friction lets a held lid creep shut (0.2 rad in 3 s).
    free.solref_friction = [0.002, 1.0]
    free.solimp_friction = [0.99, 0.999, 0.001, 0.5, 2.0]
    plate_t = 0.006
    lid.add_geom(name=f"{lid_name}_plate", type=box, size=[length / 2, hy + t + 0.005, plate_t / 2],
                 pos=[-length / 2, 0, plate_t / 2], mass=lid_mass, rgba=rgba)
    if handle is not None:
        lid.add_geom(name=f"{lid_name}_handle", type=box, size=list(handle),
                     pos=[-length + handle_inset, handle_y, plate_t + handle[2]], mass=0.01, rgba=[0.5, 0.4, 0.3, 1],
                     friction=[1.2, 0.02, 0.002], condim=4)
    for side, sy in (("left", 1.0), ("right", -1.0)):
        spec.add_equality(name=f"{lid_name}_hinge_{side}", type=mujoco.mjtEq.mjEQ_CONNECT,
                          objtype=mujoco.mjtObj.mjOBJ_BODY, name1=lid_name, name2=name,
                          data=[0, sy * (hy + t), 0] + [0] * 9, solref=[0.005, 1.0])
    return LiddedBox(name=name, lid=lid_name, inner_half=np.array([hx, hy]), wall_height=wall_height,
                     thickness=t, lid_length=length,
                     handle_local=np.array([hx + t - length + handle_inset, handle_y, t + wall_height + plate_t]))


def set_static_pose(model: mujoco.MjModel, body: str, pos: np.ndarray, quat_wxyz: np.ndarray) -> None:
    """Move a joint-less body (and what it carries) to a new pose relative to its parent.

    For seeded layouts of static fixtures; call ``mj_forward`` (or
    ``mj_kinematics``) afterwards.
    """
    b = model.body(body)
    b.pos[:] = pos
    b.quat[:] = quat_wxyz
