"""What goes wrong in sorting: the failures the expert injects, and the unrecoverable state.

Injected (for PRO data, once per episode, on the first object):
:data:`~cortex_sdk.sim.expert.PICK_PLACE_FAILURES`; ``wrong_bin`` releases
over the other bin. Unrecoverable: an object off the table; the minimum fix
returns it to the tote, upright, where the robot reaches it and clear of what lies there (:func:`return_xy`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from cortex_sdk.sim.expert import PICK_PLACE_FAILURES
from cortex_sdk.sim.objects import set_free_pose

from cortex_sorting.checks import position
from cortex_sorting.scene import SLOTS, category, footprint, item_spec

FAILURES = PICK_PLACE_FAILURES
RETURN_TRIES = 64
"""Spots drawn in the tote for an object returned to it (:func:`return_xy`)."""
RETURN_GAP = 0.03
"""A returned object's footprint clears every other's by this (m) where a drawn spot allows: room for the
open fingers."""
RETURN_MIN_GAP = 0.005
"""... and by at least this (m): it is dropped from 3 cm above the tote floor."""
RETURN_WALL_MARGIN = 0.04
"""A returned object's centre stays this far (m) inside the tote's walls."""


def off_table(scene) -> list[int]:
    return [s for s in scene.task_state["active"] if scene.layout.table.off_table(position(scene, s))]


def unrecoverable(scene) -> list[str]:
    return [f"{SLOTS[s]} ({category(s).name}) fell off the table" for s in off_table(scene)]


def upright_radius(slot: int) -> float:
    """Radius (m) of the circle around an object's footprint standing upright (as :func:`recover` sets it)."""
    c = category(slot)
    return float(np.hypot(c.size[0], c.size[1]) if c.shape == "box" else c.size[0])


def return_xy(scene, slot: int, rng, exclude=()) -> np.ndarray:
    """Where in the tote an object fallen off the table is put back: among :data:`RETURN_TRIES` spots drawn
    :data:`RETURN_WALL_MARGIN` inside its walls and inside the embodiment's workspace box (where the tote reaches
    past it), the first whose footprint clears every other object's (``exclude``: those not counted) by
    :data:`RETURN_GAP`, else by :data:`RETURN_MIN_GAP`; with none, the first of as many spots drawn over the
    whole tote that clears them by :data:`RETURN_MIN_GAP`; else the widest gap of all.

    A spot drawn over the whole tote put a wrapper at x = 0.015 m, 3.5 cm outside the humanoid's box (the arms
    never reached it again, development seeds 1000, 1002, 1003), and another object onto one lying there (seed
    1008: ``object_01`` 40 mm into ``object_13``, a simulation fault)."""
    tote, box = scene.layout.tote, scene.layout.workspace
    own = upright_radius(slot)
    lo = tote.center[:2] - tote.inner_half + RETURN_WALL_MARGIN
    hi = tote.center[:2] + tote.inner_half - RETURN_WALL_MARGIN
    # Inside the workspace box by the object's own footprint, where that leaves any of the tote.
    lo_in, hi_in = np.maximum(lo, box.lower[:2] + own), np.minimum(hi, box.upper[:2] - own)
    lo_in, hi_in = np.where(lo_in < hi_in, lo_in, lo), np.where(lo_in < hi_in, hi_in, hi)
    draws = rng.uniform(0.0, 1.0, (2, RETURN_TRIES, 2))
    spots = np.concatenate([lo_in + draws[0] * (hi_in - lo_in), lo + draws[1] * (hi - lo)])
    others = [s for s in scene.task_state["active"] if s != slot and s not in exclude]
    if not others:
        return spots[0]
    centres = np.array([scene.data.body(SLOTS[s]).xpos[:2] for s in others])
    radii = np.array([footprint(scene, s) for s in others])
    gaps = np.min(np.linalg.norm(spots[:, None, :] - centres[None], axis=2) - radii[None] - own, axis=1)
    reach = np.arange(len(spots)) < RETURN_TRIES
    for ok in (reach & (gaps >= RETURN_GAP), reach & (gaps >= RETURN_MIN_GAP), gaps >= RETURN_MIN_GAP):
        if np.any(ok):
            return spots[int(np.flatnonzero(ok)[0])]
    return spots[int(np.argmax(gaps))]


def recover(scene, reasons, rng) -> str:
    tote = scene.layout.tote
    moved = []
    fallen = off_table(scene)
    for k, s in enumerate(fallen):
        xy = return_xy(scene, s, rng, exclude=fallen[k + 1:])  # those still to return lie off the table
        set_free_pose(scene.model, scene.data, SLOTS[s], [*xy, tote.center[2] + item_spec(s).half_height + 0.03],
                      [1, 0, 0, 0])
        mujoco.mj_kinematics(scene.model, scene.data)  # where it now lies, for the next one's spot
        moved.append(SLOTS[s])
    return f"returned {', '.join(moved)} to the tote"
