"""Sorting scene: a tote of objects in the middle of the table, the trash bin left (+y), the item bin right.

The scene holds :data:`MAX_OBJECTS` free objects, one per slot, each slot of
a fixed category (``CATEGORIES[slot % 8]``). A reset draws ``n`` (10 to 15)
active slots and lays them on a jittered 3 x 5 grid in the tote, narrow side
along x with random yaw, as from an upstream conveyor; the other slots wait
in storage off the table (on the floor, far from the robot) and take no part
in the trial.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cortex_sdk.contract import SceneLayout
from cortex_sdk.control.rotations import yaw_quat
from cortex_sdk.sim.objects import Bin, ItemSpec, add_bin, add_item, set_free_pose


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
SLOTS = tuple(f"object_{i:02d}" for i in range(MAX_OBJECTS))
"""Body name of each slot's object."""
TOTE_HALF = (0.2, 0.16)
ROW_PITCH = 0.12
"""Grid pitch along x (the fingers close along x, so this gap takes the open fingers)."""
COL_PITCH = 0.07
YAW_JITTER = 0.45
"""Radians around the grasp-friendly yaw (narrow side facing the fingers)."""
BIN_HALF = (0.1, 0.1)


@dataclasses.dataclass(frozen=True)
class SortingLayout(SceneLayout):
    """The tote and the two bins of one scene."""

    tote: Bin
    trash_bin: Bin
    item_bin: Bin

    def bin_for(self, trash: bool) -> Bin:
        """Where an object of a category with this ``trash`` flag belongs."""
        return self.trash_bin if trash else self.item_bin

    @property
    def containers(self) -> tuple[Bin, Bin, Bin]:
        return self.tote, self.trash_bin, self.item_bin


def category(slot: int) -> Category:
    return CATEGORIES[slot % len(CATEGORIES)]


def item_spec(slot: int) -> ItemSpec:
    c = category(slot)
    return ItemSpec(SLOTS[slot], c.shape, c.size, c.mass, c.rgba)


def storage(table, slot: int) -> list[float]:
    """Off the table, far from the robot: where an object not in this trial waits."""
    return [table.center[0] - 2.5 - 0.15 * (slot % 5), table.center[1] + 0.15 * (slot // 5) - 0.15,
            table.top_z - 0.7]


def build(spec, table, embodiment) -> SortingLayout:
    c = table.center
    side = min(0.33, table.half_size[1] - BIN_HALF[1] - 0.03)
    tote = add_bin(spec, "tote", c, table.top_z, TOTE_HALF, 0.06, rgba=(0.4, 0.4, 0.45, 1))
    trash = add_bin(spec, "trash_bin", (c[0], c[1] + side), table.top_z, BIN_HALF, 0.05, rgba=(0.55, 0.3, 0.3, 1))
    items = add_bin(spec, "item_bin", (c[0], c[1] - side), table.top_z, BIN_HALF, 0.05, rgba=(0.3, 0.55, 0.35, 1))
    for i in range(MAX_OBJECTS):
        # Each slot has a fixed category pattern; reset draws which slots take part.
        add_item(spec, item_spec(i), storage(table, i))
    return SortingLayout(table=table, workspace=embodiment.limits.workspace, tote=tote, trash_bin=trash,
                         item_bin=items)


def reset(scene, rng) -> None:
    tote, table = scene.layout.tote, scene.layout.table
    n = int(rng.integers(MIN_OBJECTS, MAX_OBJECTS + 1))
    active = sorted(rng.choice(MAX_OBJECTS, size=n, replace=False).tolist())
    cells = rng.permutation(15)[:n]
    z0 = tote.center[2]
    for i in range(MAX_OBJECTS):
        set_free_pose(scene.model, scene.data, SLOTS[i], storage(table, i), [1, 0, 0, 0])
    for slot, cell in zip(active, cells):
        col, row = cell % 5, cell // 5
        x = tote.center[0] + (row - 1) * ROW_PITCH + rng.uniform(-0.01, 0.01)
        y = tote.center[1] + (col - 2) * COL_PITCH + rng.uniform(-0.004, 0.004)
        # Items come roughly aligned in the tote, narrow side along x, as from an upstream conveyor.
        yaw = rng.choice([-1.0, 1.0]) * np.pi / 2 + rng.uniform(-YAW_JITTER, YAW_JITTER)
        quat = yaw_quat(yaw)
        set_free_pose(scene.model, scene.data, SLOTS[slot], [x, y, z0 + item_spec(slot).half_height + 0.002], quat)
    scene.task_state.update(active=active)


def footprint(scene, slot: int) -> float:
    """Radius of the circle around the object's footprint as it lies now."""
    c = category(slot)
    if c.shape == "box":
        return float(np.hypot(c.size[0], c.size[1]))
    R = scene.data.body(SLOTS[slot]).xmat.reshape(3, 3)
    return float(c.size[0] if abs(R[2, 2]) > 0.7 else max(c.size))
