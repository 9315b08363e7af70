"""The scripted sorting expert: the freest object first, a wall-aware top-down grasp, a free spot in its bin.

Each pick takes the active object whose best top-down grasp leaves the most
room around the open fingers (:func:`best_grasp`: to the neighbours, and to
every wall a finger or the housing reaches below the top of). An object no
grasp reaches without touching a wall is first nudged free (:func:`nudge`:
a lying cylinder rolled or pushed along its axis, others dragged by their
top), at most :data:`MAX_NUDGES` times. The release point is the lattice
spot on the bin floor with the widest gap to what already lies there
(:func:`place_point`). The expert replans after every intervention.

No move may reach the protective stop (issue 18): a grasp's centre moves off a
wall (:func:`grasp_centre`), its yaw keeps the wrist inside its range
(:func:`~cortex_sdk.sim.expert.wrist_safe_yaw`), the descent aims where a rolling
object will be (:func:`intercept`), the pads squeeze with :data:`SQUEEZE_N`, the
carried object comes down in steps until it touches (:func:`lower_moves`), and a
nudge touches down and pushes in steps under a force limit (:func:`nudge_moves`).
"""

from __future__ import annotations

import collections
import dataclasses

import mujoco
import numpy as np

from cortex_sdk.control.rotations import wrap_angle
from cortex_sdk.sim.expert import (
    FINGER_HALF_THICKNESS,
    FINGER_HALF_WIDTH,
    Move,
    ReplanningExpert,
    closing_direction,
    finger_clearance,
    geom_world_half_extents,
    grasp_height,
    hold_command,
    object_yaw,
    park_positions,
    pick_place_moves,
    pick_place_perturbation,
    PREGRASP_MARGIN,
    pile_top,
    pregrasp_command,
    top_down_rotation,
    wall_safe_offset,
    wrist_safe_yaw,
)

from cortex_sorting.checks import is_sorted, position, undelivered
from cortex_sorting.scene import SLOTS, category, footprint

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
ROOMY = 0.008
"""A grasp with this much finger clearance (m) or more counts as roomy: among those, the tallest object first."""
PUSH_WALL_GAP = 0.01
"""A nudged object's predicted leading end stays this far (m) inside its container's walls."""
PUSH_STEP = 0.005
"""Steps (m) of a push, between which the arm's contact force is read."""
PUSH_TOUCH_ABOVE = 0.003
"""The fingers come down in steps from this far (m) above the planned press height ..."""
PUSH_TOUCH_STEP = 0.001
"""Steps (m) of that descent (a millimetre of press is 60-80 N; the expert is asked for a chunk every 0.2 s)."""
PUSH_TOUCH_N = 10.0
"""... until they touch this hard (N): the drag then keeps that height."""
PUSH_FORCE_LIMIT = 60.0
"""A push ends early once the arm presses this hard (N) on what it touches."""
PUSH_TOUCH_LOAD = 0.25
"""... or until one of the arm's joints carries this fraction of its torque limit; and while pushing, above
:data:`PUSH_EASE_LOAD` the press eases off a millimetre a step, and above :data:`PUSH_STOP_LOAD` the push ends.
The G1's wrist pitch (5 N m) saturates under a press of 25-30 N with the arm reaching near the body, well short
of the force limits (development seed 1009: a drag at x = 0.057 m, ``left_wrist_pitch_joint`` at 0.57 of its
limit at 27 N and at 1.0 three steps later, three protective stops in 8 s). The load is read once a step
(0.2 s) and rose from 0.6 to saturation within one (0.55 and 0.8 left 4 and 6 stops in seeds 1005 and 1009).
A UR arm's joints carry at most about 0.4 of their limits at :data:`PUSH_FORCE_LIMIT`."""
PUSH_EASE_LOAD = 0.4
PUSH_STOP_LOAD = 0.6
SETTLE_CHECKS = 8
"""After a nudge, wait up to this many 0.2 s holds for the object to come to rest before planning its grasp."""
STRAY_REST_CHECKS = 5
"""An object released in its bin but not placed is picked again once it has rested this many 0.2 s checks."""
GRASP_SHIFT_MAX = 0.006
"""Furthest a grasp's centre is shifted from the object's, away from a wall (m): the pads still clear it by
6.5 mm."""
DESCEND_LOOK = 0.04
"""The grasp's descent pauses this far (m) above the grasp point to check the object has not moved."""
REPLAN_DRIFT = 0.01
"""An object that moved this far (m) between planning its grasp and the descent is planned for again."""
CLEARANCE_Z = 0.2
"""Carrying height above the table top (m)."""
WORKSPACE_MARGIN = 0.01
"""Release points stay this far (m) inside the embodiment's workspace box."""
GRASP_WORKSPACE_MARGIN = 0.003
"""Grasp centres stay this far (m) inside the workspace box (the descent's tolerance is 5 mm)."""
OFF_CENTRE_MAX = 0.006
"""Furthest (m) a grasp's centre moves across the closing direction to come inside the workspace box."""
CENTRING_MARGIN = 0.006
"""A centring grasp's far pad, the jaws fully open, clears the object's far side by this (m) as it comes down."""
SQUEEZE_N = 40.0
"""Squeeze per finger on a held object (N; the heaviest weighs 150 g). With the full command (120 N) a pad
closing on a tilted can's rim pressed it with the other's into the pile it lay on (seed 1004:
``right | object_09`` 211 N on close)."""
LOWER_FAST_TO = 0.02
"""The carried object comes down fast to this far (m) above its planned release height, then in steps."""
STEP_TIMEOUT_S = 0.6
"""A step of a push, of the touch-down before it or of the last descent into the bin (a few millimetres, a
fraction of a second) moves on after this long (s) though its 3 to 4 mm tolerance is not met: the humanoid's
arm holds 4 to 10 mm off such steps, and each waited the 4 s move limit (development seed 1000: a 5 cm push
took 42 s and the deadlock detector fired; at 1.5 s a push still took 16 s, seed 1004)."""
LOWER_STEP = 0.006
"""Steps (m) of the last descent to the release: lowering stops once the held object touches anything but
the gripper."""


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


def fingers_land_free(scene, slot: int, yaw: float, width: float, z: float, tip: float, xy=None) -> bool:
    """Whether both open fingers descend to ``z - tip`` beside the object without landing on a neighbour
    (checked on the neighbours' real extents: a leaning bottle reaches beyond its footprint circle);
    ``xy``: the grasp centre (default the object's)."""
    p = position(scene, slot) if xy is None else np.asarray(xy, dtype=float)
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


def best_grasp(scene, slot: int, avoid=()) -> tuple[int, float, float, float]:
    """(slot, yaw, grasp width, finger clearance) of the best top-down grasp of an object; a grasp within
    0.2 rad (the jaws are symmetric: modulo a half turn) of a yaw in ``avoid`` (one an intervention stopped)
    comes after every other, while there is another."""
    yaw, width, clearance = max(grasp_scores(scene, slot, avoid), key=lambda t: t[2])
    return slot, yaw, width, clearance


def grasp_scores(scene, slot: int, avoid=()) -> list[tuple[float, float, float]]:
    """(yaw, grasp width, finger clearance) of each top-down grasp of an object (:func:`best_grasp`)."""
    options = grasp_options(scene, slot)

    def avoided(yaw):
        return any(abs(wrap_angle(yaw - a, np.pi)) < 0.2 for a in avoid)

    if all(avoided(yaw) for yaw, _ in options):
        avoid = ()
    p = position(scene, slot)
    near = neighbours(scene, slot, p)
    support, tip = support_z(scene, slot), tip_depth(scene)
    scored = []
    for yaw, w in options:
        if avoided(yaw):
            scored.append((yaw, w, -2.0))
            continue
        z = grasp_z(scene, slot, support, tip, yaw)
        xy = grasp_centre(scene, slot, yaw, w)
        o = opening_width(scene, slot, yaw, w, xy)  # the object's width, or a centring grasp's opening
        # A grasp whose fingers cannot reach the object under a tall neighbour's top, or would land on a
        # neighbour, waits (other objects first, or a nudge).
        feasible = reaches(scene, slot, z, tip) and fingers_land_free(scene, slot, yaw, o, z, tip, xy)
        scored.append((yaw, w, grasp_clearance(scene.layout, xy, yaw, o, z, near) if feasible else -1.0))
    return scored


def grasp_centre(scene, slot: int, yaw: float, width: float) -> np.ndarray:
    """The grasp's centre: the object's, shifted along the closing direction away from the wall of the
    container it lies in (:func:`~cortex_sdk.sim.expert.wall_safe_offset`: up to half the opening's margin).
    An object 2 cm from the tote's wall left no unshifted grasp whose fingers cleared the wall; nudged
    and still against it, the best grasp anyway put a finger on the wall's top (seed 1005: ``left | tote``
    545 N on descend)."""
    p = position(scene, slot)
    box = next((b for b in scene.layout.containers if b.contains(p, margin=-0.02)), None)
    if box is None:
        return into_workspace(scene, p[:2].copy(), yaw, p[:2], width)
    # At most GRASP_SHIFT_MAX: shifted by the full 1.25 cm the near pad landed on a paper box's edge (seed 1005,
    # ``left | object_06`` 237 N).
    shift = float(np.clip(wall_safe_offset(box, p[:2], yaw, width), -GRASP_SHIFT_MAX, GRASP_SHIFT_MAX))
    return into_workspace(scene, p[:2] + shift * closing_direction(yaw), yaw, p[:2], width)


def centring_max(scene, width: float) -> float:
    """Furthest (m) a centring grasp's centre lies from the object's along the closing direction: the jaws open
    fully and the far pad still clears the object's far side by :data:`CENTRING_MARGIN`."""
    gripper = scene.embodiment.arms[0].gripper
    if gripper is None:
        return 0.0
    return max(0.0, (gripper.stroke - width) / 2 - CENTRING_MARGIN)


def centring(scene, slot: int, yaw: float, xy) -> bool:
    """Whether the grasp centre ``xy`` lies further from the object's centre along the closing direction than
    a wall shift does (:data:`GRASP_SHIFT_MAX`): a centring grasp (:func:`into_workspace`), made with the jaws
    fully open."""
    off = (np.asarray(xy, dtype=float) - position(scene, slot)[:2]) @ closing_direction(yaw)
    return abs(float(off)) > GRASP_SHIFT_MAX + 1e-4


def opening_width(scene, slot: int, yaw: float, width: float, xy) -> float:
    """The width the jaws open around at grasp centre ``xy`` (as :func:`pregrasp_command` opens them, by
    :data:`PREGRASP_MARGIN`): the object's ``width``, or for a centring grasp the full stroke less that margin."""
    gripper = scene.embodiment.arms[0].gripper
    if gripper is None or not centring(scene, slot, yaw, xy):
        return width
    return gripper.stroke - PREGRASP_MARGIN


def into_workspace(scene, xy: np.ndarray, yaw: float, centre=None, width: float | None = None) -> np.ndarray:
    """A grasp centre outside the embodiment's workspace box (less :data:`GRASP_WORKSPACE_MARGIN`), moved into it
    along the fingers' width (across the closing direction) by at most :data:`OFF_CENTRE_MAX`; one that this
    does not bring inside stays (the IK then ends short of it: :func:`reachable_grasp` takes another yaw).

    The humanoid's box ends at x = 0.05 and 0.30 m while the tote's near and far rows lie at 0.055 and
    0.295 m, 1 cm jittered: the TCP held 1 to 1.2 cm short of a grasp at x = 0.31 until each move timed out
    (development seed 1000). The fingers, 1.1 cm wide each, still close on the object 6 mm off its centre
    (1.2 cm off, a tall box pivoted in the pads into the housing, seed 1003: a 27 mm overlap, a simulation
    fault); further out it is dragged in (:func:`drag_into_reach`). A grasp inside the box (every one on the
    UR arms) stays where it is.

    With the object's ``centre`` and ``width``, a grasp centre this does not bring inside moves along the
    closing direction instead (and by up to :data:`OFF_CENTRE_MAX` across it), as little as brings it inside,
    at most :func:`centring_max` from the object's centre: a centring grasp. The jaws open fully
    (:func:`opening_width`), the far pad lands beyond the object, and closing, it slides the object (about 1 N
    of friction) onto the grasp centre before the near pad touches. Dragged by their top, such objects did not
    move (development seed 1000: a box at x = 0.309 m, the fingers slid over its top), and a box at x = 0.31 to
    0.32 m or a wrapper at x = 0.01 to 0.04 m (put back there by the task after falling off the table, seeds
    1000, 1002, 1003) was left for the rest of the trial."""
    box = scene.embodiment.limits.workspace
    lo, hi = box.lower[:2] + GRASP_WORKSPACE_MARGIN, box.upper[:2] - GRASP_WORKSPACE_MARGIN
    xy = np.asarray(xy, dtype=float)
    if np.all((xy >= lo) & (xy <= hi)):
        return xy
    d = closing_direction(yaw)
    n = np.array([-d[1], d[0]])
    t_lo, t_hi = -OFF_CENTRE_MAX, OFF_CENTRE_MAX
    for i in range(2):
        if abs(n[i]) < 1e-9:
            if not lo[i] <= xy[i] <= hi[i]:
                t_lo, t_hi = 1.0, 0.0
            continue
        a, b = sorted(((lo[i] - xy[i]) / n[i], (hi[i] - xy[i]) / n[i]))
        t_lo, t_hi = max(t_lo, a), min(t_hi, b)
    if t_lo <= t_hi:
        return xy + float(np.clip(0.0, t_lo, t_hi)) * n
    if centre is None or width is None:
        return xy
    # The centring grasp: the least shift along the closing direction (then across it) that comes inside.
    c = np.asarray(centre, dtype=float)
    reach = centring_max(scene, width)
    if reach <= GRASP_SHIFT_MAX:
        return xy
    m = int(np.ceil(2 * reach / 5e-4)) + 1
    across = np.repeat(np.linspace(-OFF_CENTRE_MAX, OFF_CENTRE_MAX, 13), m)  # every shift across ...
    along = np.tile(np.linspace(-reach, reach, m), 13)  # ... with every shift along
    q = c + along[:, None] * d + ((xy - c) @ n + across)[:, None] * n
    inside = np.flatnonzero(np.all((q >= lo) & (q <= hi), axis=1))
    if not len(inside):
        return xy
    # The least shift along, then across; among equals the first (lexsort is stable).
    return q[inside[np.lexsort((np.abs(across[inside]), np.abs(along[inside])))[0]]]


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
    candidates = []  # (direction, start xy, TCP z, TCP travel, predicted object shift, object's reach along it)
    if c.shape == "cylinder" and abs(R[2, 2]) < 0.7:
        axis = R[:2, 2] / max(np.linalg.norm(R[:2, 2]), 1e-9)
        across = np.array([-axis[1], axis[0]])
        for u in (across, -across):
            candidates.append((u, p[:2] - 0.012 * u, press_z, 0.07, 0.035, c.size[0]))
        low = support + tip + 0.016
        for u in (axis, -axis):
            back = c.size[1] + 0.03
            for shift in (0.05, 0.1, 0.15, 0.2):
                candidates.append((u, p[:2] - back * u, low, back - 0.016 + shift, shift, c.size[1]))
    else:
        for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            u = np.array([np.cos(ang), np.sin(ang)])
            candidates.append((u, p[:2].copy(), press_z, 0.05, 0.035, footprint(scene, slot)))
    box = next((b for b in scene.layout.containers if b.contains(p, margin=-0.02)), None)
    ws = scene.embodiment.limits.workspace
    best = None
    for u, start, z, travel, shift, ext in candidates:
        # The pushed object must not be driven into a wall: its leading end stays PUSH_WALL_GAP inside
        # (seed 1007: a lying bottle pushed along its axis into the tote's wall, ``right | object_00`` 187 N).
        if box is not None and np.any(np.abs(p[:2] + (shift + ext) * u - box.center[:2])
                                      > box.inner_half - PUSH_WALL_GAP):
            continue
        yaw = float(np.arctan2(u[1], u[0]))  # closing across the push: the wide side of the closed fingers leads
        end = start + travel * u
        # The pusher must get there: a push outside the workspace box is never arrived at (the humanoid's bins
        # reach past its box: development seed 1001, a push at y = 0.405 ended 5.5 cm short, a deadlock).
        if not all(np.all((q >= ws.lower[:2] + GRASP_WORKSPACE_MARGIN) & (q <= ws.upper[:2] - GRASP_WORKSPACE_MARGIN))
                   for q in (start, end)):
            continue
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
    # Every 3 mm of it, across its whole thickness too: sampled at its outer face and at 0.4 and 0.7 of its
    # reach, a finger straddling the tote's 1 cm wall passed with 1.6 mm to spare (seed 1011: ``left | tote``
    # 575-652 N on descend, 88 stops).
    fingers = [np.asarray(xy) + a * f * reach * d + b * FINGER_HALF_WIDTH * n
               for a in (1, -1) for b in (1, -1) for f in np.linspace(0.4, 1.0, 13)]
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


PLACE_TURNS = (0.0, np.pi / 4, -np.pi / 4, np.pi / 2)
"""Turns (rad) of the tool between the grasp and the release the expert considers: the fingers of a release
closing diagonally fit between neighbours that a release closing along a wall's normal would land on."""
PACK_GAP = 0.005
"""A floor spot counts as free when the item and the open fingers beside it clear every footprint in the bin
by this much (m); among free spots the one hugging the walls (a corner first) wins, so the floor packs."""
PACK_LATTICE = 15
"""Candidate release spots per axis over the bin floor."""
REACH_TOL = 0.008
"""A pose counts as reachable when the IK, iterated towards it for a move's time, brings the TCP this close (m)."""
REACH_TRIES = 24
"""Release options checked for reach, best first, before the closest one is taken."""
MAX_DRAGS = 2
"""Drags into the workspace box per object."""
DRAG_INSIDE = 0.02
"""A drag into the workspace box brings the object's centre this far (m) inside it."""
MAX_RELOCATIONS = 2
"""Times an object is moved to the middle of the tote for the other arm."""
RELOCATE_HALF_Y = 0.06
"""Half width (m) across the arms of the middle of the tote where an object is put down for the other arm."""
REACH_TICKS = 120
"""Control ticks (4 s, a move's time limit) the IK is iterated towards each pose of a reach check."""


def place_point(scene, target_bin, slot: int, width: float, yaw: float, tip: float, rng,
                held_above_centre: float = 0.0) -> np.ndarray:
    """TCP release point for a release with the grasp's ``yaw`` (:func:`release_pose` with no turn)."""
    return release_pose(scene, target_bin, slot, width, yaw, tip, rng, held_above_centre, turns=(0.0,))[0]


def release_pose(scene, target_bin, slot: int, width: float, yaw: float, tip: float, rng,
                 held_above_centre: float = 0.0, turns=PLACE_TURNS, reach=None, container=None
                 ) -> tuple[np.ndarray, float]:
    """(TCP release point, release yaw) on the bin floor where the item lands clear of what already lies there.

    Candidate spots form a lattice over the bin floor for each release yaw (the grasp's ``yaw`` turned by
    each of ``turns``), kept away from the walls by what opens there: along the fingers' closing direction
    the fingers opening around an item ``width`` wide, across it the item's own footprint; spots outside the
    embodiment's workspace box (less :data:`WORKSPACE_MARGIN`) are dropped while any is left. A spot where
    the item goes down to the floor beats any raised one. Among floor spots whose gap (the item and the
    fingers beside it to the footprints already in the bin) is at least :data:`PACK_GAP`, the one nearest
    the walls wins (a corner, then along a wall next to what stands there: the floor packs; the widest-gap
    spot spread the first items over the floor and left room for about five, while a trial brings up to
    eight items); with none, the widest gap. The release is 1 cm above the floor, or above whatever lies
    under the item's footprint if no spot is free.
    The finger tips stay above whatever lies under the fingers, the housing above whatever lies under
    it (a standing neighbour is taller than the fingers are long). ``held_above_centre`` is how far the TCP
    holds above the item's centre (a grasp raised for the finger tips or the housing): the TCP goes that
    much higher, or the item is driven into the floor.

    ``reach``: ``reach(point, yaw) -> (error, yaw)``, how close (m) the arm gets to a release and the yaw it
    gets there with (the given one or its half turn: the jaws are symmetric). With it, the options are tried
    best first (at most :data:`REACH_TRIES`) and the first the arm reaches within :data:`REACH_TOL` wins, else
    the one it comes closest to: the humanoid's bins reach past its workspace box, and a release yaw that
    winds its wrist the wrong way ends 3 to 20 cm short (the arm strained there until the move timed out).
    ``container``: what the neighbours counted lie in, when ``target_bin`` is only a part of it (a region of
    the tote an object is moved to for the other arm).
    """
    own = footprint(scene, slot)
    holder = target_bin if container is None else container  # what the neighbours lie in
    inside = [s for s in scene.task_state["active"] if s != slot and holder.contains(position(scene, s))]
    pos = [position(scene, s) for s in inside]
    radii = [footprint(scene, s) for s in inside]
    floor = float(target_bin.center[2])
    held = scene.object_names.index(SLOTS[slot])
    lowest = max(floor + RELEASE_HEIGHT + half_height(scene, slot) + held_above_centre, floor + tip + 0.004)
    box = scene.embodiment.limits.workspace
    half_span = (width + RELEASE_MARGIN) / 2 + FINGER_HALF_THICKNESS

    def gap(xy, finger_offset):
        """Room between the item (and the fingers beside it) and the footprints already in the bin."""
        item = min((float(np.linalg.norm(q[:2] - xy)) - r - own for q, r in zip(pos, radii)), default=1.0)
        fingers = min((float(np.linalg.norm(q[:2] - (xy + sign * finger_offset))) - r - FINGER_HALF_WIDTH
                       for q, r in zip(pos, radii) for sign in (1.0, -1.0)), default=1.0)
        return min(item, fingers)

    def release_z(xy, finger_offset) -> float:
        pile = [q[2] + half_height(scene, s) for s, q, r in zip(inside, pos, radii)
                if np.linalg.norm(q[:2] - xy) < r + own - 0.01]  # footprints are circumscribed circles
        bottom = max([floor, *pile]) + RELEASE_HEIGHT
        # The fingers beside the item reach as low as its bottom and the housing lies lower than a standing
        # neighbour's top: both must clear what lies under them, or the arm presses a neighbour into the
        # floor (300 N measured) while lowering.
        under_fingers = max(pile_top(scene, xy + sign * finger_offset, FINGER_HALF_WIDTH + 0.004, floor,
                                     exclude=(held,)) for sign in (1.0, -1.0))
        angle = float(np.arctan2(finger_offset[1], finger_offset[0]))
        under_housing = pile_top(scene, xy, 0.0, floor, exclude=(held,),
                                 box=(HOUSING_HALF[0], HOUSING_HALF[1], angle))
        return max(bottom + half_height(scene, slot) + held_above_centre, floor + tip + 0.004,
                   under_fingers + tip + 0.004, under_housing - HOUSING_BOTTOM + HOUSING_CLEARANCE)

    options = []  # (rank, score, xy, z, yaw)
    packed = False  # a packed floor spot is known
    for k, turn in enumerate(turns):
        place_yaw = yaw + turn
        d = closing_direction(place_yaw)
        finger_reach = np.abs(d) * ((width + RELEASE_MARGIN) / 2 + FINGER_HALF_THICKNESS * 2 + 0.006) \
            + np.abs(d[::-1]) * (FINGER_HALF_WIDTH + 0.006)  # an open finger's corner, along each axis
        across = own + 0.006
        margin = np.maximum(finger_reach, across)
        span = np.maximum(target_bin.inner_half - margin, 0.0)
        g = np.linspace(-1, 1, PACK_LATTICE)
        gx, gy = np.meshgrid(g, g)
        spots = target_bin.center[:2] + np.stack([gx.ravel(), gy.ravel()], axis=1) * span
        spots = spots + rng.uniform(-0.002, 0.002, spots.shape)
        # Only spots the TCP can reach: the IK keeps it inside the workspace box, and a release point
        # beyond it is never arrived at (the humanoid's bins reach 8 cm past its box: the arm strained
        # at the limit until the oscillation detector fired). A bin wholly inside the box keeps every spot.
        reachable = np.all((spots >= box.lower[:2] + WORKSPACE_MARGIN) & (spots <= box.upper[:2] - WORKSPACE_MARGIN),
                           axis=1)
        if np.any(reachable):
            spots = spots[reachable]
        finger_offset = half_span * d
        for xy in spots:
            gp = gap(xy, finger_offset)
            if gp < PACK_GAP and packed:
                continue  # a packed floor spot is already known: skip the costlier height checks
            z = release_z(xy, finger_offset)
            on_floor = z <= lowest + 1e-6
            wall = np.sort(target_bin.inner_half - np.abs(xy - target_bin.center[:2]))
            if on_floor and gp >= PACK_GAP:
                # Nearest a wall, then nearest the corner along it; the grasp's own yaw breaks ties.
                option = (2, -float(wall[0]) - 0.3 * float(wall[1]) - 0.002 * k, xy, z, place_yaw)
            elif on_floor:
                option = (1, gp, xy, z, place_yaw)
            else:
                # On what already lies there: a flat support under the item's footprint (a can's or a box's top,
                # not the edge between two), low, and away from the walls (an item released on the edge of a
                # pile tipped onto the bin's rim, seed 1002, or leaned out over it, seeds 1004 and 1012).
                ring = [pile_top(scene, xy + 0.7 * own * np.array([np.cos(a), np.sin(a)]), 0.0, floor,
                                 exclude=(held,)) for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
                flat = max(ring) - min(ring)
                option = (0, -flat - 0.3 * (z - lowest) + 0.3 * float(wall[0]), xy, z, place_yaw)
            packed = packed or option[0] == 2
            if reach is not None:
                options.append(option)
            elif not options or option[:2] > options[0][:2]:
                options = [option]
    if reach is None:
        _, _, xy, z, place_yaw = options[0]
        return np.array([*xy, z]), float(place_yaw)
    options.sort(key=lambda o: o[:2], reverse=True)
    best = None
    for _, _, xy, z, place_yaw in options[:REACH_TRIES]:
        point = np.array([*xy, z])
        error, reach_yaw = reach(point, float(place_yaw))
        if best is None or error < best[0]:
            best = (error, point, float(reach_yaw))
        if error <= REACH_TOL:
            break
    return best[1], best[2]


def ik_chain(scene, arm: int, poses, idle=None, q=None, ticks: int = REACH_TICKS):
    """(position errors, configuration): the embodiment's IK (with its joint, workspace and clearance limits)
    iterated from ``q`` (default: the measured joints) towards each of ``poses`` (``(point, rotation)``) in turn
    for ``ticks`` control ticks, arm ``arm`` driven, the others held at ``idle`` (their entries; None: where they
    are). Without an IK mapper, every error is 0."""
    mapper = getattr(scene, "mapper", None)
    if mapper is None or not hasattr(mapper, "solve_pose"):
        return [0.0] * len(poses), q
    q = scene.joint_positions.copy() if q is None else np.asarray(q, dtype=float)
    targets = np.array(mapper.ee_poses(q), dtype=float)
    for j, p in enumerate(idle or ()):
        if j != arm and p is not None:
            targets[j][:3, 3] = p
    errors = []
    for point, R in poses:
        targets[arm][:3, 3] = point
        if R is not None:
            targets[arm][:3, :3] = R
        q, _ = mapper.solve_pose(q, targets, ticks)
        errors.append(float(np.linalg.norm(mapper.ee_poses(q)[arm][:3, 3] - np.asarray(point))))
    return errors, q


def half_turn(yaw: float) -> float:
    """The same top-down grasp turned half round (the jaws are symmetric), within [-pi, pi)."""
    return float((yaw + 2 * np.pi) % (2 * np.pi) - np.pi)


def half_height(scene, slot: int) -> float:
    """Half height of an object as it lies now (a lying cylinder: its radius)."""
    c = category(slot)
    R = scene.data.body(SLOTS[slot]).xmat.reshape(3, 3)
    if c.shape == "cylinder":
        # Its end disc's rim at a tilt (a can leaning on a pile reaches higher than its half length or
        # radius: the housing came down on one's rim, seed 1004: ``right | object_09`` 200 N on close).
        a = abs(R[2, 2])
        return float(a * c.size[1] + c.size[0] * np.sqrt(max(1.0 - a * a, 0.0)))
    return float(np.abs(R[2, :]) @ np.asarray(c.size))


def expert(scene, rng, failure=None):
    n_arms = len(scene.embodiment.arms)
    layout, table = scene.layout, scene.layout.table
    injected = {"done": False}
    nudges = collections.Counter()
    rests = collections.Counter()
    stops = collections.Counter()
    current = {"slot": None, "seen": 0, "yaw": None}
    moves_for = collections.Counter()  # per object, how often it was moved for another arm
    drags = collections.Counter()  # per object, how often it was dragged into the workspace box
    unreachable = {}  # (slot, arm, where it lies to 5 mm) -> the closest grasp that arm has of it, out of reach

    def reach_of(c, arm: int):
        """:func:`reachable_grasp` of candidate ``c`` by ``arm``; an object found out of an arm's reach is not
        checked again while it lies where it was (each check of one runs the IK for seconds)."""
        key = (c[0], arm, tuple(np.round(position(scene, c[0]) / 0.005).astype(int)))
        if key in unreachable:
            return unreachable[key]
        r = reachable_grasp(scene, arm, c[0], c[1], c[2], c[3], failed[c[0]])
        if r[3] > REACH_TOL:
            unreachable[key] = r
        return r

    def bin_arm(slot: int) -> int:
        """The arm nearest the object's bin at home: the one that carries it there (nearest as the arms stand
        now, the humanoid's arm that had moved an object to the middle of the tote was sent for it again)."""
        ee = scene.home_ee_poses()[:, :3, 3]
        return int(np.argmin(np.linalg.norm(ee[:, :2] - layout.bin_for(category(slot).trash).center[:2], axis=1)))

    failed = collections.defaultdict(list)  # per object, the grasp yaws an intervention stopped

    def push_moves(slot: int, start, end, push_yaw: float, wrist_safe: bool):
        """The nearest arm pushes ``slot`` from ``start`` to ``end``; then up to :data:`SETTLE_CHECKS` holds while it
        comes to rest (a rolled cylinder keeps rolling: its grasp is planned where it rests, or a finger descends
        onto it, 300 N on its side, measured, where it was when the push ended)."""
        ee = scene.ee_poses()[:, :3, 3]
        arm = int(np.argmin(np.linalg.norm(ee[:, :2] - start[:2], axis=1)))
        if wrist_safe:
            push_yaw = wrist_safe_yaw(scene, arm, push_yaw, [start, end])
        push_yaw = reachable_push_yaw(scene, arm, start, end, push_yaw)
        yield from park_turns(scene, nudge_moves(arm, n_arms, start, end, push_yaw, CLEARANCE_Z + table.top_z,
                                                 park=reachable_park(scene, arm), scene=scene), arm)
        for _ in range(SETTLE_CHECKS):
            if scene.at_rest(SLOTS[slot], speed=0.01):
                break
            yield Move([None] * n_arms, [None] * n_arms, [0.0] * n_arms, dwell_s=0.2, label="settle")

    def plan():
        # The plan restarts after every intervention: one that stopped a pick or a nudge counts against its object.
        if len(scene.interventions) > current["seen"] and current["slot"] is not None:
            stops[current["slot"]] += 1
            if current["yaw"] is not None:
                failed[current["slot"]].append(current["yaw"])
        current["seen"], current["slot"], current["yaw"] = len(scene.interventions), None, None
        while True:
            # An object placed on what already lies in its bin (the strict check has no height limit) stands
            # higher than delivered() looks: picked out of the pile again, it was squeezed against the pile
            # (seed 1004: a can re-picked twice, then off the table).
            left = [s for s in undelivered(scene) if not is_sorted(scene, s)]
            if not left:
                # Released in its bin but not placed: still settling, or come to rest over a wall (on the rim,
                # leaning out). The plan waits for it to settle, then picks it again (seed 1002: a box at rest on
                # the item bin's rim; the plan had ended and the arms stood still to the time limit).
                unsorted = [s for s in scene.task_state["active"] if not is_sorted(scene, s)]
                if not unsorted:
                    return
                resting = [s for s in unsorted if not scene.held(SLOTS[s]) and scene.at_rest(SLOTS[s], speed=0.01)]
                rested = collections.Counter({s: rests[s] + 1 for s in resting})
                rests.clear()
                rests.update(rested)
                left = [s for s in resting if rests[s] >= STRAY_REST_CHECKS]
                if not left:
                    yield Move([None] * n_arms, [None] * n_arms, [0.0] * n_arms, dwell_s=0.2, label="settle")
                    continue
            candidates = [best_grasp(scene, s, failed[s]) for s in left]
            # Among the grasps with room to spare, the tallest object first, else the one with the most room
            # around its fingers: a bin holds about six objects on its floor and a trial brings up to eight
            # items; the tall ones stand on the floor, the short ones (stable on a flat top) go on top last. A
            # bottle released on a pile toppled out of the bin and off the table (seed 1006).
            # An object whose pick or nudge was stopped by an intervention waits behind the others, and one with
            # no wall- and neighbour-free grasp behind those that have one: removing a neighbour often frees it
            # (seed 1011: a cup 1.6 cm from the tote's wall, a wrapper beside it; the taller cup was chosen, its
            # grasp put a finger on the wall, 87 stops, while the wrapper had a free grasp).
            # Among those with none, the flattest first: its nudge drags a low object, not a tall one that tips
            # under the pressing fingers (the cup's push stopped at 168 N; the wrapper's moved it free).
            ranked = sorted(
                candidates, key=lambda c: (-stops[c[0]], c[3] >= ROOMY, c[3] >= 0,
                                           (1 if c[3] >= 0 else -1) * round(2 * half_height(scene, c[0]), 2), c[3]),
                reverse=True)  # stable: the first of equals leads, as max() took it
            slot, yaw, width, clearance = ranked[0]
            # The arm of the object's bin must reach its grasp: the first object in that order whose grasp
            # (some grasp yaw, or its half turn) it reaches goes first. With none, another arm moves one of
            # them to the middle of the tote, where the bin's arm reaches it (:func:`relocation_region`); an
            # object no arm reaches is dragged into the workspace box, else left where it lies.
            # The humanoid's arms reach 8 to 20 cm short of the tote's far side and of its near corners
            # (development seed 1000: the right arm sent to an item at (0.045, 0.13) stalled 14 cm short
            # until the deadlock detector fired); the UR arms reach every grasp in the tote.
            relocating = None
            if failure is None:
                unreached = []
                for c in ranked:
                    r = reach_of(c, bin_arm(c[0]))
                    if r[3] <= REACH_TOL:
                        slot, yaw, width, clearance = c[0], r[0], r[1], r[2]
                        break
                    unreached.append(c)
                else:
                    for c in unreached:
                        if moves_for[c[0]] >= MAX_RELOCATIONS:
                            continue
                        for other in range(n_arms):
                            if other == bin_arm(c[0]):
                                continue
                            r = reach_of(c, other)
                            if r[3] <= REACH_TOL:
                                relocating = (other, bin_arm(c[0]))
                                slot, yaw, width, clearance = c[0], r[0], r[1], r[2]
                                break
                        if relocating is not None:
                            break
                    else:
                        # Out of every arm's reach (the workspace box ends short of it): dragged by its top into it.
                        drag = next(((c[0], d) for c in unreached if drags[c[0]] < MAX_DRAGS
                                     for d in [drag_into_reach(scene, c[0])] if d is not None), None)
                        if drag is not None:
                            slot, (start, end, push_yaw) = drag
                            drags[slot] += 1
                            current["slot"], current["yaw"] = slot, None
                            yield from push_moves(slot, start, end, push_yaw, wrist_safe=False)
                            continue
                        # Nothing left that an arm reaches: wait and look again, rather than strain at a grasp
                        # the arm ends centimetres short of (development seed 1003: an object the task put back at
                        # x = 0.015 m, 3.5 cm outside the humanoid's box, was tried 12 times, each ending in a
                        # protective stop on it).
                        unreachable.clear()
                        yield Move([None] * n_arms, [None] * n_arms, [0.0] * n_arms, dwell_s=1.0,
                                   label="wait: out of reach")
                        continue
            current["slot"], current["yaw"] = slot, None
            # Each stopped attempt earns the object another nudge (up to three more): the grasp that was
            # stopped comes after every other, and a nudge may free it (seed 1005: a grasp with a finger
            # on the tote's wall repeated 100 times).
            if clearance < 0 and nudges[slot] < MAX_NUDGES + min(stops[slot], 3) and failure is None \
                    and relocating is None:
                push = nudge(scene, slot, clearance)
                if push is not None:
                    nudges[slot] += 1
                    start, end, push_yaw = push
                    yield from push_moves(slot, start, end, push_yaw, wrist_safe=True)
                    continue
            current["yaw"] = yaw
            cat = category(slot)
            target_bin, holder, then_arm = layout.bin_for(cat.trash), None, None
            arm = bin_arm(slot)
            if relocating is not None:
                arm, then_arm = relocating
                target_bin, holder = relocation_region(layout.tote), layout.tote
                moves_for[slot] += 1
            gripper = scene.embodiment.arms[arm].gripper
            tip = gripper.tip_depth if gripper else 0.0
            p = position(scene, slot)
            support = support_z(scene, slot)
            grasp = p.copy()
            grasp[:2] = grasp_centre(scene, slot, yaw, width)
            grasp[2] = grasp_z(scene, slot, support, tip, yaw)
            perturb = None
            if failure is not None and not injected["done"]:
                injected["done"] = True
                perturb = pick_place_perturbation(failure, rng, layout.bin_for(not cat.trash).center + [0, 0, 0.08])
            opening = opening_width(scene, slot, yaw, width, grasp[:2])
            pre = pregrasp_command(opening, gripper.stroke) if gripper else 0.0
            place, place_yaw = release_pose(scene, target_bin, slot, width, yaw, tip, rng,
                                            held_above_centre=grasp[2] - p[2], container=holder)
            let_go = pregrasp_command(width, gripper.stroke, RELEASE_MARGIN) if gripper else 0.0
            # The jaws are symmetric: the yaw (or its half turn) that keeps the last wrist joint inside its
            # range (seed 1006: ``left_wrist_3_joint`` at 2 pi, the arm stalled short of the trash bin until
            # the deadlock detector stopped it).
            turn = place_yaw - yaw
            yaw = wrist_safe_yaw(scene, arm, yaw, [grasp, place])
            # The release's turn from the grasp (the jaws are symmetric: at most a quarter turn), its yaw kept
            # inside the wrist's range too.
            place_yaw = wrist_safe_yaw(scene, arm, yaw + wrap_angle(turn, np.pi), [place])
            if failure is None:
                yaw, place, place_yaw = reachable_pick(scene, arm, slot, target_bin, grasp, yaw, place, place_yaw,
                                                       width, tip, rng, grasp[2] - p[2], holder, then_arm)
            # How far the object reaches below the TCP as planned (its centre under the grasp point, as it lies).
            planned_below = float(grasp[2] - p[2] + half_height(scene, slot))
            hold = hold_command(width, gripper.stroke, gripper.max_force, SQUEEZE_N) if gripper else 1.0
            released_at = None
            for move in park_turns(scene, pick_place_moves(arm, n_arms, grasp, yaw, place,
                                                           CLEARANCE_Z + table.top_z, perturb, pregrasp=pre,
                                                           release=let_go, grip=hold, place_yaw=place_yaw,
                                                           park=reachable_park(scene, arm)), arm):
                if move.label == "descend":
                    # A lying cylinder on the flat floor rolls on until a wall turns it back (the contacts have no
                    # rolling friction): a finger landed on one where it had rolled to (seed 1007: ``right |
                    # object_00`` 256 N on descend), and one replanned for each time it had moved rolled for a
                    # minute. Aim where it will be when the fingers get there, most of the way down, then again.
                    shift = grasp[:2] - p[:2]  # the grasp centre off the object's (grasp_centre)
                    aim = intercept(scene, slot, yaw, opening, float(grasp[2]), p[:2],
                                    (CLEARANCE_Z + table.top_z - grasp[2]) / 0.15 + 0.3, shift)
                    if aim is None:
                        break  # it moved otherwise since the grasp was planned: plan afresh
                    part = dataclasses.replace(move, positions=list(move.positions), tolerance=0.01,
                                               label="descend")
                    part.positions[arm] = np.array([*(aim + shift), grasp[2] + DESCEND_LOOK])
                    yield part
                    aim = intercept(scene, slot, yaw, opening, float(grasp[2]), aim, DESCEND_LOOK / 0.15 + 0.3,
                                    shift)
                    if aim is None:
                        break
                    grasp[:2] = aim + shift
                    move.positions[arm] = grasp.copy()
                if move.label in ("close", "lift"):
                    move.positions[arm][:2] = grasp[:2]
                if move.label == "lower" and perturb is None:
                    released_at = yield from lower_moves(scene, arm, move, slot, float(target_bin.center[2]),
                                                          planned_below)
                    continue
                if move.label == "release" and released_at is not None:
                    move.positions[arm] = released_at
                yield move

    return ReplanningExpert(plan, scene, n_arms=n_arms, control_dt=scene.config.control_dt, max_moves_s=4.0)


def relocation_region(tote):
    """The middle of the tote, between the arms' sides: where an object is put down for the other arm."""
    half = np.array([tote.inner_half[0], min(tote.inner_half[1], RELOCATE_HALF_Y)])
    return dataclasses.replace(tote, inner_half=half)


def reachable_park(scene, arm: int) -> list[np.ndarray | None]:
    """:func:`~cortex_sdk.sim.expert.park_positions` for arm ``arm``'s pick."""
    return park_positions(scene.home_ee_poses()[:, :3, 3], arm, scene.embodiment.limits.workspace)


def park_turns(scene, moves, arm: int):
    """``moves`` with each idle arm's tool turned to its home rotation on the way to its park where the IK
    (:func:`ik_chain`, the tool as it is turned now) ends more than :data:`REACH_TOL` short of that park: a move
    waits for every arm with a goal, and the humanoid's idle arm, turned as it released over its bin, ended 2 to
    4 cm short of its park every pick (4 s each until the move timed out; development seed 1004). A UR arm
    reaches its park as it is turned, and keeps its turn."""
    park = reachable_park(scene, arm)
    home = scene.home_ee_poses()
    turn = [None] * len(park)
    for j, p in enumerate(park):
        if j != arm and p is not None and max(ik_chain(scene, j, [(p, None)])[0]) > REACH_TOL:
            turn[j] = home[j][:3, :3].copy()
    for move in moves:
        for j, R in enumerate(turn):
            if R is not None and move.positions[j] is not None and move.rotations[j] is None:
                move.rotations[j] = R
        yield move


def reachable_push_yaw(scene, arm: int, start, end, yaw: float) -> float:
    """``yaw`` or its half turn (the closed fingers are symmetric): the first with which the IK
    (:func:`ik_chain`) takes the arm above the push's start, down to it and along to its end within
    :data:`REACH_TOL`, else the one it gets closer with. A UR arm reaches its push at ``yaw``, which stays;
    the humanoid's left arm, sent to a push in its bin with its tool turned past its wrist's range, stalled
    19 cm short (development seed 1003) and its wrist met its head."""
    park = park_positions(scene.home_ee_poses()[:, :3, 3], arm, scene.embodiment.limits.workspace)
    above = np.array([start[0], start[1], CLEARANCE_Z + scene.layout.table.top_z])
    best = None
    for candidate in (yaw, half_turn(yaw)):
        R = top_down_rotation(candidate)
        e, _ = ik_chain(scene, arm, [(above, R), (np.asarray(start, float), R), (np.asarray(end, float), R)], park)
        if best is None or max(e) < best[0] - 1e-3:
            best = (max(e), candidate)
        if max(e) <= REACH_TOL:
            break
    return best[1]


def drag_into_reach(scene, slot: int):
    """(start, end, yaw) TCP points of a drag by the object's top (:func:`nudge_moves`) that brings its
    centre :data:`DRAG_INSIDE` inside the workspace box, or None: when it lies inside, or the box ends too far
    short of it for the closed fingers to press on its top.

    On the humanoid an object knocked against the tote's near wall lay at x = 0.038 m, 1.2 cm short of the
    box (development seed 1002): both arms' grasps ended short of it until the deadlock detector fired."""
    box = scene.embodiment.limits.workspace
    lo, hi = box.lower[:2] + GRASP_WORKSPACE_MARGIN, box.upper[:2] - GRASP_WORKSPACE_MARGIN
    p = position(scene, slot)
    start = np.clip(p[:2], lo, hi)
    if np.linalg.norm(start - p[:2]) < 1e-6:
        return None
    goal = np.clip(p[:2], lo + DRAG_INSIDE, hi - DRAG_INSIDE)
    u = (goal - p[:2]) / np.linalg.norm(goal - p[:2])
    # The closed fingers reach FINGER_HALF_WIDTH either way along the drag from the TCP: at least 6 mm of
    # them must lie over the object's top (its world bounding box along the drag).
    held = scene.object_names.index(SLOTS[slot])
    geoms = np.flatnonzero(scene.index.object_of_geom == held)
    half = geom_world_half_extents(scene.model, scene.data, geoms).max(axis=0)
    if np.linalg.norm(start - p[:2]) > abs(u[0]) * half[0] + abs(u[1]) * half[1] + FINGER_HALF_WIDTH - 0.006:
        return None
    z = p[2] + half_height(scene, slot) - NUDGE_PRESS + tip_depth(scene)
    # A lying cylinder rolls (its centre moves half the fingers' way), anything else slides with them.
    c = category(slot)
    rolls = c.shape == "cylinder" and abs(scene.data.body(SLOTS[slot]).xmat.reshape(3, 3)[2, 2]) < 0.7
    travel = min((2.0 if rolls else 1.0) * float(np.linalg.norm(goal - p[:2])) + 0.005, 0.06)
    end = start + travel * u
    return np.array([*start, z]), np.array([*end, z]), float(np.arctan2(u[1], u[0]))


def reachable_grasp(scene, arm: int, slot: int, yaw: float, width: float, clearance: float, avoid=()):
    """(yaw, width, clearance, error): the grasp the arm reaches (:func:`ik_chain`: above the object, then
    down to the grasp, the idle arms at their park), the given one first, then its half turn, then the
    object's other grasps as good or free (:func:`grasp_scores`), best first; with none within
    :data:`REACH_TOL`, the one the arm gets closest to, with its error (m)."""
    tip, support = tip_depth(scene), support_z(scene, slot)
    park = park_positions(scene.home_ee_poses()[:, :3, 3], arm, scene.embodiment.limits.workspace)
    carry = CLEARANCE_Z + scene.layout.table.top_z
    tries = [(yaw, width, clearance)] + sorted(
        ((y, w, c) for y, w, c in grasp_scores(scene, slot, avoid)
         if c >= min(0.0, clearance) and abs(wrap_angle(y - yaw, np.pi)) > 1e-6),
        key=lambda t: -t[2])
    best = None
    for y, w, c in tries:
        for candidate in (y, half_turn(y)):
            g = np.array([*grasp_centre(scene, slot, candidate, w), grasp_z(scene, slot, support, tip, candidate)])
            e, _ = ik_chain(scene, arm, [(np.array([g[0], g[1], carry]), top_down_rotation(candidate)),
                                         (g, top_down_rotation(candidate))], park)
            if best is None or max(e) < best[3] - 1e-3:
                best = (candidate, w, c, max(e))
            if max(e) <= REACH_TOL:
                return best
    return best


def reachable_pick(scene, arm: int, slot: int, target_bin, grasp, yaw: float, place, place_yaw: float,
                   width: float, tip: float, rng, held_above_centre: float, container=None, then_arm=None):
    """(grasp yaw, release point, release yaw) the arm reaches: the plan as made when the IK (:func:`ik_chain`,
    the idle arms at their park) takes the arm through it, above the grasp, down, up, above the release and
    down, within :data:`REACH_TOL`; else the grasp yaw or its half turn, whichever the arm gets closer to the
    grasp with, and the best release :func:`release_pose` finds that the arm reaches from there.

    On the humanoid (development seed 1000) the wrist-safe yaw of a UR arm sent the left arm to the trash
    bin with its tool turned past its wrist's range: the arm ended 2 to 5 cm short of the carrying pose
    above the bin, and 10 to 20 cm short of a pose lower down, until the move timed out and the deadlock
    detector fired. The UR arms reach their plans as made, which then stay as they were.

    ``then_arm``: the arm that picks the object from its release (it is moved for that arm, into a region of
    ``container``); the release must be in that arm's reach too.
    """
    park = park_positions(scene.home_ee_poses()[:, :3, 3], arm, scene.embodiment.limits.workspace)
    carry = CLEARANCE_Z + scene.layout.table.top_z

    def up(point):
        return np.array([point[0], point[1], carry])

    R = top_down_rotation
    errors, _ = ik_chain(scene, arm, [(up(grasp), R(yaw)), (grasp, R(yaw)), (up(grasp), R(yaw)),
                                      (up(place), R(place_yaw)), (place, R(place_yaw))], park)
    if max(errors) <= REACH_TOL and then_arm is None:
        return yaw, place, place_yaw
    best = None
    for candidate in (yaw, half_turn(yaw)):
        e, q_lift = ik_chain(scene, arm, [(up(grasp), R(candidate)), (grasp, R(candidate)),
                                          (up(grasp), R(candidate))], park)
        if best is None or max(e) < best[0] - 1e-3:
            best = (max(e), candidate, q_lift)
    _, yaw, q_lift = best

    def reach(point, candidate_yaw):
        out = None
        for candidate in (candidate_yaw, half_turn(candidate_yaw)):
            e, _ = ik_chain(scene, arm, [(up(point), R(candidate)), (point, R(candidate))], park, q=q_lift)
            if out is None or max(e) < out[0]:
                out = (max(e), candidate)
            if max(e) <= REACH_TOL:
                break
        if then_arm is not None:  # and the arm it is moved for reaches it there, at either yaw
            then_park = park_positions(scene.home_ee_poses()[:, :3, 3], then_arm, scene.embodiment.limits.workspace)
            later = min(max(ik_chain(scene, then_arm, [(up(point), R(y)), (point, R(y))], then_park)[0])
                        for y in (candidate_yaw, half_turn(candidate_yaw)))
            out = (max(out[0], later), out[1])
        return out

    place, place_yaw = release_pose(scene, target_bin, slot, width, yaw, tip, rng, held_above_centre, reach=reach,
                                    container=container)
    return yaw, place, place_yaw


def intercept(scene, slot: int, yaw: float, width: float, z: float, planned_xy, t: float, shift=(0.0, 0.0)):
    """Where the object will be ``t`` seconds from now: where it is, moved on at its speed if it rolls along
    the closing direction (a lying cylinder), or None if it has moved otherwise more than half
    :data:`REPLAN_DRIFT` from ``planned_xy``, or the grasp there (its centre ``shift`` off the object's)
    would put a finger on a wall or a neighbour."""
    q = position(scene, slot)
    v = np.zeros(6)
    mujoco.mj_objectVelocity(scene.model, scene.data, mujoco.mjtObj.mjOBJ_BODY,
                             scene.model.body(SLOTS[slot]).id, v, 0)
    d = closing_direction(yaw)
    rolling = float(v[3:5] @ d) * d
    aim = q[:2] + rolling * min(t, 1.5)
    moved = aim - np.asarray(planned_xy, dtype=float)
    across = moved - (moved @ d) * d
    if np.linalg.norm(across) > REPLAN_DRIFT / 2 or abs(moved @ d) > 0.1:
        return None
    if np.linalg.norm(moved) > REPLAN_DRIFT / 2:
        near = neighbours(scene, slot, q)
        if grasp_clearance(scene.layout, aim + np.asarray(shift), yaw, width, z, near) < 0:
            return None
    return aim


def touches_support(scene, slot: int) -> bool:
    """Whether the slot's object touches anything but the robot (what it is being lowered onto)."""
    index = scene.index
    obj = scene.object_names.index(SLOTS[slot])
    d = scene.data
    for i in range(d.ncon):
        g1, g2 = d.contact[i].geom1, d.contact[i].geom2
        for a, b in ((g1, g2), (g2, g1)):
            if index.object_of_geom[a] == obj and not index.robot_geom[b]:
                return True
    return False


def lower_moves(scene, arm: int, lower: Move, slot: int, floor: float, planned_below: float):
    """The carried object down to its release: fast to :data:`LOWER_FAST_TO` above where it would touch
    down, then in :data:`LOWER_STEP` steps until it touches what lies under it. Returns the TCP point to
    release at.

    The release height is planned before the grasp, for the object held as planned; one that slipped or
    turned in the pads hangs lower and wider, and was pressed into the bin floor or onto a neighbour
    (seeds 1005, 1006: ``object_08 | item_bin`` 366 N, ``object_01 | item_bin`` 169 N on lower; seed
    1006: a cup hanging tilted lowered onto the cup beside its spot, ``left | object_12`` 162 N; seed 1002:
    the shoulder at its torque limit). So, above the bin, the held object's world bounding box is measured:
    the TCP goes as much higher than planned as the object reaches further below it than planned (never
    lower: the planned point keeps the fingers' and the housing's clearances), and comes down fast only
    while the object's bottom stays a centimetre above the highest surface under its box's footprint at the
    release point (:func:`pile_top`); below that, in steps, each after checking for a touch
    (:func:`touches_support`). The expert is asked for a chunk every 0.2 s: a step is what the arm travels
    in about that time, and the whole, from the grasp to the release, stays inside the deadlock
    detector's 7.5 s window for progress.
    """
    target = np.asarray(lower.positions[arm], dtype=float).copy()
    tcp = scene.ee_poses()[arm][:3, 3]
    if not scene.held(SLOTS[slot]):
        # Lost on the way (it slipped out over the bin or its rim): nothing to lower; the fingers open where they
        # are and the plan looks again. Measured as if held, the lost object's bottom lay 10 cm below the
        # planned one and the TCP was sent to z = 0.30 m, above the humanoid's workspace box (0.25): the arm
        # strained there until the move timed out, then the oscillation detector and three wrist-pitch
        # protective stops fired (development seed 1009).
        return tcp.copy()
    held = scene.object_names.index(SLOTS[slot])
    geoms = np.flatnonzero(scene.index.object_of_geom == held)
    half = geom_world_half_extents(scene.model, scene.data, geoms)
    centre = scene.data.geom_xpos[geoms]
    below = float(tcp[2] - np.min(centre[:, 2] - half[:, 2]))  # the object's bottom under the TCP
    lo, hi = np.min(centre[:, :2] - half[:, :2], axis=0), np.max(centre[:, :2] + half[:, :2], axis=0)
    foot = target[:2] + (lo + hi) / 2 - tcp[:2]
    ext = (hi - lo) / 2 + 0.005
    support = pile_top(scene, foot, 0.0, floor, exclude=(held,), box=(float(ext[0]), float(ext[1]), 0.0))
    # Slipped or turned in the pads: the object reaches further below the TCP than planned; the TCP stays
    # that much higher.
    target[2] += max(0.0, below - planned_below)
    near = target.copy()
    # Fast only while the object's bottom stays a centimetre above whatever lies under its footprint (the
    # footprint's box is wider than the circle the release spot was chosen by: below it, in steps).
    near[2] = max(target[2] + LOWER_FAST_TO, support + below + 0.01)
    # Never above the workspace box: the IK stops there and the move would wait its time limit.
    top = float(scene.embodiment.limits.workspace.upper[2]) - WORKSPACE_MARGIN
    target[2], near[2] = min(target[2], top), min(near[2], top)
    fast = dataclasses.replace(lower, positions=list(lower.positions), label="lower")
    fast.positions[arm] = near
    yield fast
    step = near.copy()
    while step[2] > target[2] + 1e-9:
        if touches_support(scene, slot):
            break
        step[2] = max(step[2] - LOWER_STEP, target[2])
        move = dataclasses.replace(lower, positions=list(lower.positions), speed=0.04, tolerance=0.004,
                                   label="lower onto the bin floor", timeout_s=STEP_TIMEOUT_S)
        move.positions[arm] = step.copy()
        yield move
    return scene.ee_poses()[arm][:3, 3].copy()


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


def arm_force(scene, arm: int) -> float:
    """Net contact force (N) of arm ``arm`` on everything but the robot, as its wrist sensor would read it."""
    index, m, d = scene.index, scene.model, scene.data
    total = np.zeros(3)
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        a1, a2 = index.arm_of_geom[c.geom1] == arm, index.arm_of_geom[c.geom2] == arm
        if a1 == a2 or index.robot_geom[c.geom2 if a1 else c.geom1]:
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        normal = c.frame[:3] * f6[0]  # the frame's first row is the normal, from geom1 to geom2
        total += normal if a1 else -normal
    return float(np.linalg.norm(total))


def nudge_moves(arm: int, n_arms: int, start: np.ndarray, end: np.ndarray, yaw: float, clearance_z: float,
                park: list[np.ndarray | None] | None = None, scene=None):
    """Moves for a push with the closed fingers: above ``start``, down to it, slowly along to ``end``, up.

    With ``scene``, the push goes in :data:`PUSH_STEP` steps and ends early once the arm's net contact
    force (:func:`arm_force`) passes :data:`PUSH_FORCE_LIMIT`: an object that tilts under the pressing
    fingers, or jams against a neighbour or a wall, is pressed harder at every millimetre (seeds 1005,
    1007: ``left | object_06`` 198 N, ``right | object_00`` 184 N on push).
    """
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
    if scene is None:
        yield move(start, 0.1, 0.005, "descend to push")
        yield move(end, 0.05, 0.01, "push")
    else:
        # Down to the press height in half-millimetre steps, stopping at the first touch: the servo turns each
        # millimetre of press into 60-80 N (2 mm on a paper box's top: 160 N, seed 1005).
        touch = start.copy()
        touch[2] += PUSH_TOUCH_ABOVE
        yield move(touch + [0, 0, 0.02], 0.1, 0.005, "descend to push")
        while touch[2] > start[2] + 1e-9 and arm_force(scene, arm) < PUSH_TOUCH_N \
                and scene.joint_load(arm) < PUSH_TOUCH_LOAD:
            touch[2] = max(touch[2] - PUSH_TOUCH_STEP, start[2])
            step = move(touch, 0.02, 0.003, "descend to push")
            step.dwell_s = 0.05  # arrived at once (within 3 mm): the reference moves on meanwhile
            step.timeout_s = STEP_TIMEOUT_S
            yield step
        offset = touch - start
        n = max(1, int(np.ceil(np.linalg.norm(end - start) / PUSH_STEP)))
        for t in np.linspace(0, 1, n + 1)[1:]:
            load = scene.joint_load(arm)
            if arm_force(scene, arm) > PUSH_FORCE_LIMIT or load > PUSH_STOP_LOAD:
                break
            if load > PUSH_EASE_LOAD:
                offset[2] += PUSH_TOUCH_STEP  # a joint near its torque limit: press less
            step = move(start + offset + t * (end - start), 0.03, 0.003, "push")
            step.timeout_s = STEP_TIMEOUT_S
            yield step
    here = scene.ee_poses()[arm][:3, 3] if scene is not None else end
    yield move(np.array([here[0], here[1], clearance_z]), 0.25, 0.015, "lift from push")
