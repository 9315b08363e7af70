"""Shoebox steps, progress, subtasks and outcome.

Steps, in order (each reshapes the scene for the next): ``open_lid`` (the lid
past :data:`LID_OPEN`, where it falls open onto its stop, and let go;
lifting or pressing at the hinge side does nothing), ``remove_paper`` (every
segment of the paper wholly inside the left bin's walls, above its floor, at
rest, and not pinched), ``shoe_1`` and ``shoe_2`` (each shoe placed in the
right bin: :func:`cortex_sdk.sim.success.placed`). Success only when all four
are done; credit is the fraction done.

Progress in [0, 1]: 0.25 per step done, plus a part of the current step:
the lid's angle (or, while it is shut, how near a gripper is to its tab);
half a step while the paper or a shoe is held, else how near a gripper is
to the paper's crease or the nearest shoe.
"""

from __future__ import annotations

import numpy as np

from cortex_sdk.contract import Outcome
from cortex_sdk.sim.success import at_rest, inside, placed

from cortex_shoebox.scene import PAPER_SEGMENTS, SHOES, to_world

LID_OPEN = np.deg2rad(95)
"""Hinge angle past which the lid stays open by itself (rad)."""


def lid_angle(scene) -> float:
    return scene.layout.box.lid_angle(scene.data)


def lid_open(scene) -> bool:
    """The lid past :data:`LID_OPEN` and no gripper holding it there."""
    return bool(lid_angle(scene) > LID_OPEN) and not scene.held(scene.layout.box.lid)


def _geoms_of(scene, bodies) -> set[int]:
    ids = {scene.model.body(b).id for b in bodies}
    return {g for g in range(scene.model.ngeom) if scene.model.geom_bodyid[g] in ids}


def paper_pinched(scene) -> bool:
    """Both fingers of one gripper touch the sheet (any of its segments)."""
    if "_paper_geoms" not in scene.task_state:
        scene.task_state["_paper_geoms"] = _geoms_of(scene, PAPER_SEGMENTS)
    paper = scene.task_state["_paper_geoms"]
    finger = scene.index.finger_of_geom
    arm = scene.index.arm_of_geom
    touching: dict[int, set[int]] = {}
    for c in scene.data.contact[: scene.data.ncon]:
        for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
            if a in paper and finger[b] >= 0:
                touching.setdefault(int(arm[b]), set()).add(int(finger[b]))
    return any(len(f) >= 2 for f in touching.values())


def paper_points(scene) -> np.ndarray:
    return np.stack([scene.data.body(b).xpos for b in PAPER_SEGMENTS])


def paper_crease(scene) -> tuple[np.ndarray, np.ndarray]:
    """World position of the crease's midpoint and the crease line's direction."""
    b = scene.data.body("paper")
    return b.xpos.copy(), b.xmat.reshape(3, 3)[:, 1].copy()


def paper_creased(scene) -> bool:
    """The sheet still has a ridge to pinch: its crease bent more than 60 degrees."""
    return float(scene.data.joint("paper_crease").qpos[0]) > np.deg2rad(60)


def paper_out(scene) -> bool:
    """Every segment of the sheet wholly inside the left bin's walls, above its floor, at rest; not pinched.

    A folded sheet may stand up in the bin, but no segment may reach over a wall.
    """
    b = scene.layout.paper_bin
    return (all(inside(scene.model, scene.data, seg, b) and at_rest(scene.model, scene.data, seg)
                for seg in PAPER_SEGMENTS) and not paper_pinched(scene))


def paper_delivered(scene) -> bool:
    """Every segment's centre inside the left bin's walls, the sheet not pinched: the expert's bookkeeping.

    Looser than :func:`paper_out` (a sheet still settling, or one segment
    over a wall, passes): the expert and the stuck-sheet check use it to
    tell a sheet that was carried over from one that was not.
    """
    b = scene.layout.paper_bin
    for seg in PAPER_SEGMENTS:
        g = scene.data.geom(f"{seg}_geom")
        if np.any(np.abs(g.xpos[:2] - b.center[:2]) > b.inner_half) or not (
                b.center[2] - 0.01 < g.xpos[2] < b.center[2] + b.wall_height + 0.08):
            return False
    return not paper_pinched(scene)


def shoe_out(scene, shoe: str) -> bool:
    """The shoe placed in the right bin (the strict check)."""
    return placed(scene, shoe, scene.layout.shoe_bin)


def shoe_delivered(scene, shoe: str) -> bool:
    """The shoe's centre in the right bin, released and nearly still: the expert's bookkeeping, not success."""
    return (scene.layout.shoe_bin.contains(scene.data.body(shoe).xpos, margin=0.0) and not scene.held(shoe)
            and scene.at_rest(shoe, 0.1))


def steps(scene) -> list[bool]:
    """Done flags of the four steps, in order (the strict checks)."""
    shoes = sorted(shoe_out(scene, s) for s in SHOES)[::-1]
    return [bool(lid_open(scene)), bool(paper_out(scene)), bool(shoes[0]), bool(shoes[1])]


def delivered_steps(scene) -> list[bool]:
    """The expert's view of the four steps: what it has carried out, settled or not (no success)."""
    shoes = sorted(shoe_delivered(scene, s) for s in SHOES)[::-1]
    return [bool(lid_angle(scene) > LID_OPEN), bool(paper_delivered(scene)), bool(shoes[0]), bool(shoes[1])]


def progress(scene) -> float:
    done = steps(scene)
    n = sum(done)
    if n == 4:
        return 1.0
    ee = scene.ee_poses()[:, :3, 3]

    def near(p) -> float:  # 1 at the nearest gripper, 0 from 0.5 m away
        return float(np.clip(1 - np.min(np.linalg.norm(ee - p, axis=1)) / 0.5, 0, 1))

    part = 0.0
    if not done[0]:
        handle = to_world(scene, scene.layout.box.handle_local) if lid_angle(scene) < 0.05 else None
        part = max(0.8 * float(np.clip(lid_angle(scene) / LID_OPEN, 0, 1)),
                   0.1 * near(handle) if handle is not None else 0.0)
    elif not done[1]:
        part = 0.5 if paper_pinched(scene) else 0.3 * near(paper_crease(scene)[0])
    elif any(scene.held(s) for s in SHOES):
        part = 0.5
    else:
        left = [s for s in SHOES if not shoe_out(scene, s)]
        part = 0.3 * max(near(scene.data.body(s).xpos) for s in left) if left else 0.0
    return float(np.clip((n + part) / 4, 0, 1))


def subtask_index(scene) -> int:
    """The first step not done (the last once all are)."""
    for i, d in enumerate(steps(scene)):
        if not d:
            return i
    return 3


def outcome(scene, names) -> Outcome:
    """Success when all four steps are done; credit the fraction done. ``names`` are the subtasks' names."""
    done = steps(scene)
    n = sum(done)
    detail = "all four steps done" if n == 4 else "done: " + (", ".join(nm for nm, d in zip(names, done) if d) or "nothing")
    return Outcome(success=bool(n == 4), credit=float(n / 4), detail=detail)
