"""Scene assembly: one embodiment and one task in one MuJoCo model.

The embodiment supplies the robot as an MjSpec (its bases already placed in
the world frame); this module adds the room (floor, table, lights, the fixed
scene camera, physics options), the task adds its objects
(:meth:`~cortex_sdk.contract.Task.build_scene`), and the result is compiled
once. :class:`SceneIndex` then sorts every geom into robot links (per arm,
with the gripper and fingers marked), static environment and free objects, so
telemetry can classify contacts the way deployment telemetry would.

World convention: the table top is the plane ``z = TABLE_TOP_Z`` = 0 and
spans the xy extent of the embodiment's workspace box (plus a margin); tasks
place their objects on it, inside the workspace box, so they are in reach.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import mujoco
import numpy as np

from cortex_sdk.config import Config, require
from cortex_sdk.contract import Embodiment, SceneLayout, TableLayout, Task
from cortex_sdk.errors import SimulationError
from cortex_sdk.sim.randomize import RandomizeLevel, check_level

TABLE_TOP_Z = 0.0
TABLE_BODY = "table"
SCENE_CAMERA = "scene"


@dataclasses.dataclass
class SimConfig(Config):
    """Simulation settings. The physics step divides the control period exactly."""

    control_hz: float = 30.0
    physics_substeps: int = 20
    """Physics steps per control step: 30 Hz x 20 = 600 Hz, a 1.67 ms step."""
    camera_width: int = 96
    camera_height: int = 96
    observation_mode: Literal["rgb", "state"] = "rgb"
    """``state`` adds the privileged object state (poses and categories) to observations."""
    render: bool = True
    """Render the policy cameras each control step (experts and telemetry do not need them)."""
    replan_ticks: int = 6
    """Ticks of each controller chunk that :func:`~cortex_sdk.sim.env.run_trial` and collection execute
    before asking for the next (the deploy loop's rhythm: a new chunk arrives before the running one
    ends). The rest of the chunk is lookahead: a chunk run to its end brings the stream to rest."""
    table_margin: float = 0.15
    table_thickness: float = 0.04
    table_height: float = 0.75
    randomize: RandomizeLevel = "none"
    """Robustness variation drawn at every reset (:mod:`cortex_sdk.sim.randomize`): ``none`` (the nominal
    scene, untouched), ``light`` or ``full``."""

    def __post_init__(self) -> None:
        check_level(self.randomize, "sim.randomize")
        require(self.control_hz > 0, f"sim.control_hz = {self.control_hz} must be > 0")
        require(self.physics_substeps >= 1, "sim.physics_substeps must be >= 1")
        require(isinstance(self.replan_ticks, int) and self.replan_ticks >= 1,
                f"sim.replan_ticks = {self.replan_ticks!r} must be an integer >= 1")
        require(
            self.timestep <= 0.002 + 1e-12,
            f"sim physics step {self.timestep * 1e3:.2f} ms exceeds 2 ms; raise physics_substeps",
        )
        require(16 <= self.camera_width <= 1024 and 16 <= self.camera_height <= 1024,
                "sim camera resolution must be within 16..1024 pixels")

    @property
    def control_dt(self) -> float:
        return 1.0 / self.control_hz

    @property
    def timestep(self) -> float:
        return self.control_dt / self.physics_substeps


def table_layout(embodiment: Embodiment, margin: float = 0.15) -> TableLayout:
    box = embodiment.limits.workspace
    center = (box.lower[:2] + box.upper[:2]) / 2
    half = (box.upper[:2] - box.lower[:2]) / 2 + margin
    return TableLayout(center=center, half_size=half, top_z=TABLE_TOP_Z)


def _look_at_xyaxes(eye: np.ndarray, target: np.ndarray) -> list[float]:
    """Camera x and y axes (MuJoCo looks along -z) for a camera at ``eye`` facing ``target``."""
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return [*right, *up]


def add_room(spec: mujoco.MjSpec, embodiment: Embodiment, config: SimConfig) -> TableLayout:
    """Physics options, floor, table, lights and the fixed scene camera."""
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0  # stiffer friction cone: grasps hold by friction without slip creep
    spec.visual.quality.shadowsize = 0  # policy cameras: no shadows, no multisampling (20x faster)
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, config.camera_width, 640)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, config.camera_height, 480)

    layout = table_layout(embodiment, config.table_margin)
    world = spec.worldbody
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[4, 4, 0.1],
        pos=[0, 0, TABLE_TOP_Z - config.table_height], rgba=[0.55, 0.55, 0.5, 1],
    )
    table = world.add_body(name=TABLE_BODY, pos=[*layout.center, TABLE_TOP_Z - config.table_thickness / 2])
    table.add_geom(
        name="table_top", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[*layout.half_size, config.table_thickness / 2], rgba=[0.62, 0.5, 0.38, 1],
        friction=[1.0, 0.005, 0.0001],
    )
    world.add_light(name="key", pos=[*layout.center, 2.5], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7])
    world.add_light(name="fill", pos=[layout.center[0] + 1.5, layout.center[1], 1.5],
                    dir=[-1, 0, -1], diffuse=[0.3, 0.3, 0.3])

    # Fixed scene camera: across the table from the robot (which works towards +x), above it,
    # looking back at the table centre, so grasps face the camera.
    target = np.array([*layout.center, TABLE_TOP_Z])
    reach = float(max(layout.half_size))
    eye = target + np.array([1.0, 0.0, 1.1]) * (0.9 * reach + 0.45)
    cam = world.add_camera(name=SCENE_CAMERA, pos=eye.tolist(), fovy=55.0)
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = _look_at_xyaxes(eye, target)
    return layout


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Geom and body classes of a compiled scene.

    ``arm_of_geom[g]`` is the arm index of a robot geom and -1 otherwise;
    ``gripper_geom`` marks geoms the arm's last joint carries beyond its own link
    (flange, gripper, fingers);
    ``finger_of_geom`` is, for a geom moved by a gripper (finger) joint, the body
    id of that finger's root, and -1 otherwise;
    ``robot_geom`` marks every geom of the robot (arms, torso, legs, base);
    ``static_geom`` everything fixed that is not the robot (table, bins, floor);
    ``object_bodies`` lists bodies with a free joint (the task's movable items).
    """

    arm_of_geom: np.ndarray
    gripper_geom: np.ndarray
    finger_of_geom: np.ndarray
    robot_geom: np.ndarray
    static_geom: np.ndarray
    structural: np.ndarray
    """(nbody, nbody): pairs of robot bodies whose contact is part of the design."""
    object_bodies: tuple[int, ...]
    object_of_geom: np.ndarray
    robot_qpos: np.ndarray
    robot_qvel: np.ndarray
    finger_joints: tuple[tuple[int, ...], ...]

    @staticmethod
    def build(model: mujoco.MjModel, embodiment: Embodiment, robot_bodies: frozenset[str]) -> "SceneIndex":
        n_arms = len(embodiment.arms)
        arm_of_body = np.full(model.nbody, -1)
        gripper_body = np.zeros(model.nbody, dtype=bool)
        robot_qpos, robot_qvel = [], []
        for name in embodiment.joint_names:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise SimulationError(
                    f"embodiment {embodiment.name!r}: joint {name!r} is in its limits but not in its MuJoCo model"
                )
            robot_qpos.append(model.jnt_qposadr[jid])
            robot_qvel.append(model.jnt_dofadr[jid])
        arm_joint = {name: i for i, arm in enumerate(embodiment.arms) for name in arm.joints}
        for arm in embodiment.arms:
            _body_of_frame(model, arm.ee_frame, embodiment.name)  # fail early on a missing frame
        # The gripper is everything the arm's last joint carries beyond its own link (flange,
        # mount, housing, fingers, TCP): contact there is handling, contact elsewhere is a collision.
        wrist_bodies = {
            int(model.jnt_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, arm.joints[-1])])
            for arm in embodiment.arms
        }
        finger_root = np.full(model.nbody, -1)
        # Bodies come in tree order (parents first): inherit arm, gripper and finger membership.
        for b in range(1, model.nbody):
            parent = model.body_parentid[b]
            arm_of_body[b] = arm_of_body[parent]
            gripper_body[b] = gripper_body[parent] or parent in wrist_bodies
            finger_root[b] = finger_root[parent]
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                if name in arm_joint:
                    arm_of_body[b] = arm_joint[name]
                elif gripper_body[b] and arm_of_body[b] >= 0:
                    finger_root[b] = b  # a gripper joint that is not an arm joint moves a finger
        finger_joints = []
        for i in range(n_arms):
            finger_joints.append(tuple(
                j for j in range(model.njnt)
                if finger_root[model.jnt_bodyid[j]] == model.jnt_bodyid[j]
                and arm_of_body[model.jnt_bodyid[j]] == i
            ))
        free = [
            b for b in range(model.nbody)
            if model.body_jntnum[b] == 1 and model.jnt_type[model.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE
        ]
        object_of_body = np.full(model.nbody, -1)
        for i, b in enumerate(free):
            object_of_body[b] = i
        # A body carried by a free body (welded, or hinged like the plates of a paper sheet) is part
        # of that object: squeezing it is handling, not pressing on the environment.
        for b in range(1, model.nbody):
            if object_of_body[b] < 0:
                object_of_body[b] = object_of_body[model.body_parentid[b]]
        gb = model.geom_bodyid
        arm_of_geom = arm_of_body[gb]
        object_of_geom = object_of_body[gb]
        robot_body = np.array([model.body(b).name in robot_bodies for b in range(model.nbody)])
        robot_geom = robot_body[gb]
        # Bodies so close in the kinematic tree (up to grandparent, or siblings) that their
        # collision meshes touch by construction: such contacts are not self-collisions.
        parent = model.body_parentid
        structural = np.zeros((model.nbody, model.nbody), dtype=bool)
        for b in range(model.nbody):
            for other in {parent[b], parent[parent[b]]}:
                structural[b, other] = structural[other, b] = True
            structural[b, parent == parent[b]] = True
            structural[parent == parent[b], b] = True
        return SceneIndex(
            arm_of_geom=arm_of_geom,
            gripper_geom=gripper_body[gb] & (arm_of_geom >= 0),
            finger_of_geom=np.where(arm_of_geom >= 0, finger_root[gb], -1),
            robot_geom=robot_geom,
            static_geom=~robot_geom & (object_of_geom < 0),
            structural=structural,
            object_bodies=tuple(free),
            object_of_geom=object_of_geom,
            robot_qpos=np.array(robot_qpos, dtype=int),
            robot_qvel=np.array(robot_qvel, dtype=int),
            finger_joints=tuple(finger_joints),
        )


def _body_of_frame(model: mujoco.MjModel, frame: str, embodiment: str) -> int:
    """The MuJoCo body carrying an end-effector frame (a body or a site of that name)."""
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, frame)
    if bid >= 0:
        return bid
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, frame)
    if sid >= 0:
        return int(model.site_bodyid[sid])
    raise SimulationError(
        f"embodiment {embodiment!r}: end-effector frame {frame!r} is neither a body nor a site of its MuJoCo model"
    )


def build_scene(
    embodiment: Embodiment, task: Task, config: SimConfig
) -> tuple[mujoco.MjModel, TableLayout, frozenset[str], SceneLayout]:
    """Robot + room + task objects, compiled; also the names of the robot's own bodies and the
    task's :class:`~cortex_sdk.contract.SceneLayout` for this scene (the simulation holds it).

    The pairing is :func:`cortex_sdk.registry.check_pairing`'s to decide (a
    ConfigError); a scene that fails to build or compile is a SimulationError
    naming the culprit.
    """
    from cortex_sdk import registry

    registry.check_pairing(task, embodiment)
    spec = embodiment.mujoco_spec()
    robot_bodies = frozenset(b.name for b in spec.bodies if b.name and b.name != "world")
    table = add_room(spec, embodiment, config)
    layout = task.build_scene(spec, table, embodiment)
    if layout is None:  # a plugin written before layouts: it gets the base one
        layout = SceneLayout(table=table, workspace=embodiment.limits.workspace)
    elif not isinstance(layout, SceneLayout):
        raise SimulationError(
            f"task {task.name!r}: build_scene returned a {type(layout).__name__}; return a frozen "
            "cortex_sdk.contract.SceneLayout (or a dataclass extending it), or None"
        )
    from cortex_sdk.sim.objects import harden_contacts

    harden_contacts(spec)  # light items stay on (not in) what they touch: see objects.item_contact
    try:
        model = spec.compile()
    except Exception as exc:
        raise SimulationError(
            f"scene of task {task.name!r} on embodiment {embodiment.name!r} failed to compile: {exc}"
        ) from exc
    return model, table, robot_bodies, layout
