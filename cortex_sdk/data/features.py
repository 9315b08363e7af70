r"""The features of a ``cortex collect`` dataset: entry names, the spec, and poses read back.

Frames
------
Frame ``t`` is the observation *before* control tick ``t`` and the action
commanded *at* tick ``t``; the labels describe what executing tick ``t``
did::

    observation.images.<camera>  (H, W, 3) uint8   each arm's wrist camera and "scene"
    observation.state            (S,)  joint positions, joint velocities, per arm the
                                       end-effector position (3) and 6D rotation (6),
                                       gripper widths (Observation.state_vector; entries named)
    observation.force            (6 n_arms,)  wrist force (N) and torque (N m) per arm
    action                       (ACTION_DIM,) ABSOLUTE canonical targets of tick t:
                                       per arm [p* (3), r6(R*) (6), g], padded slots zero
    telemetry.<channel>          one per StepTelemetry channel, plus ``grasp`` (1 while
                                       any gripper holds an object) and ``drop`` (1 when an
                                       object slipped out of a closed gripper)
    progress                     task progress after tick t
    subtask_index                the task's stage after tick t
    failure                      0, or the cause of an event at tick t: collision,
                                       deadlock, unrecoverable (a counted intervention,
                                       which wins) or drop

Training makes a relative chunk from a window of absolute actions starting
at frame ``t`` with the end-effector poses of frame ``t``::

    relative = to_relative(actions[t : t + H], ee_poses_from_state(state[t], state_names))

(:func:`ee_poses_from_state` finds the poses by the state's entry names, so
no caller slices the state by position.)

Per episode ``meta/episodes`` holds the embodiment, the task's outcome
(success, credit) at the end, the counted interventions and
``failure_cause`` = the injected failure mode (None for clean episodes).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM, MAX_ARMS, Embodiment, InterventionCause, Task
from cortex_sdk.control.rotations import rot6d_to_matrix
from cortex_sdk.data.spec import DatasetSpec
from cortex_sdk.errors import DatasetError

DROP_CAUSE = "drop"
FAILURE_CAUSES = tuple(c.value for c in InterventionCause) + (DROP_CAUSE,)
"""Labels of the per-frame ``failure`` feature (index k + 1 is ``FAILURE_CAUSES[k]``; 0 is none)."""
EXTRA_TELEMETRY = ("grasp", "drop")
ROTATION_NAMES = ("r11", "r21", "r31", "r12", "r22", "r32")
"""6D rotation entries: the first two columns of the rotation matrix, column by column."""


def camera_names(embodiment: Embodiment) -> tuple[str, ...]:
    """The cameras a simulation of ``embodiment`` renders: each arm's wrist camera, then the scene camera."""
    from cortex_sdk.sim.scene import SCENE_CAMERA

    return tuple(a.camera.name for a in embodiment.arms if a.camera) + (SCENE_CAMERA,)


VELOCITY_SUFFIX = ".vel"
"""Suffix of the joint-velocity entries of ``observation.state`` (:func:`state_names`)."""


def joint_velocity_indices(names: Sequence[str]) -> list[int]:
    """Positions of the joint velocities among ``observation.state``'s entry ``names``."""
    return [i for i, name in enumerate(names) if str(name).endswith(VELOCITY_SUFFIX)]


def state_names(embodiment: Embodiment) -> list[str]:
    """Names of :meth:`Observation.state_vector` entries, in order."""
    joints = list(embodiment.joint_names)
    names = [f"{j}.pos" for j in joints] + [f"{j}{VELOCITY_SUFFIX}" for j in joints]
    for arm in embodiment.arms:
        names += [f"{arm.name}.ee.{c}" for c in ("x", "y", "z")]
        names += [f"{arm.name}.ee.{r}" for r in ROTATION_NAMES]
    names += [f"{arm.name}.gripper_width" for arm in embodiment.arms]
    return names


def action_names(embodiment: Embodiment) -> list[str]:
    """Names of the :data:`ACTION_DIM` absolute action entries (absent arm slots are ``slot<k>.*``)."""
    slots = [a.name for a in embodiment.arms] + [f"slot{k}" for k in range(len(embodiment.arms), MAX_ARMS)]
    names = []
    for slot in slots:
        names += [f"{slot}.x", f"{slot}.y", f"{slot}.z", *(f"{slot}.{r}" for r in ROTATION_NAMES), f"{slot}.gripper"]
    assert len(names) == ACTION_DIM == ARM_ACTION_DIM * MAX_ARMS
    return names


def environment_state_names(object_names: Sequence[str]) -> list[str]:
    """Names of :meth:`Observation.environment_vector` entries: per object ``x y z`` and the 6D rotation."""
    return [f"{obj}.{c}" for obj in object_names for c in ("x", "y", "z", *ROTATION_NAMES)]


def scene_object_names(embodiment: Embodiment, task: Task) -> tuple[str, ...]:
    """The task objects (free bodies) of ``task``'s scene on ``embodiment``, in simulation order."""
    from cortex_sdk.sim.env import Simulation
    from cortex_sdk.sim.scene import SimConfig

    sim = Simulation(embodiment, task, SimConfig(render=False))
    try:
        return tuple(sim.object_names)
    finally:
        sim.close()


def collection_spec(embodiment: Embodiment, task: Task, camera_size: int = 96,
                    object_names: Sequence[str] = ()) -> DatasetSpec:
    """The :class:`DatasetSpec` of a collection of ``task`` on ``embodiment`` (module docstring)."""
    from cortex_sdk.data.format import FORCE_NAMES
    from cortex_sdk.sim.telemetry import CHANNELS

    return DatasetSpec(
        state_names=state_names(embodiment),
        action_names=action_names(embodiment),
        fps=30,
        cameras={cam: [camera_size, camera_size] for cam in camera_names(embodiment)},
        force=True,
        force_names=[f"{arm.name}.{c}" for arm in embodiment.arms for c in FORCE_NAMES],
        environment_state_names=environment_state_names(object_names),
        telemetry=[*CHANNELS, *EXTRA_TELEMETRY],
        progress=True,
        subtasks=[s.name for s in task.subtasks],
        failure_causes=list(FAILURE_CAUSES),
        robot_type=embodiment.name,
    )


def ee_poses_from_state(state: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """End-effector poses ``(..., n_arms, 4, 4)`` from recorded ``observation.state`` rows.

    ``names`` are the state's entry names (``features["observation.state"]["names"]``);
    the arms are those with ``<arm>.ee.x`` entries, in state order (the canonical arm order).
    """
    names = list(names)
    arms = [n[: -len(".ee.x")] for n in names if n.endswith(".ee.x")]
    if not arms:
        raise DatasetError(
            "observation.state has no '<arm>.ee.x' entries; this dataset was not recorded by cortex collect, "
            "so read the end-effector poses from its own features"
        )
    state = np.asarray(state, dtype=np.float64)
    out = np.zeros((*state.shape[:-1], len(arms), 4, 4))
    out[..., :, 3, 3] = 1.0
    for a, arm in enumerate(arms):
        try:
            p = [names.index(f"{arm}.ee.{c}") for c in ("x", "y", "z")]
            r = [names.index(f"{arm}.ee.{c}") for c in ROTATION_NAMES]
        except ValueError:
            raise DatasetError(f"observation.state names arm {arm!r} but lacks its full end-effector pose "
                               f"({arm}.ee.x/y/z and {arm}.ee.r11..r32)") from None
        out[..., a, :3, 3] = state[..., p]
        out[..., a, :3, :3] = rot6d_to_matrix(state[..., r])
    return out


__all__ = [
    "DROP_CAUSE",
    "EXTRA_TELEMETRY",
    "FAILURE_CAUSES",
    "ROTATION_NAMES",
    "action_names",
    "camera_names",
    "collection_spec",
    "ee_poses_from_state",
    "environment_state_names",
    "joint_velocity_indices",
    "scene_object_names",
    "state_names",
]
