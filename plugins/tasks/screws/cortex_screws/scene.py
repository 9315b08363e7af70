"""Screws scene: a four-compartment toolbox in the middle of the table, screws standing beside it.

Each screw is one free rigid body, a cylinder head plus a cylinder shank,
standing on its head as fasteners stand in a tray. The scene holds
:data:`MAX_SCREWS` of them, slot ``i`` of type ``SCREW_TYPES[i % 4]``; a
reset draws 5 to 7 active slots (every type at least once) and stands them
at seeded spots at least :data:`MIN_SPACING` apart, in two regions beside
the toolbox inside the workspace box. The others wait in storage off the
table.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from cortex_sdk.contract import SceneLayout
from cortex_sdk.errors import SimulationError
from cortex_sdk.sim.objects import CompartmentBox, add_compartment_box, set_free_pose, yaw_quat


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
SLOTS = tuple(f"screw_{i}" for i in range(MAX_SCREWS))
"""Body name of each slot's screw."""
COMPARTMENT_HALF = (0.065, 0.035)
"""Long along x: the fingers close and open along x, so they never meet a divider."""
TOOLBOX_WALL = 0.035
MIN_SPACING = 0.07


@dataclasses.dataclass(frozen=True)
class ScrewsLayout(SceneLayout):
    """The toolbox of one scene (compartment ``i`` takes screws of ``SCREW_TYPES[i]``)."""

    toolbox: CompartmentBox


def kind(slot: int) -> ScrewType:
    return SCREW_TYPES[slot % len(SCREW_TYPES)]


def add_screw(spec: mujoco.MjSpec, name: str, kind: ScrewType, pos) -> None:
    """A free screw body whose origin is the bottom centre of its head (it stands on the head)."""
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    body.add_freejoint(name=f"{name}_free")
    cyl = mujoco.mjtGeom.mjGEOM_CYLINDER
    common = dict(condim=4, friction=[0.9, 0.01, 0.0005])  # contact stiffness: sim.objects.harden_contacts
    head_mass = kind.mass * 0.4
    body.add_geom(name=f"{name}_head", type=cyl, size=[kind.head_radius, kind.head_height / 2, 0],
                  pos=[0, 0, kind.head_height / 2], mass=head_mass, rgba=list(kind.rgba), **common)
    body.add_geom(name=f"{name}_shank", type=cyl, size=[kind.shank_radius, kind.shank_length / 2, 0],
                  pos=[0, 0, kind.head_height + kind.shank_length / 2], mass=kind.mass - head_mass,
                  rgba=list(kind.rgba), **common)


def storage(table, slot: int) -> list[float]:
    """Off the table, far from the robot: where screws not in this trial wait."""
    return [table.center[0] - 2.5 - 0.1 * slot, table.center[1], table.top_z - 0.7]


def build(spec, table, embodiment) -> ScrewsLayout:
    toolbox = add_compartment_box(spec, "toolbox", table.center, table.top_z, len(SCREW_TYPES), COMPARTMENT_HALF,
                                  TOOLBOX_WALL)
    for i, name in enumerate(SLOTS):
        add_screw(spec, name, kind(i), storage(table, i))
    return ScrewsLayout(table=table, workspace=embodiment.limits.workspace, toolbox=toolbox)


def scatter_regions(layout: ScrewsLayout) -> list[tuple[np.ndarray, np.ndarray]]:
    """Two table areas beside the toolbox, inside the workspace box: (lower, upper) xy corners."""
    lo, hi = layout.workspace.lower[:2] + 0.07, layout.workspace.upper[:2] - 0.1
    y_in = layout.toolbox.compartments[-1].center[1] + COMPARTMENT_HALF[1] + 0.07
    return [(np.array([lo[0], y_in]), np.array([hi[0], min(hi[1], y_in + 0.25)])),
            (np.array([lo[0], max(lo[1], -y_in - 0.25)]), np.array([hi[0], -y_in]))]


def free_spot(scene, rng, avoid: list[int]) -> np.ndarray:
    """A seeded spot in :func:`scatter_regions` at least :data:`MIN_SPACING` from the screws in ``avoid``."""
    regions = scatter_regions(scene.layout)
    others = [scene.data.body(SLOTS[s]).xpos[:2].copy() for s in avoid]
    for _ in range(200):
        lo, hi = regions[int(rng.integers(2))]
        xy = rng.uniform(lo, hi)
        if all(np.linalg.norm(xy - o) >= MIN_SPACING for o in others):
            return xy
    raise SimulationError("no free spot on the table for a screw: the workspace box leaves too little room")


def stand(scene, slot: int, xy, yaw: float = 0.0) -> None:
    """Stand screw ``slot`` on its head at ``xy`` on the table."""
    set_free_pose(scene.model, scene.data, SLOTS[slot], [xy[0], xy[1], scene.layout.table.top_z + 0.0005],
                  yaw_quat(yaw))
    mujoco.mj_kinematics(scene.model, scene.data)


def reset(scene, rng) -> None:
    n = int(rng.integers(MIN_SCREWS, MAX_SCREWS + 1))
    # Every type at least once: slots 0..3 are one of each type, the rest repeat types.
    active = list(range(len(SCREW_TYPES))) + sorted(
        rng.choice(np.arange(len(SCREW_TYPES), MAX_SCREWS), size=n - len(SCREW_TYPES), replace=False).tolist())
    for i in range(MAX_SCREWS):
        set_free_pose(scene.model, scene.data, SLOTS[i], storage(scene.layout.table, i), [1, 0, 0, 0])
    mujoco.mj_kinematics(scene.model, scene.data)
    placed: list[int] = []
    for slot in active:
        stand(scene, slot, free_spot(scene, rng, placed), rng.uniform(-np.pi, np.pi))
        placed.append(slot)
    scene.task_state.update(active=active)
