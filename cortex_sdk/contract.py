"""The plugin contract: what an embodiment and a task must supply.

Built-in plugins and third-party packages implement the same two abstract
classes, :class:`Embodiment` and :class:`Task`, and register them through the
entry-point groups ``cortex.embodiments`` and ``cortex.tasks``::

    [project.entry-points."cortex.embodiments"]
    single_ur = "cortex_single_ur:SingleUR"

The entry point names a class (constructed with no arguments) or a factory
returning an instance. The registry (:mod:`cortex_sdk.registry`) validates it
with :func:`embodiment_checks` / :func:`task_checks` before anyone uses it.

Canonical action space
----------------------
Actions are future end-effector states relative to the end-effector pose at
the start of the chunk. Per arm, :data:`ARM_ACTION_DIM` = 10 numbers::

    [dx, dy, dz,  r11, r21, r31, r12, r22, r32,  g]

``d*`` is the translation of the target from the chunk-start position, in
metres, in the embodiment's world frame; ``r`` is the 6D rotation (the first
two columns of ``R_delta``) with ``R_target = R_delta @ R_start`` (world
frame); ``g`` in [0, 1] is the gripper command (0 open, 1 closed). Arms are
stacked in the order of :attr:`Embodiment.arms`, padded with zeros to
:data:`MAX_ARMS` slots, with a mask marking the present ones, so every
embodiment shares one action width :data:`ACTION_DIM`.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from cortex_sdk.config import Config, require
from cortex_sdk.errors import ConfigError, EmbodimentError

if TYPE_CHECKING:  # heavy imports only for type checkers
    import mujoco
    import pinocchio as pin

    from cortex_sdk.sim.scene import SceneIndex, SimConfig

ARM_ACTION_DIM = 10
"""Per-arm canonical action width: translation 3 + 6D rotation 6 + gripper 1."""
MAX_ARMS = 2
"""Arm slots in the shared canonical action space."""
ACTION_DIM = ARM_ACTION_DIM * MAX_ARMS
"""Width of one canonical action for every embodiment."""

NAME_PATTERN = re.compile(r"^[a-z][a-z0-9_]*$")

MAX_JOINT_POSITION = 4 * math.pi
"""Largest ``|position limit|`` an embodiment may declare: two turns either way (rad; m for a
prismatic joint). Real arm joints turn at most about two turns (UR: +-2 pi); a larger bound is a
placeholder for "unlimited" (URDFs write 1e16) that makes home search, IK and sampling meaningless.
A joint that really turns without end is ``continuous``, not a revolute joint with a huge range."""
MAX_JOINT_VELOCITY = 60.0
"""Largest velocity limit an embodiment may declare (rad/s; m/s for a prismatic joint): tens of
rad/s. The fastest real joints in example-robot-data are about 52 rad/s (a Laikago hip); values of
100, 1000 or 1e4 are placeholders for "unlimited", and a jerk-limited stream planned with them
would command whatever the IK asks."""


def check_name(name: object, what: str) -> str:
    """A plugin name: lower-case identifier, the same in registry, CLI and module."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise ConfigError(
            f"{what} name {name!r} is not a lower-case identifier (letters, digits, _); rename it"
        )
    return name


def implausible_limits(name: str, lower: float | None, upper: float | None, velocity: float | None) -> str | None:
    """What is wrong with one joint's position and velocity limits, or None when they are plausible.

    Non-finite values and values beyond :data:`MAX_JOINT_POSITION` / :data:`MAX_JOINT_VELOCITY`
    are refused where a limit enters (URDF analysis, :class:`JointLimits`); None means "not given".
    """
    wrong = []
    if any(v is not None and not abs(v) <= MAX_JOINT_POSITION for v in (lower, upper)):
        wrong.append(f"position [{lower:.6g}, {upper:.6g}]" if None not in (lower, upper)
                     else f"position {lower if upper is None else upper:.6g}")
    if velocity is not None and not 0 < velocity <= MAX_JOINT_VELOCITY:
        wrong.append(f"velocity {velocity:.6g}")
    return f"{name!r}: {', '.join(wrong)}" if wrong else None


def describe_implausible(problems: Sequence[str], shown: int = 3) -> str:
    """One sentence listing (the first few) implausible limits and the bounds they break."""
    listed = "; ".join(problems[:shown]) + (f" (and {len(problems) - shown} more)" if len(problems) > shown else "")
    return (f"implausible joint limits {listed}: positions must lie within +-{MAX_JOINT_POSITION:.2f} (two turns) "
            f"and velocities in (0, {MAX_JOINT_VELOCITY:g}] per second")


def _array(values: Any, what: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arr = np.asarray(values, dtype=float).copy()
    if shape is not None and arr.shape != shape:
        raise EmbodimentError(f"{what} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise EmbodimentError(f"{what} contains NaN or infinity: {arr}")
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------- embodiment data


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """Per-joint position, velocity, acceleration and jerk limits (SI units).

    ``lower <= q <= upper``, ``|dq| <= velocity``, ``|ddq| <= acceleration``,
    ``|dddq| <= jerk``; one entry per name in ``names`` (the order every joint
    vector of the embodiment uses).
    """

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(self.names))
        n = (len(self.names),)
        if len(set(self.names)) != len(self.names):
            raise EmbodimentError(f"joint limits name a joint twice: {self.names}")
        for field in ("lower", "upper", "velocity", "acceleration", "jerk"):
            object.__setattr__(self, field, _array(getattr(self, field), f"joint {field} limits", n))
        bad = [nm for nm, lo, hi in zip(self.names, self.lower, self.upper) if not lo < hi]
        if bad:
            raise EmbodimentError(f"joint position limits have lower >= upper for {bad}")
        for field in ("velocity", "acceleration", "jerk"):
            values = getattr(self, field)
            bad = [nm for nm, v in zip(self.names, values) if not v > 0]
            if bad:
                raise EmbodimentError(f"joint {field} limits must be positive; not for {bad}")
        found = [implausible_limits(*args) for args in zip(self.names, self.lower, self.upper, self.velocity)]
        problems = [p for p in found if p]
        if problems:
            raise EmbodimentError(
                f"{describe_implausible(problems)}. Give the real limits in the URDF, or override them "
                "(URDFEmbodimentConfig.position, .velocity or .max_velocity)"
            )

    @property
    def size(self) -> int:
        return len(self.names)


@dataclasses.dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box, in the embodiment's world frame, that end effectors stay in."""

    lower: np.ndarray
    upper: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "lower", _array(self.lower, "workspace lower corner", (3,)))
        object.__setattr__(self, "upper", _array(self.upper, "workspace upper corner", (3,)))
        if not np.all(self.lower < self.upper):
            raise EmbodimentError(f"workspace box lower {self.lower} is not below upper {self.upper}")

    def contains(self, point: np.ndarray, margin: float = 0.0) -> bool:
        p = np.asarray(point, dtype=float)
        return bool(np.all(p >= self.lower - margin) and np.all(p <= self.upper + margin))

    def clip(self, point: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(point, dtype=float), self.lower, self.upper)


@dataclasses.dataclass(frozen=True)
class Limits:
    """Everything the robot must never be commanded past."""

    joints: JointLimits
    workspace: WorkspaceBox
    min_arm_clearance: float | None = None
    """Minimum distance (m) between the two arms' collision geometry; None for one arm."""

    def __post_init__(self) -> None:
        if self.min_arm_clearance is not None and not self.min_arm_clearance > 0:
            raise EmbodimentError(f"min_arm_clearance must be positive, got {self.min_arm_clearance}")


@dataclasses.dataclass(frozen=True)
class GripperSpec:
    """A one-command gripper (parallel jaw or a hand closed by one synergy)."""

    actuator: str
    """MuJoCo actuator that takes the command (0 open .. 1 closed, scaled inside the model)."""
    stroke: float
    """Full opening (m) between the finger pads."""
    max_force: float
    """Grip force (N) at full command."""
    touch_sensors: tuple[str, ...] = ()
    """MuJoCo touch sensors on the finger pads."""
    tip_depth: float = 0.0
    """How far the finger tips reach beyond the end-effector (TCP) frame along the approach axis (m)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "touch_sensors", tuple(self.touch_sensors))
        if not self.stroke > 0 or not self.max_force > 0:
            raise EmbodimentError(f"gripper {self.actuator!r}: stroke and max_force must be positive")


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A camera in the MuJoCo model of the robot or scene."""

    name: str
    width: int = 96
    height: int = 96
    fovy: float = 60.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or not 0 < self.fovy < 180:
            raise EmbodimentError(f"camera {self.name!r}: bad resolution or field of view")


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    """One manipulator arm of an embodiment.

    ``base_frame`` and ``ee_frame`` are frame names in the Pinocchio model
    (and bodies or sites of the same name in the MuJoCo model); ``joints`` are
    the arm's actuated joints from base to tip.
    """

    name: str
    base_frame: str
    ee_frame: str
    joints: tuple[str, ...]
    gripper: GripperSpec | None = None
    camera: CameraSpec | None = None
    force_torque_sensor: str | None = None
    """Prefix of the MuJoCo force and torque sensors at the wrist (``<p>_force``, ``<p>_torque``)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", tuple(self.joints))
        if not self.joints:
            raise EmbodimentError(f"arm {self.name!r} lists no joints")


@runtime_checkable
class ActionMapper(Protocol):
    """Turns a chunk of canonical actions into a limit-respecting joint trajectory.

    Implemented once in :mod:`cortex_sdk.control.mapper`
    (:class:`~cortex_sdk.control.mapper.IKActionMapper`, whose module
    docstring is the reference); embodiments configure it. Per chunk,
    ``map_chunk(q, chunk)`` runs the IK QP and returns a ``JointTrajectory``
    (waypoints, gripper commands, flags, safety events); per stream period
    ``step()`` returns the next jerk-limited ``JointCommand`` for the
    actuators; ``reset(q)`` restarts the stream at rest; ``ee_poses(q)``
    gives the end-effector world poses ``(n_arms, 4, 4)``.
    """

    def map_chunk(self, q: np.ndarray, chunk: np.ndarray) -> Any: ...

    def step(self) -> Any: ...

    def reset(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None: ...

    def ee_poses(self, q: np.ndarray) -> np.ndarray: ...


class Embodiment(abc.ABC):
    """A robot described once: URDF, arms, limits, kinematics, simulation model, action mapping.

    Pinocchio's model/data split applies: :meth:`pinocchio_model` returns the
    immutable kinematic model (arms only, no free objects); callers make their
    own ``model.createData()``.
    """

    name: ClassVar[str]
    summary: ClassVar[str] = ""
    tasks: ClassVar[tuple[str, ...]] = ()
    """Tasks this embodiment opts in to beyond those whose ``Task.embodiments`` name it (a
    third-party robot joining a built-in task whose scene derives from the workspace box)."""
    recipe_model: ClassVar[tuple[str, ...]] = ()
    """``ModelConfig`` overrides (``KEY=VALUE``) the default recipe (``cortex train``) applies on this
    robot after its own defaults (:func:`cortex_sdk.training.recipe.default_model`); explicit ``--model``
    flags still win. Empty: the recipe's defaults. For settings measured to suit one robot better."""
    recipe_episodes: ClassVar[int | None] = None
    """Demonstrations the default recipe collects on this robot (:attr:`cortex_sdk.training.recipe.RecipeConfig.episodes`);
    an explicit ``--episodes`` still wins. None: the recipe's own (:data:`cortex_sdk.training.recipe.RECIPE_EPISODES`)."""

    @property
    @abc.abstractmethod
    def urdf_path(self) -> Path:
        """The URDF on disk, resolved offline (for example from example-robot-data)."""

    @property
    @abc.abstractmethod
    def arms(self) -> tuple[ArmSpec, ...]:
        """The arms, in the fixed order they take in the canonical action."""

    @property
    @abc.abstractmethod
    def limits(self) -> Limits:
        """Joint, workspace and clearance limits."""

    @property
    @abc.abstractmethod
    def home_configuration(self) -> np.ndarray:
        """Joint positions (in ``limits.joints.names`` order) of the home pose."""

    @abc.abstractmethod
    def pinocchio_model(self) -> "pin.Model":
        """Kinematic model whose configuration is ``limits.joints.names``, in order."""

    @abc.abstractmethod
    def mujoco_spec(self) -> "mujoco.MjSpec":
        """A fresh MjSpec of the robot: actuators, grippers, wrist cameras, F/T and touch sensors."""

    @abc.abstractmethod
    def action_mapper(self, config: Any = None) -> ActionMapper:
        """A fresh action mapper (IK QP + jerk-limited streaming) for this robot.

        ``config`` (a :class:`cortex_sdk.control.mapper.MapperConfig`) overrides
        the embodiment's own rates and IK settings; None keeps them.
        """

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.limits.joints.names

    def action_mask(self) -> np.ndarray:
        """Boolean mask over :data:`ACTION_DIM`: True where this embodiment has an arm."""
        mask = np.zeros(ACTION_DIM, dtype=bool)
        mask[: ARM_ACTION_DIM * len(self.arms)] = True
        return mask


# --------------------------------------------------------------------------- task data


@dataclasses.dataclass
class Subtask(Config):
    """One stage of a task, with its advantage threshold ``eps(s_t)``."""

    name: str
    description: str = ""

    def __post_init__(self) -> None:
        check_name(self.name, "subtask")


PLANNING_BUDGET = 2
"""Candidate futures per decision, k, unless a task or a run says otherwise (the paper evaluates with k = 2)."""
RISK_WEIGHT = 1.0
"""lambda in S = dp - lambda * rho + beta * d, unless a task or a run says otherwise."""
COMPLETION_WEIGHT = 0.5
"""beta in S = dp - lambda * rho + beta * d, unless a task or a run says otherwise."""


@dataclasses.dataclass
class ProtectiveStop(Config):
    """Limits of the UR-style protective stop (a safety-critical collision of the protocol).

    A UR arm stops when the force it exerts on its surroundings, or a joint's
    torque, leaves its limits, whichever contact causes it. The simulation
    checks, every physics step, the normal force summed over all contacts of
    one *pair*, never the largest single contact (a gripper on a floor presses
    with two fingers and a housing; each contact alone can stay under a
    limit its sum exceeds):

    - robot-environment: an arm (all its links and gripper) against one
      static body (table, bin, toolbox, box): ``sum_i f_i`` > ``force_n``;
    - robot-object: an arm against one object (all its bodies: a lid, the
      plates of a paper sheet): ``|sum_i f_i n_i|`` > ``force_n``, the net
      normal force, because a grasp's squeeze (up to the gripper's force
      per finger, from both sides) cancels inside the gripper as it does in a
      real wrist force sensor, while a press does not;
    - object-environment: one object the robot touches against one static
      body: ``sum_i f_i`` > ``force_n`` (an item driven into a floor; a
      falling item's landing is no press of the robot's);
    - joint torque: an arm joint's actuator force at ``torque_fraction`` of
      its limit or more for ``torque_hold_s`` (the arm pushes on something it
      cannot move).

    Defaults follow a UR's factory safety configuration (150 N). A task sets
    its own through ``Thresholds(protective_stop=ProtectiveStop(...))``.
    """

    force_n: float = 150.0
    """Summed normal force per pair (N) above which the arm stops."""
    torque_fraction: float = 0.98
    """Fraction of a joint's actuator force limit that counts as saturated."""
    torque_hold_s: float = 0.1
    """Saturated for this long (s, robot time) stops the arm; shorter peaks are accelerations."""

    def __post_init__(self) -> None:
        require(math.isfinite(self.force_n) and self.force_n > 0,
                f"protective_stop.force_n = {self.force_n} must be a finite force > 0 N")
        require(0 < self.torque_fraction <= 1,
                f"protective_stop.torque_fraction = {self.torque_fraction} must be in (0, 1]")
        require(math.isfinite(self.torque_hold_s) and self.torque_hold_s > 0,
                f"protective_stop.torque_hold_s = {self.torque_hold_s} must be a finite time > 0 s")


@dataclasses.dataclass
class Thresholds(Config):
    """PRO and planning settings a task supplies.

    Score ``S = dp - risk_weight * rho + completion_weight * d``; a decision's
    indicator is ``I_t = 1[adv > eps[subtask]]``.
    """

    eps: dict[str, float]
    risk_weight: float = RISK_WEIGHT
    """lambda in the paper."""
    completion_weight: float = COMPLETION_WEIGHT
    """beta in the paper."""
    k: int = PLANNING_BUDGET
    wm_horizon: int = 5
    time_limit_s: float = 120.0
    deadlock_s: float = 10.0
    """Motion without progress for this long counts as a persistent deadlock."""
    protective_stop: ProtectiveStop = dataclasses.field(default_factory=ProtectiveStop)
    """Force and torque limits of the protective stop (see :class:`ProtectiveStop`)."""

    def __post_init__(self) -> None:
        require(bool(self.eps), "thresholds.eps must give a threshold for every subtask")
        for name, value in self.eps.items():
            require(
                isinstance(value, (int, float)) and np.isfinite(value) and value >= 0,
                f"thresholds.eps[{name!r}] = {value!r} must be a finite number >= 0",
            )
        require(self.risk_weight >= 0, f"thresholds.risk_weight (lambda) = {self.risk_weight} must be >= 0")
        require(
            self.completion_weight >= 0,
            f"thresholds.completion_weight (beta) = {self.completion_weight} must be >= 0",
        )
        require(1 <= self.k <= 256, f"thresholds.k = {self.k} must be in 1..256")
        require(1 <= self.wm_horizon <= 64, f"thresholds.wm_horizon = {self.wm_horizon} must be in 1..64")
        require(self.time_limit_s > 0, f"thresholds.time_limit_s = {self.time_limit_s} must be > 0")
        require(self.deadlock_s > 0, f"thresholds.deadlock_s = {self.deadlock_s} must be > 0")
        require(isinstance(self.protective_stop, ProtectiveStop),
                f"thresholds.protective_stop is a {type(self.protective_stop).__name__}; "
                "give a cortex_sdk.contract.ProtectiveStop")


class InterventionCause(str, enum.Enum):
    """The paper's three conditions for a human intervention."""

    COLLISION = "collision"
    """Safety-critical collision: robot with environment, itself or the other arm."""
    DEADLOCK = "deadlock"
    """Persistent motion without task progress that does not resolve."""
    UNRECOVERABLE = "unrecoverable"
    """A task-specific scene state the robot cannot recover from (item off the table)."""


@dataclasses.dataclass(frozen=True)
class Intervention:
    """One counted human intervention: why, when, and the minimum fix applied."""

    cause: InterventionCause
    time_s: float
    detail: str
    remedy: str

    def to_dict(self) -> dict[str, Any]:
        return {"cause": self.cause.value, "time_s": self.time_s, "detail": self.detail, "remedy": self.remedy}


@dataclasses.dataclass(frozen=True)
class Outcome:
    """How well a trial went: success (the task's definition) and fractional credit."""

    success: bool
    credit: float
    detail: str = ""

    def __post_init__(self) -> None:
        if not 0.0 <= self.credit <= 1.0:
            raise ValueError(f"credit {self.credit} must lie in [0, 1]")


@dataclasses.dataclass(frozen=True)
class TableLayout:
    """The table top a task builds on: a rectangle at height ``top_z`` in world coordinates.

    The simulator derives it from the embodiment's workspace box, so whatever
    a task places on it is in the robot's reach.
    """

    center: np.ndarray
    half_size: np.ndarray
    top_z: float = 0.0

    def random_xy(self, rng: np.random.Generator, margin: float = 0.05) -> np.ndarray:
        return np.asarray(self.center) + rng.uniform(-1, 1, 2) * (np.asarray(self.half_size) - margin)

    def off_table(self, point: np.ndarray, drop: float = 0.03) -> bool:
        """Whether ``point`` fell below the top (by more than ``drop``) or lies beyond the table's edge."""
        p = np.asarray(point, dtype=float)
        return bool(p[2] < self.top_z - drop or np.any(np.abs(p[:2] - np.asarray(self.center)) > self.half_size))


@dataclasses.dataclass(frozen=True)
class SceneLayout:
    """What a task placed in one scene: the task's half of Pinocchio's model/data split.

    A task plugin is one object per process (the registry caches it), while a
    process may hold many scenes of it (evaluation workers, vectorised
    environments, a single-arm and a humanoid scene side by side). So
    :meth:`Task.build_scene` keeps nothing on ``self``: it returns the scene's
    geometry as a frozen layout (this class, or a frozen dataclass extending it
    with the task's bins, boxes and slots), the simulation holds it as
    :attr:`SceneHandle.layout`, and every task method reads it back from the
    scene it is given. What changes during a trial lives in
    :attr:`SceneHandle.task_state`; what the scene is built from, here.
    """

    table: TableLayout
    workspace: WorkspaceBox
    """The embodiment's end-effector box: where the task's objects are in reach."""


@runtime_checkable
class SceneHandle(Protocol):
    """What a task sees of the running simulation (:class:`cortex_sdk.sim.env.Simulation`).

    Every member a task plugin may read is declared here; a backend that hands
    tasks a scene (a replay, a real-robot mirror) provides all of them.
    """

    model: "mujoco.MjModel"
    data: "mujoco.MjData"
    embodiment: Embodiment
    table: TableLayout
    layout: SceneLayout
    """What :meth:`Task.build_scene` returned for this scene (the task's own layout class)."""
    config: "SimConfig"
    """The simulation settings (``config.control_dt`` paces the scripted experts)."""
    index: "SceneIndex"
    """Geom classes of the compiled scene (robot, fingers, objects), for contact tests."""
    task_state: dict[str, Any]
    """The task's per-scene memory (e.g. stages reached), cleared at every reset."""
    interventions: list[Intervention]
    """Interventions applied so far this trial (a replanning expert restarts after each)."""

    def held(self, name: str) -> bool:
        """Whether a gripper holds object ``name`` (from contact telemetry)."""
        ...

    def at_rest(self, name: str, speed: float = 0.05) -> bool:
        """Whether object ``name`` moves slower than ``speed`` (m/s and rad/s)."""
        ...

    def ee_poses(self) -> np.ndarray:
        """(n_arms, 4, 4) end-effector poses."""
        ...

    def home_ee_poses(self) -> np.ndarray:
        """(n_arms, 4, 4) end-effector poses at the home configuration."""
        ...


def check_failure_mode(failure: str | None, modes: Sequence[str], owner: str) -> None:
    """Refuse a failure ``owner`` cannot inject: the one place this rule is written.

    ``None`` (a clean episode) always passes. The error is a
    :class:`~cortex_sdk.errors.ConfigError`, so the CLI prints it as one line.
    """
    if failure is not None and failure not in modes:
        raise ConfigError(f"{owner} has no failure mode {failure!r}; choose from {', '.join(modes) or 'none'}")


class Task(abc.ABC):
    """A task described once: prompts, scene, success, subtasks, thresholds, expert.

    The scene is built into the same MjSpec as the embodiment; the scripted
    expert acts only through the canonical action interface, so its episodes
    are demonstrations in the policy's own action space.
    """

    name: ClassVar[str]
    summary: ClassVar[str] = ""
    prompts: ClassVar[tuple[str, ...]]
    """Several phrasings of the instruction; one is drawn per episode."""
    embodiments: ClassVar[tuple[str, ...]]
    """Supported embodiments; the first is the reference embodiment."""
    subtasks: ClassVar[tuple[Subtask, ...]]
    thresholds: ClassVar[Thresholds]
    failure_modes: ClassVar[tuple[str, ...]] = ()
    """Names of the failures :meth:`expert` can inject for PRO data."""

    @abc.abstractmethod
    def build_scene(self, spec: "mujoco.MjSpec", table: TableLayout, embodiment: Embodiment) -> SceneLayout | None:
        """Add the task's fixed and free objects to ``spec`` on ``table`` (in the embodiment's reach).

        Returns the scene's frozen :class:`SceneLayout` (the task's own subclass
        holding what it placed); the other methods find it as ``scene.layout``.
        Store nothing on ``self``: one task object serves every scene in the
        process. ``None`` (plugins written before layouts) gets the base layout.
        """

    @abc.abstractmethod
    def reset(self, scene: SceneHandle, rng: np.random.Generator) -> None:
        """Seeded randomisation of everything the task randomises."""

    @abc.abstractmethod
    def progress(self, scene: SceneHandle) -> float:
        """Task progress in [0, 1]."""

    @abc.abstractmethod
    def subtask_index(self, scene: SceneHandle) -> int:
        """Index into :attr:`subtasks` of the stage the scene is in."""

    @abc.abstractmethod
    def outcome(self, scene: SceneHandle) -> Outcome:
        """Success and fractional credit as the task defines them."""

    @abc.abstractmethod
    def unrecoverable(self, scene: SceneHandle) -> list[str]:
        """Reasons the scene is unrecoverable without a human (empty when fine)."""

    @abc.abstractmethod
    def recover(self, scene: SceneHandle, reasons: list[str], rng: np.random.Generator) -> str:
        """The minimum human fix for :meth:`unrecoverable` ``reasons`` (e.g. return the item
        into reach); returns what was done, for the intervention log."""

    @abc.abstractmethod
    def expert(self, scene: SceneHandle, rng: np.random.Generator, failure: str | None = None) -> Any:
        """A scripted expert acting through canonical actions, optionally injecting ``failure``."""

    def prompt(self, rng: np.random.Generator) -> str:
        return self.prompts[int(rng.integers(len(self.prompts)))]

    def check_failure(self, failure: str | None) -> None:
        """Refuse a ``failure`` not in :attr:`failure_modes` with a :class:`ConfigError` naming the choices;
        :meth:`expert` calls it first, and so may anyone who takes a failure name from a user."""
        check_failure_mode(failure, self.failure_modes, f"task {self.name!r}")
