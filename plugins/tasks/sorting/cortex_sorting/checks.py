"""Sorting credit, progress and subtasks.

Credit: the fraction of active objects placed in their correct bin (wholly
inside its walls, above its floor, at rest, released:
:func:`cortex_sdk.sim.success.placed`); success when all are. Progress adds
half an object while one is held.
Subtasks: ``pick`` (nothing held) and ``place`` (an object held).
"""

from __future__ import annotations

import numpy as np

from cortex_sdk.contract import Outcome
from cortex_sdk.sim.success import placed

from cortex_sorting.scene import SLOTS, category


def position(scene, slot: int) -> np.ndarray:
    return scene.data.body(SLOTS[slot]).xpos.copy()


def is_sorted(scene, slot: int) -> bool:
    """The slot's object placed in its category's bin (the strict check)."""
    return placed(scene, SLOTS[slot], scene.layout.bin_for(category(slot).trash))


def delivered(scene, slot: int) -> bool:
    """The slot's object released with its centre in its bin: the expert's bookkeeping, not success.

    The expert does not pick such an object again (one still settling after
    its release would otherwise be fetched back out); whether it counts is
    :func:`is_sorted`'s call.
    """
    return (scene.layout.bin_for(category(slot).trash).contains(position(scene, slot), margin=0.0)
            and not scene.held(SLOTS[slot]))


def remaining(scene) -> list[int]:
    """Active slots not sorted (strict)."""
    return [s for s in scene.task_state["active"] if not is_sorted(scene, s)]


def undelivered(scene) -> list[int]:
    """Active slots the expert still has to move (:func:`delivered`)."""
    return [s for s in scene.task_state["active"] if not delivered(scene, s)]


def progress(scene) -> float:
    active = scene.task_state["active"]
    done = len(active) - len(remaining(scene))
    held = any(scene.held(SLOTS[s]) for s in active)
    return float((done + (0.5 if held else 0.0)) / len(active))


def subtask_index(scene) -> int:
    return int(any(scene.held(SLOTS[s]) for s in scene.task_state["active"]))


def outcome(scene) -> Outcome:
    active = scene.task_state["active"]
    done = len(active) - len(remaining(scene))
    return Outcome(success=done == len(active), credit=done / len(active), detail=f"{done}/{len(active)} objects sorted")
