"""The Unitree G1 (example-robot-data ``g1_29dof_rev_1_0.urdf``), fixed base, at a table.

* Fixed base: the pelvis is bolted at ``(-0.2, 0, 0.05)`` in the world frame
  (table top at z = 0); the 12 leg joints are locked straight.
* Manipulation joints: waist (yaw, roll, pitch) and both 7-DoF arms, 17 in all;
  the IK uses the waist to extend reach.
* Grippers: the G1's rubber hands are removed and the Cortex parallel-jaw gripper
  is mounted on each wrist (one command per arm, like the UR embodiments), tilted
  45 degrees down from the forearm so top-down grasps sit mid-range of the wrist.
  (The ``with_hand`` URDF's 7-DoF Dex3 hands are not used.)
* The IK keeps each arm (upper arm to gripper) 1.5 cm off the torso; wrist yaw is limited to
  +-1.2 rad so the gripper cannot fold into its own forearm, wrist pitch to +-1.4 rad (the wrist's own links touch
  beyond +-1.5), and shoulder roll to >= 0.1 rad away from the torso (the shoulder's roll link presses the torso
  below -0.05 rad with the arm raised).
* Velocities: the URDF lists motor no-load speeds (20-37 rad/s); the arm is
  limited to 3 rad/s for tabletop work.
"""

from __future__ import annotations

from cortex_sdk.robots import ArmConfig, PartConfig, URDFEmbodiment, URDFEmbodimentConfig

G1_URDF = "g1_description/urdf/g1_29dof_rev_1_0.urdf"
LEG_JOINTS = tuple(
    f"{side}_{j}_joint"
    for side in ("left", "right")
    for j in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
)


def arm_joints(side: str) -> tuple[str, ...]:
    return tuple(
        f"{side}_{j}_joint"
        for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
    )


# Home: hands 0.2 m in front, 0.15 m to each side, 0.12 m above the table, grippers pointing down.
_HOME_ARM = {"left": (-1.08, 0.19, 0.2, 0.56, -0.11, 1.17, 0.05), "right": (-1.08, -0.19, -0.2, 0.56, 0.11, 1.17, -0.05)}


class Humanoid(URDFEmbodiment):
    """Unitree G1, fixed base, both arms and waist, parallel-jaw grippers on the wrists."""

    name = "humanoid"
    summary = "Unitree G1 on a fixed base: waist + two 7-DoF arms with parallel-jaw grippers"
    recipe_model = ("policy_dim=64", "policy_layers=2")
    """The 64-wide, 2-layer action head: on pick_place the 256 x 3 head of the other robots succeeded in 4/20
    validation trials on the simulation's poses (runs/rh30), this one in 17/20 on the same data (session 26,
    docs/results/pick_place_humanoid.md)."""
    recipe_episodes = 400
    """Twice the recipe's 200 demonstrations: with the head above, on the simulation's poses 47/50 validation trials
    against 42/50 with 200, and from the camera 41/50 against 38/50 through the same estimator (session 27,
    docs/results/pick_place_humanoid.md); the heads trained on 200 failed on seeds that differed head to head."""

    @classmethod
    def default_config(cls) -> URDFEmbodimentConfig:
        home = {"waist_pitch_joint": 0.11}
        for side, values in _HOME_ARM.items():
            home |= dict(zip(arm_joints(side), values))
        arms = tuple(
            ArmConfig(
                name=side, base_link="torso_link", flange_link=f"{side}_wrist_yaw_link", joints=arm_joints(side),
                mount_xyz=(0.05, 0.0, 0.0), mount_rpy=(0.0, 2.37, 0.0),
                collision_links=tuple(f"{side}_{l}_link" for l in ("elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")),
                body_clearance_links=tuple(
                    f"{side}_{l}_link" for l in ("shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
                ),
            )
            for side in ("left", "right")
        )
        return URDFEmbodimentConfig(
            parts=(
                PartConfig(
                    urdf=G1_URDF, base_xyz=(-0.2, 0.0, 0.05), locked_joints=LEG_JOINTS,
                    dropped_links=("left_rubber_hand", "right_rubber_hand"),
                ),
            ),
            arms=arms,
            home=home,
            workspace_lower=(0.05, -0.35, 0.015),
            workspace_upper=(0.30, 0.35, 0.25),
            min_arm_clearance=0.04,
            # The upper arm hangs 3 cm beside the torso at home; without this it pressed the torso.
            body_links=("torso_link",),
            body_clearance=0.015,
            max_velocity=3.0,
            # Beyond +-1.2 rad of wrist yaw the gripper folds into its own forearm (wrist_roll_link):
            # at +-1.6 they touch, at +-1.2 they keep >= 1.4 cm over the whole wrist-pitch range.
            # Wrist pitch and shoulder roll likewise (pairs the contact model keeps but the IK cannot see): beyond
            # +-1.5 rad of wrist pitch wrist_roll_link touches wrist_yaw_link (at +-1.4: >= 4.6 mm at any wrist
            # yaw); a shoulder roll below -0.05 rad (left; mirrored right) presses shoulder_roll_link into the torso
            # once the arm is raised (at 0.1: >= 4.7 mm for shoulder pitch -2.0 to -0.4). Carrying across the
            # body, the IK drove both there: 580-1200 N and a saturated shoulder or wrist, a protective stop in
            # 8 of 20 humanoid pick_place trials (seeds 1000-1019).
            position={f"{side}_wrist_yaw_joint": (-1.2, 1.2) for side in ("left", "right")}
            | {f"{side}_wrist_pitch_joint": (-1.4, 1.4) for side in ("left", "right")}
            | {"left_shoulder_roll_joint": (0.1, 2.2515), "right_shoulder_roll_joint": (-2.2515, -0.1)},
        )


__all__ = ["Humanoid", "G1_URDF", "LEG_JOINTS", "arm_joints"]
