"""Scripted experts that act through the canonical action interface.

A task writes its expert as a *plan*: a generator that yields
:class:`Move` goals one after another, computing each from the scene when
it is reached (so "above the item" means above where the item is now). The
:class:`WaypointExpert` turns the current goal into canonical action chunks
exactly like the policy's: per arm a translation from the chunk-start
end-effector position, a 6D rotation ``R_delta`` with
``R_target = R_delta @ R_start``, and a gripper command, for ``horizon``
ticks at 30 Hz. Motion is a straight line at bounded speed and a rotation
about one axis at bounded angular speed; a goal is done when the measured
end effector is within tolerance and its dwell time has passed.

Each chunk continues the previous one: it starts from the pose the previous
chunk targeted for the tick that just ended (the *reference*), not from the
measured pose, which lags the reference by the stream's and actuators' delay
(2-4 cm at 0.3 m/s). Starting every chunk at the measured pose made the arm
stop at every chunk boundary (0.03 m/s between two 0.3 m/s stretches) and
the recorded targets a sawtooth in the lead over the pose, with a phase no
observation shows. The chunk is relative to the measured pose, as every
canonical chunk is; the reference is dropped (the chunk starts at the
measured pose) when the previous chunk has run out (a re-home), and pulled
back to within ``max_lead_s`` of the move's motion ahead of the measured
pose where the arm trails it further (blocked by contact, or held back by
its velocity limits).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Generator, Iterator

import mujoco
import numpy as np

from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM, check_failure_mode
from cortex_sdk.control.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_rot6d,
    rotation_error,
    wrap_angle,
)
from cortex_sdk.robots.mjcf import GRIPPER_SATURATION_LAG
from cortex_sdk.sim.env import Observation


@dataclasses.dataclass
class Move:
    """A goal for every arm: pose (None keeps the arm where it is), gripper, speed, dwell."""

    positions: list[np.ndarray | None]
    rotations: list[np.ndarray | None]
    gripper: list[float]
    speed: float = 0.25
    """Linear speed limit (m/s)."""
    angular_speed: float = 1.5
    """Angular speed limit (rad/s)."""
    dwell_s: float = 0.0
    """Time to wait once arrived (e.g. for the gripper to close)."""
    tolerance: float = 0.01
    label: str = ""
    timeout_s: float | None = None
    """Time (s) after which the plan moves on though the goal is not reached (default: the expert's
    ``max_moves_s``): a short step the arm stalls a few millimetres short of need not wait that long."""


Plan = Generator[Move, Observation, None]



class WaypointExpert:
    """Follows a task's plan of :class:`Move` goals with canonical action chunks."""

    max_lead_s = 0.15
    """A chunk starts at most this much of its move's motion ahead of the measured pose (about the
    stream's and actuators' delay): an arm blocked by contact, or held back by its velocity limits,
    is not pulled by an ever larger lead."""
    min_lead = (0.01, np.deg2rad(5.0))
    """Floor on that lead (m, rad), so slow moves still continue their reference."""

    def __init__(self, plan: Callable[[], Plan], n_arms: int, horizon: int = 12, control_dt: float = 1 / 30,
                 max_moves_s: float = 8.0):
        self.plan_factory = plan
        self.n_arms = n_arms
        self.horizon = horizon
        self.dt = control_dt
        self.max_move_s = max_moves_s
        self._plan: Iterator[Move] | None = None
        self.goal: Move | None = None
        self._arrived_at: float | None = None
        self._goal_started: float = 0.0
        self.finished = False
        self._rows: list[tuple[np.ndarray, np.ndarray]] = []
        """Per arm, the target positions ``(H, 3)`` and rotations ``(H, 3, 3)`` of the last chunk."""
        self._rows_time = 0.0
        """Observation time of the last chunk (its row ``i`` targets ``_rows_time + (i + 1) dt``)."""

    def _chunk_start(self, obs: Observation, arm: int, speed: float, angular_speed: float
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Where arm ``arm``'s chunk starts: the reference when it continues the previous chunk, else measured."""
        T = obs.ee_poses[arm]
        if not self._rows:
            return T[:3, 3], T[:3, :3]  # the first chunk
        elapsed = round((obs.time_s - self._rows_time) / self.dt)
        if not 1 <= elapsed <= self.horizon:
            return T[:3, 3], T[:3, :3]  # the previous chunk ran out
        positions, rotations = self._rows[arm]
        p, R = positions[elapsed - 1], rotations[elapsed - 1]
        lead = p - T[:3, 3]
        dist, max_dist = float(np.linalg.norm(lead)), max(self.min_lead[0], speed * self.max_lead_s)
        if dist > max_dist:
            p = T[:3, 3] + lead * (max_dist / dist)
        axis, angle = matrix_to_axis_angle(R @ T[:3, :3].T)
        max_angle = max(self.min_lead[1], angular_speed * self.max_lead_s)
        if angle > max_angle:
            R = axis_angle_to_matrix(axis, max_angle) @ T[:3, :3]
        return p, R

    def _next(self, obs: Observation) -> None:
        try:
            if self._plan is None:
                self._plan = self.plan_factory()
                self.goal = next(self._plan)
            else:
                self.goal = self._plan.send(obs)
        except StopIteration:
            self.goal = None
            self.finished = True
        self._arrived_at = None
        self._goal_started = obs.time_s

    def _arrived(self, obs: Observation) -> bool:
        g = self.goal
        for a in range(self.n_arms):
            T = obs.ee_poses[a]
            if g.positions[a] is not None and np.linalg.norm(T[:3, 3] - g.positions[a]) > g.tolerance:
                return False
            if g.rotations[a] is not None and np.rad2deg(rotation_error(T[:3, :3], g.rotations[a])) > 4.0:
                return False
        return True

    def __call__(self, obs: Observation) -> np.ndarray:
        if self._plan is None:
            self._next(obs)
        # Advance through every goal already satisfied (a goal may be reached at once).
        for _ in range(8):
            if self.goal is None:
                break
            limit = self.max_move_s if self.goal.timeout_s is None else min(self.goal.timeout_s, self.max_move_s)
            timed_out = obs.time_s - self._goal_started > limit
            if self._arrived(obs) or timed_out:
                if self._arrived_at is None:
                    self._arrived_at = obs.time_s
                if obs.time_s - self._arrived_at >= self.goal.dwell_s - 1e-9 or timed_out:
                    self._next(obs)
                    continue
            break
        return self.chunk(obs)

    def chunk(self, obs: Observation) -> np.ndarray:
        """Canonical chunk moving each arm toward the goal at bounded speed, then holding."""
        out = np.zeros((self.horizon, ACTION_DIM))
        ticks = np.arange(1, self.horizon + 1) * self.dt
        rows = []
        for a in range(self.n_arms):
            T0 = obs.ee_poses[a]
            base = a * ARM_ACTION_DIM
            g = self.goal
            grip = obs.gripper_commands[a] if g is None else g.gripper[a]
            speed = g.speed if g is not None else 0.0
            ang_speed = g.angular_speed if g is not None else 0.0
            if g is None or (g.positions[a] is None and g.rotations[a] is None):
                # An idle arm holds where it is: the IK's clearance may push it aside for the other arm,
                # and a held reference would push back (both arms then stall at the clearance).
                p0, R0 = T0[:3, 3], T0[:3, :3]
            else:
                p0, R0 = self._chunk_start(obs, a, speed, ang_speed)
            target_p = g.positions[a] if g is not None and g.positions[a] is not None else p0
            target_R = g.rotations[a] if g is not None and g.rotations[a] is not None else R0
            delta = target_p - p0
            dist = float(np.linalg.norm(delta))
            step = np.minimum(ticks * speed, dist)
            direction = delta / dist if dist > 1e-9 else np.zeros(3)
            positions = p0 + step[:, None] * direction
            # Relative to the measured chunk-start pose T0, as every canonical chunk is.
            out[:, base : base + 3] = positions - T0[:3, 3]
            axis, angle = matrix_to_axis_angle(target_R @ R0.T)
            rotations = np.stack([axis_angle_to_matrix(axis, min(angle, t * ang_speed)) @ R0 for t in ticks])
            out[:, base + 3 : base + 9] = matrix_to_rot6d(rotations @ T0[:3, :3].T)
            out[:, base + 9] = grip
            rows.append((positions, rotations))
        self._rows, self._rows_time = rows, obs.time_s
        return out


def top_down_rotation(yaw: float) -> np.ndarray:
    """End-effector rotation pointing the approach axis (+z) down, fingers closing along world yaw + 90 deg.

    Columns are the tool axes in the world frame: ``z`` = (0, 0, -1); ``y``
    (the closing direction) = (-sin yaw, cos yaw, 0); ``x = y x z``.
    """
    y = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([np.cross(y, z), y, z], axis=1)


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """A realistic way for the expert to fail, for labelled failure data (PRO training)."""

    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Added to the grasp point (m): a sloppy grasp that may slip."""
    speed_scale: float = 1.0
    """Rushed approach: faster and with a looser arrival tolerance."""
    release_early: bool = False
    """Open the gripper halfway through the transport."""
    press_into_table: float = 0.0
    """Descend this far below the grasp height (m): a collision-prone path."""
    place_override: np.ndarray | None = None
    """Place the item here instead (a wrong bin)."""


def pick_place_moves(
    arm: int,
    n_arms: int,
    grasp_position: np.ndarray,
    yaw: float,
    place_position: np.ndarray,
    clearance_z: float,
    perturbation: Perturbation | None = None,
    pregrasp: float = 0.0,
    park: list[np.ndarray | None] | None = None,
    grip: float = 1.0,
    release: float | None = None,
    place_yaw: float | None = None,
    settle_s: float = 0.0,
) -> Generator[Move, Observation, None]:
    """Moves for one arm to pick at ``grasp_position`` (TCP point) and release at ``place_position``.

    The other arms move to ``park`` (their entries; None holds still) during
    the approach and stay there. ``clearance_z`` is the travel height;
    ``pregrasp`` is the gripper command while approaching (a partly closed
    hand clears neighbours and bin walls: see :func:`pregrasp_command`);
    ``grip`` is the command while holding (below 1 for a lighter squeeze);
    ``release`` the command that lets go (default ``pregrasp``; a narrower
    opening lets a task place items closer to walls and neighbours);
    ``place_yaw`` turns the tool on the way to the target (default: it keeps ``yaw``);
    ``settle_s`` holds the open hand at the grasp point, within 3 mm, that long before closing: fingers
    that close on the item while the arm still descends drag it into the support (a protective stop
    of the item against the floor). Yields the eight stages: above item, descend, close, lift, above target,
    descend, open, retreat.
    """
    p = perturbation or Perturbation()
    R_pick = top_down_rotation(yaw)
    R_place = R_pick if place_yaw is None else top_down_rotation(place_yaw)
    fast = p.speed_scale

    def move(pos, grip, speed=0.3, dwell=0.0, tol=0.008, label="", idle=None, R=R_pick):
        positions = list(idle) if idle is not None else [None] * n_arms
        rotations = [None] * n_arms
        grips = [0.0] * n_arms
        positions[arm] = np.asarray(pos, dtype=float)
        rotations[arm] = R
        grips[arm] = grip
        return Move(positions, rotations, grips, speed=speed * fast, dwell_s=dwell,
                    tolerance=tol * (3.0 if fast > 1.5 else 1.0), label=label)

    grasp = np.asarray(grasp_position, dtype=float) + np.asarray(p.grasp_offset)
    grasp[2] -= p.press_into_table
    above = grasp.copy()
    above[2] = clearance_z
    target = np.asarray(p.place_override if p.place_override is not None else place_position, dtype=float)
    above_target = target.copy()
    above_target[2] = clearance_z
    idle = None
    if park is not None:
        idle = [None if j == arm else (None if park[j] is None else np.asarray(park[j], float)) for j in range(n_arms)]
    yield move(above, pregrasp, speed=0.4, label="approach", idle=idle)
    yield move(grasp, pregrasp, speed=0.15, tol=0.003 if settle_s else 0.005, dwell=settle_s, label="descend")
    yield move(grasp, grip, speed=0.05, dwell=0.5, tol=0.02, label="close")
    yield move(above, grip, speed=0.25, tol=0.015, label="lift")
    if p.release_early:
        midway = (above + above_target) / 2
        yield move(midway, grip, speed=0.3, tol=0.02, label="transport")
        yield move(midway, 0.0, speed=0.05, dwell=0.4, tol=0.03, label="release early")
    yield move(above_target, grip, speed=0.3, tol=0.015, label="transport", R=R_place)
    yield move(target, grip, speed=0.15, tol=0.01, label="lower", R=R_place)
    # Release to the approach opening, not wide open: open fingers near a bin wall would press on it.
    let_go = pregrasp if release is None else release
    yield move(target, let_go, speed=0.05, dwell=0.4, tol=0.03, label="release", R=R_place)
    yield move(above_target, let_go, speed=0.3, tol=0.02, label="retreat", R=R_place)


def park_positions(ee_positions: np.ndarray, active: int, workspace, push: float = 0.15, lift: float = 0.05
                   ) -> list[np.ndarray | None]:
    """Where the idle arms wait: their current position pushed ``push`` away from the active arm
    (along y) and ``lift`` up, inside the workspace box, so they leave the active arm's path clear."""
    out: list[np.ndarray | None] = []
    for j, p in enumerate(ee_positions):
        if j == active:
            out.append(None)
            continue
        side = np.sign(p[1] - ee_positions[active][1]) or 1.0
        out.append(workspace.clip(p + np.array([0.0, side * push, lift])))
    return out


def geom_world_half_extents(model, data, geoms: np.ndarray) -> np.ndarray:
    """(n, 3) half extents of each geom's world-axis-aligned bounding box.

    A box of half sizes ``s`` rotated by ``R`` spans ``|R| s`` along the world
    axes; a cylinder of radius ``r`` and half length ``h`` along its axis
    ``a`` spans ``|a_i| h + r sqrt(1 - a_i^2)`` along world axis ``i`` (its
    end discs), a capsule ``|a_i| h + r``; anything else its bounding sphere.
    """
    geoms = np.asarray(geoms, dtype=int)
    R = data.geom_xmat[geoms].reshape(-1, 3, 3)
    size = model.geom_size[geoms]
    kind = model.geom_type[geoms]
    out = np.repeat(model.geom_rbound[geoms][:, None], 3, axis=1)
    axis = np.abs(R[:, :, 2])  # the geom's local z in world coordinates, per world axis
    box = kind == mujoco.mjtGeom.mjGEOM_BOX
    out[box] = np.einsum("nij,nj->ni", np.abs(R[box]), size[box])
    cyl = kind == mujoco.mjtGeom.mjGEOM_CYLINDER
    out[cyl] = axis[cyl] * size[cyl, 1:2] + size[cyl, 0:1] * np.sqrt(np.clip(1 - axis[cyl] ** 2, 0, 1))
    cap = kind == mujoco.mjtGeom.mjGEOM_CAPSULE
    out[cap] = axis[cap] * size[cap, 1:2] + size[cap, 0:1]
    sphere = kind == mujoco.mjtGeom.mjGEOM_SPHERE
    out[sphere] = size[sphere, 0:1]
    return out


def pile_top(scene, center_xy: np.ndarray, radius: float, floor_z: float, exclude: tuple[int, ...] = (),
             box: tuple[float, float, float] | None = None) -> float:
    """Height of the highest object surface over the disc of ``radius`` about ``center_xy``, or ``floor_z``.

    With ``box = (half_x, half_y, angle)`` the footprint is that rectangle about ``center_xy``
    instead, its x axis at ``angle`` from world x (a gripper housing); ``radius`` is then unused.

    An expert releases an item above this, not above the bare floor: a screw
    lowered to 1 cm above a compartment floor with three screws lying there
    is driven into them by the arm (and them into the floor). ``exclude``
    lists object indices (:attr:`SceneIndex.object_bodies` order) to ignore,
    e.g. the item being placed. Uses each geom's world bounding box, which
    overestimates a tilted item's top by at most its radius: a release a few
    millimetres high is a shorter drop, a release too low a press.
    """
    index = scene.index
    geoms = np.flatnonzero((index.object_of_geom >= 0) & ~np.isin(index.object_of_geom, list(exclude)))
    if not len(geoms):
        return float(floor_z)
    centre = scene.data.geom_xpos[geoms]
    half = geom_world_half_extents(scene.model, scene.data, geoms)
    offset = centre[:, :2] - np.asarray(center_xy)[:2]
    if box is None:
        # The disc overlaps a box footprint where the distance from its centre to the box is below radius.
        over = np.linalg.norm(np.maximum(np.abs(offset) - half[:, :2], 0.0), axis=1) < radius
    else:
        c, s = np.cos(box[2]), np.sin(box[2])
        R = np.array([[c, -s], [s, c]])
        local = offset @ R  # rows: offsets in the rectangle's frame
        # Each footprint's extent along the rectangle's axes: |R|^T half (conservative). The abs of the
        # projection, |R^T half|, let the half extents cancel at a slant: a cup 6 cm beside a grasp at
        # 26 degrees reached 1.3 cm across instead of 3.7, and the housing came down on it (sorting
        # seed 1002: ``right | object_01`` 379 N).
        reach = half[:, :2] @ np.abs(R)
        over = np.all(np.abs(local) <= np.array(box[:2]) + reach, axis=1)
    tops = centre[over, 2] + half[over, 2]
    return float(max([floor_z, *tops[tops > floor_z - 0.05]])) if len(tops) else float(floor_z)


def grasp_height(center_z: float, support_z: float, tip_depth: float, clearance: float = 0.004) -> float:
    """TCP height for a top-down grasp of an item centred at ``center_z`` on a support at ``support_z``:
    the item's centre, unless that would drive the finger tips into the support."""
    return max(center_z, support_z + tip_depth + clearance)


PREGRASP_MARGIN = 0.025
"""How much wider than the item (m) the jaws open before a grasp (:func:`pregrasp_command`)."""


def pregrasp_command(item_width: float, stroke: float, margin: float = PREGRASP_MARGIN) -> float:
    """Gripper command (0 open .. 1 closed) that opens the jaws to ``item_width + margin``."""
    return float(np.clip(1.0 - (item_width + margin) / stroke, 0.0, 1.0))


def hold_command(item_width: float, stroke: float, max_force: float, squeeze_n: float) -> float:
    """Gripper command that holds an item ``item_width`` wide with about ``squeeze_n`` per finger.

    The project gripper's fingers are position servos that saturate at ``max_force`` once they lag the
    command by :data:`~cortex_sdk.robots.mjcf.GRIPPER_SATURATION_LAG` of the stroke; closed on the item
    (command ``1 - item_width / stroke``), a lag ``l`` squeezes with ``max_force * l / GRIPPER_SATURATION_LAG``.
    Why not the full command: a 120 N squeeze on a misaligned or still-descending grasp drives a light item
    into its support past the protective stop's 150 N, where a lighter one lets the pads slip.
    """
    lag = GRIPPER_SATURATION_LAG * min(squeeze_n / max_force, 1.0)
    return float(np.clip(1.0 - item_width / stroke + lag, 0.0, 1.0))


FINGER_HALF_THICKNESS = 0.008
"""Half of the project gripper's finger (robots/mjcf.py ``add_gripper``) from the pad's inner face to the
link's outer face (m)."""
FINGER_THICKNESS = 2 * FINGER_HALF_THICKNESS
FINGER_HALF_WIDTH = 0.011
"""Half width of that finger across the closing direction (m)."""


def wall_safe_offset(box, center_xy: np.ndarray, yaw: float, item_width: float, margin: float = 0.025,
                     finger_thickness: float = FINGER_THICKNESS, finger_half_width: float = FINGER_HALF_WIDTH,
                     step: float = 2.5e-4) -> float:
    r"""Shift :math:`\delta` (m, along :func:`closing_direction` ``(yaw)``) of a top-down grasp's centre
    from the item's centre that keeps the open fingers furthest from both the item and ``box``'s walls.

    Opened by ``margin`` (:func:`pregrasp_command`), the pads' inner faces stand at :math:`c \pm r\,d`
    with :math:`c = p + \delta d`, :math:`r` = (``item_width`` + margin) / 2, so each pad clears the
    item by :math:`r - |\delta| - w_i/2 = \text{margin}/2 - |\delta|`. Each finger's outer corners
    :math:`c \pm (r + t)\,d \pm w\,n` clear the inner wall faces by
    :math:`\min_i (h_i - |e_i|)`. The shift maximises the smaller of the two clearances over
    :math:`|\delta| \le \text{margin}/2` (searched on a grid of ``step``); away from the walls it is 0
    (the item clearance alone binds).
    Closing, the wall-side pad touches first and slides the item by :math:`|\delta|` towards the
    grasp centre (a push of about 1 N of friction).

    Why a shift and not a narrower opening: near a wall the default 2.5 cm margin put a finger on the
    bin's wall top (pick_place seed 50000: 610 N, a protective stop). Narrowed to 7 mm instead, each pad
    cleared the item by 3.5 mm, less than the deploy path reproduces: recorded expert actions replayed
    through it landed a pad on the item in 4 of those 5 validation seeds (50000-50019), and a cloned
    policy also chose the narrow level on seeds that did not need it. The shift keeps one opening (a
    cloned policy snaps its gripper command to the dataset's few levels,
    :data:`cortex_sdk.training.data.MAX_GRIPPER_LEVELS`) and moves only the grasp point, continuously.
    Over 5000 poses pick_place's reset draws (4.5 cm from the walls), the smaller clearance is at least
    3.6 mm and at least 5.5 mm in 95 % of them (3.5 mm in every narrowed pose before).
    """
    d = closing_direction(yaw)
    n = np.array([-d[1], d[0]])
    half = np.asarray(box.inner_half, dtype=float)
    e0 = np.asarray(center_xy, dtype=float)[:2] - box.center[:2]
    r = (item_width + margin) / 2
    steps = int(round(margin / 2 / step))
    deltas = step * np.arange(-steps, steps + 1)  # exactly 0 in the middle
    corners = np.array([s * (r + finger_thickness) * d + b * finger_half_width * n for s in (1, -1) for b in (1, -1)])
    # (deltas, corners, 2): each corner's position relative to the box centre for each shift.
    pos = e0 + deltas[:, None, None] * d + corners[None]
    wall = (half - np.abs(pos)).min(axis=(1, 2))
    item = margin / 2 - np.abs(deltas)
    score = np.minimum(wall, item)
    best = np.flatnonzero(score >= score.max() - 1e-12)
    return float(deltas[best[np.argmin(np.abs(deltas[best]))]])  # the smallest shift among the best


PICK_PLACE_FAILURES = ("grasp_offset", "rushed_approach", "early_release", "collision_path", "wrong_bin")
"""Failure modes every pick-and-place style task can inject through :func:`pick_place_perturbation`."""


def pick_place_perturbation(failure: str, rng: np.random.Generator, wrong_place: np.ndarray) -> Perturbation:
    """The :class:`Perturbation` for one of :data:`PICK_PLACE_FAILURES`.

    ``grasp_offset``: 2.5 to 4 cm off along the gripper's open axis and 2 cm
    high (the item slips or is pushed); ``rushed_approach``: 3x speed with
    loose tolerances; ``early_release``: opens mid-transport;
    ``collision_path``: drives 6 cm below the grasp point into the bin floor;
    ``wrong_bin``: releases at ``wrong_place``.
    """
    if failure == "grasp_offset":
        return Perturbation(grasp_offset=(float(rng.choice([-1, 1]) * rng.uniform(0.025, 0.04)), 0.0, 0.02))
    if failure == "rushed_approach":
        return Perturbation(speed_scale=3.0)
    if failure == "early_release":
        return Perturbation(release_early=True)
    if failure == "collision_path":
        return Perturbation(press_into_table=0.06)
    if failure == "wrong_bin":
        return Perturbation(place_override=np.asarray(wrong_place, dtype=float))
    check_failure_mode(failure, PICK_PLACE_FAILURES, "pick_place_perturbation")
    raise AssertionError(f"{failure!r} is in PICK_PLACE_FAILURES but has no perturbation")


def object_yaw(scene, name: str) -> float:
    """Yaw of body ``name`` about world z, folded to [-pi/2, pi/2) (boxes and cylinders repeat every half turn)."""
    R = scene.data.body(name).xmat.reshape(3, 3)
    return float(wrap_angle(np.arctan2(R[1, 0], R[0, 0]), np.pi))


class ReplanningExpert(WaypointExpert):
    """A :class:`WaypointExpert` that starts its plan afresh after every intervention.

    An intervention (re-homing, an item returned) invalidates the goals
    planned before it; the new plan is computed from the scene as it is now.
    ``scene`` is the simulation (anything with an ``interventions`` list).
    """

    def __init__(self, plan: Callable[[], Plan], scene, **kwargs):
        super().__init__(plan, **kwargs)
        self.scene = scene
        self._interventions_seen = len(scene.interventions)

    def __call__(self, obs: Observation) -> np.ndarray:
        count = len(self.scene.interventions)
        if count != self._interventions_seen:
            self._interventions_seen = count
            self._plan, self.goal, self.finished = None, None, False
        return super().__call__(obs)


def wrist_safe_yaw(scene, arm, yaw: float, points, margin: float = 0.8) -> float:
    """``yaw`` or ``yaw + pi`` (the jaws are symmetric): whichever keeps the last wrist joint inside its range.

    A top-down tool's yaw is the shoulder pan less the last wrist joint (plus a constant), and the
    differential IK follows the wrist continuously: turned from one shoe's yaw to the next, the wrist
    can end up near a full turn, and the pan's change on the way to the bin then drives it into its
    limit (shoebox seed 1000: ``right_wrist_3_joint`` at -2 pi, the transport stalled at y = -0.356 until the
    deadlock detector stopped it). The wrist angle at each of ``points`` is predicted from its angle now,
    the tool's turn (the shortest one, as a :class:`Move` turns) and the pan's change (the TCP's bearing
    from the arm's base); the other yaw is taken only when ``yaw``'s comes within ``margin`` (rad) of
    the limit and the other's does not come as close.
    """
    spec = scene.embodiment.arms[arm]
    try:
        pan_joint, wrist = scene.model.joint(spec.joints[0]), scene.model.joint(spec.joints[-1])
        base = scene.data.body(spec.base_frame).xpos
    except (KeyError, IndexError):
        return yaw
    if not bool(np.asarray(wrist.limited).ravel()[0]):
        return yaw
    limit = float(min(abs(wrist.range[0]), abs(wrist.range[1])))
    T = scene.ee_poses()[arm]
    yaw_now = float(np.arctan2(-T[0, 1], T[1, 1]))
    w_now = float(scene.data.qpos[wrist.qposadr[0]])

    def bearing(p):
        return float(np.arctan2(p[1] - base[1], p[0] - base[0]))

    def worst(candidate):
        turn = (candidate - yaw_now + np.pi) % (2 * np.pi) - np.pi
        return max(abs(w_now + bearing(p) - bearing(T[:3, 3]) - turn) for p in points)

    other = yaw + np.pi if yaw < 0 else yaw - np.pi
    if worst(yaw) > limit - margin and worst(other) < worst(yaw):
        return other
    return yaw


def closing_direction(yaw: float) -> np.ndarray:
    """World xy direction the fingers close along for :func:`top_down_rotation` ``(yaw)``."""
    return np.array([-np.sin(yaw), np.cos(yaw)])


def finger_clearance(
    center_xy: np.ndarray, yaw: float, half_span: float, obstacles: np.ndarray, walls=None
) -> float:
    """Free space (m) around the two open fingers of a top-down grasp.

    The fingers stand at ``center_xy +- half_span * closing_direction(yaw)``;
    ``obstacles`` is ``(n, 3)`` of ``(x, y, radius)`` (neighbouring items),
    ``walls`` an optional :class:`~cortex_sdk.sim.objects.Bin` whose inner
    walls bound the fingers. Larger is safer; negative means a finger would
    land on something.
    """
    d = closing_direction(yaw)
    best = np.inf
    for sign in (1.0, -1.0):
        finger = np.asarray(center_xy, dtype=float) + sign * half_span * d
        if len(obstacles):
            gaps = np.linalg.norm(obstacles[:, :2] - finger, axis=1) - obstacles[:, 2]
            best = min(best, float(gaps.min()))
        if walls is not None:
            best = min(best, float(np.min(walls.inner_half - np.abs(finger - walls.center[:2]))))
    return best
