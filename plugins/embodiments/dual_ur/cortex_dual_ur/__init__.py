"""Two UR5 arms (``left_``, ``right_``) side by side at one table, each with a parallel-jaw gripper.

World frame: both bases sit on the table top (z = 0) at ``y = +-base_separation / 2``
and work towards +x; their home poses hold the grippers 0.15 m inboard of
their bases, 0.32 m above the table, pointing down. The workspace box spans
the shared tabletop; the IK keeps 5 cm between the arms (links and grippers).
"""

from __future__ import annotations

import math

from cortex_sdk.robots import ArmConfig, PartConfig, URDFEmbodiment, URDFEmbodimentConfig
from cortex_single_ur import UR5_ARM_LINKS, UR5_JOINTS, UR5_URDF, ur5_home

# The UR5 TCP at pan = 0 of ur5_home() sits at (0.487, 0.109) from the base; pan
# theta moves its y to r sin(theta + phi): solve for 0.15 m inboard.
_R, _PHI = math.hypot(0.487, 0.109), math.atan2(0.109, 0.487)


def inboard_pan(y_offset: float) -> float:
    """Shoulder pan that puts the home TCP ``y_offset`` (m) sideways of its base."""
    return math.asin(y_offset / _R) - _PHI


def dual_ur_config(base_separation: float = 0.8, base_x: float = 0.0, inboard: float = 0.15) -> URDFEmbodimentConfig:
    """Two UR5s ``base_separation`` apart (m), both facing +x; configurable base poses."""
    half = base_separation / 2
    parts = (
        PartConfig(urdf=UR5_URDF, prefix="left_", base_xyz=(base_x, half, 0.0)),
        PartConfig(urdf=UR5_URDF, prefix="right_", base_xyz=(base_x, -half, 0.0)),
    )
    arms = tuple(
        ArmConfig(name=side, part=i, base_link="base_link", flange_link="tool0", joints=UR5_JOINTS,
                  collision_links=UR5_ARM_LINKS)
        for i, side in enumerate(("left", "right"))
    )
    home = dict(zip((f"left_{j}" for j in UR5_JOINTS), ur5_home(inboard_pan(-inboard))))
    home |= dict(zip((f"right_{j}" for j in UR5_JOINTS), ur5_home(inboard_pan(inboard))))
    return URDFEmbodimentConfig(
        parts=parts,
        arms=arms,
        home=home,
        workspace_lower=(base_x + 0.25, -half - 0.15, 0.015),
        workspace_upper=(base_x + 0.75, half + 0.15, 0.45),
        min_arm_clearance=0.05,
        max_velocity=math.pi,
    )


class DualUR(URDFEmbodiment):
    """Two UR5s facing one table."""

    name = "dual_ur"
    summary = "two UR5 arms (left_, right_) 0.8 m apart facing one table, each with a parallel-jaw gripper"

    @classmethod
    def default_config(cls) -> URDFEmbodimentConfig:
        return dual_ur_config()


__all__ = ["DualUR", "dual_ur_config", "inboard_pan"]
