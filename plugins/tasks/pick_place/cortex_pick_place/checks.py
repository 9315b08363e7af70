"""Pick-and-place stages, progress, subtasks and outcome.

Stages (monotone over a trial: the best one reached is kept in
``scene.task_state["best"]``): 0 free; 1 ``grasped`` (both fingers on the
item and the item lifted 3 cm off the source-bin floor); 2 ``transported``
(held above the target bin); 3 ``placed`` (wholly inside the target bin,
above its floor, at rest and released: :func:`cortex_sdk.sim.success.placed`). Credit is ``min(best, 2) / 3`` until placed, then 1.

Progress in [0, 1] is dense: ``0.35 (1 - d / 0.5)`` for the gripper's
distance ``d`` to the item before the grasp, ``0.4 + 0.5 (1 - d / d0)`` for
the item's distance to the target bin while held (``d0`` the bins' spacing),
1 when placed.
"""

from __future__ import annotations

import numpy as np

from cortex_sdk.contract import Outcome
from cortex_sdk.sim.success import placed

from cortex_pick_place.scene import ITEM


def item_position(scene) -> np.ndarray:
    return scene.data.body(ITEM.name).xpos.copy()


def stage(scene) -> int:
    """0 free, 1 grasped and lifted, 2 held over the target bin, 3 placed; updates the best stage."""
    source, target = scene.layout.source, scene.layout.target
    p = item_position(scene)
    held = scene.held(ITEM.name)
    lifted = p[2] > source.center[2] + ITEM.half_height + 0.03
    if placed(scene, ITEM.name, target):
        now = 3
    elif held and lifted and target.contains([p[0], p[1], target.center[2]]):
        now = 2
    elif held and lifted:
        now = 1
    else:
        now = 0
    scene.task_state["best"] = max(scene.task_state.get("best", 0), now)
    return now


def progress(scene) -> float:
    now = stage(scene)
    p = item_position(scene)
    if now == 3:
        return 1.0
    if now >= 1:
        source, target = scene.layout.source, scene.layout.target
        d = np.linalg.norm(p[:2] - target.center[:2])
        d0 = np.linalg.norm(source.center[:2] - target.center[:2])
        return float(0.4 + 0.5 * np.clip(1 - d / d0, 0, 1))
    ee = scene.ee_poses()[:, :3, 3]
    d = float(np.min(np.linalg.norm(ee - p, axis=1)))
    return float(0.35 * np.clip(1 - d / 0.5, 0, 1))


def subtask_index(scene) -> int:
    """``grasp`` until grasped, ``transport`` while carried, ``place`` from over the target bin on."""
    return {0: 0, 1: 1, 2: 2, 3: 2}[stage(scene)]


def outcome(scene) -> Outcome:
    now = stage(scene)
    best = scene.task_state["best"]
    if now == 3:
        return Outcome(success=True, credit=1.0, detail="placed")
    return Outcome(success=False, credit=min(best, 2) / 3,
                   detail=["not grasped", "grasped", "transported", "transported"][best])
