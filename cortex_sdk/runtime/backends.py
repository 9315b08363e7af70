r"""Robot backends: what the deploy loop drives, one 30 Hz control tick at a time.

A backend owns the robot (simulated or real) and its safety layer, the
embodiment's :class:`~cortex_sdk.control.mapper.IKActionMapper`. The loop
calls::

    obs  = backend.reset(seed)          # robot at home, holding
    traj = backend.command(chunk)       # relative chunk from the CURRENT end-effector poses -> IK -> stream
    traj = backend.hold()               # stop where it is (jerk-limited), gripper unchanged
    tick = backend.step()               # advance one control tick along the stream
    obs  = backend.observe(render=True)

Backends:

* :class:`SimBackend` (``sim``, the default): the embedded MuJoCo
  :class:`~cortex_sdk.sim.env.Simulation`, with its intervention detectors.
* :class:`~cortex_sdk.runtime.ur.URBackend` (``ur``): Universal Robots arms
  through ``ur_rtde`` (``pip install 'cortex-sdk[ur]'``), streaming the
  mapper's joint targets with ``servoJ`` at the controller's rate, every arm's
  safety state read every tick (:mod:`cortex_sdk.runtime.ur`). Its dry run
  records the calls it would send and checks them. A policy needs cameras
  wired into observations, which no plugin provides for a real cell yet, so
  ``cortex deploy --backend ur`` runs the dry run only.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Protocol

import numpy as np

from cortex_sdk.contract import Embodiment, Intervention, Outcome, Task
from cortex_sdk.control.mapper import JointTrajectory


@dataclasses.dataclass
class Tick:
    """What one control tick did."""

    time_s: float
    joint_command: np.ndarray
    intervention: Intervention | None = None
    progress: float = 0.0


class Backend(Protocol):
    name: str
    embodiment: Embodiment
    control_dt: float

    def reset(self, seed: int) -> Any: ...
    def observe(self, render: bool = True) -> Any: ...
    def ee_poses(self) -> np.ndarray: ...
    def command(self, chunk: np.ndarray, skip: int = 0) -> JointTrajectory: ...
    def hold(self) -> JointTrajectory: ...
    def step(self) -> Tick: ...
    def outcome(self) -> Outcome: ...
    def close(self) -> None: ...


class SimBackend:
    """The embedded MuJoCo simulation as a backend (module docstring)."""

    name = "sim"

    def __init__(self, embodiment: Embodiment, task: Task, camera_size: int = 96, randomize: str = "none") -> None:
        from cortex_sdk.sim.env import Simulation
        from cortex_sdk.sim.scene import SimConfig

        self.embodiment = embodiment
        self.task = task
        # Policy frames are rendered on demand (once per decision), not every tick.
        # The object poses ride along in every observation (cheap); only a state-mode checkpoint reads them.
        self.sim = Simulation(embodiment, task, SimConfig(render=False, camera_width=camera_size,
                                                           camera_height=camera_size, observation_mode="state",
                                                           randomize=randomize))
        self.control_dt = self.sim.config.control_dt
        self.mapper = self.sim.mapper

    @property
    def max_translation(self) -> float:
        return float(getattr(self.mapper.config, "max_translation", math.inf))

    def reset(self, seed: int):
        return self.sim.reset(seed)

    def observe(self, render: bool = True):
        return self.sim.observe(render=render)

    def ee_poses(self) -> np.ndarray:
        return self.sim.ee_poses()

    def command(self, chunk: np.ndarray, skip: int = 0) -> JointTrajectory:
        """Map a chunk relative to the CURRENT end-effector poses, its first ``skip`` rows past.

        The IK continues the running plan (:meth:`Simulation.load` says how and why).
        """
        return self.sim.load(chunk, skip)

    def hold(self) -> JointTrajectory:
        return self.sim.hold()

    def step(self) -> Tick:
        record = self.sim.step()
        return Tick(time_s=record.time_s, joint_command=record.joint_command, intervention=record.intervention,
                    progress=record.progress)

    def outcome(self) -> Outcome:
        """The task's strict check, success once it has held (:meth:`Simulation.outcome`)."""
        return self.sim.outcome()

    def render(self, camera: str, width: int, height: int) -> np.ndarray:
        return self.sim.render(camera, width, height)

    def close(self) -> None:
        self.sim.close()


# --------------------------------------------------------------------------- Universal Robots

_UR_NAMES = ("URBackend", "URConfig", "DryRunReport", "validate_ur_config", "UR_HARDWARE_MAX_SPEED")


def __getattr__(name: str) -> Any:
    """The UR backend lives in :mod:`cortex_sdk.runtime.ur`; its names stay importable from here."""
    if name in _UR_NAMES:
        from cortex_sdk.runtime import ur

        return getattr(ur, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
