"""The simulated robot: one embodiment and one task in MuJoCo, driven at 30 Hz.

Each control step (1/30 s) the action mapper's jerk-limited stream is
advanced once per physics step (``SimConfig.physics_substeps`` of them,
1.67 ms each by default) and its joint command goes to the position
actuators; gripper commands go to the gripper actuators. Contacts are read
every physics step (:class:`~cortex_sdk.sim.telemetry.ContactMonitor`).
After every control step the intervention detectors run
(:mod:`cortex_sdk.sim.interventions`); an intervention applies its minimum
remedy, is logged, and ends the chunk early so the controller replans.
Every physics step the integrity monitor (:mod:`cortex_sdk.sim.integrity`)
checks the simulation itself; its first fault (``Simulation.fault``) ends
the chunk, and the trial.

A controller is any callable ``controller(obs) -> chunk`` returning a
canonical action chunk ``(H, ACTION_DIM)``: the scripted experts and the
learned policy use the same interface. Running one for a whole seeded trial
is :func:`~cortex_sdk.sim.trial.run_trial`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from cortex_sdk.contract import ActionMapper, Embodiment, Intervention, InterventionCause, Task
from cortex_sdk.control.actions import hold_chunk, to_absolute, to_relative
from cortex_sdk.control.mapper import IKActionMapper, JointTrajectory
from cortex_sdk.control.rotations import matrix_to_quat, matrix_to_rot6d, quat_to_matrix
from cortex_sdk.errors import SimulationError
from cortex_sdk.sim.integrity import ROBOT_ENVIRONMENT, IntegrityConfig, IntegrityMonitor, SimulationFault
from cortex_sdk.sim.interventions import DeadlockDetector, InterventionConfig, collision_reason
from cortex_sdk.sim.randomize import SceneRandomizer, Variation
from cortex_sdk.sim.success import SuccessHold
from cortex_sdk.sim.scene import SCENE_CAMERA, SceneIndex, SimConfig, build_scene
from cortex_sdk.sim.telemetry import ContactMonitor, StepTelemetry

DROP_SPEED = 0.8
"""m/s downward: faster than a placement from 1.5 cm (0.54 m/s), slower than a 3.3 cm fall."""
DROP_WINDOW_S = 0.5


@dataclasses.dataclass
class Observation:
    """What the robot perceives at one control step."""

    time_s: float
    instruction: str
    images: dict[str, np.ndarray]
    """Camera name -> (H, W, 3) uint8 RGB; empty when rendering is off."""
    joint_positions: np.ndarray
    joint_velocities: np.ndarray
    ee_poses: np.ndarray
    """(n_arms, 4, 4) end-effector poses in the world frame."""
    gripper_widths: np.ndarray
    """(n_arms,) finger opening (m)."""
    gripper_commands: np.ndarray
    force_torque: np.ndarray
    """(n_arms, 6) wrist force (N) and torque (N m) in the sensor frame."""
    object_state: np.ndarray | None = None
    """``state`` mode only: (n_objects, 7) position and quaternion (w, x, y, z) of each task object."""
    object_names: tuple[str, ...] = ()

    def ee_vector(self) -> np.ndarray:
        """Per arm position (3) and 6D rotation (6), flattened: (n_arms * 9,)."""
        return np.concatenate(
            [np.concatenate([T[:3, 3], matrix_to_rot6d(T[:3, :3])]) for T in self.ee_poses]
        )

    def environment_vector(self) -> np.ndarray | None:
        """Privileged scene state (LeRobot's ``observation.environment_state``), or None outside the ``state``
        observation mode: per task object its position (3) and 6D rotation (6), flattened ``(n_objects * 9,)``.
        Why 6D and not the quaternion: ``q`` and ``-q`` are one rotation, a jump a network would have to learn."""
        if self.object_state is None:
            return None
        return np.concatenate([np.concatenate([o[:3], matrix_to_rot6d(quat_to_matrix(o[3:7]))])
                               for o in self.object_state] or [np.zeros(0)]).astype(np.float32)

    def state_vector(self) -> np.ndarray:
        """The robot state r_t: joints, velocities, end-effector poses, gripper widths."""
        return np.concatenate(
            [self.joint_positions, self.joint_velocities, self.ee_vector(), self.gripper_widths]
        ).astype(np.float32)


@dataclasses.dataclass
class StepRecord:
    """One executed control step, for logs and datasets."""

    time_s: float
    progress: float
    subtask: int
    telemetry: StepTelemetry
    joint_command: np.ndarray
    gripper_command: np.ndarray
    intervention: Intervention | None = None
    fault: SimulationFault | None = None
    """Set once the simulation broke (see :mod:`cortex_sdk.sim.integrity`): the trial must end."""


@dataclasses.dataclass
class ChunkResult:
    """What executing one chunk did."""

    steps: list[StepRecord]
    trajectory: JointTrajectory
    interrupted: bool


class Simulation:
    """Embodiment + task in one MuJoCo model; see the module docstring.

    The object is also the :class:`~cortex_sdk.contract.SceneHandle` a task
    receives: ``model``, ``data``, ``embodiment``, ``table``, ``layout`` (what the task's
    ``build_scene`` returned for this scene), ``rng``.
    """

    def __init__(
        self,
        embodiment: Embodiment,
        task: Task,
        config: SimConfig | None = None,
        interventions: InterventionConfig | None = None,
        integrity: IntegrityConfig | None = None,
    ) -> None:
        self.embodiment = embodiment
        self.task = task
        self.config = config or SimConfig()
        self.intervention_config = interventions or InterventionConfig()
        self.model, self.table, robot_bodies, self.layout = build_scene(embodiment, task, self.config)
        self.data = mujoco.MjData(self.model)
        self.index = SceneIndex.build(self.model, embodiment, robot_bodies)
        self.randomizer = SceneRandomizer(self.model, self.index, self.config.randomize)
        self.variation: Variation | None = None
        """What the last reset drew (``SimConfig.randomize``); None at level ``none``."""
        self.n_arms = len(embodiment.arms)
        self.mapper = _mapper_at_rates(embodiment.action_mapper(), self.config)
        self._joint_act = np.array([self._actuator(name) for name in embodiment.joint_names])
        self.monitor = ContactMonitor(self.model, self.index, self.n_arms, self._joint_act,
                                      task.thresholds.protective_stop.torque_fraction,
                                      tuple(a.name for a in embodiment.arms))
        # Per arm, its torque-limited joint actuators and their limits (joint_load).
        force_limited = {a for a in range(self.model.nu)
                         if self.model.actuator_forcelimited[a] and self.model.actuator_forcerange[a, 1] > 0}
        self._arm_torque_limits = []
        for arm in embodiment.arms:
            acts = np.array([a for a in map(self._actuator, arm.joints) if a in force_limited], dtype=int)
            self._arm_torque_limits.append((acts, self.model.actuator_forcerange[acts, 1]))
        self.integrity = IntegrityMonitor(self.model, self.index, integrity)
        self.fault: SimulationFault | None = None
        """The first simulation fault since the reset (None while the simulation is sound)."""
        self._gripper_act = np.array(
            [self._actuator(a.gripper.actuator) if a.gripper else -1 for a in embodiment.arms]
        )
        self._ft = [
            (self.model.sensor(f"{a.force_torque_sensor}_force").adr[0],
             self.model.sensor(f"{a.force_torque_sensor}_torque").adr[0]) if a.force_torque_sensor else None
            for a in embodiment.arms
        ]
        self.cameras = tuple(a.camera.name for a in embodiment.arms if a.camera) + (SCENE_CAMERA,)
        self.object_names = tuple(self.model.body(b).name for b in self.index.object_bodies)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.rng = np.random.default_rng(0)
        self.seed: int | None = None
        """The seed of the last :meth:`reset` (None before the first)."""
        self.instruction = task.prompts[0]
        self.deadlock = DeadlockDetector(task.thresholds.deadlock_s, self.intervention_config)
        self.interventions: list[Intervention] = []
        self._gripper_cmd = np.zeros(self.n_arms)
        self._was_held: set[int] = set()
        self._released: dict[int, float] = {}
        self.home = np.asarray(embodiment.home_configuration, dtype=float)
        self.task_state: dict[str, Any] = {}
        """Per-scene memory of the task (stages reached, item assignments); cleared on reset."""
        self._plan: JointTrajectory | None = None
        """The chunk being executed (see :meth:`load`) and the ticks it has run."""
        self._plan_ticks = 0
        self.success_hold = SuccessHold()
        self._outcome: Outcome | None = None

    # ------------------------------------------------------------------ set-up

    def _actuator(self, name: str) -> int:
        aid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        if aid < 0:
            raise SimulationError(
                f"embodiment {self.embodiment.name!r}: no MuJoCo actuator named {name!r}; "
                "each joint needs a position actuator of the same name"
            )
        return aid

    @property
    def time(self) -> float:
        return float(self.data.time)

    def reset(self, seed: int) -> Observation:
        """Seeded reset: robot at home, task randomised, a prompt drawn, counters cleared.

        The robustness variation (``SimConfig.randomize``) is drawn first, from its own stream of
        ``seed``; the task's layout and prompt come from ``self.rng`` as at level ``none``.
        """
        self.seed = int(seed)
        self.variation = self.randomizer.apply(self.data, seed)
        self.rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.index.robot_qpos] = self.home
        self.data.ctrl[self._joint_act] = self.home
        self._gripper_cmd[:] = 0.0
        self._apply_gripper()
        self.task_state = {}
        self.task.reset(self, self.rng)
        self.instruction = self.task.prompt(self.rng)
        mujoco.mj_forward(self.model, self.data)
        self.mapper.reset(self.home, self._gripper_cmd)
        self._plan, self._plan_ticks = None, 0
        self.deadlock.reset()
        self.interventions = []
        self._was_held = set()
        self._released = {}
        self._settle(0.3)
        self.monitor.reset_torque_runs()
        self.integrity.reset(self.data)
        self.fault = None
        self.success_hold.reset()
        self._outcome = self.success_hold.update(self.time, self.task.outcome(self))
        return self.observe()

    def _settle(self, seconds: float) -> None:
        """Let objects come to rest while the robot holds its pose (not counted as task time)."""
        t0 = self.data.time
        for _ in range(int(round(seconds / self.model.opt.timestep))):
            mujoco.mj_step(self.model, self.data)
        self.data.time = t0

    def _apply_gripper(self) -> None:
        for a, aid in enumerate(self._gripper_act):
            if aid >= 0:
                self.data.ctrl[aid] = self._gripper_cmd[a]

    # ------------------------------------------------------------------ sensing

    @property
    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self.index.robot_qpos].copy()

    def ee_poses(self) -> np.ndarray:
        return self.mapper.ee_poses(self.joint_positions)

    def home_ee_poses(self) -> np.ndarray:
        """(n_arms, 4, 4) end-effector poses at the home configuration."""
        return self.mapper.ee_poses(self.home)

    def gripper_widths(self) -> np.ndarray:
        widths = np.zeros(self.n_arms)
        for a, joints in enumerate(self.index.finger_joints):
            for j in joints:
                # Each finger joint opens from 0 (closed) by its travel: sum the two sides.
                lo, hi = self.model.jnt_range[j]
                widths[a] += hi - self.data.qpos[self.model.jnt_qposadr[j]]
        return widths

    def joint_load(self, arm: int) -> float:
        """The largest fraction of its torque limit (its actuator's force range) any joint of arm ``arm``
        carries now, as joint torque sensors would read it; joints without a limit count 0. The protective
        stop holds the same forces against the task's fraction of these limits (:class:`ContactMonitor`)."""
        acts, limit = self._arm_torque_limits[arm]
        return float(np.max(np.abs(self.data.actuator_force[acts]) / limit)) if len(acts) else 0.0

    def render(self, camera: str, width: int | None = None, height: int | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB from ``camera`` (policy resolution unless given)."""
        size = (height or self.config.camera_height, width or self.config.camera_width)
        renderer = self._renderers.get(size)
        if renderer is None:
            renderer = self._renderers[size] = mujoco.Renderer(self.model, *size)
        renderer.update_scene(self.data, camera=camera)
        return renderer.render().copy()

    def held(self, name: str) -> bool:
        """Whether any gripper holds object ``name`` (both fingers on it) after the last step."""
        index = self.object_names.index(name)
        return index in self.monitor.current.grasp

    def at_rest(self, name: str, speed: float = 0.05) -> bool:
        """Whether object ``name`` moves slower than ``speed`` (m/s and rad/s)."""
        return bool(np.linalg.norm(self.data.body(name).cvel) < speed)

    def outcome(self) -> Outcome:
        """The trial's outcome after the last step: the task's, success only once it has held (sim/success.py).

        The task's :meth:`~cortex_sdk.contract.Task.outcome` says whether the scene
        satisfies it now; a trial ends on this one, which waits for that to hold
        :data:`~cortex_sdk.sim.success.HOLD_S` without a break.
        """
        if self._outcome is None:
            raise SimulationError("no outcome before the first reset; call reset(seed) first")
        return self._outcome

    def object_pose(self, name: str) -> np.ndarray:
        body = self.data.body(name)
        return np.concatenate([body.xpos, body.xquat])

    def observe(self, render: bool | None = None) -> Observation:
        render = self.config.render if render is None else render
        images = {cam: self.render(cam) for cam in self.cameras} if render else {}
        ft = np.zeros((self.n_arms, 6))
        for a, adr in enumerate(self._ft):
            if adr is not None:
                ft[a, :3] = self.data.sensordata[adr[0] : adr[0] + 3]
                ft[a, 3:] = self.data.sensordata[adr[1] : adr[1] + 3]
        obj = None
        if self.config.observation_mode == "state":
            obj = np.stack([self.object_pose(n) for n in self.object_names]) if self.object_names else np.zeros((0, 7))
        return Observation(
            time_s=self.time,
            instruction=self.instruction,
            images=images,
            joint_positions=self.joint_positions,
            joint_velocities=self.data.qvel[self.index.robot_qvel].copy(),
            ee_poses=self.ee_poses(),
            gripper_widths=self.gripper_widths(),
            gripper_commands=self._gripper_cmd.copy(),
            force_torque=ft,
            object_state=obj,
            object_names=self.object_names,
        )

    # ------------------------------------------------------------------ acting

    def plan_start(self) -> np.ndarray | None:
        """Joint configuration a new chunk's IK continues from, or None: the measured joints (see :meth:`load`)."""
        plan = self._plan
        if plan is None or self._plan_ticks < 1 or not isinstance(self.mapper, IKActionMapper):
            return None
        commanded = self.mapper.stream_.state.q
        if np.max(np.abs(commanded - self.joint_positions)) > self.mapper.config.resync_tolerance:
            return None  # the robot does not follow its commands (contact): start from where it is
        return plan.waypoints[min(self._plan_ticks, plan.horizon) - 1]

    def load(self, chunk: np.ndarray, skip: int = 0) -> JointTrajectory:
        """Map a chunk relative to the CURRENT (measured) end-effector poses; its first ``skip`` rows are past.

        Row ``i`` of the chunk targets the end of tick ``i`` after its observation;
        ``skip`` rows (a policy's decision latency) have gone by when it is
        loaded, so the stream starts at row ``skip``. The IK, however, continues
        a chain:

        * while a plan is running, from the waypoint that plan's IK reached for
          the tick that just ended, not from the measured joints, which lag the
          plan by the stream's and actuators' delay (several ticks while moving);
        * at rest (first chunk, after a hold or re-home), from the measured
          joints through the skipped rows' targets.

        An IK restarted from the lagging measured joints sees a target that
        leads the measured pose (as every running plan's does) as several ticks
        away, saturates its velocity limits and trades position for orientation,
        and a chunk that starts at the measured pose makes the stream turn back
        to it (the arm stops at every chunk boundary). Targets stay those of the
        chunk (made absolute at the measured poses).
        """
        chunk = np.asarray(chunk, dtype=float)
        if chunk.ndim != 2 or not 0 <= skip < chunk.shape[0]:
            raise ValueError(f"skip = {skip} must index a row of the chunk of shape {chunk.shape}")
        measured = self.ee_poses()
        q0 = self.plan_start()
        if q0 is None and skip and isinstance(self.mapper, IKActionMapper):
            q0 = self.mapper.follow(self.joint_positions, chunk[:skip])
        rows = chunk[skip:]
        if q0 is None:
            traj = self.mapper.map_chunk(self.joint_positions, rows)
        else:
            rows = to_relative(to_absolute(rows, measured), self.mapper.ee_poses(q0))
            traj = self.mapper.map_chunk(self.joint_positions, rows, ik_start=q0)
        self._plan, self._plan_ticks = traj, 0
        return traj

    def hold(self) -> JointTrajectory:
        """Stop where the robot is (jerk-limited), grippers as commanded; the running plan ends."""
        traj = self.mapper.map_chunk(self.joint_positions, hold_chunk(self._gripper_cmd.copy(), self.n_arms))
        self._plan, self._plan_ticks = None, 0
        return traj

    def execute(self, chunk: np.ndarray, on_step: Callable[[StepRecord], Any] | None = None,
                ticks: int | None = None) -> ChunkResult:
        """Execute the first ``ticks`` rows (all by default) of a canonical chunk tick by tick.

        Loaded by :meth:`load`; stops early on an intervention.
        """
        traj = self.load(chunk)
        steps: list[StepRecord] = []
        for _ in range(traj.horizon if ticks is None else min(ticks, traj.horizon)):
            record = self.step()
            steps.append(record)
            if on_step is not None:
                on_step(record)
            if record.intervention is not None or record.fault is not None:
                return ChunkResult(steps, traj, interrupted=True)
        return ChunkResult(steps, traj, interrupted=False)

    def step(self) -> StepRecord:
        """Advance one control step along the mapper's current stream."""
        self.monitor.start()
        cmd = None
        for _ in range(self.config.physics_substeps):
            cmd = self.mapper.step()
            self.data.ctrl[self._joint_act] = cmd.q
            self._gripper_cmd[:] = cmd.gripper
            self._apply_gripper()
            mujoco.mj_step(self.model, self.data)
            self.monitor.observe(self.data)
            if self.integrity.config.enabled:
                self.integrity.observe(self.data, self.time)
        tele = self.monitor.finish()
        self._plan_ticks += 1
        self._detect_drops(tele)
        progress = float(self.task.progress(self))
        self._outcome = self.success_hold.update(self.time, self.task.outcome(self))
        record = StepRecord(
            time_s=self.time, progress=progress, subtask=int(self.task.subtask_index(self)), telemetry=tele,
            joint_command=cmd.q.copy(), gripper_command=self._gripper_cmd.copy(),
        )
        if self.integrity.config.enabled:
            fault = self.integrity.finish(self.data, self.time)
            if (fault is not None and fault.contact == ROBOT_ENVIRONMENT and self.intervention_config.enabled
                    and collision_reason(tele, self.intervention_config, self.task.thresholds.protective_stop)):
                self.integrity.dismiss()  # the arm was driven into the environment: the collision below counts
            elif fault is not None:
                record.fault = self.fault = self.fault or fault
                return record  # a broken simulation decides nothing more: the trial ends
        if self.intervention_config.enabled:
            record.intervention = self._check_interventions(tele, progress)
            if record.intervention is not None:
                self._plan = None  # re-homed: the plan is void
        return record

    def _detect_drops(self, tele: StepTelemetry) -> None:
        """A drop: an object leaves a grasp and then falls faster than ``DROP_SPEED``.

        A placement releases the item a centimetre or two above its support
        (it lands at about 0.5 m/s); a slip or an early release mid-air falls
        further and faster. Watched for ``DROP_WINDOW_S`` after the release.
        """
        held_now = {o for o in tele.grasp if o >= 0}
        for obj in self._was_held - held_now:
            self._released[obj] = self.time
        self._was_held = held_now
        for obj, t_release in list(self._released.items()):
            body = self.index.object_bodies[obj]
            vz = self.data.cvel[body][5]  # linear velocity z (cvel is [angular, linear])
            if obj in held_now or self.time - t_release > DROP_WINDOW_S:
                del self._released[obj]
            elif vz < -DROP_SPEED:
                tele.drop.append(obj)
                del self._released[obj]

    # ------------------------------------------------------------------ interventions

    def _check_interventions(self, tele: StepTelemetry, progress: float) -> Intervention | None:
        reason = collision_reason(tele, self.intervention_config, self.task.thresholds.protective_stop)
        if reason:
            return self._intervene(InterventionCause.COLLISION, reason, self.rehome())
        ee = self.ee_poses()[:, :3, 3]
        reason = self.deadlock.update(self.time, progress, ee)
        if reason:
            return self._intervene(InterventionCause.DEADLOCK, reason, self.rehome())
        reasons = self.task.unrecoverable(self)
        if reasons:
            remedy = self.task.recover(self, reasons, self.rng)
            mujoco.mj_forward(self.model, self.data)
            self.integrity.rebase(self.data)
            return self._intervene(InterventionCause.UNRECOVERABLE, "; ".join(reasons), remedy)
        return None

    def _intervene(self, cause: InterventionCause, detail: str, remedy: str) -> Intervention:
        event = Intervention(cause=cause, time_s=self.time, detail=detail, remedy=remedy)
        self.interventions.append(event)
        self.deadlock.reset()
        return event

    def rehome(self) -> str:
        """The minimum fix after a collision or deadlock: the arms back at home, grippers open."""
        self.data.qpos[self.index.robot_qpos] = self.home
        self.data.qvel[self.index.robot_qvel] = 0.0
        self.data.ctrl[self._joint_act] = self.home
        self._gripper_cmd[:] = 0.0
        self._apply_gripper()
        mujoco.mj_forward(self.model, self.data)
        self.mapper.reset(self.home, self._gripper_cmd)
        self._plan, self._plan_ticks = None, 0
        self.monitor.reset_torque_runs()
        self.integrity.rebase(self.data)  # the teleport is the harness's, not an energy spike
        return "re-homed the arms and opened the grippers"

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()


def _mapper_at_rates(mapper: ActionMapper, config: SimConfig) -> ActionMapper:
    """The embodiment's mapper, streaming once per physics step of this simulation."""
    if not isinstance(mapper, IKActionMapper):
        return mapper
    rates = dataclasses.replace(mapper.config, control_dt=config.control_dt, stream_dt=config.timestep)
    if rates == mapper.config:
        return mapper
    return IKActionMapper(mapper.ik, mapper.arm_names, mapper.joint_limits, mapper.workspace, rates)


# run_trial is public API (generated plugin tests import it from here); its home is sim/trial.py.
from cortex_sdk.sim.trial import run_trial  # noqa: E402,F401
