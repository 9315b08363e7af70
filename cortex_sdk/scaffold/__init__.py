"""Third-party plugin generation: ``cortex add-embodiment`` and ``cortex add-task``.

* :mod:`.analysis`: URDF arm chains, flanges, the URDF's own hand, meshes, limits.
* :mod:`.layout`: home pose and workspace box derived from the kinematics.
* :mod:`.plan`: the :class:`~cortex_sdk.robots.URDFEmbodimentConfig` a generated plugin bakes in.
* :mod:`.generate`: the package writers.

The user guide is ``docs/plugins.md``.
"""

from cortex_sdk.scaffold.analysis import ArmChain, URDFAnalysis, analyze_urdf
from cortex_sdk.scaffold.generate import Generated, generate_embodiment, generate_task
from cortex_sdk.scaffold.layout import Layout, derive_layout
from cortex_sdk.scaffold.plan import EmbodimentPlan, plan_embodiment

__all__ = [
    "ArmChain",
    "URDFAnalysis",
    "analyze_urdf",
    "Layout",
    "derive_layout",
    "EmbodimentPlan",
    "plan_embodiment",
    "Generated",
    "generate_embodiment",
    "generate_task",
]
