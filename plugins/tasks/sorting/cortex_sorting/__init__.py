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

import collections
import dataclasses

import numpy as np

from cortex_sdk.contract import Outcome, Subtask, Task, Thresholds
from cortex_sdk.control.rotations import yaw_quat
from cortex_sdk.sim.expert import (
    PICK_PLACE_FAILURES,
    Move,
    ReplanningExpert,
    top_down_rotation,
    closing_direction,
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
FINGER_HALF_WIDTH = 0.011
"""Half width of a finger across the closing direction (m)."""
HOUSING_HALF = (0.0625, 0.03)
"""Gripper housing half extents along and across the closing direction (m)."""
HOUSING_BOTTOM = 0.04
"""Housing underside above the TCP (m)."""
TIP_DEPTH = 0.02
"""Finger tips below the TCP (m)."""
WALL_THICKNESS = 0.01
RELEASE_MARGIN = 0.01
"""The fingers open to the item's width plus this to let go (m): a narrow release fits more items in a bin."""
RELEASE_HEIGHT = 0.01
"""Gap (m) between a released item and the floor (or pile) under it."""
NUDGE_PRESS = 0.005
"""How far (m) the closed fingers press into an object's top while rolling or dragging it."""
MAX_NUDGES = 3
"""Nudges per object before the expert tries its best grasp anyway."""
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
        """Radius of the circle around the object's footprint as it lies now."""
        c = self.category(slot)
        if c.shape == "box":
            return float(np.hypot(c.size[0], c.size[1]))
        R = scene.data.body(self.slots[slot]).xmat.reshape(3, 3)
        return float(c.size[0] if abs(R[2, 2]) > 0.7 else max(c.size))

    def _support_z(self, scene, slot: int) -> float:
        """Floor height of the container the object is in (tote or a bin), else the table."""
        p = self._pos(scene, slot)
        for container in (self.tote, *self.bins.values()):
            if container.contains(p, margin=-0.02):
                return float(container.center[2])
        return float(self.table.top_z)

    def _grasp(self, scene, slot: int) -> tuple[int, float, float, float]:
        """(slot, yaw, grasp width, finger clearance) of the best top-down grasp of an object."""
        p = self._pos(scene, slot)
        near = self._neighbours(scene, slot, p)
        grasp_z = grasp_height(p[2], self._support_z(scene, slot), self._tip(scene))
        scored = [(yaw, w, self._clearance(p[:2], yaw, w, grasp_z, near)) for yaw, w in self._options(scene, slot)]
        yaw, width, clearance = max(scored, key=lambda t: t[2])
        return slot, yaw, width, clearance

    def _options(self, scene, slot: int) -> list[tuple[float, float]]:
        """(yaw, grasp width) of the top-down grasps an object offers as it lies."""
        c = self.category(slot)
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
        return options

    def _nudge(self, scene, slot: int, clearance: float):
        """A push that frees an object no grasp reaches without touching a wall, or None.

        A lying cylinder is rolled across its axis by the closed fingers pressing on its top and
        dragging (the top moves twice as far as the centre), or pushed along its axis from behind
        its end, low; other objects are dragged by their top. Each candidate is scored by the best
        grasp clearance at the object's predicted new place; the pusher itself must clear the walls.
        Returns (start, end, yaw) TCP points of the push.
        """
        c = self.category(slot)
        p = self._pos(scene, slot)
        R = scene.data.body(self.slots[slot]).xmat.reshape(3, 3)
        tip = self._tip(scene)
        support = self._support_z(scene, slot)
        top = p[2] + self._height(scene, slot)
        press_z = top - NUDGE_PRESS + tip
        near = self._neighbours(scene, slot, p)
        candidates = []  # (direction, start xy, TCP z, TCP travel, predicted object shift)
        if c.shape == "cylinder" and abs(R[2, 2]) < 0.7:
            axis = R[:2, 2] / max(np.linalg.norm(R[:2, 2]), 1e-9)
            across = np.array([-axis[1], axis[0]])
            for u in (across, -across):
                candidates.append((u, p[:2] - 0.012 * u, press_z, 0.07, 0.035))
            low = support + tip + 0.016
            for u in (axis, -axis):
                back = c.size[1] + 0.03
                for shift in (0.05, 0.1, 0.15, 0.2):
                    candidates.append((u, p[:2] - back * u, low, back - 0.016 + shift, shift))
        else:
            for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
                u = np.array([np.cos(ang), np.sin(ang)])
                candidates.append((u, p[:2].copy(), press_z, 0.05, 0.035))
        best = None
        for u, start, z, travel, shift in candidates:
            yaw = float(np.arctan2(u[1], u[0]))  # closing across the push: the wide side of the closed fingers leads
            end = start + travel * u
            pusher = min(self._wall_clearance(q, yaw, -0.025, z) for q in (start, end))
            if pusher < 0.004:
                continue
            if z < top and len(near):  # a low push must not land on a neighbour
                if np.min(np.linalg.norm(near[:, :2] - start, axis=1) - near[:, 2]) < 0.02:
                    continue
            q = p[:2] + shift * u
            gz = grasp_height(p[2], support, tip)
            score = max(self._clearance(q, gy, w, gz, near) for gy, w in self._options(scene, slot))
            if best is None or score > best[0]:
                best = (score, np.array([*start, z]), np.array([*end, z]), yaw)
        if best is None or best[0] < clearance + 0.005:
            return None
        return best[1], best[2], best[3]

    def _tip(self, scene) -> float:
        gripper = scene.embodiment.arms[0].gripper
        return gripper.tip_depth if gripper else 0.0

    def _neighbours(self, scene, slot: int, p: np.ndarray) -> np.ndarray:
        """(x, y, footprint radius) of the other objects within 25 cm of ``p``."""
        others = [s for s in scene.task_state["active"] if s != slot]
        obstacles = np.array([[*self._pos(scene, s)[:2], self._footprint(scene, s)] for s in others]).reshape(-1, 3)
        return obstacles[np.linalg.norm(obstacles[:, :2] - p[:2], axis=1) < 0.25]

    def _clearance(self, xy, yaw: float, width: float, grasp_z: float, near: np.ndarray) -> float:
        """Free space of a top-down grasp: the open fingers to the neighbours, and every part of the
        gripper that reaches below a wall top (the fingers' outer faces, the housing) to that wall."""
        fingers = finger_clearance(xy, yaw, width / 2 + FINGER_HALF_THICKNESS + 0.012, near)
        return min(fingers, self._wall_clearance(xy, yaw, width, grasp_z))

    def _wall_clearance(self, xy, yaw: float, width: float, grasp_z: float) -> float:
        d = closing_direction(yaw)
        n = np.array([-d[1], d[0]])
        reach = (width + 0.025) / 2 + 2 * FINGER_HALF_THICKNESS  # outer face of an open finger
        # Along each finger's closing sweep, not only where it lands: a finger outside a wall would close through it.
        fingers = [np.asarray(xy) + a * f * reach * d + b * FINGER_HALF_WIDTH * n
                   for a in (1, -1) for b in (1, -1) for f in (0.4, 0.7, 1.0)]
        housing = [np.asarray(xy) + a * HOUSING_HALF[0] * d + b * HOUSING_HALF[1] * n
                   for a in (1, 0, -1) for b in (1, -1)]
        tip_z = grasp_z - TIP_DEPTH  # the project gripper (GripperConfig defaults)
        best = np.inf
        for box in (self.tote, *self.bins.values()):
            top = box.center[2] + box.wall_height
            points = (fingers if tip_z < top + 0.003 else []) + (housing if grasp_z + HOUSING_BOTTOM < top + 0.003 else [])
            for q in points:
                best = min(best, _wall_distance(box, q, tip_z))
        return float(best)

    def _place(self, scene, target_bin, slot: int, width: float, yaw: float, tip: float, rng) -> np.ndarray:
        """TCP release point on the bin floor where the item lands clear of what already lies there.

        Candidate spots form a lattice over the bin floor, kept away from the walls by what opens
        there: along the fingers' closing direction the fingers opening around an item ``width``
        wide, across it the item's own footprint. The spot with the widest gap to the footprints
        already in the bin wins (the corners fill first and items stand on the floor, not on one
        another: an item released on a pile topples and may bounce out of the bin). The release is
        1 cm above the floor, or above whatever lies under the item's footprint if no spot is free.
        """
        own = self._footprint(scene, slot)
        inside = [s for s in scene.task_state["active"] if s != slot and target_bin.contains(self._pos(scene, s))]
        pos = [self._pos(scene, s) for s in inside]
        radii = [self._footprint(scene, s) for s in inside]
        close = np.abs(closing_direction(yaw))
        finger_reach = (width + RELEASE_MARGIN) / 2 + FINGER_HALF_THICKNESS * 2 + 0.006
        across = own + 0.006
        margin = np.maximum(close * finger_reach + (1 - close) * across, across)
        span = np.maximum(target_bin.inner_half - margin, 0.0)
        gx, gy = np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9))
        spots = target_bin.center[:2] + np.stack([gx.ravel(), gy.ravel()], axis=1) * span
        spots = spots + rng.uniform(-0.002, 0.002, spots.shape)

        def gap(xy):
            return min((float(np.linalg.norm(q[:2] - xy)) - r - own for q, r in zip(pos, radii)), default=1.0)

        tall = self._height(scene, slot) > target_bin.wall_height / 2

        def score(xy):
            # A tall item (taller than the walls when standing) may topple at release: away from the walls.
            wall = float(np.min(target_bin.inner_half - np.abs(xy - target_bin.center[:2])))
            g = gap(xy)
            return min(g, 0.02) + 0.5 * wall if tall else g

        xy = spots[int(np.argmax([score(xy) for xy in spots]))]
        floor = float(target_bin.center[2])
        pile = [q[2] + self._height(scene, s) for s, q, r in zip(inside, pos, radii)
                if np.linalg.norm(q[:2] - xy) < r + own - 0.01]  # footprints are circumscribed circles
        bottom = max([floor, *pile]) + RELEASE_HEIGHT
        return np.array([*xy, max(bottom + self._height(scene, slot), floor + tip + 0.004)])

    def _height(self, scene, slot: int) -> float:
        """Half height of an object as it lies now (a lying cylinder: its radius)."""
        c = self.category(slot)
        R = scene.data.body(self.slots[slot]).xmat.reshape(3, 3)
        if c.shape == "cylinder":
            return c.size[0] if abs(R[2, 2]) < 0.7 else c.size[1]
        return float(np.abs(R[2, :]) @ np.asarray(c.size))

    def expert(self, scene, rng, failure=None):
        n_arms = len(scene.embodiment.arms)
        if failure is not None and failure not in self.failure_modes:
            raise ValueError(f"unknown failure mode {failure!r}; choose from {self.failure_modes}")
        injected = {"done": False}
        nudges = collections.Counter()

        def plan():
            while True:
                remaining = self.remaining(scene)
                if not remaining:
                    return
                candidates = [self._grasp(scene, s) for s in remaining]
                # The object with the most room around its fingers first.
                slot, yaw, width, clearance = max(candidates, key=lambda c: c[3])
                if clearance < 0 and nudges[slot] < MAX_NUDGES and failure is None:
                    push = self._nudge(scene, slot, clearance)
                    if push is not None:
                        nudges[slot] += 1
                        start, end, push_yaw = push
                        ee = scene.ee_poses()[:, :3, 3]
                        arm = int(np.argmin(np.linalg.norm(ee[:, :2] - start[:2], axis=1)))
                        yield from nudge_moves(arm, n_arms, start, end, push_yaw, CLEARANCE_Z + self.table.top_z,
                                               park=park_positions(scene.home_ee_poses()[:, :3, 3], arm,
                                                                   scene.embodiment.limits.workspace))
                        continue
                cat = self.category(slot)
                target_bin = self.bins[cat.trash]
                ee = scene.ee_poses()[:, :3, 3]
                arm = int(np.argmin(np.linalg.norm(ee[:, :2] - target_bin.center[:2], axis=1)))
                gripper = scene.embodiment.arms[arm].gripper
                tip = gripper.tip_depth if gripper else 0.0
                p = self._pos(scene, slot)
                support = self._support_z(scene, slot)
                grasp = p.copy()
                grasp[2] = grasp_height(p[2], support, tip)
                perturb = None
                if failure is not None and not injected["done"]:
                    injected["done"] = True
                    perturb = pick_place_perturbation(failure, rng, self.bins[not cat.trash].center + [0, 0, 0.08])
                pre = pregrasp_command(width, gripper.stroke) if gripper else 0.0
                place = self._place(scene, target_bin, slot, width, yaw, tip, rng)
                let_go = pregrasp_command(width, gripper.stroke, RELEASE_MARGIN) if gripper else 0.0
                yield from pick_place_moves(arm, n_arms, grasp, yaw, place,
                                            CLEARANCE_Z + self.table.top_z, perturb, pregrasp=pre, release=let_go,
                                            park=park_positions(scene.home_ee_poses()[:, :3, 3], arm,
                                                                scene.embodiment.limits.workspace))

        return ReplanningExpert(plan, scene, n_arms=n_arms, control_dt=scene.config.control_dt, max_moves_s=4.0)


def _wall_distance(box, q: np.ndarray, tip_z: float) -> float:
    """Signed distance (m) from point ``q`` (reaching down to ``tip_z``) to the walls of ``box``:
    positive inside its floor (when above it) or outside its outer rim, negative within the wall band
    or under the floor."""
    d = np.abs(np.asarray(q, dtype=float) - box.center[:2])
    inner = box.inner_half
    outer = inner + WALL_THICKNESS
    if np.all(d < outer) and tip_z < box.center[2] - 0.002:
        return -float(np.min(outer - d))
    if np.all(d < inner):
        return float(np.min(inner - d))
    if np.any(d > outer):
        return float(np.linalg.norm(np.maximum(d - outer, 0.0)))
    return -float(np.min(np.where(d >= inner, np.minimum(d - inner, outer - d), np.inf)))


def nudge_moves(arm: int, n_arms: int, start: np.ndarray, end: np.ndarray, yaw: float, clearance_z: float,
                park: list[np.ndarray | None] | None = None):
    """Moves for a push with the closed fingers: above ``start``, down to it, slowly along to ``end``, up."""
    R = top_down_rotation(yaw)

    def move(pos, speed, tol, label, idle=None):
        positions = list(idle) if idle is not None else [None] * n_arms
        rotations = [None] * n_arms
        grips = [0.0] * n_arms
        positions[arm], rotations[arm], grips[arm] = np.asarray(pos, dtype=float), R, 1.0
        return Move(positions, rotations, grips, speed=speed, tolerance=tol, label=label)

    idle = None
    if park is not None:
        idle = [None if j == arm or park[j] is None else np.asarray(park[j], float) for j in range(n_arms)]
    above = np.array([start[0], start[1], clearance_z])
    yield move(above, 0.4, 0.008, "approach push", idle)
    yield move(start, 0.1, 0.005, "descend to push")
    yield move(end, 0.05, 0.01, "push")
    yield move(np.array([end[0], end[1], clearance_z]), 0.25, 0.015, "lift from push")
