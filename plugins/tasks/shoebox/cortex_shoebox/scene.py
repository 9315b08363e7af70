"""Shoebox scene: a closed, lidded shoebox between two bins; two shoes inside under creased paper.

The box (:func:`~cortex_sdk.sim.objects.add_lidded_box`) stands in the middle
of the table, :data:`BOX_SETBACK` nearer the robots; its lid is hinged along
the back wall and carries a pinch tab near its free (front) edge. Inside,
two shoes side by side under a sheet of creased packing paper; an open bin
on each side of the table (paper left, shoes right).

The paper is an **articulated thin sheet**, not a MuJoCo flex: four 1.5 mm
plates joined by three hinges with paper-like bending springs (a sharp crease
in the middle whose rest angle holds a tent shape, two soft drapes that lie
on the shoes). A parallel gripper picks it up the way a person does, pinching
the crease (a rolled fold 16 mm thick, part of the sheet's free root body);
the leaves fold together below it as the pads close. A flex sheet was not
tried: its grasp would rest on a pinch of a zero-thickness surface, and the
contact telemetry (which object is held) is defined on bodies.

Seeded randomisation (:func:`reset`): box yaw (+-:data:`BOX_YAW`) and
position (+-2 cm), paper crease angle, offset and yaw, shoe positions, yaws
and order.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from cortex_sdk.contract import SceneLayout
from cortex_sdk.control.rotations import axis_angle_to_matrix, matrix_to_quat
from cortex_sdk.sim.objects import Bin, LiddedBox, add_bin, add_lidded_box, set_free_pose, set_static_pose, yaw_quat

BOX_INNER = (0.13, 0.15)
BOX_WALL = 0.12
BIN_HALF = (0.11, 0.11)
BIN_WALL = 0.05
HINGE_FRICTION = 0.35
"""N m: more than the lid's largest gravity torque (0.27 N m), so it stays where it is left."""
BOX_SETBACK = 0.1
"""The box stands this far nearer the robots than the table centre: the arm must reach over the hinge."""
TAB_Y = -0.12
"""The tab sits toward the right arm's side of the lid: at the lid's top the arm is near its reach."""
TAB_INSET = 0.035
TAB_HALF_THICKNESS = 0.006
BOX_YAW = 0.3
"""Box yaw range (rad): the closed tab and the opened lid top both stay within the right arm reach."""
SHOES = ("shoe_a", "shoe_b")


@dataclasses.dataclass(frozen=True)
class ShoeSpec:
    """A shoe as three welded boxes: sole, heel-side upper, toe cap (half sizes, local x toe-ward)."""

    sole: tuple[float, float, float] = (0.09, 0.025, 0.007)
    upper: tuple[float, float, float] = (0.055, 0.024, 0.021)
    upper_x: float = -0.025
    toe: tuple[float, float, float] = (0.033, 0.023, 0.011)
    toe_x: float = 0.052
    mass: float = 0.22

    @property
    def height(self) -> float:
        return 2 * self.sole[2] + 2 * self.upper[2]

    @property
    def width(self) -> float:
        return 2 * self.upper[1]


SHOE = ShoeSpec()
SHOE_X = 0.05
"""Shoe centres sit at box-local x = +-SHOE_X: the gripper housing (6 cm either side of its
closing axis) then clears the box walls by 1.5 cm."""


@dataclasses.dataclass(frozen=True)
class PaperSpec:
    """The creased sheet: segment widths across the crease (leaf, drape), its length, thickness, mass."""

    leaf: float = 0.075
    drape: float = 0.04
    length: float = 0.24
    half_thickness: float = 0.0015
    segment_mass: float = 0.008
    crease_stiffness: float = 0.06
    """N m / rad about the crease's rest angle."""
    drape_stiffness: float = 0.004
    crease_radius: float = 0.008


PAPER = PaperSpec()
PAPER_SEGMENTS = ("paper", "paper_leaf_b", "paper_drape_a", "paper_drape_b")


def add_shoe(spec: mujoco.MjSpec, name: str, shoe: ShoeSpec, rgba) -> None:
    body = spec.worldbody.add_body(name=name, pos=[0, 0, 1])
    body.add_freejoint(name=f"{name}_free")
    box = mujoco.mjtGeom.mjGEOM_BOX
    common = dict(condim=4, friction=[1.0, 0.01, 0.0005])  # contact stiffness: sim.objects.harden_contacts
    vol = {k: np.prod(v) for k, v in (("sole", shoe.sole), ("upper", shoe.upper), ("toe", shoe.toe))}
    total = sum(vol.values())
    body.add_geom(name=f"{name}_sole", type=box, size=list(shoe.sole), pos=[0, 0, shoe.sole[2]],
                  mass=shoe.mass * vol["sole"] / total, rgba=[0.15, 0.12, 0.1, 1], **common)
    body.add_geom(name=f"{name}_upper", type=box, size=list(shoe.upper),
                  pos=[shoe.upper_x, 0, 2 * shoe.sole[2] + shoe.upper[2]], mass=shoe.mass * vol["upper"] / total,
                  rgba=list(rgba), **common)
    body.add_geom(name=f"{name}_toe", type=box, size=list(shoe.toe),
                  pos=[shoe.toe_x, 0, 2 * shoe.sole[2] + shoe.toe[2]], mass=shoe.mass * vol["toe"] / total,
                  rgba=list(rgba), **common)


def add_paper(spec: mujoco.MjSpec, paper: PaperSpec) -> None:
    """The sheet: root leaf ``paper`` (free, frame on the crease, extending along local -x), the other
    leaf on the crease hinge, a drape on the outer edge of each leaf."""
    box = mujoco.mjtGeom.mjGEOM_BOX
    rgba = [0.93, 0.92, 0.86, 1]
    common = dict(condim=4, friction=[1.0, 0.01, 0.0005])  # contact stiffness: sim.objects.harden_contacts
    half_l, th = paper.length / 2, paper.half_thickness
    root = spec.worldbody.add_body(name="paper", pos=[0, 0, 1])
    root.add_freejoint(name="paper_free")
    root.add_geom(name="paper_geom", type=box, size=[paper.leaf / 2, half_l, th], pos=[-paper.leaf / 2, 0, 0],
                  mass=paper.segment_mass, rgba=rgba, **common)
    # The crease: where the sheet is folded over on itself, thicker than both leaves pressed together,
    # so a pinch at the fold squeezes this part of the (free) root body.
    root.add_geom(name="paper_crease_geom", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                  size=[paper.crease_radius, half_l - paper.crease_radius, 0], quat=[np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0],
                  mass=paper.segment_mass * 0.3, rgba=rgba, **common)

    def hinge(body, name, stiffness, springref, lo, hi):
        body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0], stiffness=stiffness,
                       springref=springref, damping=0.002, armature=0.0002, range=[lo, hi],
                       limited=mujoco.mjtLimited.mjLIMITED_TRUE)

    leaf_b = root.add_body(name="paper_leaf_b", pos=[0, 0, 0])
    hinge(leaf_b, "paper_crease", paper.crease_stiffness, 1.75, -0.3, 3.05)
    leaf_b.add_geom(name="paper_leaf_b_geom", type=box, size=[paper.leaf / 2, half_l, th], pos=[paper.leaf / 2, 0, 0],
                    mass=paper.segment_mass, rgba=rgba, **common)
    drape_a = root.add_body(name="paper_drape_a", pos=[-paper.leaf, 0, 0])
    hinge(drape_a, "paper_fold_a", paper.drape_stiffness, 0.0, -1.5, 1.5)
    drape_a.add_geom(name="paper_drape_a_geom", type=box, size=[paper.drape / 2, half_l, th],
                     pos=[-paper.drape / 2, 0, 0], mass=paper.segment_mass * 0.6, rgba=rgba, **common)
    drape_b = leaf_b.add_body(name="paper_drape_b", pos=[paper.leaf, 0, 0])
    hinge(drape_b, "paper_fold_b", paper.drape_stiffness, 0.0, -1.5, 1.5)
    drape_b.add_geom(name="paper_drape_b_geom", type=box, size=[paper.drape / 2, half_l, th],
                     pos=[paper.drape / 2, 0, 0], mass=paper.segment_mass * 0.6, rgba=rgba, **common)


@dataclasses.dataclass(frozen=True)
class ShoeboxLayout(SceneLayout):
    """The box and the two bins of one scene (the paper goes to ``paper_bin``, the shoes to ``shoe_bin``)."""

    box: LiddedBox
    paper_bin: Bin
    shoe_bin: Bin


def build(spec, table, embodiment) -> ShoeboxLayout:
    side = min(0.42, table.half_size[1] - BIN_HALF[1] - 0.05)
    cx = table.center[0]
    paper_bin = add_bin(spec, "paper_bin", (cx, table.center[1] + side), table.top_z, BIN_HALF, BIN_WALL,
                        rgba=(0.35, 0.45, 0.7, 1))
    shoe_bin = add_bin(spec, "shoe_bin", (cx, table.center[1] - side), table.top_z, BIN_HALF, BIN_WALL,
                       rgba=(0.35, 0.6, 0.35, 1))
    box = add_lidded_box(spec, "shoebox", BOX_INNER, BOX_WALL, handle=(0.02, TAB_HALF_THICKNESS, 0.015), handle_y=TAB_Y,
                         handle_inset=TAB_INSET, hinge_friction=HINGE_FRICTION)
    add_shoe(spec, "shoe_a", SHOE, (0.8, 0.2, 0.2, 1))
    add_shoe(spec, "shoe_b", SHOE, (0.75, 0.25, 0.2, 1))
    add_paper(spec, PAPER)
    return ShoeboxLayout(table=table, workspace=embodiment.limits.workspace, box=box, paper_bin=paper_bin,
                         shoe_bin=shoe_bin)


# --------------------------------------------------------------------------- poses


def box_frame(scene) -> tuple[np.ndarray, np.ndarray]:
    """World position and rotation of the box frame."""
    b = scene.data.body(scene.layout.box.name)
    return b.xpos.copy(), b.xmat.reshape(3, 3).copy()


def to_world(scene, local) -> np.ndarray:
    p, R = box_frame(scene)
    return p + R @ np.asarray(local, dtype=float)


def _set_hinge(scene, joint: str, angle: float) -> None:
    scene.data.qpos[scene.model.jnt_qposadr[scene.model.joint(joint).id]] = angle


def lay_paper(scene, crease_world: np.ndarray, R_crease: np.ndarray, half_angle: float) -> None:
    """Pose the sheet as a tent: crease at ``crease_world``, leaves falling ``half_angle`` each side."""
    # Root leaf extends along its -x: tilting the frame by -half_angle about y sends it downward.
    R_root = R_crease @ axis_angle_to_matrix([0, 1, 0], -half_angle)
    set_free_pose(scene.model, scene.data, "paper", crease_world, matrix_to_quat(R_root))
    _set_hinge(scene, "paper_crease", 2 * half_angle)
    _set_hinge(scene, "paper_fold_a", half_angle)
    _set_hinge(scene, "paper_fold_b", -half_angle)
    for j in ("paper_free", "paper_crease", "paper_fold_a", "paper_fold_b"):
        jid = scene.model.joint(j).id
        adr = scene.model.jnt_dofadr[jid]
        n = 6 if j == "paper_free" else 1
        scene.data.qvel[adr: adr + n] = 0.0


def reset(scene, rng) -> None:
    t, box = scene.layout.table, scene.layout.box
    yaw = rng.uniform(-BOX_YAW, BOX_YAW)
    center = np.array([t.center[0] - BOX_SETBACK, t.center[1]]) + rng.uniform(-0.02, 0.02, 2)
    set_static_pose(scene.model, box.name, [*center, t.top_z], yaw_quat(yaw))
    mujoco.mj_kinematics(scene.model, scene.data)
    box.set_lid(scene.model, scene.data, 0.0)
    _, R = box_frame(scene)
    floor = box.floor_z
    order = rng.permutation(2)
    for i, shoe in enumerate(SHOES):
        side = (-1.0, 1.0)[order[i]]
        local = np.array([side * SHOE_X + rng.uniform(-0.004, 0.004), rng.uniform(-0.02, 0.02), floor + 0.001])
        shoe_yaw = np.pi / 2 + (np.pi if rng.random() < 0.5 else 0.0) + rng.uniform(-0.05, 0.05)
        set_free_pose(scene.model, scene.data, shoe, to_world(scene, local), yaw_quat(yaw + shoe_yaw))
    half = rng.uniform(np.deg2rad(48), np.deg2rad(56))
    crease_local = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.015, 0.015),
                             floor + SHOE.height + PAPER.leaf * np.sin(half) + 0.004])
    R_crease = R @ axis_angle_to_matrix([0, 0, 1], rng.uniform(-0.08, 0.08))
    lay_paper(scene, to_world(scene, crease_local), R_crease, half)
    scene.task_state.update(best=0)
