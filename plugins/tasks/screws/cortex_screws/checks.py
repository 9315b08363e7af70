"""Screws credit, progress and subtasks.

Credit (success per placement): the fraction of active screws placed in
their own compartment (the one whose index is the screw's type): wholly
inside its walls, above its floor, at rest, released
(:func:`cortex_sdk.sim.success.placed`); success when all are. Progress adds half a screw while one is held.
Subtasks: ``pick`` (nothing held) and ``place`` (a screw held).
"""

from __future__ import annotations

import numpy as np

from cortex_sdk.contract import Outcome
from cortex_sdk.sim.success import placed as placed_in

from cortex_screws.scene import SCREW_TYPES, SLOTS, kind


def position(scene, slot: int) -> np.ndarray:
    """The bottom centre of the screw's head."""
    return scene.data.body(SLOTS[slot]).xpos.copy()


def upright(scene, slot: int) -> bool:
    """The screw's axis within 30 degrees of vertical."""
    return bool(scene.data.body(SLOTS[slot]).xmat.reshape(3, 3)[2, 2] > np.cos(np.deg2rad(30)))


def center(scene, slot: int) -> np.ndarray:
    """Centre of the screw along its axis (head bottom + half its length)."""
    body = scene.data.body(SLOTS[slot])
    return body.xpos + body.xmat.reshape(3, 3)[:, 2] * kind(slot).length / 2


def compartment(scene, slot: int) -> int:
    """Compartment holding the screw (its centre), or -1."""
    return scene.layout.toolbox.compartment_of(center(scene, slot))


def placed(scene, slot: int) -> bool:
    """The screw placed in its own compartment (the strict check)."""
    return placed_in(scene, SLOTS[slot], scene.layout.toolbox.compartments[slot % len(SCREW_TYPES)])


def delivered(scene, slot: int) -> bool:
    """The screw released with its centre in its own compartment: the expert's bookkeeping, not success.

    The expert does not pick such a screw again (one still settling would
    otherwise be fetched back out); whether it counts is :func:`placed`'s call.
    """
    return compartment(scene, slot) == slot % len(SCREW_TYPES) and not scene.held(SLOTS[slot])


def remaining(scene) -> list[int]:
    """Active screws not placed (strict)."""
    return [s for s in scene.task_state["active"] if not placed(scene, s)]


def undelivered(scene) -> list[int]:
    """Active screws the expert still has to move (:func:`delivered`)."""
    return [s for s in scene.task_state["active"] if not delivered(scene, s)]


def progress(scene) -> float:
    active = scene.task_state["active"]
    done = len(active) - len(remaining(scene))
    held = any(scene.held(SLOTS[s]) for s in active)
    return float(min(1.0, (done + (0.5 if held and done < len(active) else 0.0)) / len(active)))


def subtask_index(scene) -> int:
    return int(any(scene.held(SLOTS[s]) for s in scene.task_state["active"]))


def outcome(scene) -> Outcome:
    active = scene.task_state["active"]
    done = len(active) - len(remaining(scene))
    return Outcome(success=done == len(active), credit=done / len(active), detail=f"{done}/{len(active)} screws placed")
