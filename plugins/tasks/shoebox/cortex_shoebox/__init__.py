"""Shoebox unpacking: open the lid, packing paper into the left bin, each shoe into the right bin.

Scene: a closed shoebox (:func:`~cortex_sdk.sim.objects.add_lidded_box`)
in the middle of the table, its lid hinged along the back wall and carrying
a pinch tab near its free (front) edge; inside, two shoes side by side under
a sheet of creased packing paper; an open bin on each side of the table.

Steps, in order (each reshapes the scene for the next): ``open_lid`` (the lid
past 95 degrees, where it falls open onto its stop; lifting or pressing at
the hinge side does nothing), ``remove_paper`` (every segment of the paper in
the left bin), ``shoe_1`` and ``shoe_2`` (each shoe resting in the right
bin). Success only when all four are done; credit is the fraction done.

The expert opens the lid with both arms: the right arm pinches the tab and
lifts the lid along the hinge circle to 62 degrees (the hinge's dry friction
then holds it), the left arm pushes its underside past vertical.

The paper is an **articulated thin sheet**, not a MuJoCo flex: four 1.5 mm
plates joined by three hinges with paper-like bending springs (a sharp crease
in the middle whose rest angle holds a tent shape, two soft drapes that lie
on the shoes). A parallel gripper picks it up the way a person does, pinching
the crease (a rolled fold 16 mm thick, part of the sheet's free root body);
the leaves fold together below it as the pads close. A flex sheet was not
tried: its grasp would rest on a pinch of a zero-thickness surface, and the
contact telemetry (which object is held) is defined on bodies.

Seeded randomisation: box yaw (+-0.3 rad) and position (+-2 cm), paper
crease angle, offset and yaw, shoe positions, yaws and order.

Progress in [0, 1]: 0.25 per step done, plus a part of the current step:
the lid's angle (or, while it is shut, how near a gripper is to its tab);
half a step while the paper or a shoe is held, else how near a gripper is
to the paper's crease or the nearest shoe.

Unrecoverable (the minimum fix in brackets): a shoe or the paper off the
table or out of reach (the shoe back into the box, the paper re-creased and
laid on the table beside the box); the paper lying flat outside the left bin,
with no crease left to pinch (re-creased where it lies).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from cortex_sdk.contract import Outcome, Subtask, Task, Thresholds
from cortex_sdk.control.rotations import axis_angle_to_matrix, matrix_to_quat
from cortex_sdk.sim.expert import (
    Move,
    Perturbation,
    ReplanningExpert,
    pick_place_moves,
    pregrasp_command,
    top_down_rotation,
)
from cortex_sdk.sim.objects import add_bin, add_lidded_box, set_free_pose, set_static_pose, yaw_quat

FAILURES = ("wrong_side", "shoe_slip", "paper_miss", "lid_released_early")
"""``wrong_side``: lift at the hinge side first (the lid stays shut); ``shoe_slip``: the grip on a
shoe loosens mid-carry and it falls; ``paper_miss``: the pinch lands 3 cm beside the crease;
``lid_released_early``: the lid is let go before vertical and falls shut."""

BOX_INNER = (0.13, 0.15)
BOX_WALL = 0.12
BIN_HALF = (0.11, 0.11)
BIN_WALL = 0.05
CLEARANCE_Z = 0.24
LID_OPEN = np.deg2rad(95)
"""Hinge angle past which the lid stays open by itself (rad)."""
LID_RELEASE = np.deg2rad(100)
TIP_CLEARANCE = 0.004
TAB_HALF_THICKNESS = 0.006
TOOL_TURN_MAX = np.deg2rad(45)
LIFT_ANGLE = np.deg2rad(62)
PUSH_HEIGHT = 0.13
"""Height above the hinge (m) at which the fingers push the lifted lid's underside."""
PUSH_START = 0.22
PUSH_Y = 0.08
"""How far along the hinge from the centre (m), on the far side from the tab, the fingers push."""
PUSH_PAST = 0.035
HINGE_FRICTION = 0.35
"""N m: more than the lid's largest gravity torque (0.27 N m), so it stays where it is left."""
BOX_SETBACK = 0.1
TAB_Y = -0.12
TAB_INSET = 0.035
BOX_YAW = 0.3
"""Box yaw range (rad): the closed tab and the opened lid top both stay within the right arm reach."""
"""The tab sits toward the right arm's side of the lid: at the lid's top the arm is near its reach."""
"""The box stands this far nearer the robots than the table centre: the arm must reach over the hinge."""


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
    common = dict(condim=4, friction=[1.0, 0.01, 0.0005], solref=[0.004, 1.0], solimp=[0.95, 0.99, 0.001, 0.5, 2.0])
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
    common = dict(condim=4, friction=[1.0, 0.01, 0.0005], solref=[0.004, 1.0], solimp=[0.95, 0.99, 0.001, 0.5, 2.0])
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


def _rot_y(angle: float) -> np.ndarray:
    return axis_angle_to_matrix([0, 1, 0], angle)


class Shoebox(Task):
    name = "shoebox"
    summary = "open the shoebox, paper into the left bin, both shoes into the right bin"
    prompts = (
        "unpack the shoebox: paper in the left bin, shoes in the right bin",
        "open the shoe box, take out the packing paper, then put both shoes in the right bin",
        "open the box and move its contents: paper to the left, shoes to the right",
        "lift the lid, clear the paper into the left bin and move the two shoes to the right bin",
    )
    embodiments = ("dual_ur",)
    subtasks = (
        Subtask("open_lid", "lift the lid at its free edge and turn it past vertical"),
        Subtask("remove_paper", "pinch the packing paper at its crease and drop it in the left bin"),
        Subtask("shoe_1", "move the first shoe into the right bin"),
        Subtask("shoe_2", "move the second shoe into the right bin"),
    )
    thresholds = Thresholds(
        eps={"open_lid": 0.02, "remove_paper": 0.01, "shoe_1": 0.01, "shoe_2": 0.01},
        risk_weight=1.0, completion_weight=0.5, k=2, wm_horizon=5, time_limit_s=150.0, deadlock_s=15.0,
    )
    failure_modes = FAILURES

    # ------------------------------------------------------------------ scene

    def build_scene(self, spec, table, embodiment):
        self.table = table
        self.workspace = embodiment.limits.workspace
        side = min(0.42, table.half_size[1] - BIN_HALF[1] - 0.05)
        cx = table.center[0]
        self.bins = {
            "left": add_bin(spec, "paper_bin", (cx, table.center[1] + side), table.top_z, BIN_HALF, BIN_WALL,
                            rgba=(0.35, 0.45, 0.7, 1)),
            "right": add_bin(spec, "shoe_bin", (cx, table.center[1] - side), table.top_z, BIN_HALF, BIN_WALL,
                             rgba=(0.35, 0.6, 0.35, 1)),
        }
        self.box = add_lidded_box(spec, "shoebox", BOX_INNER, BOX_WALL, handle=(0.02, TAB_HALF_THICKNESS, 0.015), handle_y=TAB_Y, handle_inset=TAB_INSET,
                                  hinge_friction=HINGE_FRICTION)
        self.shoes = ("shoe_a", "shoe_b")
        add_shoe(spec, "shoe_a", SHOE, (0.8, 0.2, 0.2, 1))
        add_shoe(spec, "shoe_b", SHOE, (0.75, 0.25, 0.2, 1))
        add_paper(spec, PAPER)

    # ------------------------------------------------------------------ poses

    def box_frame(self, scene) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation of the box frame."""
        b = scene.data.body(self.box.name)
        return b.xpos.copy(), b.xmat.reshape(3, 3).copy()

    def to_world(self, scene, local) -> np.ndarray:
        p, R = self.box_frame(scene)
        return p + R @ np.asarray(local, dtype=float)

    def lid_angle(self, scene) -> float:
        return self.box.lid_angle(scene.data)

    def _set_hinge(self, scene, joint: str, angle: float) -> None:
        scene.data.qpos[scene.model.jnt_qposadr[scene.model.joint(joint).id]] = angle

    def _lay_paper(self, scene, crease_world: np.ndarray, R_crease: np.ndarray, half_angle: float) -> None:
        """Pose the sheet as a tent: crease at ``crease_world``, leaves falling ``half_angle`` each side."""
        # Root leaf extends along its -x: tilting the frame by -half_angle about y sends it downward.
        R_root = R_crease @ _rot_y(-half_angle)
        set_free_pose(scene.model, scene.data, "paper", crease_world, matrix_to_quat(R_root))
        self._set_hinge(scene, "paper_crease", 2 * half_angle)
        self._set_hinge(scene, "paper_fold_a", half_angle)
        self._set_hinge(scene, "paper_fold_b", -half_angle)
        for j in ("paper_free", "paper_crease", "paper_fold_a", "paper_fold_b"):
            jid = scene.model.joint(j).id
            adr = scene.model.jnt_dofadr[jid]
            n = 6 if j == "paper_free" else 1
            scene.data.qvel[adr: adr + n] = 0.0

    def reset(self, scene, rng):
        t = self.table
        yaw = rng.uniform(-BOX_YAW, BOX_YAW)
        center = np.array([t.center[0] - BOX_SETBACK, t.center[1]]) + rng.uniform(-0.02, 0.02, 2)
        set_static_pose(scene.model, self.box.name, [*center, t.top_z], yaw_quat(yaw))
        mujoco.mj_kinematics(scene.model, scene.data)
        self.box.set_lid(scene.model, scene.data, 0.0)
        _, R = self.box_frame(scene)
        floor = self.box.floor_z
        order = rng.permutation(2)
        for i, shoe in enumerate(self.shoes):
            side = (-1.0, 1.0)[order[i]]
            local = np.array([side * SHOE_X + rng.uniform(-0.004, 0.004), rng.uniform(-0.02, 0.02),
                              floor + 0.001])
            shoe_yaw = np.pi / 2 + (np.pi if rng.random() < 0.5 else 0.0) + rng.uniform(-0.05, 0.05)
            set_free_pose(scene.model, scene.data, shoe, self.to_world(scene, local), yaw_quat(yaw + shoe_yaw))
        half = rng.uniform(np.deg2rad(48), np.deg2rad(56))
        crease_local = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.015, 0.015),
                                 floor + SHOE.height + PAPER.leaf * np.sin(half) + 0.004])
        R_crease = R @ axis_angle_to_matrix([0, 0, 1], rng.uniform(-0.08, 0.08))
        self._lay_paper(scene, self.to_world(scene, crease_local), R_crease, half)
        scene.task_state.update(best=0)

    # ------------------------------------------------------------------ state

    def _geoms_of(self, scene, bodies) -> set[int]:
        ids = {scene.model.body(b).id for b in bodies}
        return {g for g in range(scene.model.ngeom) if scene.model.geom_bodyid[g] in ids}

    def paper_pinched(self, scene) -> bool:
        """Both fingers of one gripper touch the sheet (any of its segments)."""
        if "_paper_geoms" not in scene.task_state:
            scene.task_state["_paper_geoms"] = self._geoms_of(scene, PAPER_SEGMENTS)
        paper = scene.task_state["_paper_geoms"]
        finger = scene.index.finger_of_geom
        arm = scene.index.arm_of_geom
        touching: dict[int, set[int]] = {}
        for c in scene.data.contact[: scene.data.ncon]:
            for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if a in paper and finger[b] >= 0:
                    touching.setdefault(int(arm[b]), set()).add(int(finger[b]))
        return any(len(f) >= 2 for f in touching.values())

    def _paper_points(self, scene) -> np.ndarray:
        return np.stack([scene.data.body(b).xpos for b in PAPER_SEGMENTS])

    def paper_crease(self, scene) -> tuple[np.ndarray, np.ndarray]:
        """World position of the crease's midpoint and the crease line's direction."""
        b = scene.data.body("paper")
        return b.xpos.copy(), b.xmat.reshape(3, 3)[:, 1].copy()

    def paper_creased(self, scene) -> bool:
        """The sheet still has a ridge to pinch: its crease bent more than 60 degrees."""
        return float(scene.data.joint("paper_crease").qpos[0]) > np.deg2rad(60)

    def lid_open(self, scene) -> bool:
        return bool(self.lid_angle(scene) > LID_OPEN)

    def paper_out(self, scene) -> bool:
        """Every segment of the sheet inside the left bin's walls (a folded sheet may stand up in it)."""
        b = self.bins["left"]
        for seg in PAPER_SEGMENTS:
            g = scene.data.geom(f"{seg}_geom")
            if np.any(np.abs(g.xpos[:2] - b.center[:2]) > b.inner_half) or not (
                    b.center[2] - 0.01 < g.xpos[2] < b.center[2] + b.wall_height + 0.08):
                return False
        return not self.paper_pinched(scene)

    def shoe_out(self, scene, shoe: str) -> bool:
        return (self.bins["right"].contains(scene.data.body(shoe).xpos, margin=0.0) and not scene.held(shoe)
                and scene.at_rest(shoe, 0.1))

    def steps(self, scene) -> list[bool]:
        """Done flags of the four steps, in order."""
        shoes = sorted(self.shoe_out(scene, s) for s in self.shoes)[::-1]
        return [bool(self.lid_open(scene)), bool(self.paper_out(scene)), bool(shoes[0]), bool(shoes[1])]

    def progress(self, scene):
        done = self.steps(scene)
        n = sum(done)
        if n == 4:
            return 1.0
        ee = scene.ee_poses()[:, :3, 3]

        def near(p) -> float:  # 1 at the nearest gripper, 0 from 0.5 m away
            return float(np.clip(1 - np.min(np.linalg.norm(ee - p, axis=1)) / 0.5, 0, 1))

        part = 0.0
        if not done[0]:
            handle = self.to_world(scene, self.box.handle_local) if self.lid_angle(scene) < 0.05 else None
            part = max(0.8 * float(np.clip(self.lid_angle(scene) / LID_OPEN, 0, 1)),
                       0.1 * near(handle) if handle is not None else 0.0)
        elif not done[1]:
            part = 0.5 if self.paper_pinched(scene) else 0.3 * near(self.paper_crease(scene)[0])
        elif any(scene.held(s) for s in self.shoes):
            part = 0.5
        else:
            left = [s for s in self.shoes if not self.shoe_out(scene, s)]
            part = 0.3 * max(near(scene.data.body(s).xpos) for s in left) if left else 0.0
        return float(np.clip((n + part) / 4, 0, 1))

    def subtask_index(self, scene):
        done = self.steps(scene)
        for i, d in enumerate(done):
            if not d:
                return i
        return 3

    def outcome(self, scene):
        done = self.steps(scene)
        names = [s.name for s in self.subtasks]
        n = sum(done)
        detail = "all four steps done" if n == 4 else "done: " + (", ".join(
            nm for nm, d in zip(names, done) if d) or "nothing")
        return Outcome(success=bool(n == 4), credit=float(n / 4), detail=detail)

    def _out_of_reach(self, p) -> bool:
        t = self.table
        return bool(t.off_table(p)
                    or np.any(p[:2] < self.workspace.lower[:2] - 0.05)
                    or np.any(p[:2] > self.workspace.upper[:2] + 0.05))

    def _problems(self, scene) -> list[tuple[str, str]]:
        out = []
        for shoe in self.shoes:
            if self._out_of_reach(scene.data.body(shoe).xpos):
                out.append((shoe, f"{shoe} fell out of reach"))
        paper = self._paper_points(scene)
        if any(self._out_of_reach(p) for p in paper):
            out.append(("paper", "the packing paper fell out of reach"))
        elif (not self.paper_out(scene) and not self.paper_creased(scene) and not self.paper_pinched(scene)
              and scene.at_rest("paper")):
            out.append(("paper", "the packing paper lies flat with no crease to pinch"))
        return out

    def unrecoverable(self, scene):
        return [reason for _, reason in self._problems(scene)]

    def recover(self, scene, reasons, rng):
        fixes = []
        _, R = self.box_frame(scene)
        for what, reason in self._problems(scene):
            if what == "paper":
                if "flat" in reason:
                    crease, _ = self.paper_crease(scene)
                    spot = np.array([*crease[:2], max(crease[2], self.table.top_z)])
                else:
                    spot = self.to_world(scene, [-BOX_INNER[0] - 0.12, 0.0, 0.0])
                ground = self._support_below(scene, spot)
                spot[2] = ground + PAPER.leaf * np.sin(np.deg2rad(52)) + 0.005
                self._lay_paper(scene, spot, R, np.deg2rad(52))
                fixes.append("re-creased the packing paper and laid it down")
            else:
                slot = self.shoes.index(what)
                local = [(-1, 1)[slot] * SHOE_X, 0.0, self.box.floor_z + 0.002]
                yaw = np.arctan2(R[1, 0], R[0, 0]) + np.pi / 2
                set_free_pose(scene.model, scene.data, what, self.to_world(scene, local), yaw_quat(yaw))
                fixes.append(f"put {what} back into the box")
        mujoco.mj_kinematics(scene.model, scene.data)
        return "; ".join(fixes)

    def _support_below(self, scene, p) -> float:
        """Height of the first surface under point ``p`` (a ray cast down, the paper itself excluded)."""
        geomid = np.zeros(1, dtype=np.int32)
        body = scene.model.body("paper").id
        top = np.array([p[0], p[1], self.table.top_z + 0.5])
        d = mujoco.mj_ray(scene.model, scene.data, top, np.array([0, 0, -1.0]), None, 1, body, geomid)
        return float(top[2] - d) if d >= 0 else self.table.top_z

    # ------------------------------------------------------------------ expert

    def expert(self, scene, rng, failure=None):
        n_arms = len(scene.embodiment.arms)
        if failure is not None and failure not in self.failure_modes:
            raise ValueError(f"unknown failure mode {failure!r}; choose from {self.failure_modes}")
        home = scene.ee_poses()
        pending = {failure} if failure else set()

        def one_arm(arm, pos, R, grip, speed=0.25, tol=0.01, dwell=0.0, label="", angular_speed=1.5):
            positions, rotations, grips = [None] * n_arms, [None] * n_arms, [0.0] * n_arms
            positions[arm], rotations[arm], grips[arm] = np.asarray(pos, dtype=float), R, grip
            return Move(positions, rotations, grips, speed=speed, angular_speed=angular_speed, dwell_s=dwell,
                        tolerance=tol, label=label)

        def go_home(arm):
            return one_arm(arm, home[arm][:3, 3], home[arm][:3, :3], 0.0, speed=0.4, tol=0.03, label="home")

        def plan():
            while not all(self.steps(scene)):
                done = self.steps(scene)
                if not done[0]:
                    wrong = "wrong_side" in pending
                    early = "lid_released_early" in pending
                    pending.difference_update({"wrong_side", "lid_released_early"})
                    yield from self._open_lid(scene, one_arm, go_home, wrong_side=wrong, release_early=early)
                elif not done[1]:
                    miss = "paper_miss" in pending
                    pending.discard("paper_miss")
                    yield from self._move_paper(scene, rng, one_arm, go_home, n_arms, miss)
                else:
                    slip = "shoe_slip" in pending
                    pending.discard("shoe_slip")
                    yield from self._move_shoe(scene, rng, one_arm, go_home, n_arms, slip)

        return ReplanningExpert(plan, scene, n_arms=n_arms, control_dt=scene.config.control_dt, max_moves_s=5.0)

    def _open_lid(self, scene, one_arm, go_home, wrong_side=False, release_early=False):
        """Lift the lid by its tab to :data:`LIFT_ANGLE`, then push it past vertical from below.

        Lift: the tab's path is the circle ``h + R(theta) (g - h)`` about the
        hinge line; the tool turns with the lid up to :data:`TOOL_TURN_MAX`,
        beyond which the light pinch lets the tab turn between the pads. The
        stiff hinge holds the lid where it is released. Push: the closed
        fingers meet the lid's underside :data:`PUSH_HEIGHT` above the hinge
        and drive it past vertical (at ``x`` beyond the hinge, the lid stands
        at ``90 + atan(dx / PUSH_HEIGHT)`` degrees).
        """
        box = self.box
        p_box, R_box = self.box_frame(scene)
        hinge = p_box + R_box @ box.hinge_local
        axis, front = R_box[:, 1], -R_box[:, 0]
        handle = self.to_world(scene, box.handle_local + [0, 0, 0.015])
        if wrong_side:
            # Lift at the hinge edge: there is nothing to hold and no lever; the lid stays shut.
            handle = self.to_world(scene, box.hinge_local + [-0.03, TAB_Y, 0.006 + 0.015])
        arm = len(scene.embodiment.arms) - 1 if TAB_Y <= 0 else 0
        gripper = scene.embodiment.arms[arm].gripper
        box_yaw = float(np.arctan2(R_box[1, 0], R_box[0, 0]))
        # The fingers close along the hinge axis, across the tab: the one direction the tab never
        # moves in, so the stiff arm never fights the hinge.
        R0 = top_down_rotation(box_yaw)
        lid_top = handle[2] - 0.015
        grasp = handle.copy()
        grasp[2] = lid_top + gripper.tip_depth + TIP_CLEARANCE
        # A light pinch (the fingers just past contact): enough friction to lift the lid against the
        # hinge's friction, little enough torsion for the tab to turn between the pads.
        pinch = float(np.clip(1.0 - 2 * TAB_HALF_THICKNESS / gripper.stroke + 0.02, 0.0, 1.0))
        yield one_arm(arm, grasp + [0, 0, 0.08], R0, 0.4, speed=0.4, label="above lid tab")
        yield one_arm(arm, grasp, R0, 0.4, speed=0.12, tol=0.005, label="down to tab")
        yield one_arm(arm, grasp, R0, pinch, speed=0.05, tol=0.02, dwell=0.5, label="pinch tab")
        stop = np.deg2rad(30) if release_early else LIFT_ANGLE
        radius = float(np.linalg.norm(np.cross(grasp - hinge, axis)))
        angles = np.linspace(0, stop, 8)
        for prev, angle in zip(angles[:-1], angles[1:]):
            R = axis_angle_to_matrix(axis, angle)
            turn = axis_angle_to_matrix(axis, min(angle, TOOL_TURN_MAX)) @ R0
            # Turn the tool at the lid's own rate (v / r) so the pinched tab moves as one with the lid.
            rate = 0.12 / radius * (min(angle, TOOL_TURN_MAX) - min(prev, TOOL_TURN_MAX)) / (angle - prev)
            yield one_arm(arm, hinge + R @ (grasp - hinge), turn, pinch, speed=0.12, tol=0.015,
                          label=f"lift lid to {np.rad2deg(angle):.0f} deg", angular_speed=max(rate, 0.05))
        release = hinge + axis_angle_to_matrix(axis, stop) @ (grasp - hinge)
        turn = axis_angle_to_matrix(axis, min(stop, TOOL_TURN_MAX)) @ R0
        yield one_arm(arm, release, turn, 0.0, speed=0.05, tol=0.03, dwell=0.3, label="release lid")
        # Back off the lid along its normal first: the open fingers still straddle the tab along the
        # hinge axis, and sliding straight along it pressed a finger into the tab (130-260 N, the arm
        # stalled until the move timed out).
        normal = axis_angle_to_matrix(axis, stop) @ R_box[:, 2]
        clear = release + 0.05 * normal
        yield one_arm(arm, clear, turn, 0.0, speed=0.1, tol=0.02, label="off the tab")
        # Slide off the lid's end along the hinge (the housing is 6 cm wide that way) and go home.
        side = -1.0 if TAB_Y <= 0 else 1.0
        beside = side * (box.inner_half[1] + 0.1)
        yield one_arm(arm, clear + axis * (beside - TAB_Y), turn, 0.0, speed=0.3, tol=0.03,
                      label="slide off lid")
        if release_early:
            yield go_home(arm)
            return
        # The other arm pushes the lid's underside from the front, on its own half of the lid; it sets
        # off while this arm goes home (both at once: the lid waits on its stiff hinge).
        pusher = len(scene.embodiment.arms) - 1 - arm
        push_y = -side * PUSH_Y
        lift = np.array([0, 0, PUSH_HEIGHT])
        start = hinge + front * PUSH_START + axis * push_y + lift
        # Over the raised lid's free edge, not through it.
        high = scene.ee_poses()[pusher][:3, 3].copy()
        high[2] = self.workspace.upper[2] - 0.02
        both = go_home(arm)
        both.positions[pusher], both.rotations[pusher], both.gripper[pusher] = high, R0, 1.0
        both.label = "home / pusher up"
        yield both
        over = start.copy()
        over[2] = high[2]
        yield one_arm(pusher, over, R0, 1.0, speed=0.4, tol=0.02, label="over the lid")
        yield one_arm(pusher, start, R0, 1.0, speed=0.2, tol=0.01, label="push start")
        end = hinge - front * PUSH_PAST + axis * push_y + lift
        yield one_arm(pusher, end, R0, 1.0, speed=0.1, tol=0.015, label="push lid open")
        yield one_arm(pusher, start, R0, 0.0, speed=0.2, tol=0.02, label="withdraw")

    def _move_paper(self, scene, rng, one_arm, go_home, n_arms, miss=False):
        crease, line = self.paper_crease(scene)
        arm = 0  # the left arm: the paper goes to the left bin
        gripper = scene.embodiment.arms[arm].gripper
        across = np.cross(line, [0, 0, 1.0])
        across /= np.linalg.norm(across)
        yaw = float(np.arctan2(-across[0], across[1]))  # tool y (closing) across the crease
        grasp = crease.copy()
        grasp[2] -= 0.002  # the pads centred just under the fold
        if miss:
            grasp[:2] += across[:2] * 0.03
        place = np.array([*self.bins["left"].center[:2], self.bins["left"].center[2] + 0.09])
        # Squeeze the fold only a little past contact: the force stays far below a full squeeze on
        # the leaves, which (jointed to the root) the press detector counts as fixtures.
        grip = float(np.clip(1.0 - 2 * PAPER.crease_radius / gripper.stroke + 0.03, 0.0, 1.0))
        yield from pick_place_moves(arm, n_arms, grasp, yaw, place, CLEARANCE_Z + self.table.top_z,
                                    pregrasp=0.0, grip=grip)

    def _move_shoe(self, scene, rng, one_arm, go_home, n_arms, slip=False):
        left = [s for s in self.shoes if not self.shoe_out(scene, s)]
        if not left:
            return
        shoe = left[0]
        body = scene.data.body(shoe)
        R_shoe = body.xmat.reshape(3, 3)
        # The jaws are symmetric: fold the grasp yaw to [-pi/2, pi/2) so the wrist never turns half round.
        yaw = (float(np.arctan2(R_shoe[1, 0], R_shoe[0, 0])) + np.pi / 2) % np.pi - np.pi / 2
        arm = n_arms - 1  # the right arm: shoes go to the right bin
        gripper = scene.embodiment.arms[arm].gripper
        grasp = body.xpos + R_shoe @ [SHOE.upper_x + 0.01, 0, 0]
        grasp[2] = body.xpos[2] + max(SHOE.height / 2, gripper.tip_depth + TIP_CLEARANCE)
        in_bin = sum(self.shoe_out(scene, s) for s in self.shoes)
        b = self.bins["right"]
        # The shoes keep their yaw (long side roughly along y): side by side along x.
        place = np.array([b.center[0] + (0.05 if in_bin == 0 else -0.05), b.center[1],
                          b.center[2] + 0.012 + (grasp[2] - body.xpos[2])])
        perturb = Perturbation(release_early=True) if slip else None
        pre = pregrasp_command(SHOE.width, gripper.stroke)
        yield from pick_place_moves(arm, n_arms, grasp, yaw, place, CLEARANCE_Z + self.table.top_z, perturb,
                                    pregrasp=pre)


__all__ = ["Shoebox", "ShoeSpec", "PaperSpec", "add_shoe", "add_paper", "FAILURES"]
