"""The scripted sorting expert: the freest object first, a wall-aware top-down grasp, a free spot in its bin.

Each pick takes the active object whose best top-down grasp leaves the most
room around the open fingers (:func:`best_grasp`: to the neighbours, and to
every wall a finger or the housing reaches below the top of). An object no
grasp reaches without touching a wall is first nudged free (:func:`nudge`:
a lying cylinder rolled or pushed along its axis, others dragged by their
top), at most :data:`MAX_NUDGES` times. The release point is the lattice
spot on the bin floor with the widest gap to what already lies there
(:func:`place_point`). The expert replans after every intervention.
"""

from __future__ import annotations

import collections

import numpy as np

from cortex_sdk.sim.expert import (
    FINGER_HALF_THICKNESS,
    FINGER_HALF_WIDTH,
    Move,
    ReplanningExpert,
    closing_direction,
    finger_clearance,
    grasp_height,
    object_yaw,
    park_positions,
    pick_place_moves,
    pick_place_perturbation,
    pile_top,
    pregrasp_command,
    top_down_rotation,
)

from cortex_sorting.checks import position, undelivered
from cortex_sorting.scene import SLOTS, category

HOUSING_HALF = (0.0625, 0.03)
"""Gripper housing half extents along and across the closing direction (m)."""
HOUSING_BOTTOM = 0.04
"""Housing underside above the TCP (m)."""
HOUSING_CLEARANCE = 0.005
"""The housing stays this far above an object's top while grasping it (m)."""
TIP_DEPTH = 0.02
"""Finger tips below the TCP (m)."""
WALL_THICKNESS = 0.01
RELEASE_MARGIN = 0.01
"""The fingers open to the item's width plus this to let go (m): a narrow release fits more items in a bin."""
RELEASE_HEIGHT = 0.01
"""Gap (m) between a released item and the floor (or pile) under it."""
NUDGE_PRESS = 0.002
"""How far (m) the closed fingers press into an object's top while rolling or dragging it: with hard contacts
the arm's servo turns each millimetre into about 30 N (5 mm tripped the 150 N protective stop)."""
MAX_NUDGES = 3
"""Nudges per object before the expert tries its best grasp anyway."""
SETTLE_CHECKS = 8
"""After a nudge, wait up to this many 0.2 s holds for the object to come to rest before planning its grasp."""
REPLAN_DRIFT = 0.01
"""An object that moved this far (m) between planning its grasp and the descent is planned for again."""
CLEARANCE_Z = 0.2
"""Carrying height above the table top (m)."""
WORKSPACE_MARGIN = 0.01
"""Release points stay this far (m) inside the embodiment's workspace box."""


def footprint(scene, slot: int) -> float:
    """Radius of the circle around the object's footprint as it lies now."""
    c = category(slot)
    if c.shape == "box":
        return float(np.hypot(c.size[0], c.size[1]))
    R = scene.data.body(SLOTS[slot]).xmat.reshape(3, 3)
    return float(c.size[0] if abs(R[2, 2]) > 0.7 else max(c.size))


def support_z(scene, slot: int) -> float:
    """Floor height of the container the object is in (tote or a bin), else the table."""
    p = position(scene, slot)
    for container in scene.layout.containers:
        if container.contains(p, margin=-0.02):
            return float(container.center[2])
    return float(scene.layout.table.top_z)


def grasp_z(scene, slot: int, support: float, tip: float, yaw: float | None = None) -> float:
    """TCP height of a top-down grasp: the object's centre, unless the finger tips would reach the support
    (:func:`grasp_height`) or the housing the object's top (a bottle standing is taller than the fingers:
    grasped at its centre, the housing presses 5 mm into its cap, with up to the arm's force). With the
    grasp's ``yaw``, the housing also clears every neighbour under its footprint (a can 5 cm beside the
    object: 420 N on its top, measured)."""
    p = position(scene, slot)
    top = p[2] + half_height(scene, slot)
    if yaw is not None:
        d = closing_direction(yaw)
        held = scene.object_names.index(SLOTS[slot])
        top = pile_top(scene, p[:2], 0.0, top, exclude=(held,),
                       box=(HOUSING_HALF[0], HOUSING_HALF[1], float(np.arctan2(d[1], d[0]))))
    return max(grasp_height(p[2], support, tip), top - HOUSING_BOTTOM + HOUSING_CLEARANCE)


def fingers_land_free(scene, slot: int, yaw: float, width: float, z: float, tip: float) -> bool:
    """Whether both open fingers descend to ``z - tip`` beside the object without landing on a neighbour
    (checked on the neighbours' real extents: a leaning bottle reaches beyond its footprint circle)."""
    p = position(scene, slot)
    d = closing_direction(yaw)
    offset = ((width + 0.025) / 2 + FINGER_HALF_THICKNESS) * d  # pregrasp_command's opening
    held = scene.object_names.index(SLOTS[slot])
    finger = (FINGER_HALF_THICKNESS, FINGER_HALF_WIDTH, float(np.arctan2(d[1], d[0])))
    return all(pile_top(scene, p[:2] + sign * offset, 0.0, -np.inf, exclude=(held,), box=finger) < z - tip
               for sign in (1.0, -1.0))


def reaches(scene, slot: int, z: float, tip: float) -> bool:
    """Whether finger tips at ``z - tip`` reach at least 1.5 cm down the object's side (a grasp raised
    for the housing may leave them above a short object)."""
    return z - tip <= position(scene, slot)[2] + half_height(scene, slot) - 0.015


def best_grasp(scene, slot: int) -> tuple[int, float, float, float]:
    """(slot, yaw, grasp width, finger clearance) of the best top-down grasp of an object."""
    p = position(scene, slot)
    near = neighbours(scene, slot, p)
    support, tip = support_z(scene, slot), tip_depth(scene)
    scored = []
    for yaw, w in grasp_options(scene, slot):
        z = grasp_z(scene, slot, support, tip, yaw)
        # A grasp whose fingers cannot reach the object under a tall neighbour's top, or would land on a
        # neighbour, waits (other objects first, or a nudge).
        feasible = reaches(scene, slot, z, tip) and fingers_land_free(scene, slot, yaw, w, z, tip)
        scored.append((yaw, w, grasp_clearance(scene.layout, p[:2], yaw, w, z, near) if feasible else -1.0))
    yaw, width, clearance = max(scored, key=lambda t: t[2])
    return slot, yaw, width, clearance


def grasp_options(scene, slot: int) -> list[tuple[float, float]]:
    """(yaw, grasp width) of the top-down grasps an object offers as it lies."""
    c = category(slot)
    R = scene.data.body(SLOTS[slot]).xmat.reshape(3, 3)
    upright = abs(R[2, 2]) > 0.9
    if c.shape == "cylinder" and not upright:
        axis = R[:2, 2]
        options = [(float(np.arctan2(axis[1], axis[0])), 2 * c.size[0])]  # across the lying body
    elif c.shape == "cylinder":
        options = [(y, 2 * c.size[0]) for y in np.linspace(-np.pi / 2, np.pi / 2, 6, endpoint=False)]
    else:
        yaw = object_yaw(scene, SLOTS[slot])
        options = [(yaw, 2 * c.size[1]), (yaw + np.pi / 2, 2 * c.size[0])]
    return options


def nudge(scene, slot: int, clearance: float):
    """A push that frees an object no grasp reaches without touching a wall, or None.

    A lying cylinder is rolled across its axis by the closed fingers pressing on its top and
    dragging (the top moves twice as far as the centre), or pushed along its axis from behind
    its end, low; other objects are dragged by their top. Each candidate is scored by the best
    grasp clearance at the object's predicted new place; the pusher itself must clear the walls.
    Returns (start, end, yaw) TCP points of the push.
    """
    c = category(slot)
    p = position(scene, slot)
    R = scene.data.body(SLOTS[slot]).xmat.reshape(3, 3)
    tip = tip_depth(scene)
    support = support_z(scene, slot)
    top = p[2] + half_height(scene, slot)
    press_z = top - NUDGE_PRESS + tip
    near = neighbours(scene, slot, p)
    candidates = []  # (direction, start xy, TCP z, TCP travel, predicted object shift)
    if c.shape == "cylinder" and abs(R[2, 2]) < 0.7:
        axis = R[:2, 2] / max(np.linalg.norm(R[:2, 2]), 1e-9)
        across = np.array([-axis[1], axis[0]])
        for u in (across, -across):
            candidates.append((u, p[:2] - 0.012 * u, press_z, 0.07, 0.035))
        low = support + tip + 0.016
        for u in (axis, -axis):
            back = c.size[1] + 0.03
            for shift in (0.05, 0.1, 0.15, 0.2):
                candidates.append((u, p[:2] - back * u, low, back - 0.016 + shift, shift))
    else:
        for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            u = np.array([np.cos(ang), np.sin(ang)])
            candidates.append((u, p[:2].copy(), press_z, 0.05, 0.035))
    best = None
    for u, start, z, travel, shift in candidates:
        yaw = float(np.arctan2(u[1], u[0]))  # closing across the push: the wide side of the closed fingers leads
        end = start + travel * u
        pusher = min(wall_clearance(scene.layout, q, yaw, -0.025, z) for q in (start, end))
        if pusher < 0.004:
            continue
        if z < top and len(near):  # a low push must not land on a neighbour
            if np.min(np.linalg.norm(near[:, :2] - start, axis=1) - near[:, 2]) < 0.02:
                continue
        q = p[:2] + shift * u
        gz = grasp_z(scene, slot, support, tip)
        score = max(grasp_clearance(scene.layout, q, gy, w, gz, near) for gy, w in grasp_options(scene, slot))
        if best is None or score > best[0]:
            best = (score, np.array([*start, z]), np.array([*end, z]), yaw)
    if best is None or best[0] < clearance + 0.005:
        return None
    return best[1], best[2], best[3]


def tip_depth(scene) -> float:
    gripper = scene.embodiment.arms[0].gripper
    return gripper.tip_depth if gripper else 0.0


def neighbours(scene, slot: int, p: np.ndarray) -> np.ndarray:
    """(x, y, footprint radius) of the other objects within 25 cm of ``p``."""
    others = [s for s in scene.task_state["active"] if s != slot]
    obstacles = np.array([[*position(scene, s)[:2], footprint(scene, s)] for s in others]).reshape(-1, 3)
    return obstacles[np.linalg.norm(obstacles[:, :2] - p[:2], axis=1) < 0.25]


def grasp_clearance(layout, xy, yaw: float, width: float, grasp_z: float, near: np.ndarray) -> float:
    """Free space of a top-down grasp: the open fingers to the neighbours, and every part of the
    gripper that reaches below a wall top (the fingers' outer faces, the housing) to that wall."""
    fingers = finger_clearance(xy, yaw, width / 2 + FINGER_HALF_THICKNESS + 0.012, near)
    return min(fingers, wall_clearance(layout, xy, yaw, width, grasp_z))


def wall_clearance(layout, xy, yaw: float, width: float, grasp_z: float) -> float:
    d = closing_direction(yaw)
    n = np.array([-d[1], d[0]])
    reach = (width + 0.025) / 2 + 2 * FINGER_HALF_THICKNESS  # outer face of an open finger
    # Along each finger's closing sweep, not only where it lands: a finger outside a wall would close through it.
    fingers = [np.asarray(xy) + a * f * reach * d + b * FINGER_HALF_WIDTH * n
               for a in (1, -1) for b in (1, -1) for f in (0.4, 0.7, 1.0)]
    housing = [np.asarray(xy) + a * HOUSING_HALF[0] * d + b * HOUSING_HALF[1] * n
               for a in (1, 0, -1) for b in (1, -1)]
    tip_z = grasp_z - TIP_DEPTH  # the project gripper (GripperConfig defaults)
    best = np.inf
    for box in layout.containers:
        top = box.center[2] + box.wall_height
        points = (fingers if tip_z < top + 0.003 else []) + (housing if grasp_z + HOUSING_BOTTOM < top + 0.003 else [])
        for q in points:
            best = min(best, _wall_distance(box, q, tip_z))
    return float(best)


def place_point(scene, target_bin, slot: int, width: float, yaw: float, tip: float, rng,
                held_above_centre: float = 0.0) -> np.ndarray:
    """TCP release point on the bin floor where the item lands clear of what already lies there.

    Candidate spots form a lattice over the bin floor, kept away from the walls by what opens
    there: along the fingers' closing direction the fingers opening around an item ``width``
    wide, across it the item's own footprint; spots outside the embodiment's workspace box
    (less :data:`WORKSPACE_MARGIN`) are dropped while any is left. The spot with the widest gap to the footprints
    already in the bin wins (the corners fill first and items stand on the floor, not on one
    another: an item released on a pile topples and may bounce out of the bin). The release is
    1 cm above the floor, or above whatever lies under the item's footprint if no spot is free.
    The finger tips stay above whatever lies under the fingers, the housing above whatever lies under
    it (a standing neighbour is taller than the fingers are long); spots where the item still goes
    down to the floor come first. ``held_above_centre`` is how far the TCP holds above the item's
    centre (a grasp raised for the finger tips or the housing): the TCP goes that much higher, or
    the item is driven into the floor.
    """
    own = footprint(scene, slot)
    inside = [s for s in scene.task_state["active"] if s != slot and target_bin.contains(position(scene, s))]
    pos = [position(scene, s) for s in inside]
    radii = [footprint(scene, s) for s in inside]
    close = np.abs(closing_direction(yaw))
    finger_reach = (width + RELEASE_MARGIN) / 2 + FINGER_HALF_THICKNESS * 2 + 0.006
    across = own + 0.006
    margin = np.maximum(close * finger_reach + (1 - close) * across, across)
    span = np.maximum(target_bin.inner_half - margin, 0.0)
    gx, gy = np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9))
    spots = target_bin.center[:2] + np.stack([gx.ravel(), gy.ravel()], axis=1) * span
    spots = spots + rng.uniform(-0.002, 0.002, spots.shape)
    # Only spots the TCP can reach: the IK keeps it inside the workspace box, and a release point
    # beyond it is never arrived at (the humanoid's bins reach 8 cm past its box: the arm strained
    # at the limit until the oscillation detector fired). A bin wholly inside the box keeps every spot.
    box = scene.embodiment.limits.workspace
    reachable = np.all((spots >= box.lower[:2] + WORKSPACE_MARGIN) & (spots <= box.upper[:2] - WORKSPACE_MARGIN), axis=1)
    if np.any(reachable):
        spots = spots[reachable]

    half_span = (width + RELEASE_MARGIN) / 2 + FINGER_HALF_THICKNESS
    finger_offset = half_span * closing_direction(yaw)

    def gap(xy):
        """Room between the item (and the fingers beside it) and the footprints already in the bin."""
        item = min((float(np.linalg.norm(q[:2] - xy)) - r - own for q, r in zip(pos, radii)), default=1.0)
        fingers = min((float(np.linalg.norm(q[:2] - (xy + sign * finger_offset))) - r - FINGER_HALF_WIDTH
                       for q, r in zip(pos, radii) for sign in (1.0, -1.0)), default=1.0)
        return min(item, fingers)

    tall = half_height(scene, slot) > target_bin.wall_height / 2

    def score(xy):
        # A tall item (taller than the walls when standing) may topple at release: away from the walls.
        wall = float(np.min(target_bin.inner_half - np.abs(xy - target_bin.center[:2])))
        g = gap(xy)
        return min(g, 0.02) + 0.5 * wall if tall else g

    floor = float(target_bin.center[2])
    held = scene.object_names.index(SLOTS[slot])
    angle = float(np.arctan2(finger_offset[1], finger_offset[0]))
    lowest = max(floor + RELEASE_HEIGHT + half_height(scene, slot) + held_above_centre, floor + tip + 0.004)

    def release_z(xy) -> float:
        pile = [q[2] + half_height(scene, s) for s, q, r in zip(inside, pos, radii)
                if np.linalg.norm(q[:2] - xy) < r + own - 0.01]  # footprints are circumscribed circles
        bottom = max([floor, *pile]) + RELEASE_HEIGHT
        # The fingers beside the item reach as low as its bottom and the housing lies lower than a standing
        # neighbour's top: both must clear what lies under them, or the arm presses a neighbour into the
        # floor (300 N measured) while lowering.
        under_fingers = max(pile_top(scene, xy + sign * finger_offset, FINGER_HALF_WIDTH + 0.004, floor,
                                     exclude=(held,)) for sign in (1.0, -1.0))
        under_housing = pile_top(scene, xy, 0.0, floor, exclude=(held,),
                                 box=(HOUSING_HALF[0], HOUSING_HALF[1], angle))
        return max(bottom + half_height(scene, slot) + held_above_centre, floor + tip + 0.004,
                   under_fingers + tip + 0.004, under_housing - HOUSING_BOTTOM + HOUSING_CLEARANCE)

    heights = [release_z(xy) for xy in spots]
    # A spot where the item can go down to the floor beats any raised one; among those, the widest gap.
    best = int(np.argmax([score(xy) - (1.0 if z > lowest + 1e-6 else 0.0) for xy, z in zip(spots, heights)]))
    return np.array([*spots[best], heights[best]])


def half_height(scene, slot: int) -> float:
    """Half height of an object as it lies now (a lying cylinder: its radius)."""
    c = category(slot)
    R = scene.data.body(SLOTS[slot]).xmat.reshape(3, 3)
    if c.shape == "cylinder":
        return c.size[0] if abs(R[2, 2]) < 0.7 else c.size[1]
    return float(np.abs(R[2, :]) @ np.asarray(c.size))


def expert(scene, rng, failure=None):
    n_arms = len(scene.embodiment.arms)
    layout, table = scene.layout, scene.layout.table
    injected = {"done": False}
    nudges = collections.Counter()

    def plan():
        while True:
            left = undelivered(scene)
            if not left:
                return
            candidates = [best_grasp(scene, s) for s in left]
            # The object with the most room around its fingers first.
            slot, yaw, width, clearance = max(candidates, key=lambda c: c[3])
            if clearance < 0 and nudges[slot] < MAX_NUDGES and failure is None:
                push = nudge(scene, slot, clearance)
                if push is not None:
                    nudges[slot] += 1
                    start, end, push_yaw = push
                    ee = scene.ee_poses()[:, :3, 3]
                    arm = int(np.argmin(np.linalg.norm(ee[:, :2] - start[:2], axis=1)))
                    yield from nudge_moves(arm, n_arms, start, end, push_yaw, CLEARANCE_Z + table.top_z,
                                           park=park_positions(scene.home_ee_poses()[:, :3, 3], arm,
                                                               scene.embodiment.limits.workspace))
                    # A rolled cylinder keeps rolling: plan the grasp where it comes to rest, or a finger
                    # descends onto it (300 N on its side, measured) where it was when the push ended.
                    for _ in range(SETTLE_CHECKS):
                        if scene.at_rest(SLOTS[slot]):
                            break
                        yield Move([None] * n_arms, [None] * n_arms, [0.0] * n_arms, dwell_s=0.2, label="settle")
                    continue
            cat = category(slot)
            target_bin = layout.bin_for(cat.trash)
            ee = scene.ee_poses()[:, :3, 3]
            arm = int(np.argmin(np.linalg.norm(ee[:, :2] - target_bin.center[:2], axis=1)))
            gripper = scene.embodiment.arms[arm].gripper
            tip = gripper.tip_depth if gripper else 0.0
            p = position(scene, slot)
            support = support_z(scene, slot)
            grasp = p.copy()
            grasp[2] = grasp_z(scene, slot, support, tip, yaw)
            perturb = None
            if failure is not None and not injected["done"]:
                injected["done"] = True
                perturb = pick_place_perturbation(failure, rng, layout.bin_for(not cat.trash).center + [0, 0, 0.08])
            pre = pregrasp_command(width, gripper.stroke) if gripper else 0.0
            place = place_point(scene, target_bin, slot, width, yaw, tip, rng, held_above_centre=grasp[2] - p[2])
            let_go = pregrasp_command(width, gripper.stroke, RELEASE_MARGIN) if gripper else 0.0
            for move in pick_place_moves(arm, n_arms, grasp, yaw, place,
                                         CLEARANCE_Z + table.top_z, perturb, pregrasp=pre, release=let_go,
                                         park=park_positions(scene.home_ee_poses()[:, :3, 3], arm,
                                                             scene.embodiment.limits.workspace)):
                if move.label == "descend" and np.linalg.norm(position(scene, slot)[:2] - p[:2]) > REPLAN_DRIFT:
                    break  # it rolled since the grasp was planned (a finger would land on it): plan afresh
                yield move

    return ReplanningExpert(plan, scene, n_arms=n_arms, control_dt=scene.config.control_dt, max_moves_s=4.0)


def _wall_distance(box, q: np.ndarray, tip_z: float) -> float:
    """Signed distance (m) from point ``q`` (reaching down to ``tip_z``) to the walls of ``box``:
    positive inside its floor (when above it) or outside its outer rim, negative within the wall band
    or under the floor."""
    d = np.abs(np.asarray(q, dtype=float) - box.center[:2])
    inner = box.inner_half
    outer = inner + WALL_THICKNESS
    if np.all(d < outer) and tip_z < box.center[2] - 0.002:
        return -float(np.min(outer - d))
    if np.all(d < inner):
        return float(np.min(inner - d))
    if np.any(d > outer):
        return float(np.linalg.norm(np.maximum(d - outer, 0.0)))
    return -float(np.min(np.where(d >= inner, np.minimum(d - inner, outer - d), np.inf)))


def nudge_moves(arm: int, n_arms: int, start: np.ndarray, end: np.ndarray, yaw: float, clearance_z: float,
                park: list[np.ndarray | None] | None = None):
    """Moves for a push with the closed fingers: above ``start``, down to it, slowly along to ``end``, up."""
    R = top_down_rotation(yaw)

    def move(pos, speed, tol, label, idle=None):
        positions = list(idle) if idle is not None else [None] * n_arms
        rotations = [None] * n_arms
        grips = [0.0] * n_arms
        positions[arm], rotations[arm], grips[arm] = np.asarray(pos, dtype=float), R, 1.0
        return Move(positions, rotations, grips, speed=speed, tolerance=tol, label=label)

    idle = None
    if park is not None:
        idle = [None if j == arm or park[j] is None else np.asarray(park[j], float) for j in range(n_arms)]
    above = np.array([start[0], start[1], clearance_z])
    yield move(above, 0.4, 0.008, "approach push", idle)
    yield move(start, 0.1, 0.005, "descend to push")
    yield move(end, 0.05, 0.01, "push")
    yield move(np.array([end[0], end[1], clearance_z]), 0.25, 0.015, "lift from push")
