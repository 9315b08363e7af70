"""Robot descriptions: URDF assembly (:mod:`.urdf`), MuJoCo models (:mod:`.mjcf`) and the
generic URDF-driven embodiment every built-in plugin uses (:mod:`.embodiment`)."""

from cortex_sdk.robots.embodiment import (
    ArmConfig,
    PartConfig,
    ServoConfig,
    URDFEmbodiment,
    URDFEmbodimentConfig,
)
from cortex_sdk.robots.mjcf import GripperConfig

__all__ = ["ArmConfig", "PartConfig", "ServoConfig", "URDFEmbodiment", "URDFEmbodimentConfig", "GripperConfig"]
