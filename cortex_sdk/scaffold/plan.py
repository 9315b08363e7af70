"""From a URDF analysis to a :class:`~cortex_sdk.robots.URDFEmbodimentConfig`: the plan a generated plugin bakes in.

:func:`plan_embodiment` turns :func:`~cortex_sdk.scaffold.analysis.analyze_urdf`'s
answer into parts and arms, derives limits from the URDF (position and
velocity limits as written; 1 rad/s where the URDF gives no velocity, the
SDK's 15 rad/s^2 and 300 rad/s^3 where it cannot give acceleration and jerk),
and derives the home pose and workspace box
(:func:`~cortex_sdk.scaffold.layout.derive_layout`). One arm is mounted at the
world origin; ``arms=2`` on a one-arm URDF mounts two copies (``left_``,
``right_``) ``separation`` apart along ``y``, both facing ``+x``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from cortex_sdk.contract import check_name
from cortex_sdk.robots.embodiment import ArmConfig, PartConfig, URDFEmbodiment, URDFEmbodimentConfig
from cortex_sdk.robots.urdf import robots_dir
from cortex_sdk.scaffold.analysis import URDFAnalysis
from cortex_sdk.scaffold.layout import Layout, derive_layout

DEFAULT_VELOCITY = 1.0
"""rad/s (or m/s) for a joint whose URDF ``<limit>`` gives no velocity."""
DUAL_SEPARATION = 0.8
"""Metres between the two bases when one arm's URDF is mounted twice."""
DUAL_CLEARANCE = 0.05


@dataclasses.dataclass(frozen=True)
class EmbodimentPlan:
    """Everything a generated embodiment module writes down."""

    name: str
    urdf_ref: str
    """How the module names its URDF: a path inside example-robot-data, or ``urdf/<file>`` in the package."""
    config: URDFEmbodimentConfig
    layout: Layout
    analysis: URDFAnalysis
    velocity_defaults: tuple[str, ...]
    """Joints whose velocity limit is :data:`DEFAULT_VELOCITY` because the URDF gives none."""


def _probe_class(name: str) -> type[URDFEmbodiment]:
    return type("Probe", (URDFEmbodiment,), {"name": name})


def _tip_y(name: str, parts, chains) -> float:
    """y of the first chain's flange minus the second's, with every joint at the middle of its range."""
    config = URDFEmbodimentConfig(
        parts=parts, workspace_lower=(-5.0, -5.0, -5.0), workspace_upper=(5.0, 5.0, 5.0), min_arm_clearance=0.05,
        arms=tuple(ArmConfig(name=f"a{i}", part=p, base_link=c.base_link, flange_link=c.flange_link, joints=c.joints)
                   for i, (p, c) in enumerate(chains)),
    )
    probe = _probe_class(name)(config)
    lim = probe.limits.joints
    poses = probe.ee_poses((lim.lower + lim.upper) / 2)
    return float(poses[0, 1, 3] - poses[1, 1, 3])


def plan_embodiment(
    name: str, analysis: URDFAnalysis, urdf_path: Path | None = None, arms: int = 1, home_height: float = 0.30
) -> EmbodimentPlan:
    """The config of embodiment ``name`` for ``analysis``; ``urdf_path`` is the URDF the plugin will read
    (defaults to the analysed file)."""
    check_name(name, "embodiment")
    urdf_path = Path(urdf_path or analysis.path)
    urdf_ref = (
        str(urdf_path.relative_to(robots_dir().resolve())) if analysis.in_robot_data and urdf_path == analysis.path
        else str(urdf_path)
    )
    joints = analysis.joints
    two_copies = arms == 2 and len(analysis.arms) == 1
    arm_names = ("left", "right") if (two_copies or len(analysis.arms) == 2) else ("arm",)
    part_kw = dict(urdf=str(urdf_path), locked_joints=analysis.locked_joints, dropped_links=analysis.dropped_links)
    if two_copies:
        half = DUAL_SEPARATION / 2
        parts = (PartConfig(prefix="left_", base_xyz=(0.0, half, 0.0), **part_kw),
                 PartConfig(prefix="right_", base_xyz=(0.0, -half, 0.0), **part_kw))
        chains = [(0, analysis.arms[0]), (1, analysis.arms[0])]
    else:
        parts = (PartConfig(**part_kw),)
        chains = [(0, c) for c in analysis.arms]
        if len(chains) == 2 and _tip_y(name, parts, chains) < 0:
            chains = chains[::-1]  # "left" is the arm on +y
    arm_cfgs = tuple(
        ArmConfig(name=arm_names[i], part=part, base_link=c.base_link, flange_link=c.flange_link, joints=c.joints,
                  collision_links=tuple(link for link in c.links if link not in analysis.dropped_links))
        for i, (part, c) in enumerate(chains)
    )
    prefixes = [parts[p].prefix for p, _ in chains]
    velocity, defaults = {}, []
    for (part, c), prefix in zip(chains, prefixes):
        for j in c.joints:
            v = joints[j].velocity
            if v is None or v <= 0:
                velocity[prefix + j] = DEFAULT_VELOCITY
                defaults.append(prefix + j)
    n = len(arm_cfgs)
    config = URDFEmbodimentConfig(
        parts=parts, arms=arm_cfgs, workspace_lower=(-5.0, -5.0, -5.0), workspace_upper=(5.0, 5.0, 5.0),
        velocity=velocity, min_arm_clearance=DUAL_CLEARANCE if n == 2 else None,
    )
    probe = _probe_class(name)

    def with_mount(cfg: URDFEmbodimentConfig, yaws) -> URDFEmbodimentConfig:
        arms_ = tuple(dataclasses.replace(arm, mount_rpy=(0.0, 0.0, float(y))) for arm, y in zip(cfg.arms, yaws))
        return dataclasses.replace(cfg, arms=arms_)

    y_offsets = (-0.15, 0.15) if n == 2 else None  # two arms: each home TCP 15 cm inboard, as dual_ur
    layout = derive_layout(lambda yaws: probe(with_mount(config, yaws)), home_height, y_offsets)
    config = dataclasses.replace(
        with_mount(config, layout.mount_yaws),
        home=layout.home, workspace_lower=layout.workspace_lower, workspace_upper=layout.workspace_upper,
    )
    return EmbodimentPlan(name, urdf_ref, config, layout, analysis, tuple(defaults))


__all__ = ["EmbodimentPlan", "plan_embodiment", "DEFAULT_VELOCITY", "DUAL_SEPARATION", "DUAL_CLEARANCE"]
