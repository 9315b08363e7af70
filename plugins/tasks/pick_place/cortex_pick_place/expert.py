"""The scripted pick-and-place expert: grasp the item from above with the nearest arm, carry it
at :data:`CLEARANCE_Z` over the target bin, release, and repeat until the item is in the bin (a
grasp that slipped is retried from wherever the item lies). The idle arm parks out of the way."""

from __future__ import annotations

import numpy as np

from cortex_sdk.control.rotations import wrap_angle
from cortex_sdk.sim.expert import (
    WaypointExpert,
    closing_direction,
    grasp_height,
    hold_command,
    object_yaw,
    park_positions,
    pick_place_moves,
    pick_place_perturbation,
    pregrasp_command,
    wall_safe_offset,
)

from cortex_pick_place.checks import item_position
from cortex_pick_place.scene import ITEM

CLEARANCE_Z = 0.17
"""Carrying height above the table top (m): clears the bin walls with the item hanging below."""


SETTLE_S = 0.2
"""Seconds the open hand rests at the grasp point before it closes (``pick_place_moves``): closing while the
arm still descended pressed the item into the bin floor (150 to 170 N) in 4 of 10 validation trials of a
cloned policy, and in 1 of 20 replays of recorded expert actions. Not longer than a chunk's executed part:
with 0.5 s (``runs/r20``, session 19) the cloned head rested at the grasp height and did not close (its
rollouts 44 % against 83 %, oscillation deadlocks): how long it has rested is not in its observation, so it
re-planned the same late close every chunk."""


SQUEEZE_N = 30.0
"""Squeeze per finger that holds the 120 g item (pads' friction 1.2: 72 N of grip against about 2 N of weight and
inertia), not the gripper's full 120 N: squeezed that hard, a grasp a few degrees off the item's yaw, or closed
while the arm still descended, pressed the item into the bin floor past 150 N."""


PLACE_AT_HOME_YAW = ("humanoid",)
"""Embodiments whose expert turns the item to the arm's home tool yaw on the way to the target (the item's yaw
in the bin is free): the G1's arm carries the item across its body to the target bin, and kept at the grasp
yaw (up to 90 degrees off home, its wrist yaw limited to +-1.2 rad) it wound the arm up (shoulder yaw and waist
roll at their limits), a self-collision or a saturated wrist placing seed 1017's item (yaw 85 degrees). The UR
arms' wrists turn freely: they keep the grasp yaw."""


def home_yaw(scene, arm: int) -> float:
    """Yaw (:func:`~cortex_sdk.sim.expert.top_down_rotation`'s, folded to [-pi/2, pi/2)) of arm ``arm``'s tool at home."""
    closing = scene.home_ee_poses()[arm][:3, 1]
    return float(wrap_angle(np.arctan2(-closing[0], closing[1]), np.pi))


def grasp_point(scene, arm: int = 0) -> np.ndarray:
    """Where the expert closes ``arm``'s gripper on the item as it lies now (world m): over the item's centre,
    at :func:`grasp_height`, and beside a wall shifted along the closing direction by :func:`wall_safe_offset`
    (a finger on a wall top, or on the item, is a protective stop). The fingers close along
    ``closing_direction(object_yaw(scene, "item"))``."""
    source = scene.layout.source
    p = item_position(scene)
    yaw = object_yaw(scene, ITEM.name)
    gripper = scene.embodiment.arms[arm].gripper
    grasp = p.copy()
    grasp[2] = grasp_height(max(p[2], source.center[2] + ITEM.half_height), source.center[2],
                            gripper.tip_depth if gripper else 0.0)
    grasp[:2] += wall_safe_offset(source, p[:2], yaw, ITEM.grasp_width) * closing_direction(yaw)
    return grasp


def expert(scene, rng, failure=None) -> WaypointExpert:
    n_arms = len(scene.embodiment.arms)
    source, target, table = scene.layout.source, scene.layout.target, scene.layout.table

    def plan():
        while True:
            p = item_position(scene)
            yaw = object_yaw(scene, ITEM.name)
            ee = scene.ee_poses()[:, :3, 3]
            arm = int(np.argmin(np.linalg.norm(ee[:, :2] - p[:2], axis=1)))
            place = target.center + [0, 0, ITEM.half_height + 0.015]
            place_yaw = home_yaw(scene, arm) if scene.embodiment.name in PLACE_AT_HOME_YAW else None
            perturb = (pick_place_perturbation(failure, rng, source.center + [0, 0, ITEM.half_height + 0.015])
                       if failure else None)
            gripper = scene.embodiment.arms[arm].gripper
            grasp = grasp_point(scene, arm)
            pre = pregrasp_command(ITEM.grasp_width, gripper.stroke) if gripper else 0.0
            hold = hold_command(ITEM.grasp_width, gripper.stroke, gripper.max_force, SQUEEZE_N) if gripper else 1.0
            yield from pick_place_moves(arm, n_arms, grasp, yaw, place, CLEARANCE_Z + table.top_z,
                                        perturb, pregrasp=pre, grip=hold, settle_s=SETTLE_S, place_yaw=place_yaw,
                                        park=park_positions(scene.home_ee_poses()[:, :3, 3], arm,
                                                            scene.embodiment.limits.workspace))
            if target.contains(item_position(scene), margin=0.005):
                return

    return WaypointExpert(plan, n_arms=n_arms, control_dt=scene.config.control_dt)
