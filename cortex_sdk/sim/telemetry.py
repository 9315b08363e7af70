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

Protective-stop channels (not dataset channels; see
:class:`~cortex_sdk.contract.ProtectiveStop` for the pairs and why the
robot-object one is a net force):

- ``robot_env_pair_force``: largest summed normal force of one arm (or the
  robot's body) against one static body (N);
- ``robot_object_pair_force``: largest net normal force of one arm on one
  object, all its bodies together (N);
- ``object_env_pair_force``: largest summed normal force of one object
  that the robot touches against one static body (N);
- ``pressing``: the pair behind the largest of those three, by name;
- ``torque_saturated_s``: longest run (s, up to this step) of an arm joint's
  actuator force at the saturation fraction of its limit or above, and
  ``saturated_joint`` its name.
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
    robot_env_pair_force: float = 0.0
    robot_object_pair_force: float = 0.0
    object_env_pair_force: float = 0.0
    pressing: dict[str, str] = dataclasses.field(default_factory=dict)
    """Contact class -> the pair (``"left arm | toolbox"``) behind that class's largest pair force."""
    torque_saturated_s: float = 0.0
    saturated_joint: str = ""

    def vector(self) -> np.ndarray:
        """Numeric channels in :data:`CHANNELS` order, for datasets."""
        return np.array([float(getattr(self, c)) for c in CHANNELS], dtype=np.float32)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class ContactMonitor:
    """Accumulates contact telemetry over the physics substeps of one control step.

    ``joint_actuators`` (the arm joints' position actuators) and
    ``torque_fraction`` feed the joint-torque saturation channels; without
    them those channels stay 0. ``arm_names`` name the arms in ``pressing``.
    """

    def __init__(self, model: mujoco.MjModel, index: SceneIndex, n_arms: int,
                 joint_actuators: np.ndarray | None = None, torque_fraction: float = 1.0,
                 arm_names: tuple[str, ...] = ()):
        self.model = model
        self.index = index
        self.n_arms = n_arms
        self._fingers = [
            set(int(f) for f in np.unique(index.finger_of_geom[index.arm_of_geom == a]) if f >= 0)
            for a in range(n_arms)
        ]
        # Entities of the protective stop: an arm (0..n_arms-1) or the robot's body (n_arms) for a robot
        # geom, the object index for an object geom, the body id for a static geom.
        self._robot_entity = np.where(index.arm_of_geom >= 0, index.arm_of_geom, n_arms)
        self._arm_names = tuple(arm_names) or tuple(f"arm {a}" for a in range(n_arms))
        self._object_names = tuple(model.body(b).name for b in index.object_bodies)
        self._joint_act = np.asarray(joint_actuators if joint_actuators is not None else [], dtype=int)
        limit = model.actuator_forcerange[self._joint_act, 1] if len(self._joint_act) else np.zeros(0)
        limited = model.actuator_forcelimited[self._joint_act] == 1 if len(self._joint_act) else np.zeros(0, bool)
        # An unlimited actuator never saturates: an infinite limit.
        self._torque_limit = np.where(limited & (limit > 0), limit, np.inf) * torque_fraction
        self._saturated_run = np.zeros(len(self._joint_act))
        self.start()

    def reset_torque_runs(self) -> None:
        """Forget saturation runs (a reset or re-home starts the arm afresh)."""
        self._saturated_run[:] = 0.0

    def _entity_name(self, kind: str, entity: int) -> str:
        if kind == "robot":
            return self._arm_names[entity] if entity < self.n_arms else "robot body"
        if kind == "object":
            return self._object_names[entity]
        return self.model.body(entity).name or "world"

    def _pair_force(self, mask: np.ndarray, left: np.ndarray, right: np.ndarray, force: np.ndarray,
                    normal: np.ndarray | None, nright: int) -> tuple[float, int, int]:
        """Largest per-pair force over the contacts in ``mask``: the sum of ``force`` per (left, right)
        pair, or with ``normal`` (signed per contact) the norm of the summed force vectors."""
        key = left[mask] * nright + right[mask]
        pairs, inverse = np.unique(key, return_inverse=True)
        if normal is None:
            totals = np.bincount(inverse, weights=force[mask], minlength=len(pairs))
        else:
            vec = normal[mask] * force[mask, None]
            totals = np.linalg.norm(np.stack([np.bincount(inverse, weights=vec[:, i], minlength=len(pairs))
                                              for i in range(3)], axis=1), axis=1)
        best = int(np.argmax(totals))
        return float(totals[best]), int(pairs[best] // nright), int(pairs[best] % nright)

    def _record_pair(self, channel: str, value: float, names: tuple[str, str]) -> None:
        t = self.current
        if value > getattr(t, channel):
            setattr(t, channel, value)
            t.pressing[channel.removesuffix("_pair_force")] = f"{names[0]} | {names[1]}"

    def start(self) -> None:
        self.current = StepTelemetry(
            gripper_object_contact=[False] * self.n_arms, grasp=[-1] * self.n_arms, drop=[], pressing={}
        )
        self._touch: list[dict[int, set[int]]] = [dict() for _ in range(self.n_arms)]

    def observe(self, data: mujoco.MjData) -> None:
        """Read the contacts and joint torques of the current physics state (call after each mj_step)."""
        if len(self._joint_act):
            saturated = np.abs(data.actuator_force[self._joint_act]) >= self._torque_limit
            self._saturated_run = np.where(saturated, self._saturated_run + self.model.opt.timestep, 0.0)
            j = int(np.argmax(self._saturated_run))
            if self._saturated_run[j] > self.current.torque_saturated_s:
                self.current.torque_saturated_s = float(self._saturated_run[j])
                self.current.saturated_joint = self.model.actuator(int(self._joint_act[j])).name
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
        body = self.model.geom_bodyid[g]
        nbody = self.model.nbody
        if np.any(re):
            side = static[:, 1]  # the robot is side 0 where the static geom is side 1
            rent = np.where(side, self._robot_entity[g[:, 0]], self._robot_entity[g[:, 1]])
            sbody = np.where(side, body[:, 1], body[:, 0])
            value, r, b = self._pair_force(re, rent, sbody, force, None, nbody)
            self._record_pair("robot_env_pair_force", value,
                              (self._entity_name("robot", r), self._entity_name("static", b)))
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
        oe = ((obj[:, 0] >= 0) & static[:, 1]) | ((obj[:, 1] >= 0) & static[:, 0])
        ro = (robot[:, 0] & (obj[:, 1] >= 0)) | (robot[:, 1] & (obj[:, 0] >= 0))
        # Only an object the robot touches now: a robot drives it into the environment. A falling or toppling
        # item's landing is an impact of its own (hard contacts make brief 200 N peaks), no robot's press.
        pushed = np.unique(np.where(robot[:, 0], obj[:, 1], obj[:, 0])[ro])
        oe &= np.isin(np.where(obj[:, 0] >= 0, obj[:, 0], obj[:, 1]), pushed)
        if np.any(oe):
            side = obj[:, 0] >= 0
            oent = np.where(side, obj[:, 0], obj[:, 1])
            sbody = np.where(side, body[:, 1], body[:, 0])
            value, o, b = self._pair_force(oe, oent, sbody, force, None, nbody)
            self._record_pair("object_env_pair_force", value,
                              (self._entity_name("object", o), self._entity_name("static", b)))
        if np.any(ro):
            side = robot[:, 0]
            rent = np.where(side, self._robot_entity[g[:, 0]], self._robot_entity[g[:, 1]])
            oent = np.where(side, obj[:, 1], obj[:, 0])
            # The contact normal points from geom 0 to geom 1: flip it where the robot is geom 1, so every
            # contact of a pair pushes the same way and a squeeze from both sides cancels.
            normal = con.frame[:ncon, :3][active] * np.where(side, 1.0, -1.0)[:, None]
            value, r, o = self._pair_force(ro, rent, oent, force, normal, max(len(self._object_names), 1))
            self._record_pair("robot_object_pair_force", value,
                              (self._entity_name("robot", r), self._entity_name("object", o)))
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
