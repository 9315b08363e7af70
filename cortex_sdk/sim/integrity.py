"""Simulation integrity: a per-step monitor that tells a broken simulation from a failing policy.

A soft-contact simulator can let a light screw sink into a floor, a finger
pass into a can, or an item shoot off with energy no actuator gave it. A
trial that ran through such a state measured the simulator, not the
policy: the monitor ends it as a *simulation fault*
(:class:`SimulationFault`, recorded in the trial record's ``fault``),
reported apart from the policy's failures and from the protocol's
interventions.

Checks (every physics step, limits in :class:`IntegrityConfig`):

- **penetration**: a contact deeper than ``max_penetration_m`` (MuJoCo's
  contact distance ``dist < 0`` is the overlap of the two geoms) that
  involves an object (with the robot, the environment or another object)
  or the robot against the environment. The simulator counts the latter as
  the collision it is where the same step raises one (a link through the
  table, a protective stop): the controller drove the arm there. Contacts between robot links are
  left out: the collision meshes of neighbouring links overlap by
  construction (:class:`~cortex_sdk.sim.scene.SceneIndex`'s structural pairs)
  and arm-arm and self contact are collisions of the protocol already.
- **velocity**: an object faster than ``max_object_speed`` (m/s) or
  spinning faster than ``max_object_spin`` (rad/s).
- **energy**: the objects' kinetic energy ``sum_i (m_i |v_i|^2 + w_i^T I_i w_i) / 2``
  rising by more than ``max_energy_step_j`` within one control step (an
  ejection out of an overlap: no arm hands an item that much in 1/30 s).
- **instability**: a non-finite state, or MuJoCo's bad-acceleration
  warning (it resets the state when the solver diverges).

The deepest contact of each class over a trial is kept (``deepest``) for
benchmarks (``benchmarks/contact_integrity.py``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import mujoco
import numpy as np

from cortex_sdk.config import Config, require
from cortex_sdk.sim.scene import SceneIndex

OBJECT = "object"
"""Contact class: an object against anything."""
ROBOT_ENVIRONMENT = "robot_environment"
"""Contact class: the robot against the static environment."""


@dataclasses.dataclass
class IntegrityConfig(Config):
    """Limits past which a simulated state is a simulation fault, not a policy's doing."""

    max_penetration_m: float = 0.003
    """Deepest allowed overlap of two geoms in contact (m)."""
    max_object_speed: float = 6.0
    """m/s: an item falling off a 0.75 m table lands at 3.8 m/s."""
    max_object_spin: float = 300.0
    """rad/s: a screw's rim at 300 rad/s moves at 2.4 m/s."""
    max_energy_step_j: float = 2.0
    """Kinetic energy the objects may gain in one control step (J)."""
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in ("max_penetration_m", "max_object_speed", "max_object_spin", "max_energy_step_j"):
            value = getattr(self, name)
            require(isinstance(value, (int, float)) and math.isfinite(value) and value > 0,
                    f"integrity.{name} = {value!r} must be a finite number > 0")


@dataclasses.dataclass(frozen=True)
class SimulationFault:
    """Why a trial's simulation can no longer be trusted: ``kind`` is ``penetration``, ``velocity``,
    ``energy`` or ``unstable``; ``detail`` names the bodies and the numbers."""

    kind: str
    time_s: float
    detail: str
    contact: str = ""
    """For a penetration, its contact class (:data:`OBJECT` or :data:`ROBOT_ENVIRONMENT`)."""

    def __str__(self) -> str:
        return f"{self.kind} at {self.time_s:.2f} s: {self.detail}"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class IntegrityMonitor:
    """Watches one simulation's physics steps; see the module docstring for the checks."""

    def __init__(self, model: mujoco.MjModel, index: SceneIndex, config: IntegrityConfig | None = None):
        self.model = model
        self.index = index
        self.config = config or IntegrityConfig()
        self._objects = np.asarray(index.object_bodies, dtype=int)
        # Every body an object carries (a lid, the plates of a paper sheet) counts for its energy.
        self._object_tree = np.flatnonzero(index.object_of_geom[np.arange(model.ngeom)] >= 0)
        self._object_bodies_all = np.unique(model.geom_bodyid[self._object_tree]) if len(self._object_tree) else \
            np.zeros(0, dtype=int)
        self.reset(None)

    def reset(self, data: mujoco.MjData | None) -> None:
        """Start a new trial: forget the deepest contacts and the energy baseline."""
        self.deepest: dict[str, tuple[float, str]] = {OBJECT: (0.0, ""), ROBOT_ENVIRONMENT: (0.0, "")}
        self._fault: SimulationFault | None = None
        self._energy = self.kinetic_energy(data) if data is not None else 0.0
        self._warnings = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number) if data is not None else 0

    def rebase(self, data: mujoco.MjData) -> None:
        """Take the current energy as the baseline (after a harness teleport, which is no spike)."""
        self._energy = self.kinetic_energy(data)

    def kinetic_energy(self, data: mujoco.MjData) -> float:
        """Kinetic energy of the task's objects (J), from each body's spatial velocity and inertia."""
        bodies = self._object_bodies_all
        if not len(bodies):
            return 0.0
        v = np.empty((len(bodies), 6))
        for i, b in enumerate(bodies):
            mujoco.mj_objectVelocity(self.model, data, mujoco.mjtObj.mjOBJ_BODY, int(b), v[i], 1)  # local frame
        m = self.model.body_mass[bodies]
        inertia = self.model.body_inertia[bodies]  # principal, in the inertia frame; local frame is close enough
        return float(0.5 * np.sum(m * np.sum(v[:, 3:] ** 2, axis=1)) + 0.5 * np.sum(inertia * v[:, :3] ** 2))

    def _pair(self, g0: int, g1: int) -> str:
        def name(g: int) -> str:
            return mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or self.model.body(
                int(self.model.geom_bodyid[g])).name
        return f"{name(g0)} | {name(g1)}"

    def observe(self, data: mujoco.MjData, time_s: float) -> None:
        """Check the current physics state (call after each mj_step); the first fault is kept."""
        ncon = data.ncon
        if ncon:
            con = data.contact
            active = con.efc_address[:ncon] >= 0
            depth = -con.dist[:ncon]
            g = con.geom[:ncon]
            idx = self.index
            obj = (idx.object_of_geom[g] >= 0).any(axis=1)
            robot, static = idx.robot_geom[g], idx.static_geom[g]
            robot_env = (robot[:, 0] & static[:, 1]) | (robot[:, 1] & static[:, 0])
            for kind, mask in ((OBJECT, obj & active), (ROBOT_ENVIRONMENT, robot_env & active)):
                if not np.any(mask):
                    continue
                i = int(np.flatnonzero(mask)[np.argmax(depth[mask])])
                if depth[i] > self.deepest[kind][0]:
                    self.deepest[kind] = (float(depth[i]), self._pair(int(g[i, 0]), int(g[i, 1])))
                if depth[i] > self.config.max_penetration_m and self._fault is None:
                    self._fault = SimulationFault(
                        "penetration", time_s,
                        f"{self._pair(int(g[i, 0]), int(g[i, 1]))} overlap by {1e3 * depth[i]:.1f} mm "
                        f"> {1e3 * self.config.max_penetration_m:.1f} mm", contact=kind)
        if self._fault is None and len(self._objects):
            vel = data.cvel[self._objects]  # [angular, linear] at the body's centre of mass frame origin
            speed = np.linalg.norm(vel[:, 3:], axis=1)
            spin = np.linalg.norm(vel[:, :3], axis=1)
            k = int(np.argmax(speed))
            if speed[k] > self.config.max_object_speed:
                self._fault = SimulationFault(
                    "velocity", time_s, f"{self.model.body(int(self._objects[k])).name} moves at {speed[k]:.1f} m/s "
                    f"> {self.config.max_object_speed:.1f} m/s")
            k = int(np.argmax(spin))
            if self._fault is None and spin[k] > self.config.max_object_spin:
                self._fault = SimulationFault(
                    "velocity", time_s, f"{self.model.body(int(self._objects[k])).name} spins at {spin[k]:.0f} rad/s "
                    f"> {self.config.max_object_spin:.0f} rad/s")

    def finish(self, data: mujoco.MjData, time_s: float) -> SimulationFault | None:
        """Close a control step: the energy and stability checks, then the step's fault (or None)."""
        warnings = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        if self._fault is None and (warnings > self._warnings or not np.all(np.isfinite(data.qpos))
                                    or not np.all(np.isfinite(data.qvel))):
            self._fault = SimulationFault("unstable", time_s, "the physics diverged (non-finite state or bad "
                                          "acceleration: MuJoCo reset the state)")
        self._warnings = warnings
        energy = self.kinetic_energy(data)
        if self._fault is None and energy - self._energy > self.config.max_energy_step_j:
            self._fault = SimulationFault(
                "energy", time_s, f"the objects gained {energy - self._energy:.1f} J in one control step "
                f"> {self.config.max_energy_step_j:.1f} J")
        self._energy = energy
        return self._fault

    @property
    def fault(self) -> SimulationFault | None:
        return self._fault

    def dismiss(self) -> None:
        """Drop the step's fault: the simulator decided it was a protocol event (a robot driven into the
        environment is a collision the harness counts and re-homes, not a broken simulation)."""
        self._fault = None


__all__ = ["IntegrityConfig", "IntegrityMonitor", "SimulationFault", "OBJECT", "ROBOT_ENVIRONMENT"]
