"""Screw sorting: small screws of four types, each into its compartment of a toolbox.

Scene: a static toolbox with four compartments in a row (one per screw type)
in the middle of the table, and 5 to 7 screws (every type at least once)
scattered on the table to its left and right, at seeded positions at least
7 cm apart. Each screw is one free rigid body, a cylinder head plus a
cylinder shank, standing on its head as fasteners stand in a tray: the
parallel gripper pinches the shank from above. Screws can topple, roll and
shift when pushed.

Why standing: the finger pads' lowest edge is 6.5 mm above the finger tips,
and the tips stay 4 mm above whatever the screw stands on, so a lying screw
would need a diameter above about 24 mm to be pinched. Standing, shanks down
to 7 mm diameter (M7) are grasped reliably; that is the smallest type here.

Credit (success per placement): the fraction of screws resting, released,
in their own compartment; success when all are. Progress adds half a screw
while one is held. Subtasks: ``pick`` and ``place``.

Unrecoverable (the minimum fix in brackets):

- a screw out of reach: off the table or outside the robot's workspace box
  (stood back up on the table, inside reach);
- a screw in the wrong compartment (taken out and stood on the table);
- a screw lying on its side outside the toolbox: a top-down parallel
  gripper cannot pinch it (stood back up where it lies).

Time limit: 300 s (the paper's cap for this task).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from cortex_sdk.contract import Outcome, Subtask, Task, Thresholds
from cortex_sdk.sim.expert import Move, ReplanningExpert, pick_place_moves, pick_place_perturbation
from cortex_sdk.sim.objects import add_compartment_box, set_free_pose, yaw_quat

FAILURES = ("dropped_screw", "wrong_compartment", "grasp_offset", "rushed_approach")
"""Failures the expert can inject: a release mid-transport, a placement into another compartment,
a grasp 1.5 to 2.5 cm off the shank, a 3x rushed approach."""


@dataclasses.dataclass(frozen=True)
class ScrewType:
    """A screw standing on its head: head and shank cylinders (radius, height), mass."""

    name: str
    head_radius: float
    head_height: float
    shank_radius: float
    shank_length: float
    mass: float
    rgba: tuple[float, float, float, float]

    @property
    def length(self) -> float:
        return self.head_height + self.shank_length


SCREW_TYPES = (
    ScrewType("hex_bolt", 0.0085, 0.0055, 0.004, 0.035, 0.017, (0.62, 0.64, 0.68, 1)),
    ScrewType("flange_bolt", 0.0105, 0.006, 0.005, 0.030, 0.022, (0.85, 0.7, 0.25, 1)),
    ScrewType("machine_screw", 0.0075, 0.004, 0.0035, 0.028, 0.008, (0.25, 0.25, 0.28, 1)),
    ScrewType("carriage_bolt", 0.011, 0.0045, 0.0045, 0.040, 0.02, (0.55, 0.35, 0.2, 1)),
)
MAX_SCREWS = 7
MIN_SCREWS = 5
COMPARTMENT_HALF = (0.065, 0.035)
"""Long along x: the fingers close and open along x, so they never meet a divider."""
TOOLBOX_WALL = 0.035
CLEARANCE_Z = 0.15
MIN_SPACING = 0.07
TIP_CLEARANCE = 0.004
"""Finger tips stay this far above the screw head (m)."""
GRASP_YAW = np.pi / 2
"""Fingers close along world x: along a compartment's long side."""


def add_screw(spec: mujoco.MjSpec, name: str, kind: ScrewType, pos) -> None:
    """A free screw body whose origin is the bottom centre of its head (it stands on the head)."""
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    body.add_freejoint(name=f"{name}_free")
    cyl = mujoco.mjtGeom.mjGEOM_CYLINDER
    common = dict(condim=4, friction=[0.9, 0.01, 0.0005], solref=[0.004, 1.0], solimp=[0.95, 0.99, 0.001, 0.5, 2.0])
    head_mass = kind.mass * 0.4
    body.add_geom(name=f"{name}_head", type=cyl, size=[kind.head_radius, kind.head_height / 2, 0],
                  pos=[0, 0, kind.head_height / 2], mass=head_mass, rgba=list(kind.rgba), **common)
    body.add_geom(name=f"{name}_shank", type=cyl, size=[kind.shank_radius, kind.shank_length / 2, 0],
                  pos=[0, 0, kind.head_height + kind.shank_length / 2], mass=kind.mass - head_mass,
                  rgba=list(kind.rgba), **common)


class Screws(Task):
    name = "screws"
    summary = "put each screw into its compartment of the toolbox"
    prompts = (
        "put each screw into its compartment of the toolbox",
        "sort the screws into the toolbox by type",
        "place every screw in the matching compartment",
        "tidy the screws away: one type per compartment",
    )
    embodiments = ("dual_ur",)
    subtasks = (Subtask("pick", "reach and pinch the next screw"),
                Subtask("place", "carry it over its compartment and release it"))
    thresholds = Thresholds(
        eps={"pick": 0.01, "place": 0.01}, risk_weight=1.0, completion_weight=0.5, k=2, wm_horizon=5,
        time_limit_s=300.0, deadlock_s=15.0,
    )
    failure_modes = FAILURES

    # ------------------------------------------------------------------ scene

    def build_scene(self, spec, table, embodiment):
        self.table = table
        self.workspace = embodiment.limits.workspace
        self.toolbox = add_compartment_box(spec, "toolbox", table.center, table.top_z, len(SCREW_TYPES),
                                           COMPARTMENT_HALF, TOOLBOX_WALL)
        self.slots = [f"screw_{i}" for i in range(MAX_SCREWS)]
        for i, name in enumerate(self.slots):
            add_screw(spec, name, SCREW_TYPES[i % len(SCREW_TYPES)], self._storage(i))

    def _storage(self, i: int) -> list[float]:
        """Off the table, far from the robot: where screws not in this trial wait."""
        return [self.table.center[0] - 2.5 - 0.1 * i, self.table.center[1], self.table.top_z - 0.7]

    def kind(self, slot: int) -> ScrewType:
        return SCREW_TYPES[slot % len(SCREW_TYPES)]

    def _scatter_regions(self):
        """Two table areas beside the toolbox, inside the workspace box: (lower, upper) xy corners."""
        lo, hi = self.workspace.lower[:2] + 0.07, self.workspace.upper[:2] - 0.1
        y_in = self.toolbox.compartments[-1].center[1] + COMPARTMENT_HALF[1] + 0.07
        return [(np.array([lo[0], y_in]), np.array([hi[0], min(hi[1], y_in + 0.25)])),
                (np.array([lo[0], max(lo[1], -y_in - 0.25)]), np.array([hi[0], -y_in]))]

    def _free_spot(self, scene, rng, avoid: list[int]) -> np.ndarray:
        regions = self._scatter_regions()
        others = [self._pos(scene, s)[:2] for s in avoid]
        for _ in range(200):
            lo, hi = regions[int(rng.integers(2))]
            xy = rng.uniform(lo, hi)
            if all(np.linalg.norm(xy - o) >= MIN_SPACING for o in others):
                return xy
        raise RuntimeError("no free spot on the table for a screw")

    def _stand(self, scene, slot: int, xy, yaw: float = 0.0) -> None:
        set_free_pose(scene.model, scene.data, self.slots[slot], [xy[0], xy[1], self.table.top_z + 0.0005],
                      yaw_quat(yaw))
        mujoco.mj_kinematics(scene.model, scene.data)

    def reset(self, scene, rng):
        n = int(rng.integers(MIN_SCREWS, MAX_SCREWS + 1))
        # Every type at least once: slots 0..3 are one of each type, the rest repeat types.
        active = list(range(len(SCREW_TYPES))) + sorted(
            rng.choice(np.arange(len(SCREW_TYPES), MAX_SCREWS), size=n - len(SCREW_TYPES), replace=False).tolist())
        for i in range(MAX_SCREWS):
            set_free_pose(scene.model, scene.data, self.slots[i], self._storage(i), [1, 0, 0, 0])
        mujoco.mj_kinematics(scene.model, scene.data)
        placed: list[int] = []
        for slot in active:
            self._stand(scene, slot, self._free_spot(scene, rng, placed), rng.uniform(-np.pi, np.pi))
            placed.append(slot)
        scene.task_state.update(active=active)

    # ------------------------------------------------------------------ state

    def _pos(self, scene, slot: int) -> np.ndarray:
        return scene.data.body(self.slots[slot]).xpos.copy()

    def _upright(self, scene, slot: int) -> bool:
        """The screw's axis within 30 degrees of vertical."""
        return bool(scene.data.body(self.slots[slot]).xmat.reshape(3, 3)[2, 2] > np.cos(np.deg2rad(30)))

    def _center(self, scene, slot: int) -> np.ndarray:
        """Centre of the screw along its axis (head bottom + half its length)."""
        body = scene.data.body(self.slots[slot])
        return body.xpos + body.xmat.reshape(3, 3)[:, 2] * self.kind(slot).length / 2

    def compartment(self, scene, slot: int) -> int:
        """Compartment holding the screw (its centre), or -1."""
        return self.toolbox.compartment_of(self._center(scene, slot))

    def placed(self, scene, slot: int) -> bool:
        return self.compartment(scene, slot) == slot % len(SCREW_TYPES) and not scene.held(self.slots[slot])

    def remaining(self, scene) -> list[int]:
        return [s for s in scene.task_state["active"] if not self.placed(scene, s)]

    def progress(self, scene):
        active = scene.task_state["active"]
        done = len(active) - len(self.remaining(scene))
        held = any(scene.held(self.slots[s]) for s in active)
        return float(min(1.0, (done + (0.5 if held and done < len(active) else 0.0)) / len(active)))

    def subtask_index(self, scene):
        return int(any(scene.held(self.slots[s]) for s in scene.task_state["active"]))

    def outcome(self, scene):
        active = scene.task_state["active"]
        done = len(active) - len(self.remaining(scene))
        return Outcome(success=done == len(active), credit=done / len(active),
                       detail=f"{done}/{len(active)} screws placed")

    def _problems(self, scene) -> list[tuple[int, str]]:
        out = []
        t = self.table
        for s in scene.task_state["active"]:
            name = self.slots[s]
            p = self._center(scene, s)
            box = self.compartment(scene, s)
            if t.off_table(p) or not (
                    np.all(p[:2] >= self.workspace.lower[:2]) and np.all(p[:2] <= self.workspace.upper[:2])):
                out.append((s, f"{name} ({self.kind(s).name}) rolled out of reach"))
            elif box >= 0 and box != s % len(SCREW_TYPES) and not scene.held(name) and scene.at_rest(name):
                out.append((s, f"{name} ({self.kind(s).name}) is in the wrong compartment "
                               f"({SCREW_TYPES[box].name})"))
            elif box < 0 and not scene.held(name) and not self._upright(scene, s) and scene.at_rest(name):
                out.append((s, f"{name} ({self.kind(s).name}) lies on its side where the gripper cannot pinch it"))
        return out

    def unrecoverable(self, scene):
        return [reason for _, reason in self._problems(scene)]

    def recover(self, scene, reasons, rng):
        fixes = []
        for s, reason in self._problems(scene):
            others = [o for o in scene.task_state["active"] if o != s]
            if "lies on its side" in reason and self._clear(scene, self._pos(scene, s)[:2], others):
                xy = self._pos(scene, s)[:2]
                fixes.append(f"stood {self.slots[s]} back up")
            else:
                xy = self._free_spot(scene, rng, others)
                fixes.append(f"stood {self.slots[s]} on the table at ({xy[0]:.2f}, {xy[1]:.2f})")
            self._stand(scene, s, xy)
        return "; ".join(fixes)

    def _clear(self, scene, xy, others) -> bool:
        lo, hi = self.workspace.lower[:2] + 0.05, self.workspace.upper[:2] - 0.05
        in_box = self.toolbox.compartment_of([xy[0], xy[1], self.table.top_z + 0.02], margin=-0.03) >= 0
        return bool(np.all(xy >= lo) and np.all(xy <= hi) and not in_box and all(
            np.linalg.norm(xy - self._pos(scene, o)[:2]) > 0.05 for o in others))

    # ------------------------------------------------------------------ expert

    def grasp_point(self, scene, slot: int, gripper) -> np.ndarray:
        """TCP target on the shank: its middle, unless that would put the finger tips within
        :data:`TIP_CLEARANCE` of the head."""
        kind = self.kind(slot)
        base = self._pos(scene, slot)
        tip = gripper.tip_depth if gripper else 0.0
        z = max(base[2] + kind.head_height + kind.shank_length / 2, base[2] + kind.head_height + tip + TIP_CLEARANCE)
        return np.array([base[0], base[1], min(z, base[2] + kind.length - 0.006)])

    def expert(self, scene, rng, failure=None):
        n_arms = len(scene.embodiment.arms)
        if failure is not None and failure not in self.failure_modes:
            raise ValueError(f"unknown failure mode {failure!r}; choose from {self.failure_modes}")
        home = scene.ee_poses()
        injected = {"done": False}

        def plan():
            while True:
                remaining = self.remaining(scene)
                if not remaining:
                    return
                # Nearest to the toolbox first: the arm's path never sweeps over a waiting screw.
                slot = min(remaining, key=lambda s: np.linalg.norm(self._pos(scene, s)[:2] - self.table.center))
                p = self._pos(scene, slot)
                arm = 0 if p[1] >= self.table.center[1] else n_arms - 1
                gripper = scene.embodiment.arms[arm].gripper
                grasp = self.grasp_point(scene, slot, gripper)
                cell = self.toolbox.compartments[slot % len(SCREW_TYPES)]
                # Release with the screw's head 1 cm above the compartment floor.
                place = np.array([*cell.center[:2], cell.center[2] + 0.01 + (grasp[2] - p[2])])
                perturb = None
                if failure is not None and not injected["done"]:
                    injected["done"] = True
                    perturb = self._perturbation(failure, rng, slot, place)
                pre = float(np.clip(1.0 - (2 * self.kind(slot).head_radius + 0.03) / gripper.stroke, 0, 1)) if gripper else 0.0
                yield from pick_place_moves(arm, n_arms, grasp, GRASP_YAW, place, CLEARANCE_Z + self.table.top_z,
                                            perturb, pregrasp=pre)
                # Back to the home hover so the other arm has the toolbox to itself.
                positions, rotations = [None] * n_arms, [None] * n_arms
                positions[arm], rotations[arm] = home[arm][:3, 3], home[arm][:3, :3]
                yield Move(positions, rotations, [0.0] * n_arms, speed=0.4, tolerance=0.03, label="home")

        return ReplanningExpert(plan, scene, n_arms=n_arms, control_dt=scene.config.control_dt)

    def _perturbation(self, failure: str, rng, slot: int, place: np.ndarray):
        if failure == "dropped_screw":
            return pick_place_perturbation("early_release", rng, place)
        if failure == "wrong_compartment":
            wrong = (slot + int(rng.integers(1, len(SCREW_TYPES)))) % len(SCREW_TYPES)
            cell = self.toolbox.compartments[wrong]
            return pick_place_perturbation("wrong_bin", rng, np.array([*cell.center[:2], place[2]]))
        if failure == "grasp_offset":
            p = pick_place_perturbation("grasp_offset", rng, place)
            # The fingers close along x here: offset across them (along y) so the pads miss the shank.
            return dataclasses.replace(p, grasp_offset=(0.0, float(rng.choice([-1, 1]) * rng.uniform(0.015, 0.025)), 0.0))
        return pick_place_perturbation(failure, rng, place)


__all__ = ["Screws", "ScrewType", "SCREW_TYPES", "add_screw", "FAILURES"]
