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
from cortex_sdk.sim.expert import Move, Perturbation, ReplanningExpert, pick_place_moves, pregrasp_command, top_down_rotation

from cortex_shoebox.checks import delivered_steps, paper_crease, shoe_delivered
from cortex_shoebox.scene import PAPER, SHOE, SHOES, TAB_HALF_THICKNESS, TAB_Y, box_frame, to_world

CLEARANCE_Z = 0.24
"""Carrying height above the table top (m): clears the box walls and the raised lid."""
TIP_CLEARANCE = 0.004
"""Finger tips stay this far above the lid top or the shoe's floor (m)."""
TOOL_TURN_MAX = np.deg2rad(45)
"""The tool turns with the lid up to this angle; beyond it the light pinch lets the tab turn between the pads."""
LIFT_ANGLE = np.deg2rad(62)
"""Lid angle (rad) the tab is lifted to before the other arm pushes."""
PUSH_HEIGHT = 0.13
"""Height above the hinge (m) at which the fingers push the lifted lid's underside."""
PUSH_START = 0.22
"""How far in front of the hinge (m) the push starts."""
PUSH_Y = 0.08
"""How far along the hinge from the centre (m), on the far side from the tab, the fingers push."""
PUSH_PAST = 0.035
"""How far behind the hinge (m) the push ends: the lid stands past vertical there."""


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
    hinge line; the tool turns with the lid up to :data:`TOOL_TURN_MAX`,
    beyond which the light pinch lets the tab turn between the pads. The
    stiff hinge holds the lid where it is released. Push: the closed
    fingers meet the lid's underside :data:`PUSH_HEIGHT` above the hinge
    and drive it past vertical (at ``x`` beyond the hinge, the lid stands
    at ``90 + atan(dx / PUSH_HEIGHT)`` degrees).
    """
    box = scene.layout.box
    p_box, R_box = box_frame(scene)
    hinge = p_box + R_box @ box.hinge_local
    axis, front = R_box[:, 1], -R_box[:, 0]
    handle = to_world(scene, box.handle_local + [0, 0, 0.015])
    if wrong_side:
        # Lift at the hinge edge: there is nothing to hold and no lever; the lid stays shut.
        handle = to_world(scene, box.hinge_local + [-0.03, TAB_Y, 0.006 + 0.015])
    arm = len(scene.embodiment.arms) - 1 if TAB_Y <= 0 else 0
    gripper = scene.embodiment.arms[arm].gripper
    box_yaw = float(np.arctan2(R_box[1, 0], R_box[0, 0]))
    # The fingers close along the hinge axis, across the tab: the one direction the tab never
    # moves in, so the stiff arm never fights the hinge.
    R0 = top_down_rotation(box_yaw)
    lid_top = handle[2] - 0.015
    grasp = handle.copy()
    grasp[2] = lid_top + gripper.tip_depth + TIP_CLEARANCE
    # A light pinch (the fingers just past contact): enough friction to lift the lid against the
    # hinge's friction, little enough torsion for the tab to turn between the pads.
    pinch = float(np.clip(1.0 - 2 * TAB_HALF_THICKNESS / gripper.stroke + 0.02, 0.0, 1.0))
    yield one_arm(arm, grasp + [0, 0, 0.08], R0, 0.4, speed=0.4, label="above lid tab")
    yield one_arm(arm, grasp, R0, 0.4, speed=0.12, tol=0.005, label="down to tab")
    yield one_arm(arm, grasp, R0, pinch, speed=0.05, tol=0.02, dwell=0.5, label="pinch tab")
    stop = np.deg2rad(30) if release_early else LIFT_ANGLE
    radius = float(np.linalg.norm(np.cross(grasp - hinge, axis)))
    angles = np.linspace(0, stop, 8)
    for prev, angle in zip(angles[:-1], angles[1:]):
        R = axis_angle_to_matrix(axis, angle)
        turn = axis_angle_to_matrix(axis, min(angle, TOOL_TURN_MAX)) @ R0
        # Turn the tool at the lid's own rate (v / r) so the pinched tab moves as one with the lid.
        rate = 0.12 / radius * (min(angle, TOOL_TURN_MAX) - min(prev, TOOL_TURN_MAX)) / (angle - prev)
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
    side = -1.0 if TAB_Y <= 0 else 1.0
    beside = side * (box.inner_half[1] + 0.1)
    yield one_arm(arm, clear + axis * (beside - TAB_Y), turn, 0.0, speed=0.3, tol=0.03,
                  label="slide off lid")
    if release_early:
        yield go_home(arm)
        return
    # The other arm pushes the lid's underside from the front, on its own half of the lid; it sets
    # off while this arm goes home (both at once: the lid waits on its stiff hinge).
    pusher = len(scene.embodiment.arms) - 1 - arm
    push_y = -side * PUSH_Y
    lift = np.array([0, 0, PUSH_HEIGHT])
    start = hinge + front * PUSH_START + axis * push_y + lift
    # Over the raised lid's free edge, not through it.
    high = scene.ee_poses()[pusher][:3, 3].copy()
    high[2] = scene.layout.workspace.upper[2] - 0.02
    both = go_home(arm)
    both.positions[pusher], both.rotations[pusher], both.gripper[pusher] = high, R0, 1.0
    both.label = "home / pusher up"
    yield both
    over = start.copy()
    over[2] = high[2]
    yield one_arm(pusher, over, R0, 1.0, speed=0.4, tol=0.02, label="over the lid")
    yield one_arm(pusher, start, R0, 1.0, speed=0.2, tol=0.01, label="push start")
    end = hinge - front * PUSH_PAST + axis * push_y + lift
    yield one_arm(pusher, end, R0, 1.0, speed=0.1, tol=0.015, label="push lid open")
    yield one_arm(pusher, start, R0, 0.0, speed=0.2, tol=0.02, label="withdraw")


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
