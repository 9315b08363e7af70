"""One UR5 arm (example-robot-data ``ur5_robot.urdf``) with the Cortex parallel-jaw gripper.

World frame: the arm's base sits on the table top (z = 0) at the origin and
works towards +x; the home pose holds the gripper 0.32 m above the table,
pointing down. The workspace box spans the tabletop in front of the arm.
"""

from __future__ import annotations

import math

from cortex_sdk.robots import ArmConfig, PartConfig, URDFEmbodiment, URDFEmbodimentConfig

UR5_URDF = "ur_description/urdf/ur5_robot.urdf"
UR5_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
UR5_ARM_LINKS = ("upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
"""Links that can come near another arm (the base and shoulder stay put)."""


def ur5_home(pan: float = 0.0) -> tuple[float, ...]:
    """Elbow up, tool pointing straight down, 0.49 m in front of the base at ``pan = 0``."""
    return (pan, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)


class SingleUR(URDFEmbodiment):
    """A UR5 on the table with a parallel-jaw gripper."""

    name = "single_ur"
    summary = "one UR5 arm with an 85 mm parallel-jaw gripper, tabletop in front (+x)"

    @classmethod
    def default_config(cls) -> URDFEmbodimentConfig:
        return URDFEmbodimentConfig(
            parts=(PartConfig(urdf=UR5_URDF),),
            arms=(ArmConfig(name="arm", base_link="base_link", flange_link="tool0", joints=UR5_JOINTS,
                            collision_links=UR5_ARM_LINKS),),
            home=dict(zip(UR5_JOINTS, ur5_home())),
            workspace_lower=(0.25, -0.35, 0.015),
            workspace_upper=(0.75, 0.35, 0.45),
            # UR5 datasheet: 180 deg/s on every joint (the URDF says 3.15 / 3.2 rad/s).
            max_velocity=math.pi,
        )


__all__ = ["SingleUR", "UR5_URDF", "UR5_JOINTS", "UR5_ARM_LINKS", "ur5_home"]
