"""The scripted screws expert: the screw nearest the toolbox first, pinched by the shank from above.

Why standing screws: the finger pads' lowest edge is 6.5 mm above the finger
tips, and the tips stay :data:`TIP_CLEARANCE` above whatever the screw
stands on, so a lying screw would need a diameter above about 24 mm to be
pinched. Standing, shanks down to 7 mm diameter (M7) are grasped reliably.
The arm on the screw's side picks it, releases it with its head 1 cm above
its compartment's floor or above the screws already lying under the gripper,
and goes back to its home hover so the other arm has the toolbox to itself.
"""

from __future__ import annotations

import numpy as np

from cortex_sdk.sim.expert import Move, ReplanningExpert, pick_place_moves, pile_top

from cortex_screws.checks import position, undelivered
from cortex_screws.failures import perturbation
from cortex_screws.scene import SCREW_TYPES, SLOTS, kind

CLEARANCE_Z = 0.15
"""Carrying height above the table top (m)."""
TIP_CLEARANCE = 0.004
"""Finger tips stay this far above the screw head (m)."""
RELEASE_GAP = 0.01
"""The screw's head is released this far above the floor or the screws under it (m)."""
GRASP_YAW = np.pi / 2
"""Fingers close along world x: along a compartment's long side."""


def grasp_point(scene, slot: int, gripper) -> np.ndarray:
    """TCP target on the shank: its middle, unless that would put the finger tips within
    :data:`TIP_CLEARANCE` of the head."""
    k = kind(slot)
    base = position(scene, slot)
    tip = gripper.tip_depth if gripper else 0.0
    z = max(base[2] + k.head_height + k.shank_length / 2, base[2] + k.head_height + tip + TIP_CLEARANCE)
    return np.array([base[0], base[1], min(z, base[2] + k.length - 0.006)])


def expert(scene, rng, failure=None) -> ReplanningExpert:
    n_arms = len(scene.embodiment.arms)
    layout, table = scene.layout, scene.layout.table
    home = scene.ee_poses()
    injected = {"done": False}

    def plan():
        while True:
            left = undelivered(scene)
            if not left:
                return
            # Nearest to the toolbox first: the arm's path never sweeps over a waiting screw.
            slot = min(left, key=lambda s: np.linalg.norm(position(scene, s)[:2] - table.center))
            p = position(scene, slot)
            arm = 0 if p[1] >= table.center[1] else n_arms - 1
            gripper = scene.embodiment.arms[arm].gripper
            grasp = grasp_point(scene, slot, gripper)
            cell = layout.toolbox.compartments[slot % len(SCREW_TYPES)]
            # Release with the screw's head RELEASE_GAP above what lies under it: the compartment floor,
            # or the screws already in it (lowering to the bare floor drives the arm into them).
            reach = kind(slot).head_radius + 0.02  # the head and the opening fingers beside it
            support = pile_top(scene, cell.center[:2], reach, cell.center[2], exclude=(scene.object_names.index(
                SLOTS[slot]),))
            place = np.array([*cell.center[:2], support + RELEASE_GAP + (grasp[2] - p[2])])
            perturb = None
            if failure is not None and not injected["done"]:
                injected["done"] = True
                perturb = perturbation(layout, failure, rng, slot, place)
            pre = float(np.clip(1.0 - (2 * kind(slot).head_radius + 0.03) / gripper.stroke, 0, 1)) if gripper else 0.0
            yield from pick_place_moves(arm, n_arms, grasp, GRASP_YAW, place, CLEARANCE_Z + table.top_z,
                                        perturb, pregrasp=pre)
            # Back to the home hover so the other arm has the toolbox to itself.
            positions, rotations = [None] * n_arms, [None] * n_arms
            positions[arm], rotations[arm] = home[arm][:3, 3], home[arm][:3, :3]
            yield Move(positions, rotations, [0.0] * n_arms, speed=0.4, tolerance=0.03, label="home")

    return ReplanningExpert(plan, scene, n_arms=n_arms, control_dt=scene.config.control_dt)
