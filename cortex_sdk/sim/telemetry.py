"""Per-step telemetry from MuJoCo contacts, as a deployed robot would log it.

Contact normal forces come straight from the constraint solver: with
elliptic friction cones (set in :func:`~cortex_sdk.sim.scene.add_room`) the
first row of each contact's constraint block is its normal force, so
``efc_force[contact.efc_address]`` gives every normal force in one vectorised
read, every physics substep, at negligible cost.

Channels (maxima over the substeps of one control step):

- ``contact_force_max``: largest contact normal force anywhere (N);
- ``robot_env_force``: largest force between a robot geom and the static
  environment (table, bins, floor) (N);
- ``link_env_contact``: a robot link that is not part of a gripper touches
  the environment (a collision whatever the force);
- ``arm_arm_force``: largest force between geoms of two different arms (N);
- ``self_force``: largest force between two robot links of one arm, or an arm
  and the robot's body, that do not touch by design (not parent, grandparent
  or sibling, not both in one gripper) (N);
- ``gripper_object_contact[arm]``: the arm's gripper touches an object;
- ``grasp[arm]``: index of the object both fingers of that arm touch, else -1;
- ``object_robot_force``: largest force between an object and the robot (N).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import mujoco
import numpy as np

from cortex_sdk.sim.scene import SceneIndex

CHANNELS = (
    "contact_force_max",
    "robot_env_force",
    "link_env_contact",
    "arm_arm_force",
    "self_force",
    "object_robot_force",
)


@dataclasses.dataclass
class StepTelemetry:
    """Telemetry of one control step (see module docstring for the channels)."""

    contact_force_max: float = 0.0
    robot_env_force: float = 0.0
    link_env_contact: bool = False
    arm_arm_force: float = 0.0
    self_force: float = 0.0
    object_robot_force: float = 0.0
    gripper_object_contact: list[bool] = dataclasses.field(default_factory=list)
    grasp: list[int] = dataclasses.field(default_factory=list)
    drop: list[int] = dataclasses.field(default_factory=list)
    """Objects released from a grasp while still in the air this step (filled by the simulator)."""

    def vector(self) -> np.ndarray:
        """Numeric channels in :data:`CHANNELS` order, for datasets."""
        return np.array([float(getattr(self, c)) for c in CHANNELS], dtype=np.float32)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class ContactMonitor:
    """Accumulates contact telemetry over the physics substeps of one control step."""

    def __init__(self, model: mujoco.MjModel, index: SceneIndex, n_arms: int):
        self.model = model
        self.index = index
        self.n_arms = n_arms
        self._fingers = [
            set(int(f) for f in np.unique(index.finger_of_geom[index.arm_of_geom == a]) if f >= 0)
            for a in range(n_arms)
        ]
        self.start()

    def start(self) -> None:
        self.current = StepTelemetry(
            gripper_object_contact=[False] * self.n_arms, grasp=[-1] * self.n_arms, drop=[]
        )
        self._touch: list[dict[int, set[int]]] = [dict() for _ in range(self.n_arms)]

    def observe(self, data: mujoco.MjData) -> None:
        """Read the contacts of the current physics state (call after each mj_step)."""
        ncon = data.ncon
        if ncon == 0:
            return
        con = data.contact
        adr = con.efc_address[:ncon]
        active = adr >= 0
        if not np.any(active):
            return
        g = con.geom[:ncon][active]
        force = np.abs(data.efc_force[adr[active]])
        idx = self.index
        t = self.current
        t.contact_force_max = max(t.contact_force_max, float(force.max()))
        arm = idx.arm_of_geom[g]  # (n, 2)
        static = idx.static_geom[g]
        obj = idx.object_of_geom[g]
        robot = idx.robot_geom[g]
        grip = idx.gripper_geom[g]
        # robot vs environment; a link that is not part of a gripper touching it is a collision
        re = (robot[:, 0] & static[:, 1]) | (robot[:, 1] & static[:, 0])
        if np.any(re):
            t.robot_env_force = max(t.robot_env_force, float(force[re].max()))
            link = (robot[:, 0] & ~grip[:, 0] & static[:, 1]) | (robot[:, 1] & ~grip[:, 1] & static[:, 0])
            t.link_env_contact |= bool(np.any(link & (force > 1.0)))
        both = robot[:, 0] & robot[:, 1]
        if np.any(both):
            bodies = self.model.geom_bodyid[g]
            designed = idx.structural[bodies[:, 0], bodies[:, 1]] | (grip[:, 0] & grip[:, 1] & (arm[:, 0] == arm[:, 1]))
            cross = both & (arm[:, 0] >= 0) & (arm[:, 1] >= 0) & (arm[:, 0] != arm[:, 1]) & ~designed
            if np.any(cross):
                t.arm_arm_force = max(t.arm_arm_force, float(force[cross].max()))
            own = both & ~cross & ((arm[:, 0] >= 0) | (arm[:, 1] >= 0)) & ~designed
            if np.any(own):
                t.self_force = max(t.self_force, float(force[own].max()))
        ro = (robot[:, 0] & (obj[:, 1] >= 0)) | (robot[:, 1] & (obj[:, 0] >= 0))
        if np.any(ro):
            t.object_robot_force = max(t.object_robot_force, float(force[ro].max()))
            for (g0, g1), o0, o1 in zip(g[ro], obj[ro][:, 0], obj[ro][:, 1]):
                for geom, other_obj in ((g0, o1), (g1, o0)):
                    a = idx.arm_of_geom[geom]
                    if a < 0 or other_obj < 0:
                        continue
                    if idx.gripper_geom[geom]:
                        t.gripper_object_contact[a] = True
                    finger = idx.finger_of_geom[geom]
                    if finger >= 0:
                        self._touch[a].setdefault(int(other_obj), set()).add(int(finger))

    def finish(self) -> StepTelemetry:
        """Close the control step: decide grasps (both fingers on one object)."""
        t = self.current
        for a in range(self.n_arms):
            for obj, touched in self._touch[a].items():
                # Two opposing fingers (a parallel jaw) or most fingers of a hand on one object.
                if len(touched) >= 2 and len(touched) >= min(len(self._fingers[a]), 2):
                    t.grasp[a] = obj
        return t
