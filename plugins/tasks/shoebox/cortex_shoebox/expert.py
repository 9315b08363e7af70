"""The scripted shoebox expert: open the lid with both arms, the paper to the left bin, the shoes to the right.

The right arm pinches the lid's tab and lifts the lid along the hinge circle
to :data:`LIFT_ANGLE` (the hinge's dry friction then holds it); the left arm
pushes its underside past vertical. The left arm then pinches the paper at
its crease and drops it in the left bin; the right arm carries each shoe to
the right bin. The plan is recomputed after every intervention
(:class:`~cortex_sdk.sim.expert.ReplanningExpert`); an injected failure is
applied once, at the step it belongs to.
"""

from __future__ import annotations

import numpy as np

from cortex_sdk.control.rotations import axis_angle_to_matrix
from cortex_sdk.sim.expert import (
    Move,
    Perturbation,
    ReplanningExpert,
    pick_place_moves,
    pregrasp_command,
    top_down_rotation,
)

from cortex_shoebox.checks import delivered_steps, paper_crease, shoe_delivered
from cortex_shoebox.scene import PAPER, SHOE, SHOES, TAB_HALF_THICKNESS, TAB_Y, box_frame, to_world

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
    crease, line = paper_crease(scene)
    arm = 0  # the left arm: the paper goes to the left bin
    gripper = scene.embodiment.arms[arm].gripper
    across = np.cross(line, [0, 0, 1.0])
    across /= np.linalg.norm(across)
    yaw = float(np.arctan2(-across[0], across[1]))  # tool y (closing) across the crease
    grasp = crease.copy()
    grasp[2] -= 0.002  # the pads centred just under the fold
    if miss:
        grasp[:2] += across[:2] * 0.03
    place = np.array([*scene.layout.paper_bin.center[:2], scene.layout.paper_bin.center[2] + 0.09])
    # Squeeze the fold only a little past contact: the force stays far below a full squeeze on
    # the leaves, which (jointed to the root) the press detector counts as fixtures.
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
    yaw = (float(np.arctan2(R_shoe[1, 0], R_shoe[0, 0])) + np.pi / 2) % np.pi - np.pi / 2
    arm = n_arms - 1  # the right arm: shoes go to the right bin
    gripper = scene.embodiment.arms[arm].gripper
    grasp = body.xpos + R_shoe @ [SHOE.upper_x + 0.01, 0, 0]
    grasp[2] = body.xpos[2] + max(SHOE.height / 2, gripper.tip_depth + TIP_CLEARANCE)
    in_bin = sum(shoe_delivered(scene, s) for s in SHOES)
    b = scene.layout.shoe_bin
    # The shoes keep their yaw (long side roughly along y): side by side along x.
    place = np.array([b.center[0] + (0.05 if in_bin == 0 else -0.05), b.center[1],
                      b.center[2] + 0.012 + (grasp[2] - body.xpos[2])])
    perturb = Perturbation(release_early=True) if slip else None
    pre = pregrasp_command(SHOE.width, gripper.stroke)
    yield from pick_place_moves(arm, n_arms, grasp, yaw, place, CLEARANCE_Z + scene.layout.table.top_z, perturb,
                                pregrasp=pre)
