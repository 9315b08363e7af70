"""Item/trash sorting from a tote into two bins.

Scene: a tote in the middle of the table holds ``n`` objects (10 to 15 per
seed, each of one of :data:`CATEGORIES`) on a jittered grid with random yaw;
the trash bin stands on the left (+y), the item bin on the right (-y).
Objects beyond ``n`` wait in storage off the table (on the floor, far from
the robot) and take no part in the trial.

Credit: the fraction of active objects resting in their correct bin; success
when all are. Progress adds a fraction of the next pick's state to that
count. Subtasks: ``pick`` (reach and grasp an object) and ``place`` (carry it
to its bin and release). Unrecoverable: an object off the table (returned to
the tote by the minimum fix).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cortex_sdk.contract import Outcome, Subtask, Task, Thresholds
from cortex_sdk.control.rotations import yaw_quat
from cortex_sdk.sim.expert import (
    PICK_PLACE_FAILURES,
    WaypointExpert,
    object_yaw,
    park_positions,
    pick_place_moves,
    pick_place_perturbation,
    grasp_height,
    finger_clearance,
    pregrasp_command,
)
from cortex_sdk.sim.objects import ItemSpec, add_bin, add_item, set_free_pose


@dataclasses.dataclass(frozen=True)
class Category:
    name: str
    trash: bool
    shape: str
    size: tuple[float, ...]
    mass: float
    rgba: tuple[float, float, float, float]


CATEGORIES = (
    Category("bottle", False, "cylinder", (0.024, 0.045), 0.15, (0.15, 0.3, 0.85, 1)),
    Category("can", False, "cylinder", (0.026, 0.04), 0.14, (0.7, 0.7, 0.72, 1)),
    Category("box", False, "box", (0.028, 0.022, 0.03), 0.12, (0.6, 0.42, 0.25, 1)),
    Category("toy", False, "box", (0.022, 0.022, 0.022), 0.08, (0.95, 0.8, 0.1, 1)),
    Category("empty_bottle", True, "cylinder", (0.024, 0.045), 0.04, (0.45, 0.6, 0.95, 1)),
    Category("cup", True, "cylinder", (0.028, 0.035), 0.03, (0.95, 0.95, 0.93, 1)),
    Category("paper", True, "box", (0.026, 0.024, 0.02), 0.02, (0.82, 0.82, 0.78, 1)),
    Category("wrapper", True, "box", (0.032, 0.02, 0.012), 0.02, (0.95, 0.5, 0.15, 1)),
)
MAX_OBJECTS = 15
MIN_OBJECTS = 10
TOTE_HALF = (0.2, 0.16)
ROW_PITCH = 0.12
"""Grid pitch along x (the fingers close along x, so this gap takes the open fingers)."""
COL_PITCH = 0.07
YAW_JITTER = 0.45
"""Radians around the grasp-friendly yaw (narrow side facing the fingers)."""
BIN_HALF = (0.1, 0.1)
FINGER_HALF_THICKNESS = 0.008
CLEARANCE_Z = 0.2


class Sorting(Task):
    name = "sorting"
    summary = "sort items and trash from a tote into two bins"
    prompts = (
        "sort the objects: trash into the left bin, items into the right bin",
        "put the trash in the left bin and the items in the right bin",
        "clear the tote, separating trash from items",
        "move every object from the box into the correct bin",
    )
    embodiments = ("dual_ur", "humanoid")
    subtasks = (Subtask("pick", "reach and grasp the next object"), Subtask("place", "put it in its bin"))
    thresholds = Thresholds(
        eps={"pick": 0.01, "place": 0.01}, risk_weight=1.0, completion_weight=0.5, k=2, wm_horizon=5,
        time_limit_s=300.0, deadlock_s=15.0,
    )
    failure_modes = PICK_PLACE_FAILURES

    def build_scene(self, spec, table, embodiment):
        self.table = table
        c = table.center
        side = min(0.33, table.half_size[1] - BIN_HALF[1] - 0.03)
        self.tote = add_bin(spec, "tote", c, table.top_z, TOTE_HALF, 0.06, rgba=(0.4, 0.4, 0.45, 1))
        self.bins = {
            True: add_bin(spec, "trash_bin", (c[0], c[1] + side), table.top_z, BIN_HALF, 0.05, rgba=(0.55, 0.3, 0.3, 1)),
            False: add_bin(spec, "item_bin", (c[0], c[1] - side), table.top_z, BIN_HALF, 0.05, rgba=(0.3, 0.55, 0.35, 1)),
        }
        self.slots: list[str] = []
        for i in range(MAX_OBJECTS):
            name = f"object_{i:02d}"
            # Each slot has a fixed category pattern; reset draws which slots take part.
            cat = CATEGORIES[i % len(CATEGORIES)]
            add_item(spec, ItemSpec(name, cat.shape, cat.size, cat.mass, cat.rgba), self._storage(i))
            self.slots.append(name)

    def _storage(self, i: int) -> list[float]:
        return [self.table.center[0] - 2.5 - 0.15 * (i % 5), self.table.center[1] + 0.15 * (i // 5) - 0.15,
                self.table.top_z - 0.7]

    def category(self, slot: int) -> Category:
        return CATEGORIES[slot % len(CATEGORIES)]

    def reset(self, scene, rng):
        n = int(rng.integers(MIN_OBJECTS, MAX_OBJECTS + 1))
        active = sorted(rng.choice(MAX_OBJECTS, size=n, replace=False).tolist())
        cells = rng.permutation(15)[:n]
        z0 = self.tote.center[2]
        for i in range(MAX_OBJECTS):
            set_free_pose(scene.model, scene.data, self.slots[i], self._storage(i), [1, 0, 0, 0])
        for slot, cell in zip(active, cells):
            col, row = cell % 5, cell // 5
            x = self.tote.center[0] + (row - 1) * ROW_PITCH + rng.uniform(-0.01, 0.01)
            y = self.tote.center[1] + (col - 2) * COL_PITCH + rng.uniform(-0.004, 0.004)
            # Items come roughly aligned in the tote, narrow side along x, as from an upstream conveyor.
            yaw = rng.choice([-1.0, 1.0]) * np.pi / 2 + rng.uniform(-YAW_JITTER, YAW_JITTER)
            item = self._spec(slot)
            quat = yaw_quat(yaw)
            set_free_pose(scene.model, scene.data, self.slots[slot], [x, y, z0 + item.half_height + 0.002], quat)
        scene.task_state.update(active=active)

    def _spec(self, slot: int) -> ItemSpec:
        c = self.category(slot)
        return ItemSpec(self.slots[slot], c.shape, c.size, c.mass, c.rgba)

    # ------------------------------------------------------------------ state

    def _pos(self, scene, slot: int) -> np.ndarray:
        return scene.data.body(self.slots[slot]).xpos.copy()

    def _sorted(self, scene, slot: int) -> bool:
        name = self.slots[slot]
        return (self.bins[self.category(slot).trash].contains(self._pos(scene, slot), margin=0.0)
                and not scene.held(name))

    def remaining(self, scene) -> list[int]:
        return [s for s in scene.task_state["active"] if not self._sorted(scene, s)]

    def progress(self, scene):
        active = scene.task_state["active"]
        done = len(active) - len(self.remaining(scene))
        held = any(scene.held(self.slots[s]) for s in active)
        return float((done + (0.5 if held else 0.0)) / len(active))

    def subtask_index(self, scene):
        return int(any(scene.held(self.slots[s]) for s in scene.task_state["active"]))

    def outcome(self, scene):
        active = scene.task_state["active"]
        done = len(active) - len(self.remaining(scene))
        return Outcome(success=done == len(active), credit=done / len(active),
                       detail=f"{done}/{len(active)} objects sorted")

    def _off_table(self, scene) -> list[int]:
        t = self.table
        out = []
        for s in scene.task_state["active"]:
            p = self._pos(scene, s)
            if t.off_table(p):
                out.append(s)
        return out

    def unrecoverable(self, scene):
        return [f"{self.slots[s]} ({self.category(s).name}) fell off the table" for s in self._off_table(scene)]

    def recover(self, scene, reasons, rng):
        moved = []
        for s in self._off_table(scene):
            xy = self.tote.random_xy(rng, margin=0.04)
            set_free_pose(scene.model, scene.data, self.slots[s],
                          [*xy, self.tote.center[2] + self._spec(s).half_height + 0.03], [1, 0, 0, 0])
            moved.append(self.slots[s])
        return f"returned {', '.join(moved)} to the tote"

    # ------------------------------------------------------------------ expert

    def _footprint(self, scene, slot: int) -> float:
        c = self.category(slot)
        return float(np.hypot(c.size[0], c.size[1])) if c.shape == "box" else c.size[0]

    def _support_z(self, scene, slot: int) -> float:
        """Floor height of the container the object is in (tote or a bin), else the table."""
        p = self._pos(scene, slot)
        for container in (self.tote, *self.bins.values()):
            if container.contains(p, margin=-0.02):
                return float(container.center[2])
        return float(self.table.top_z)

    def _grasp(self, scene, slot: int) -> tuple[int, float, float, float]:
        """(slot, yaw, grasp width, finger clearance) of the best top-down grasp of an object."""
        c = self.category(slot)
        p = self._pos(scene, slot)
        R = scene.data.body(self.slots[slot]).xmat.reshape(3, 3)
        upright = abs(R[2, 2]) > 0.9
        if c.shape == "cylinder" and not upright:
            axis = R[:2, 2]
            options = [(float(np.arctan2(axis[1], axis[0])), 2 * c.size[0])]  # across the lying body
        elif c.shape == "cylinder":
            options = [(y, 2 * c.size[0]) for y in np.linspace(-np.pi / 2, np.pi / 2, 6, endpoint=False)]
        else:
            yaw = object_yaw(scene, self.slots[slot])
            options = [(yaw, 2 * c.size[1]), (yaw + np.pi / 2, 2 * c.size[0])]
        others = [s for s in scene.task_state["active"] if s != slot]
        obstacles = np.array([[*self._pos(scene, s)[:2], self._footprint(scene, s)] for s in others]).reshape(-1, 3)
        near = obstacles[np.linalg.norm(obstacles[:, :2] - p[:2], axis=1) < 0.25]
        walls = self.tote if self.tote.contains(p, margin=-0.02) else None
        scored = [(yaw, w, finger_clearance(p[:2], yaw, w / 2 + FINGER_HALF_THICKNESS + 0.012, near, walls))
                  for yaw, w in options]
        yaw, width, clearance = max(scored, key=lambda t: t[2])
        return slot, yaw, width, clearance

    def _place(self, scene, target_bin, item: ItemSpec, width: float, tip: float, rng) -> np.ndarray:
        """TCP release point: the emptiest spot of the bin, 1.5 cm above whatever lies there, far
        enough from the walls for the fingers opening around an item ``width`` wide."""
        inside = [s for s in scene.task_state["active"] if target_bin.contains(self._pos(scene, s))]
        margin = max(0.045, (width + 0.025) / 2 + FINGER_HALF_THICKNESS * 2 + 0.006)
        spots = [target_bin.random_xy(rng, margin=margin) for _ in range(12)]
        pos = [self._pos(scene, s) for s in inside]

        def room(xy):
            return min((np.linalg.norm(q[:2] - xy) for q in pos), default=1.0)

        xy = max(spots, key=room)
        floor = float(target_bin.center[2])
        pile = [q[2] + self._spec(s).half_height for s, q in zip(inside, pos) if np.linalg.norm(q[:2] - xy) < 0.07]
        bottom = max([floor, *pile]) + 0.015
        return np.array([*xy, max(bottom + item.half_height, floor + tip + 0.004)])

    def expert(self, scene, rng, failure=None):
        n_arms = len(scene.embodiment.arms)
        if failure is not None and failure not in self.failure_modes:
            raise ValueError(f"unknown failure mode {failure!r}; choose from {self.failure_modes}")
        injected = {"done": False}

        def plan():
            while True:
                remaining = self.remaining(scene)
                if not remaining:
                    return
                candidates = [self._grasp(scene, s) for s in remaining]
                # The object with the most room around its fingers first.
                slot, yaw, width, clearance = max(candidates, key=lambda c: c[3])
                cat = self.category(slot)
                target_bin = self.bins[cat.trash]
                ee = scene.ee_poses()[:, :3, 3]
                arm = int(np.argmin(np.linalg.norm(ee[:, :2] - target_bin.center[:2], axis=1)))
                gripper = scene.embodiment.arms[arm].gripper
                tip = gripper.tip_depth if gripper else 0.0
                p = self._pos(scene, slot)
                item = self._spec(slot)
                support = self._support_z(scene, slot)
                grasp = p.copy()
                grasp[2] = grasp_height(p[2], support, tip)
                perturb = None
                if failure is not None and not injected["done"]:
                    injected["done"] = True
                    perturb = pick_place_perturbation(failure, rng, self.bins[not cat.trash].center + [0, 0, 0.08])
                pre = pregrasp_command(width, gripper.stroke) if gripper else 0.0
                place = self._place(scene, target_bin, item, width, tip, rng)
                yield from pick_place_moves(arm, n_arms, grasp, yaw, place,
                                            CLEARANCE_Z + self.table.top_z, perturb, pregrasp=pre,
                                            park=park_positions(scene.home_ee_poses()[:, :3, 3], arm,
                                                                scene.embodiment.limits.workspace))

        return WaypointExpert(plan, n_arms=n_arms, control_dt=scene.config.control_dt, max_moves_s=4.0)
