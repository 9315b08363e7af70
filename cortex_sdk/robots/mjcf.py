r"""MuJoCo models of robots, built with :class:`mujoco.MjSpec` from assembled URDF text.

* :func:`spec_from_urdf` loads URDF text with the compiler options the SDK
  needs, placed inside a ``<mujoco><compiler/></mujoco>`` element of the URDF:
  ``fusestatic="false"`` keeps fixed frames (``tool0``, the TCP) as bodies;
  ``strippath="false"`` keeps the absolute mesh paths written by
  :func:`cortex_sdk.robots.urdf.assemble_urdf`; visuals are discarded (the
  collision meshes are drawn), and meshes over :data:`MAX_MESH_FACES` triangles
  are decimated (:func:`simplify_meshes`).
* :func:`add_position_actuators` gives every arm joint a position servo
  (``kp``, ``kv``, torque bound from the URDF effort) and
  :func:`enable_gravity_compensation` sets ``gravcomp = 1`` on the robot's
  bodies, as a real arm controller compensates gravity.
* :func:`add_parallel_gripper` writes this project's parallel-jaw gripper (see
  :class:`GripperConfig`), :func:`add_wrist_camera` and
  :func:`add_wrist_force_torque` the wrist sensors.

Gripper frame: ``+z`` is the approach direction (out of the flange), the
fingers slide along ``+-y``; the tool centre point (TCP) is the centre
between the finger pads, ``tcp_offset`` along ``+z`` from the mount.
"""

from __future__ import annotations

import dataclasses
import functools
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from pathlib import Path

import mujoco
import numpy as np

from cortex_sdk.config import Config, require
from cortex_sdk.contract import CameraSpec, GripperSpec
from cortex_sdk.errors import SimulationError

COMPILER_OPTIONS = {
    "fusestatic": "false",
    "strippath": "false",
    "discardvisual": "true",
    "balanceinertia": "true",
    "angle": "radian",
}


MAX_MESH_FACES = 1200
"""Triangles a robot mesh keeps (a cap above the UR arms' largest mesh, 1176, so their models are
unchanged). Why: MuJoCo draws every triangle on the CPU rasteriser (Mesa llvmpipe); the
humanoid's meshes hold 170 000 triangles (17 000 to 19 000 in the large ones) and rendering was
80 % of its collection time. Decimated to 60 000 a 96 px frame of the robot costs 27.6 ms
against 105.7 ms (3.8x; `python benchmarks/meshes.py`, interleaved in one process on 2 shared
cores at load 7). Collisions use each mesh's convex hull, which decimation barely moves
(tests/test_robots_meshes.py)."""


def spec_from_urdf(urdf_text: str, max_mesh_faces: int | None = MAX_MESH_FACES) -> mujoco.MjSpec:
    """An MjSpec of URDF text, with :data:`COMPILER_OPTIONS` injected into the URDF and its
    meshes capped at ``max_mesh_faces`` triangles (None keeps them as they are)."""
    root = ET.fromstring(urdf_text)
    for old in root.findall("mujoco"):
        root.remove(old)
    block = ET.Element("mujoco")
    ET.SubElement(block, "compiler", COMPILER_OPTIONS)
    root.insert(0, block)
    try:
        spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))
    except ValueError as exc:
        raise SimulationError(f"MuJoCo could not read the robot URDF ({exc})") from None
    if max_mesh_faces is not None:
        simplify_meshes(spec, max_mesh_faces)
    exclude_static_parent_contacts(spec)
    return spec


def is_static(body: mujoco.MjsBody) -> bool:
    """True when neither the body nor any ancestor has a joint: it never moves (welded to the world)."""
    while body is not None and body.name != "world":
        if body.joints:
            return False
        body = body.parent
    return True


def first_moving_bodies(spec: mujoco.MjSpec) -> list[mujoco.MjsBody]:
    """Bodies with a joint whose parent never moves: each arm's first link, turning on its fixed base."""
    return [b for b in spec.bodies if b.joints and b.parent is not None and is_static(b.parent)]


def exclude_static_parent_contacts(spec: mujoco.MjSpec) -> int:
    """Exclude contacts between each jointed link and a parent that does not move; returns how many.

    MuJoCo already ignores contacts between a body and its parent (``filterparent``), but not
    when the parent is welded to the world: there the first arm link and the fixed base it turns
    on are two colliding bodies. Where their meshes touch (the Kinova Jaco's shoulder ring sits
    on its base), the contact friction locks the first joint and the arm cannot turn. A joint's
    two links never collide with each other on a real robot, so the pair is excluded.
    """
    count = 0
    for body in first_moving_bodies(spec):
        if body.parent.name != "world":
            spec.add_exclude(bodyname1=body.parent.name, bodyname2=body.name)
            count += 1
    return count


STL_RECORD = np.dtype([("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])
"""One triangle of a binary STL file (after its 80-byte header and uint32 count)."""


def read_stl(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (V, 3) float64, faces (F, 3) int64)`` of a binary or ASCII STL file, shared
    vertices merged (STL stores three corners per triangle)."""
    raw = Path(path).read_bytes()
    count = int(np.frombuffer(raw, np.uint32, 1, 80)[0]) if len(raw) >= 84 else -1
    if len(raw) == 84 + 50 * count:
        corners = np.frombuffer(raw, STL_RECORD, count, 84)["corners"].reshape(-1, 3)
    else:
        words = raw.decode("ascii", errors="replace").split()
        at = [i for i, w in enumerate(words) if w == "vertex"]
        if not at:
            raise SimulationError(f"mesh {path} is neither a binary nor an ASCII STL file; re-export it as STL")
        corners = np.array([[float(words[i + k]) for k in (1, 2, 3)] for i in at])
    vertices, index = np.unique(corners.astype(np.float64), axis=0, return_inverse=True)
    return vertices, index.reshape(-1, 3).astype(np.int64)


def write_stl(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a binary STL of ``vertices (V, 3)`` and ``faces (F, 3)``; the inverse of :func:`read_stl`."""
    corners = np.asarray(vertices, dtype=np.float32)[np.asarray(faces, dtype=np.int64)]
    edges = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = edges / np.maximum(np.linalg.norm(edges, axis=1, keepdims=True), 1e-12)
    rows = np.zeros(len(corners), STL_RECORD)
    rows["normal"], rows["corners"] = normals, corners
    path = Path(path)
    path.write_bytes(b"cortex-sdk stl".ljust(80, b" ") + np.uint32(len(rows)).tobytes() + rows.tobytes())
    return path


def mesh_to_stl(source: str | Path, target: str | Path) -> Path:
    """Convert a mesh MuJoCo cannot read (COLLADA ``.dae``, the only collision mesh some URDFs
    ship) into a binary STL MuJoCo can, with Pinocchio's own collision library (coal, which reads
    it through assimp, exactly as Pinocchio builds its collision model from the same file).
    Raises :class:`SimulationError` naming the file when it cannot be read or holds no triangles."""
    import coal

    try:
        mesh = coal.MeshLoader().load(str(source), np.ones(3))
    except (RuntimeError, ValueError) as exc:
        raise SimulationError(f"mesh {source} cannot be read ({exc}); convert it to STL yourself") from None
    if mesh.num_tris == 0:
        raise SimulationError(f"mesh {source} holds no triangles; convert it to STL yourself")
    vertices = np.asarray(mesh.vertices(), dtype=np.float64).reshape(-1, 3)
    triangles = [mesh.tri_indices(i) for i in range(mesh.num_tris)]
    faces = np.array([(t[0], t[1], t[2]) for t in triangles], dtype=np.int64)
    return write_stl(target, vertices, faces)


MESH_EXTENT_TOLERANCE = 0.01
"""A decimation is kept only if no face of the mesh's bounding box moves by more than this
fraction of its largest side (quadric decimation can shave thin rims: 12 mm off a 36 cm link)."""


@functools.lru_cache(maxsize=64)
def _decimated(path: str, mtime: float, max_faces: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The coarsest of ``max_faces``, 2x, 4x, 8x that keeps the mesh's extent; None keeps the file."""
    import fast_simplification  # quadric edge-collapse decimation (the pyvista project's)

    vertices, faces = read_stl(path)
    box = np.stack([vertices.min(0), vertices.max(0)])
    tolerance = MESH_EXTENT_TOLERANCE * float((box[1] - box[0]).max())
    for target in (max_faces, 2 * max_faces, 4 * max_faces, 8 * max_faces):
        if len(faces) <= target:
            return None
        small_vertices, small_faces = fast_simplification.simplify(vertices, faces, target_count=target)
        moved = np.abs(np.stack([small_vertices.min(0), small_vertices.max(0)]) - box).max()
        if moved <= tolerance:
            return small_vertices, small_faces
    return None


def simplify_meshes(spec: mujoco.MjSpec, max_faces: int = MAX_MESH_FACES) -> int:
    """Replace every STL mesh of ``spec`` with more than ``max_faces`` triangles by its quadric
    decimation to ``max_faces`` (or the least multiple of it that keeps the mesh's extent within
    :data:`MESH_EXTENT_TOLERANCE`), vertices given inline, the mesh's scale kept; returns how many
    were replaced. Decimations are cached per file for the process."""
    replaced = 0
    for mesh in spec.meshes:
        if not mesh.file or Path(mesh.file).suffix.lower() != ".stl" or not Path(mesh.file).is_file():
            continue
        small = _decimated(mesh.file, Path(mesh.file).stat().st_mtime, max_faces)
        if small is None:
            continue
        vertices, faces = small
        mesh.file = ""
        mesh.uservert = vertices.astype(np.float32).reshape(-1).tolist()
        mesh.userface = faces.astype(np.int32).reshape(-1).tolist()
        replaced += 1
    return replaced


GRIPPER_SATURATION_LAG = 0.05
"""Command lag (fraction of the stroke) at which the project gripper's squeeze reaches ``max_force``: below it
the squeeze per finger is ``max_force * lag / GRIPPER_SATURATION_LAG`` (a position servo on the fingers)."""


@dataclasses.dataclass
class GripperConfig(Config):
    r"""The project's parallel-jaw gripper (sized like a common 85 mm industrial 2-finger gripper).

    Two slide fingers, coupled by an equality constraint :math:`q_b = q_a`, are
    driven by one position actuator on the fixed tendon
    :math:`L = \tfrac12 (q_a + q_b)` with gear :math:`1/q_{max}`
    (:math:`q_{max}` = stroke / 2), so the command is 0 (open) .. 1 (closed).
    The tendon force :math:`F` reaches each finger as
    :math:`f = \tfrac12 F / q_{max}`; the actuator force range is set so that
    :math:`f \le` ``max_force`` (the squeeze force on a held object).
    """

    stroke: float = 0.085
    """Full opening between the pads (m)."""
    max_force: float = 120.0
    """Squeeze force per finger at full command (N)."""
    mass: float = 0.9
    """Total mass (kg); 0.1 of it in the fingers."""
    palm_length: float = 0.07
    """Housing length along the approach axis (m)."""
    finger_length: float = 0.06
    tcp_offset: float = 0.11
    """Mount to TCP (pad centre) along +z (m)."""
    pad_friction: float = 1.2
    finger_armature: float = 1.0
    """Reflected drive inertia per finger (kg). It sets how stiff the pad contacts are:
    MuJoCo's soft contacts scale with the effective mass, and a bare 45 g finger
    would sink millimetres into what it squeezes."""
    closing_time: float = 0.3
    """Seconds to close fully at full force: finger damping ``c = max_force * closing_time / travel``."""

    def __post_init__(self) -> None:
        require(0.02 <= self.stroke <= 0.3, f"gripper.stroke = {self.stroke} m must lie in [0.02, 0.3]")
        require(self.max_force > 0, f"gripper.max_force = {self.max_force} N must be > 0")
        require(self.mass > 0, f"gripper.mass = {self.mass} kg must be > 0")
        require(
            self.palm_length < self.tcp_offset < self.palm_length + self.finger_length,
            "gripper.tcp_offset must lie between palm_length and palm_length + finger_length",
        )
        require(self.pad_friction > 0, "gripper.pad_friction must be > 0")
        require(self.closing_time > 0, "gripper.closing_time must be > 0")
        require(self.finger_armature >= 0, "gripper.finger_armature must be >= 0")

    @property
    def finger_travel(self) -> float:
        return self.stroke / 2.0

    @property
    def tip_depth(self) -> float:
        """Finger tips beyond the TCP along the approach axis (m)."""
        return self.palm_length + self.finger_length - self.tcp_offset


def _box(body: mujoco.MjsBody, name: str, half: Iterable[float], pos: Iterable[float], **kw) -> mujoco.MjsGeom:
    geom = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), **kw)
    return geom


def add_parallel_gripper(
    spec: mujoco.MjSpec, parent: str, prefix: str, config: GripperConfig | None = None
) -> GripperSpec:
    """Attach the parallel-jaw gripper to body ``parent``; names start with ``prefix``.

    Creates bodies ``{p}gripper``, ``{p}finger_a``, ``{p}finger_b``, slide joints
    ``{p}finger_a_joint``/``{p}finger_b_joint``, tendon ``{p}grip``, actuator
    ``{p}gripper`` (ctrl 0 open .. 1 closed) and touch sensors
    ``{p}finger_a_touch``/``{p}finger_b_touch`` on the pads.
    """
    cfg = config or GripperConfig()
    mount = spec.body(parent)
    if mount is None:
        raise SimulationError(f"cannot attach the gripper: the MuJoCo model has no body {parent!r}")
    p = prefix
    travel = cfg.finger_travel
    finger_mass = 0.05 * cfg.mass
    housing = mount.add_body(name=f"{p}gripper")
    half_w = travel + 0.02
    _box(
        housing, f"{p}gripper_housing", (0.03, half_w, cfg.palm_length / 2), (0, 0, cfg.palm_length / 2),
        mass=cfg.mass - 2 * finger_mass, rgba=[0.15, 0.15, 0.17, 1],
    )
    housing.add_site(name=f"{p}gripper_ft", pos=[0, 0, 0])
    pad_half_len = 0.45 * cfg.finger_length / 2
    pad_z = cfg.tcp_offset - cfg.palm_length  # pad centre, in finger coordinates
    for side, sign in (("a", 1.0), ("b", -1.0)):
        finger = housing.add_body(name=f"{p}finger_{side}", pos=[0, sign * travel, cfg.palm_length])
        finger.add_joint(
            name=f"{p}finger_{side}_joint", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, -sign, 0],
            range=[0.0, travel], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=cfg.max_force * cfg.closing_time / travel, armature=cfg.finger_armature,
        )
        # Finger body behind the pad; the pad's inner face is at finger y = 0.
        _box(
            finger, f"{p}finger_{side}_link", (0.011, 0.006, cfg.finger_length / 2),
            (0, sign * 0.010, cfg.finger_length / 2), mass=finger_mass * 0.8, rgba=[0.3, 0.3, 0.32, 1],
        )
        _box(
            finger, f"{p}finger_{side}_pad", (0.011, 0.002, pad_half_len), (0, sign * 0.002, pad_z),
            mass=finger_mass * 0.2, rgba=[0.1, 0.1, 0.1, 1], condim=4,
            friction=[cfg.pad_friction, 0.02, 0.002], solref=[0.004, 1.0], solimp=[0.99, 0.999, 0.0005, 0.5, 2],
        )
        finger.add_site(
            name=f"{p}finger_{side}_pad_site", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.012, 0.004, pad_half_len + 0.001], pos=[0, sign * 0.001, pad_z], rgba=[0, 1, 0, 0.2],
        )
        spec.add_sensor(
            name=f"{p}finger_{side}_touch", type=mujoco.mjtSensor.mjSENS_TOUCH,
            objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"{p}finger_{side}_pad_site",
        )
    spec.add_equality(
        name=f"{p}finger_coupling", type=mujoco.mjtEq.mjEQ_JOINT,
        name1=f"{p}finger_b_joint", name2=f"{p}finger_a_joint", data=[0, 1, 0, 0, 0] + [0] * 7,
        solref=[0.005, 1.0],
    )
    tendon = spec.add_tendon(name=f"{p}grip")
    tendon.wrap_joint(f"{p}finger_a_joint", 0.5)
    tendon.wrap_joint(f"{p}finger_b_joint", 0.5)
    gear = 1.0 / travel
    force_range = 2.0 * cfg.max_force / gear  # per-finger force = 0.5 * gear * F
    act = spec.add_actuator(
        name=f"{p}gripper", trntype=mujoco.mjtTrn.mjTRN_TENDON, target=f"{p}grip",
        gear=[gear, 0, 0, 0, 0, 0], ctrlrange=[0.0, 1.0], ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
        forcerange=[-force_range, force_range], forcelimited=mujoco.mjtLimited.mjLIMITED_TRUE,
    )
    # Saturate at full force once the fingers lag the command by GRIPPER_SATURATION_LAG of the stroke.
    act.set_to_position(kp=force_range / GRIPPER_SATURATION_LAG, kv=0.0)
    return GripperSpec(
        actuator=f"{p}gripper", stroke=cfg.stroke, max_force=cfg.max_force,
        touch_sensors=(f"{p}finger_a_touch", f"{p}finger_b_touch"),
        tip_depth=cfg.tip_depth,
    )


def add_gripper_proxy(spec: mujoco.MjSpec, parent: str, prefix: str, config: GripperConfig | None = None) -> str:
    """A joint-less box enclosing the open gripper, for IK collision avoidance; returns the geom name."""
    cfg = config or GripperConfig()
    length = cfg.palm_length + cfg.finger_length
    body = spec.body(parent)
    if body is None:
        raise SimulationError(f"cannot add a gripper proxy: no body {parent!r}")
    name = f"{prefix}gripper_proxy"
    _box(body, name, (0.03, cfg.finger_travel + 0.02, length / 2), (0, 0, length / 2), mass=0.0, rgba=[1, 0.5, 0, 0.3])
    return name


def add_wrist_camera(spec: mujoco.MjSpec, parent: str, camera: CameraSpec, offset: float = 0.07) -> None:
    """An RGB camera on the gripper housing, beside the fingers, looking along the approach axis.

    A MuJoCo camera looks along its own ``-z`` with ``+y`` up: rotating it by
    pi about ``x`` points it along the gripper's ``+z``; it sits ``offset``
    off the finger plane (``-x``) and is tilted 12 degrees towards the TCP.
    """
    body = spec.body(parent)
    if body is None:
        raise SimulationError(f"cannot add camera {camera.name!r}: no body {parent!r}")
    tilt = np.deg2rad(12.0)
    # Rotation pi about x, then tilt about the camera's own y so the view leans towards +x.
    q_flip = np.array([0.0, 1.0, 0.0, 0.0])
    q_tilt = np.array([np.cos(-tilt / 2), 0.0, np.sin(-tilt / 2), 0.0])
    from cortex_sdk.control.rotations import quat_multiply

    body.add_camera(
        name=camera.name, pos=[-offset, 0.0, 0.02], quat=list(quat_multiply(q_flip, q_tilt)),
        fovy=camera.fovy, resolution=[camera.width, camera.height],
    )


def add_wrist_force_torque(spec: mujoco.MjSpec, site: str, prefix: str) -> str:
    """Force and torque sensors ``{prefix}_force`` / ``{prefix}_torque`` at ``site``.

    MuJoCo reports the wrench the site's body receives from its parent, in
    the site frame: with the site on the gripper housing, that is the wrist
    wrench of a real flange-mounted F/T sensor.
    """
    for kind, typ in (("force", mujoco.mjtSensor.mjSENS_FORCE), ("torque", mujoco.mjtSensor.mjSENS_TORQUE)):
        spec.add_sensor(name=f"{prefix}_{kind}", type=typ, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=site)
    return prefix


@dataclasses.dataclass(frozen=True)
class ServoGains:
    """A position servo: ``tau = clip(kp (q* - q) - kv dq, -effort, effort)``; joint armature and damping."""

    kp: float
    kv: float
    effort: float
    armature: float = 0.1
    damping: float = 0.0


def add_position_actuators(spec: mujoco.MjSpec, gains: Mapping[str, ServoGains], ranges: Mapping[str, tuple[float, float]]) -> None:
    """One position actuator per joint, named like the joint, with control range = joint range."""
    for joint_name, g in gains.items():
        joint = spec.joint(joint_name)
        if joint is None:
            raise SimulationError(f"cannot add an actuator: the MuJoCo model has no joint {joint_name!r}")
        joint.armature = g.armature
        joint.damping = [g.damping, 0.0, 0.0] if np.ndim(joint.damping) else g.damping
        lo, hi = ranges[joint_name]
        act = spec.add_actuator(
            name=joint_name, trntype=mujoco.mjtTrn.mjTRN_JOINT, target=joint_name,
            ctrlrange=[lo, hi], ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
            forcerange=[-g.effort, g.effort], forcelimited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )
        act.set_to_position(kp=g.kp, kv=g.kv)


def enable_gravity_compensation(spec: mujoco.MjSpec, bodies: Iterable[str] | None = None) -> None:
    """``gravcomp = 1`` on the given bodies (default: every body but the world)."""
    names = list(bodies) if bodies is not None else [b.name for b in spec.bodies if b.name != "world"]
    for name in names:
        body = spec.body(name)
        if body is not None:
            body.gravcomp = 1.0


__all__ = [
    "COMPILER_OPTIONS",
    "spec_from_urdf",
    "simplify_meshes",
    "exclude_static_parent_contacts",
    "first_moving_bodies",
    "is_static",
    "read_stl",
    "write_stl",
    "mesh_to_stl",
    "MAX_MESH_FACES",
    "MESH_EXTENT_TOLERANCE",
    "GripperConfig",
    "add_parallel_gripper",
    "add_gripper_proxy",
    "add_wrist_camera",
    "add_wrist_force_torque",
    "ServoGains",
    "add_position_actuators",
    "enable_gravity_compensation",
]
