"""Cortex SDK: plan-and-act robot control with a flow-matching world model.

The front door: every name a script needs, importable from ``cortex_sdk``::

    from cortex_sdk import (DeployConfig, LocalPolicy, RecipeConfig, SimBackend, SimConfig, Simulation,
                            deploy, load_embodiment, load_task, run_recipe, run_trial)

    task, arm = load_task("pick_place"), load_embodiment("single_ur")
    record = run_trial(Simulation(arm, task, SimConfig(render=False)), lambda s: task.expert(s, s.rng), seed=0)
    run_recipe(RecipeConfig(task="pick_place", embodiment="single_ur", out="runs/pp"))
    policy = LocalPolicy.from_checkpoint("runs/pp/cortex", task, k=2)
    report = deploy(SimBackend(arm, task), policy, DeployConfig(seconds=20))

Groups of :data:`__all__`: plugins (:mod:`~cortex_sdk.registry`,
:mod:`~cortex_sdk.contract`), simulation and trials (:mod:`~cortex_sdk.sim`),
models and planning (:mod:`~cortex_sdk.models`, :mod:`~cortex_sdk.planning`),
training (:mod:`~cortex_sdk.training`), deployment (:mod:`~cortex_sdk.runtime`),
evaluation (:mod:`~cortex_sdk.evaluation`), and the error tree
(:mod:`~cortex_sdk.errors`), whose every error the CLI prints as one line.

Names resolve on first use (PEP 562 ``__getattr__``): ``import cortex_sdk``
loads neither torch nor MuJoCo, so ``cortex --version`` and plugin discovery
stay fast, and a script pays only for what it touches.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("cortex-sdk")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+local"

_ERRORS = (
    "CortexError", "ConfigError", "PluginError", "UnknownPluginError", "PluginImportError", "PluginValidationError",
    "DuplicatePluginError", "EmbodimentError", "URDFError", "AmbiguousURDFError", "IKError", "UnreachableTargetError",
    "SafetyError", "NonFiniteActionError", "ActionShapeError", "LimitViolationError", "SimulationError",
    "DatasetError", "DatasetVersionError", "CorruptDatasetError", "CheckpointError", "CheckpointMismatchError",
    "ModelError",
)
_HOMES: dict[str, tuple[str, ...]] = {
    "cortex_sdk.registry": ("load_task", "load_embodiment", "discover", "check_plugin"),
    "cortex_sdk.contract": ("Task", "Embodiment", "Thresholds", "Subtask", "Outcome", "Intervention",
                            "InterventionCause", "ACTION_DIM"),
    "cortex_sdk.sim.env": ("Simulation", "Observation"),
    "cortex_sdk.sim.scene": ("SimConfig",),
    "cortex_sdk.sim.trial": ("run_trial",),
    "cortex_sdk.sim.gym_env": ("make_env",),
    "cortex_sdk.models.config": ("ModelConfig",),
    "cortex_sdk.models.model": ("CortexModel",),
    "cortex_sdk.planning": ("Planner", "PlannerConfig", "Decision"),
    "cortex_sdk.training.config": ("TrainConfig", "FinetuneConfig", "EncoderObjectiveConfig", "PROObjectiveConfig"),
    "cortex_sdk.training.recipe": ("RecipeConfig", "run_recipe"),
    "cortex_sdk.training.stages": ("pretrain_encoder", "pretrain_pro", "finetune"),
    "cortex_sdk.training.loading": ("load_model", "load_action_normalizer"),
    "cortex_sdk.training.checkpoint": ("Checkpoint",),
    "cortex_sdk.data.collect": ("CollectConfig", "collect"),
    "cortex_sdk.runtime.loop": ("DeployConfig", "deploy"),
    "cortex_sdk.runtime.policy": ("LocalPolicy",),
    "cortex_sdk.runtime.backends": ("SimBackend",),
    "cortex_sdk.evaluation.protocol": ("EvalConfig", "run_evaluation"),
    "cortex_sdk.evaluation.records": ("TrialRecord",),
    "cortex_sdk.evaluation.report": ("combine",),
    "cortex_sdk.errors": _ERRORS,
}
_EXPORTS = {name: module for module, names in _HOMES.items() for name in names}
__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        # Submodules (``cortex_sdk.registry``...) still import the usual way: Python falls back to them.
        raise AttributeError(f"module 'cortex_sdk' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # resolved once; later lookups do not come here
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
