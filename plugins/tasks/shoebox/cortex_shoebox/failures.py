"""What goes wrong in the shoebox: the failures the expert injects, and the unrecoverable states.

Unrecoverable (the minimum fix in brackets): a shoe or the paper off the
table or out of reach (the shoe back into the box, the paper re-creased and
laid on the table beside the box); the paper lying flat outside the left bin,
with no crease left to pinch (re-creased where it lies).
"""

from __future__ import annotations

import mujoco
import numpy as np

from cortex_sdk.sim.objects import set_free_pose, yaw_quat

from cortex_shoebox.checks import paper_crease, paper_creased, paper_delivered, paper_pinched, paper_points
from cortex_shoebox.scene import BOX_INNER, PAPER, SHOE_X, SHOES, box_frame, lay_paper, to_world

FAILURES = ("wrong_side", "shoe_slip", "paper_miss", "lid_released_early")
"""``wrong_side``: lift at the hinge side first (the lid stays shut); ``shoe_slip``: the grip on a
shoe loosens mid-carry and it falls; ``paper_miss``: the pinch lands 3 cm beside the crease;
``lid_released_early``: the lid is let go before vertical and falls shut."""


def out_of_reach(layout, p) -> bool:
    """Off the table, or more than 5 cm beyond the workspace box in xy."""
    return bool(layout.table.off_table(p)
                or np.any(p[:2] < layout.workspace.lower[:2] - 0.05)
                or np.any(p[:2] > layout.workspace.upper[:2] + 0.05))


def problems(scene) -> list[tuple[str, str]]:
    """(what, reason) of every unrecoverable state: ``what`` is a shoe's name or ``"paper"``."""
    out = []
    for shoe in SHOES:
        if out_of_reach(scene.layout, scene.data.body(shoe).xpos):
            out.append((shoe, f"{shoe} fell out of reach"))
    if any(out_of_reach(scene.layout, p) for p in paper_points(scene)):
        out.append(("paper", "the packing paper fell out of reach"))
    elif (not paper_delivered(scene) and not paper_creased(scene) and not paper_pinched(scene)
          and scene.at_rest("paper")):
        out.append(("paper", "the packing paper lies flat with no crease to pinch"))
    return out


def unrecoverable(scene) -> list[str]:
    return [reason for _, reason in problems(scene)]


def recover(scene, reasons, rng) -> str:
    fixes = []
    table, box = scene.layout.table, scene.layout.box
    _, R = box_frame(scene)
    for what, reason in problems(scene):
        if what == "paper":
            if "flat" in reason:
                crease, _ = paper_crease(scene)
                spot = np.array([*crease[:2], max(crease[2], table.top_z)])
            else:
                spot = to_world(scene, [-BOX_INNER[0] - 0.12, 0.0, 0.0])
            ground = support_below(scene, spot)
            spot[2] = ground + PAPER.leaf * np.sin(np.deg2rad(52)) + 0.005
            lay_paper(scene, spot, R, np.deg2rad(52))
            fixes.append("re-creased the packing paper and laid it down")
        else:
            slot = SHOES.index(what)
            local = [(-1, 1)[slot] * SHOE_X, 0.0, box.floor_z + 0.002]
            yaw = np.arctan2(R[1, 0], R[0, 0]) + np.pi / 2
            set_free_pose(scene.model, scene.data, what, to_world(scene, local), yaw_quat(yaw))
            fixes.append(f"put {what} back into the box")
    mujoco.mj_kinematics(scene.model, scene.data)
    return "; ".join(fixes)


def support_below(scene, p) -> float:
    """Height of the first surface under point ``p`` (a ray cast down, the paper itself excluded)."""
    geomid = np.zeros(1, dtype=np.int32)
    body = scene.model.body("paper").id
    top_z = scene.layout.table.top_z
    top = np.array([p[0], p[1], top_z + 0.5])
    d = mujoco.mj_ray(scene.model, scene.data, top, np.array([0, 0, -1.0]), None, 1, body, geomid)
    return float(top[2] - d) if d >= 0 else top_z
