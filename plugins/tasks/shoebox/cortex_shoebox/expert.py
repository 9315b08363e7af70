"""The scripted shoebox expert: open the lid with both arms, the paper to the left bin, the shoes to the right.

The right arm pinches the lid's tab and lifts the lid along the hinge circle
to :data:`LIFT_ANGLE` (the hinge's dry friction then holds it); the left arm
turns it on past vertical, its gripper moving rigidly with the lid about the
hinge (:func:`push_lid`). The right arm lifts the paper by its fold, the left
folds the hanging leaves together and stands the folded sheet in the left bin
(:func:`move_paper`); the right arm carries each shoe to the right bin. Every
move is planned so that no press reaches the protective stop (issue 18). The
plan is recomputed after every intervention
(:class:`~cortex_sdk.sim.expert.ReplanningExpert`); an injected failure is
applied once, at the step it belongs to.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import ConvexHull

from cortex_sdk.control.rotations import axis_angle_to_matrix, wrap_angle
from cortex_sdk.sim.expert import (
    Move,
    Perturbation,
    ReplanningExpert,
    geom_world_half_extents,
    hold_command,
    pick_place_moves,
    pile_top,
    pregrasp_command,
    top_down_rotation,
    wrist_safe_yaw,
)

from cortex_shoebox.checks import delivered_steps, paper_crease, shoe_delivered
from cortex_shoebox.scene import PAPER, PAPER_SEGMENTS, SHOE, SHOES, TAB_HALF_THICKNESS, TAB_Y, box_frame, to_world

CLEARANCE_Z = 0.24
"""Carrying height above the table top (m): clears the box walls and the raised lid."""
TIP_CLEARANCE = 0.008
"""Finger tips stay this far above the lid top or the shoe's floor (m)."""
TOOL_TURN_MAX = np.deg2rad(45)
"""The tool turns with the lid up to this angle; beyond it the light pinch lets the tab turn between the pads."""
TAB_REACH_MARGIN = 0.004
"""The pinch point stays this far inside the workspace box's near face (m)."""
TAB_SLIDE_MAX = 0.016
"""Furthest the pinch point moves along the 4 cm tab from its centre (m): a 2.2 cm pad still holds 1.5 cm of it."""
LIFT_ANGLE = np.deg2rad(62)
"""Lid angle (rad) the tab is lifted to before the other arm pushes."""
PAPER_TRAVEL_Z = 0.30
"""Carrying height of the sheet above the table (m): it hangs up to 12 cm below the gripper, the box walls
stand 13 cm."""
PAPER_LIFT_PINCH_OFFSET = 0.09
"""The right arm pinches the fold this far (m) from the sheet's middle, towards its own side."""
PAPER_FOLD_OFFSET = 0.09
"""The left arm folds the leaves this far (m) from the middle, towards its side: the two housings (3 cm either
side of each tool centre along the crease) stay 10 cm apart, beyond the IK's arm clearance (5 cm and a 3 cm
buffer). At 11.5 cm between the tool centres the IK pushed the lifting arm 6 cm aside and the fold slid out of its
pinch."""
PAPER_TIP_CLEARANCE = 0.0015
"""The pinching finger tips clear the sloped leaves by this much (m) when the pads meet the fold."""
FINGER_SETBACK = 0.004
"""The finger link's inner face stands this far behind its pad's (m, robots/mjcf.py ``add_parallel_gripper``)."""
PAD_HALF_LENGTH = 0.0135
"""Half the pad's length along the tool axis (m): the pads must reach below the fold's axis."""
PAPER_PINCH_MARGIN = 0.010
"""Opening beyond the fold's 16 mm while the right hand descends (m)."""
PAPER_SQUEEZE_N = 25.0
"""Squeeze per finger on the fold and on the folded leaves (N): the sheet weighs 44 g."""
PAPER_LIFT = 0.045
"""How far the right arm lifts the sheet by its fold (m): the drapes come off the shoes."""
PAPER_FOLD_DEPTH = 0.03
"""The folding pads' centre this far below the crease (m), on the leaves' upper half."""
PAPER_STEP = 0.003
"""Steps (m) of the folded sheet's last descent onto the bin floor."""
PAPER_TOUCH = 0.002
"""The sheet stands on the bin floor once its lowest point is this close to it (m)."""
PAPER_NEAR_FLOOR = 0.02
"""The folded sheet comes down fast to this height of its lowest point above the bin floor (m), then slowly."""
PAPER_RELEASE_GAP = -0.008
"""Where the folded sheet's lowest point (measured as it hangs) would be, relative to the bin floor, when it is let
go (m): its drapes stand on the floor, bent, so the leaves, springing open, are held by the walls at the corners
(released 5 mm above the floor, it fell open against a wall and leaned over it)."""
SHOE_RELEASE_HEIGHT = 0.03
"""The shoe's sole is let go this high above the bin floor (m). At 1.2 cm the toe of a shoe hanging a little
tilted from its grasp met the floor first and was pressed into it (seed 1000: ``shoe_b | shoe_bin`` 170 N)."""
PARK_SHIFT = 0.12
"""While the other arm pushes, the lifting arm waits this far beyond its home, along y away from the box (m)."""
PUSH_Y = 0.08
"""How far along the hinge from the centre (m), on the far side from the tab, the pusher meets the lid."""
PUSH_REACH = 0.21
"""Distance from the hinge (m), along the lid, of the tool centre point while pushing: the housing's side
(from 4 to 11 cm behind it along the tool) lies on the lid's last 4.5 cm, the wrist beyond the free edge."""
HOUSING_HALF_X = 0.03
"""Half thickness of the gripper housing across its jaws (m, robots/mjcf.py ``add_parallel_gripper``)."""
PUSH_GAP = 0.04
"""Clearance (m) between the housing and the lid's underside before the push and after it."""
PUSH_END = np.deg2rad(102)
"""Lid angle the push ends at: past :data:`~cortex_shoebox.checks.LID_OPEN` (95), short of the stop bar (110)."""
PUSH_MIN_ANGLE = np.deg2rad(40)
"""Below this lid angle there is no underside to reach: the push is skipped and the lid lifted again."""
PUSH_SPEED = 0.06
"""Speed of the pushing face along its arc (m/s)."""
SHOE_REACH = 0.105
"""How far a carried shoe reaches along its length from the grasp point (m): half its 18 cm, plus the grasp's
1.5 cm offset towards the heel."""
SHOE_SQUEEZE_N = 30.0
"""Squeeze per finger on a shoe (N; it weighs 220 g). Squeezed with the full command, the hand's contact with the
carried shoe alone stood near the protective stop, and turning the corners around the lid put it over
(``right | shoe_a`` 153-163 N on transport)."""
WRIST_MARGIN = 0.8
"""The last wrist joint is kept this far inside its range (rad): see
:func:`~cortex_sdk.sim.expert.wrist_safe_yaw`."""
HAND_RADIUS = 0.06
"""Half extent of the open hand (fingers and housing) about the tool centre along world x and y (m)."""
LID_MARGIN = 0.03
"""Clearance (m) kept between the open lid and the hand's or carried shoe's footprint."""


def expert(scene, rng, failure=None):
    n_arms = len(scene.embodiment.arms)
    home = scene.ee_poses()
    pending = {failure} if failure else set()

    def one_arm(arm, pos, R, grip, speed=0.25, tol=0.01, dwell=0.0, label="", angular_speed=1.5):
        positions, rotations, grips = [None] * n_arms, [None] * n_arms, [0.0] * n_arms
        positions[arm], rotations[arm], grips[arm] = np.asarray(pos, dtype=float), R, grip
        return Move(positions, rotations, grips, speed=speed, angular_speed=angular_speed, dwell_s=dwell,
                    tolerance=tol, label=label)

    def go_home(arm):
        return one_arm(arm, home[arm][:3, 3], home[arm][:3, :3], 0.0, speed=0.4, tol=0.03, label="home")

    def plan():
        while not all(delivered_steps(scene)):
            done = delivered_steps(scene)
            if not done[0]:
                wrong = "wrong_side" in pending
                early = "lid_released_early" in pending
                pending.difference_update({"wrong_side", "lid_released_early"})
                yield from open_lid(scene, one_arm, go_home, wrong_side=wrong, release_early=early)
            elif not done[1]:
                miss = "paper_miss" in pending
                pending.discard("paper_miss")
                yield from move_paper(scene, rng, one_arm, go_home, n_arms, miss)
            else:
                slip = "shoe_slip" in pending
                pending.discard("shoe_slip")
                yield from move_shoe(scene, rng, one_arm, go_home, n_arms, slip)

    return ReplanningExpert(plan, scene, n_arms=n_arms, control_dt=scene.config.control_dt, max_moves_s=5.0)


def open_lid(scene, one_arm, go_home, wrong_side=False, release_early=False):
    """Lift the lid by its tab to :data:`LIFT_ANGLE`, then push it past vertical from below.

    Lift: the tab's path is the circle ``h + R(theta) (g - h)`` about the
    hinge line, from the angle the lid stands at; the tool turns with the lid up to :data:`TOOL_TURN_MAX`,
    beyond which the light pinch lets the tab turn between the pads. The
    stiff hinge holds the lid where it is released. Push: :func:`push_lid`, the lifting arm parked
    out of the lid's way (:func:`park_clear`).
    """
    box = scene.layout.box
    p_box, R_box = box_frame(scene)
    hinge = p_box + R_box @ box.hinge_local
    axis, front = R_box[:, 1], -R_box[:, 0]
    handle = to_world(scene, box.handle_local + [0, 0, 0.015])
    if wrong_side:
        # Lift at the hinge edge: there is nothing to hold and no lever; the lid stays shut.
        handle = to_world(scene, box.hinge_local + [-0.03, TAB_Y, 0.006 + 0.015])
    # A tab nearer the robots than the workspace box reaches (box turned and set forward): pinch it
    # further along its length instead. The arm stopped at the box's face while the plan still aimed at
    # the tab's centre, off the tab's line across the hinge axis: one pad pressed the tab (seed 1004:
    # ``right | shoebox_lid`` 167 N).
    reach = scene.layout.workspace.lower[0] + TAB_REACH_MARGIN
    if handle[0] < reach and R_box[0, 0] > 0.1:
        handle = handle + R_box[:, 0] * min((reach - handle[0]) / R_box[0, 0], TAB_SLIDE_MAX)
    arm = len(scene.embodiment.arms) - 1 if TAB_Y <= 0 else 0
    gripper = scene.embodiment.arms[arm].gripper
    box_yaw = float(np.arctan2(R_box[1, 0], R_box[0, 0]))
    # The fingers close along the hinge axis, across the tab: the one direction the tab never
    # moves in, so the stiff arm never fights the hinge.
    R0 = top_down_rotation(box_yaw)
    lid_top = handle[2] - 0.015
    grasp = handle.copy()
    grasp[2] = lid_top + gripper.tip_depth + TIP_CLEARANCE
    # The lid may rest a few degrees open (on the packing paper's crease: seeds 1002, 1005); the tab
    # is then up to 1 cm above its closed pose, and a pinch planned there put the finger tips on the
    # lid top, pressing it as the lift began (seed 1002: 197 N). Pinch the tab where it is.
    theta0 = float(np.clip(box.lid_angle(scene.data), 0.0, None))
    side = -1.0 if TAB_Y <= 0 else 1.0
    pusher = len(scene.embodiment.arms) - 1 - arm
    if theta0 >= PUSH_MIN_ANGLE and not (wrong_side or release_early):
        # Already raised (a plan restarted after an intervention): push it on.
        yield park_clear(scene, go_home, arm, side)
        yield from push_lid(scene, one_arm, pusher, hinge, axis, front, R0, -side * PUSH_Y)
        return
    R_now = axis_angle_to_matrix(axis, theta0)
    grasp_now = hinge + R_now @ (grasp - hinge)
    tool_now = axis_angle_to_matrix(axis, min(theta0, TOOL_TURN_MAX)) @ R0
    above = grasp_now + R_now @ R_box[:, 2] * 0.08
    # A light pinch (the fingers just past contact): enough friction to lift the lid against the
    # hinge's friction, little enough torsion for the tab to turn between the pads.
    pinch = float(np.clip(1.0 - 2 * TAB_HALF_THICKNESS / gripper.stroke + 0.02, 0.0, 1.0))
    yield one_arm(arm, above, tool_now, 0.4, speed=0.4, label="above lid tab")
    yield one_arm(arm, grasp_now, tool_now, 0.4, speed=0.12, tol=0.005, label="down to tab")
    yield one_arm(arm, grasp_now, tool_now, pinch, speed=0.05, tol=0.02, dwell=0.5, label="pinch tab")
    stop = np.deg2rad(30) if release_early else LIFT_ANGLE
    stop = max(stop, theta0)
    radius = float(np.linalg.norm(np.cross(grasp - hinge, axis)))
    angles = np.linspace(theta0, stop, max(2, int(np.ceil((stop - theta0) / np.deg2rad(9))) + 1))
    for prev, angle in zip(angles[:-1], angles[1:]):
        R = axis_angle_to_matrix(axis, angle)
        turn = axis_angle_to_matrix(axis, min(angle, TOOL_TURN_MAX)) @ R0
        # Turn the tool at the lid's own rate (v / r) so the pinched tab moves as one with the lid.
        rate = 0.12 / radius * (min(angle, TOOL_TURN_MAX) - min(prev, TOOL_TURN_MAX)) / max(angle - prev, 1e-6)
        yield one_arm(arm, hinge + R @ (grasp - hinge), turn, pinch, speed=0.12, tol=0.015,
                      label=f"lift lid to {np.rad2deg(angle):.0f} deg", angular_speed=max(rate, 0.05))
    release = hinge + axis_angle_to_matrix(axis, stop) @ (grasp - hinge)
    turn = axis_angle_to_matrix(axis, min(stop, TOOL_TURN_MAX)) @ R0
    yield one_arm(arm, release, turn, 0.0, speed=0.05, tol=0.03, dwell=0.3, label="release lid")
    # Back off the lid along its normal first: the open fingers still straddle the tab along the
    # hinge axis, and sliding straight along it pressed a finger into the tab (130-260 N, the arm
    # stalled until the move timed out).
    normal = axis_angle_to_matrix(axis, stop) @ R_box[:, 2]
    clear = release + 0.05 * normal
    yield one_arm(arm, clear, turn, 0.0, speed=0.1, tol=0.02, label="off the tab")
    # Slide off the lid's end along the hinge (the housing is 6 cm wide that way) and go home.
    beside = side * (box.inner_half[1] + 0.1)
    yield one_arm(arm, clear + axis * (beside - TAB_Y), turn, 0.0, speed=0.3, tol=0.03,
                  label="slide off lid")
    if release_early:
        yield go_home(arm)
        return
    # The other arm turns the lid on past vertical, rigidly with it about the hinge (the pusher's path
    # is the hinge circle, its tool turning with the lid): see push_lid.
    yield park_clear(scene, go_home, arm, side)
    yield from push_lid(scene, one_arm, pusher, hinge, axis, front, R0, -side * PUSH_Y)


def park_clear(scene, go_home, arm, side):
    """The lifting arm's wait while the other pushes: beyond home, along y away from the box.

    At home the gripper stands 5 cm from where the end of an upright lid passes (box turned), and the
    lid was pushed into it (seed 1004: ``left | shoebox_lid`` 166 N at 93 degrees).
    """
    park = go_home(arm)
    park.positions[arm] = scene.layout.workspace.clip(park.positions[arm] + [0, side * PARK_SHIFT, 0])
    park.label = "park clear of the lid"
    return park


def push_lid(scene, one_arm, pusher, hinge, axis, front, R0, push_y):
    """Turn the raised lid from where it stands to :data:`PUSH_END` with the side of the closed gripper's housing.

    The tool moves as if fixed to the lid: its approach axis along the lid towards the hinge, its
    housing's side face flat on the underside's last centimetres (:data:`PUSH_REACH` from the hinge),
    the fingers and wrist beyond the free edge. The push is then normal to the plate at a fixed lever:
    it only turns the lid. Pushed along a straight line at one height instead (the old expert), the
    wrist met the lid's free edge and drove it along the plate into its hinge (seed 1000:
    ``left | shoebox_lid`` 164 N at 73 degrees); pushed on to 105 degrees, against the stop bar at 110
    (236 N).
    """
    theta0 = float(scene.layout.box.lid_angle(scene.data))
    if theta0 < PUSH_MIN_ANGLE:
        return  # nothing raised to push (a lift at the hinge side): the plan lifts the lid again
    up = np.cross(axis, front)  # closed lid: +z; u(theta) = cos front + sin up
    up = up if up[2] > 0 else -up

    def pose(theta, gap):
        R = axis_angle_to_matrix(axis, theta - np.pi / 2)
        u = np.cos(theta) * front + np.sin(theta) * up
        n = np.sin(theta) * front - np.cos(theta) * up  # the underside's outward normal
        p = hinge + axis * push_y + PUSH_REACH * u + (HOUSING_HALF_X + gap) * n
        return p, R @ R0

    ws = scene.layout.workspace
    p_off, R_off = pose(theta0, PUSH_GAP)
    beside = p_off.copy()
    beside += axis * (float(np.sign(push_y)) * (scene.layout.box.inner_half[1] + 0.17) - float(axis @ (p_off - hinge)))
    yield one_arm(pusher, ws.clip(beside), R_off, 1.0, speed=0.3, tol=0.02, angular_speed=1.0, label="beside the lid")
    yield one_arm(pusher, p_off, R_off, 1.0, speed=0.2, tol=0.01, label="under the lid edge")
    p_on, R_on = pose(theta0, 0.0)
    yield one_arm(pusher, p_on, R_on, 1.0, speed=0.03, tol=0.006, label="touch the lid")
    angles = np.linspace(theta0, PUSH_END, max(2, int(np.ceil((PUSH_END - theta0) / np.deg2rad(5))) + 1))[1:]
    radius = float(np.hypot(PUSH_REACH, HOUSING_HALF_X))
    for angle in angles:
        p, R = pose(angle, 0.0)
        yield one_arm(pusher, p, R, 1.0, speed=PUSH_SPEED, tol=0.012, angular_speed=PUSH_SPEED / radius,
                      label=f"push lid to {np.rad2deg(angle):.0f} deg")
    p, R = pose(PUSH_END, PUSH_GAP + 0.02)
    yield one_arm(pusher, p, R, 0.0, speed=0.1, tol=0.015, label="off the lid")


def move_paper(scene, rng, one_arm, go_home, n_arms, miss=False):
    """The sheet to the left bin, folded: the right arm lifts it by its crease, the left folds and carries it.

    One arm cannot do both without pressing. Its pads reach the leaves below the rolled fold only
    where the finger tips land first on the sloped leaves, whose drapes lie on the shoes: squeezing
    there drives the sheet into the shoes (seed 1000: ``left | paper`` 151 N); a squeeze capped
    below that leaves the tent open and the sheet slips from the tips. Pinched by the fold alone it
    hangs open (its crease spring), 8.8 cm wide at the drapes: on the bin's diagonal its corners
    land on the wall tops, and lowered further it was pressed into them (177 N).

    So (1) the right arm pinches the fold alone, :data:`PAPER_LIFT_PINCH_OFFSET` along it from the
    middle, fingers just wider than the fold (as high above its axis as keeps the tips
    off the leaves) and lifts the sheet clear of the shoes; (2) the left arm closes its open
    hand on the hanging leaves :data:`PAPER_FOLD_DEPTH` below the crease, on the other side of the
    middle, folding them together in the air (nothing to press against); (3) the right arm lets go;
    (4) the left carries the folded sheet over the bin with the crease on its diagonal, lowers it in
    :data:`PAPER_STEP` steps until it stands on the floor (at most to :data:`PAPER_RELEASE_GAP`) and
    lets it go: springing open, the leaves are held by the walls at the corners.

    From the pinch to the release the task's progress stands still; the whole of it takes about 10 s,
    inside the deadlock detector's 15 s.
    """
    crease, line = paper_crease(scene)
    left, right = 0, n_arms - 1
    across = np.cross(line, [0, 0, 1.0])
    across /= np.linalg.norm(across)
    yaw = float(np.arctan2(-across[0], across[1]))  # tool y (closing) across the crease
    if miss or left == right:
        yield from move_paper_one_arm(scene, crease, across, yaw, n_arms, miss)
        return
    along = line if line[1] >= 0 else -line  # towards the left arm
    R = top_down_rotation(yaw)
    travel_z = PAPER_TRAVEL_Z + scene.layout.table.top_z
    # (1) Right arm: pinch the fold and lift.
    g_r = scene.embodiment.arms[right].gripper
    # The pads' centre above the fold's axis: the finger tips (``tip_depth`` below it, their links set back
    # FINGER_SETBACK behind the pads) must clear the sloped leaves when the pads meet the fold.
    slope = 0.5 * float(scene.data.joint("paper_crease").qpos[0])  # each leaf's fall below horizontal
    x_link = PAPER.crease_radius + FINGER_SETBACK
    leaf_depth = x_link * np.tan(slope) - PAPER.half_thickness / np.cos(slope)
    height = float(np.clip(g_r.tip_depth - leaf_depth + PAPER_TIP_CLEARANCE, 0.004, PAD_HALF_LENGTH - 0.002))
    pinch_point = crease - along * PAPER_LIFT_PINCH_OFFSET + [0, 0, height]
    narrow = pregrasp_command(2 * PAPER.crease_radius, g_r.stroke, PAPER_PINCH_MARGIN)
    pinch = hold_command(2 * PAPER.crease_radius, g_r.stroke, g_r.max_force, PAPER_SQUEEZE_N)
    high = pinch_point.copy()
    high[2] = travel_z
    g_l = scene.embodiment.arms[left].gripper
    fold = hold_command(4 * PAPER.half_thickness, g_l.stroke, g_l.max_force, PAPER_SQUEEZE_N)

    def fold_point():
        """Where the folding hand's centre goes: on the crease line as it hangs now, below it."""
        root = scene.data.body("paper")
        l_now = root.xmat.reshape(3, 3)[:, 1].copy()
        l_now = l_now if l_now @ along >= 0 else -l_now
        return root.xpos + l_now * PAPER_FOLD_OFFSET - [0, 0, PAPER_FOLD_DEPTH]

    # The folding hand waits above its spot first: from the pinch to the sheet's release the task's
    # progress stands still, and the deadlock detector allows 15 s of that.
    over = fold_point()
    over[2] = travel_z
    yield one_arm(left, over, R, 0.0, speed=0.4, tol=0.015, label="above the leaves")
    yield one_arm(right, high, R, narrow, speed=0.4, tol=0.01, label="above the fold")
    yield one_arm(right, pinch_point, R, narrow, speed=0.12, tol=0.003, dwell=0.2, label="down to the fold")
    yield one_arm(right, pinch_point, R, pinch, speed=0.05, tol=0.01, dwell=0.4, label="pinch the fold")
    lifted = pinch_point + [0, 0, PAPER_LIFT]
    yield one_arm(right, lifted, R, pinch, speed=0.08, tol=0.005, dwell=0.3, label="lift the sheet")
    # (2) Left arm: close the open hand on the hanging leaves.
    target = fold_point()
    yield holding(one_arm(left, target, R, 0.0, speed=0.15, tol=0.004, label="down beside the leaves"), right, pinch)
    target = fold_point()
    yield holding(one_arm(left, target, R, 0.0, speed=0.05, tol=0.003, label="beside the leaves"), right, pinch)
    yield holding(one_arm(left, target, R, fold, speed=0.05, tol=0.01, dwell=0.5, label="fold the leaves"),
                  right, pinch)
    # (3) Right arm lets go and goes home; then the left lifts the folded sheet.
    yield holding(one_arm(right, lifted, R, narrow, speed=0.05, tol=0.01, dwell=0.3, label="let go of the fold"),
                  left, fold)
    b = scene.layout.paper_bin
    R_place = top_down_rotation(diagonal_yaw(yaw))
    up = target.copy()
    up[2] = travel_z
    # The right hand clears out before the sheet rises: lifted together, the sheet's end caught up with its
    # fingers (seed 1001: ``left | paper`` 161 N).
    yield holding(one_arm(right, lifted + [0, 0, 0.05], R, narrow, speed=0.15, tol=0.01, label="up off the fold"),
                  left, fold)
    # Home around the lid's end if need be, the hand keeping its turn until it is there: turned on the spot
    # above the fold, its fingers swept the folded sheet into the box (seed 1013: ``paper | shoebox`` 171 N).
    home_r = go_home(right)
    # It turns to its home pose on the lane, not on the way in: home stands 5 cm from the lid's end, and
    # the hand turning on its way there pressed the lid onto the box (seed 1004: ``shoebox_lid | shoebox``
    # 190 N).
    now = scene.ee_poses()[right]
    waypoints = around_lid(scene, now[:3, 3], home_r.positions[right], [HAND_RADIUS] * 2)
    turns = [now[:3, :3].copy()] * len(waypoints) + [home_r.rotations[right]] * bool(waypoints)
    for waypoint, turn in zip(waypoints + waypoints[-1:], turns):
        via = dataclasses.replace(home_r, positions=list(home_r.positions), rotations=list(home_r.rotations),
                                  label="home around the lid")
        via.positions[right], via.rotations[right] = waypoint, turn
        yield holding(via, left, fold)
    yield holding(home_r, left, fold)
    yield one_arm(left, up, R, fold, speed=0.2, tol=0.015, label="lift the folded sheet")
    if scene.data.body("paper").xpos[2] < travel_z - 0.1:
        return  # dropped: the plan starts again from where the sheet lies
    # (4) Left arm: carry the sheet's middle over the bin's centre (the hand holds it PAPER_FOLD_OFFSET
    # along the crease from its middle), lower it to just above the floor, release.
    sign = 1.0 if along @ R[:, 0] >= 0 else -1.0
    over_bin = np.array([*(b.center[:2] + sign * R_place[:2, 0] * PAPER_FOLD_OFFSET), travel_z])
    # Measured once the carried sheet has stopped swinging.
    yield one_arm(left, over_bin, R_place, fold, speed=0.3, tol=0.012, dwell=0.8, label="over the paper bin")
    tcp = scene.ee_poses()[left][:3, 3]
    hang = tcp[2] - paper_lowest(scene)  # the sheet's lowest point below the hand
    near = np.array([*over_bin[:2], b.center[2] + PAPER_NEAR_FLOOR + hang])
    target = np.array([*over_bin[:2], b.center[2] + PAPER_RELEASE_GAP + hang])
    yield one_arm(left, near, R_place, fold, speed=0.12, tol=0.008, label="lower the sheet")
    # The last centimetres slowly, in steps, until the sheet stands on the floor: the drapes meet it
    # edge-on (81 N lowered at 0.12 m/s to a depth planned from the hanging sheet; 155 N where it had
    # swung a little when measured).
    step = near.copy()
    while step[2] > target[2] and paper_lowest(scene) > b.center[2] + PAPER_TOUCH:
        step[2] = max(step[2] - PAPER_STEP, target[2])
        yield one_arm(left, step, R_place, fold, speed=0.02, tol=0.002, label="onto the bin floor")
    target = scene.ee_poses()[left][:3, 3].copy()
    yield one_arm(left, target, R_place, 0.0, speed=0.05, tol=0.03, dwell=0.5, label="release the sheet")
    yield one_arm(left, over_bin, R_place, 0.0, speed=0.25, tol=0.02, label="retreat")


def holding(move, arm, grip):
    """``move`` with arm ``arm``'s gripper kept at ``grip`` (``one_arm`` opens every other gripper)."""
    move.gripper[arm] = grip
    return move


def paper_lowest(scene) -> float:
    """Height of the sheet's lowest point (m): the bottom of its segments' world bounding boxes."""
    ids = np.array([scene.model.geom(f"{seg}_geom").id for seg in PAPER_SEGMENTS])
    half = geom_world_half_extents(scene.model, scene.data, ids)
    return float(np.min(scene.data.geom_xpos[ids, 2] - half[:, 2]))


def move_paper_one_arm(scene, crease, across, yaw, n_arms, miss):
    """The old one-arm pick (the ``paper_miss`` injection keeps it): pinch under the fold, drop in the bin."""
    arm = 0
    gripper = scene.embodiment.arms[arm].gripper
    grasp = crease.copy()
    grasp[2] -= 0.002  # the pads centred just under the fold
    if miss:
        grasp[:2] += across[:2] * 0.03
    place = np.array([*scene.layout.paper_bin.center[:2], scene.layout.paper_bin.center[2] + 0.09])
    grip = float(np.clip(1.0 - 2 * PAPER.crease_radius / gripper.stroke + 0.03, 0.0, 1.0))
    yield from pick_place_moves(arm, n_arms, grasp, yaw, place, CLEARANCE_Z + scene.layout.table.top_z,
                                pregrasp=0.0, grip=grip, place_yaw=diagonal_yaw(yaw))


def diagonal_yaw(yaw: float) -> float:
    """The tool yaw nearest ``yaw`` that lays the crease along a diagonal of the (axis-aligned) paper bin.

    The sheet is longer along its crease (24 cm) than the bin is wide inside
    (22 cm): carried in at the yaw it was picked at, it lands across the rim.
    Along the diagonal (31 cm) it falls in. The jaws are symmetric, so the
    yaw counts modulo pi; the tool's x axis (the crease) is at ``yaw + pi/2``,
    on a diagonal whenever the yaw is pi/4 modulo pi/2: the nearest such yaw
    turns the wrist at most pi/4.
    """
    quarter = np.pi / 2
    return float(np.pi / 4 + quarter * np.round((yaw - np.pi / 4) / quarter))


def move_shoe(scene, rng, one_arm, go_home, n_arms, slip=False):
    left = [s for s in SHOES if not shoe_delivered(scene, s)]
    if not left:
        return
    shoe = left[0]
    body = scene.data.body(shoe)
    R_shoe = body.xmat.reshape(3, 3)
    # The jaws are symmetric: fold the grasp yaw to [-pi/2, pi/2) so the wrist never turns half round.
    yaw = float(wrap_angle(np.arctan2(R_shoe[1, 0], R_shoe[0, 0]), np.pi))
    arm = n_arms - 1  # the right arm: shoes go to the right bin
    gripper = scene.embodiment.arms[arm].gripper
    grasp = body.xpos + R_shoe @ [SHOE.upper_x + 0.01, 0, 0]
    grasp[2] = body.xpos[2] + max(SHOE.height / 2, gripper.tip_depth + TIP_CLEARANCE)
    in_bin = sum(shoe_delivered(scene, s) for s in SHOES)
    b = scene.layout.shoe_bin
    # The shoes keep their yaw (long side roughly along y): side by side along x.
    spot = np.array([b.center[0] + (0.05 if in_bin == 0 else -0.05), b.center[1]])
    # Released above whatever lies under the shoe's footprint (the first shoe, should it have come to
    # rest off its spot), else above the floor.
    support = pile_top(scene, spot, 0.0, b.center[2], exclude=(scene.object_names.index(shoe),),
                       box=(SHOE.sole[0], SHOE.sole[1] + 0.01, float(np.arctan2(R_shoe[1, 0], R_shoe[0, 0]))))
    place = np.array([*spot, support + SHOE_RELEASE_HEIGHT + (grasp[2] - body.xpos[2])])
    yaw = wrist_safe_yaw(scene, arm, yaw, [grasp, place], WRIST_MARGIN)
    perturb = Perturbation(release_early=True) if slip else None
    pre = pregrasp_command(SHOE.width, gripper.stroke)
    # The carried shoe's half extents along world x and y about the tool centre (it reaches
    # SHOE_REACH along its length from the grasp), at least the open hand's.
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    carried = np.maximum([c * SHOE_REACH + s * SHOE.width / 2, s * SHOE_REACH + c * SHOE.width / 2], HAND_RADIUS)
    empty = np.array([HAND_RADIUS, HAND_RADIUS])
    hold = hold_command(SHOE.width, gripper.stroke, gripper.max_force, SHOE_SQUEEZE_N)
    for move in pick_place_moves(arm, n_arms, grasp, yaw, place, CLEARANCE_Z + scene.layout.table.top_z, perturb,
                                 pregrasp=pre, grip=hold):
        if move.label in ("approach", "transport"):
            # Around the open lid's end, not through it: see around_lid.
            start = scene.ee_poses()[arm][:3, 3]
            ext = empty if move.label == "approach" else carried
            for waypoint in around_lid(scene, start, move.positions[arm], ext):
                via = dataclasses.replace(move, positions=list(move.positions), tolerance=0.03,
                                          label=f"{move.label} around the lid")
                via.positions[arm] = waypoint
                yield via
        yield move


def lid_footprint(scene) -> tuple[np.ndarray, float, float]:
    """The lid's outline seen from above (the convex hull of its plate's and tab's corners, (n, 2)) and its z range."""
    corners = []
    for name in ("shoebox_lid_plate", "shoebox_lid_handle"):
        g = scene.model.geom(name).id
        M = scene.data.geom_xmat[g].reshape(3, 3)
        size = scene.model.geom_size[g]
        signs = np.array([[a, b, e] for a in (-1, 1) for b in (-1, 1) for e in (-1, 1)], dtype=float)
        corners.append(scene.data.geom_xpos[g] + (signs * size) @ M.T)
    corners = np.concatenate(corners)
    xy = corners[:, :2]
    return xy[ConvexHull(xy).vertices], float(corners[:, 2].min()), float(corners[:, 2].max())


def rect_gap(hull: np.ndarray, centre: np.ndarray, ext: np.ndarray) -> float:
    """Gap (m, <= 0 when they overlap) between a convex polygon and the world-axis rectangle ``centre +- ext``.

    Separating-axis distance: the largest separation along the rectangle's two axes and the polygon's
    edge normals (a lower bound of the true distance, exact along those axes).
    """
    corners = np.array([[a, b] for a in (-1, 1) for b in (-1, 1)]) * ext + centre[:2]
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    axes = np.concatenate([np.eye(2), normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)])
    best = -np.inf
    for a in axes:
        h, r = hull @ a, corners @ a
        best = max(best, r.min() - h.max(), h.min() - r.max())
    return float(best)


def around_lid(scene, start: np.ndarray, end: np.ndarray, ext: np.ndarray) -> list[np.ndarray]:
    """Waypoints (possibly none) that take a tool from ``start`` to ``end`` past the open lid's end.

    Opened to :data:`PUSH_END`, the lid stands on the box's far side, and with the box turned its right end
    stands about 5 cm from the right arm's home: the straight path from above a shoe to above the
    bin (or back) cut through it (``right | shoebox_lid`` 360-610 N on transport, approach and home), and
    a carried shoe fell back into the box. When the straight path's footprint (the rectangle of half
    extents ``ext`` about the tool centre, :data:`LID_MARGIN` wider) meets the lid's, the tool goes
    first towards the robots (-x) to a lane in front of the whole lid (the footprint :data:`LID_MARGIN`
    clear of it), along the lane (y) to ``end``'s side, then on to ``end``: start and end lie in front
    of the lid or beyond its ends, so backing away and coming in along x come no nearer to it.
    """
    hull, z_lo, z_hi = lid_footprint(scene)
    if z_hi < min(start[2], end[2]) - 0.05:
        return []  # the lid lies low (closed): the carrying height clears it
    ext = np.asarray(ext, dtype=float) + LID_MARGIN

    def clear(p, q):
        n = max(2, int(np.ceil(np.linalg.norm(q[:2] - p[:2]) / 0.01)) + 1)
        return all(rect_gap(hull, p + t * (q - p), ext - 1e-6) > 0 for t in np.linspace(0, 1, n))

    if clear(start, end):
        return []
    lane_x = float(max(hull[:, 0].min() - ext[0], scene.layout.workspace.lower[0] + 0.02))
    z = max(float(start[2]), float(end[2]))
    return [np.array([lane_x, start[1], z]), np.array([lane_x, end[1], z])]
