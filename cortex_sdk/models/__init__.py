"""The Cortex model: flow matching, encoder, task context, world model, PRO, action head.

See :mod:`cortex_sdk.models.model` for how the pieces fit and
:mod:`cortex_sdk.planning` for one plan-and-act decision.
"""

from cortex_sdk.models.backbone import load_backbone, register_backbone, save_backbone
from cortex_sdk.models.config import PRESETS, ModelConfig, preset
from cortex_sdk.models.context import TaskContext, TaskContextOutput
from cortex_sdk.models.encoder import ImageTrunk, ObservationBatch, ObservationEncoder
from cortex_sdk.models.flow import FlowTime, euler, interpolate, target_velocity, velocity_loss
from cortex_sdk.models.model import CortexModel
from cortex_sdk.models.policy import FlowPolicy
from cortex_sdk.models.pro import PRO, PROOutput, PROTargets, advantage, composite_score, indicator
from cortex_sdk.models.text import TextEncoder, tokenize
from cortex_sdk.models.world_model import WorldModel

__all__ = [
    "PRESETS", "PRO", "CortexModel", "FlowPolicy", "FlowTime", "ImageTrunk", "ModelConfig", "ObservationBatch",
    "ObservationEncoder", "PROOutput", "PROTargets", "TaskContext", "TaskContextOutput", "TextEncoder", "WorldModel",
    "advantage", "composite_score", "euler", "indicator", "interpolate", "load_backbone", "preset",
    "register_backbone", "save_backbone", "target_velocity", "tokenize", "velocity_loss",
]
