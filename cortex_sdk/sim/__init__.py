"""The embedded MuJoCo simulation: one embodiment and one task, driven at 30 Hz, and seeded trials in it.

    from cortex_sdk import registry
    from cortex_sdk.sim import Simulation, SimConfig, run_trial

    task, arm = registry.load_task("pick_place"), registry.load_embodiment("single_ur")
    sim = Simulation(arm, task, SimConfig(render=False))
    record = run_trial(sim, lambda s: task.expert(s, s.rng), seed=0)   # a TrialRecord

Modules: :mod:`~cortex_sdk.sim.scene` (assembling the MuJoCo model),
:mod:`~cortex_sdk.sim.env` (the simulated robot), :mod:`~cortex_sdk.sim.trial`
(a seeded trial), :mod:`~cortex_sdk.sim.gym_env` (the gymnasium API, :func:`make_env`),
:mod:`~cortex_sdk.sim.randomize` (robustness variation), :mod:`~cortex_sdk.sim.interventions` (the protocol's
detectors), :mod:`~cortex_sdk.sim.integrity` (simulation faults), :mod:`~cortex_sdk.sim.telemetry` (contacts),
:mod:`~cortex_sdk.sim.objects`
and :mod:`~cortex_sdk.sim.expert` (building blocks for task plugins).

Names resolve on first use (PEP 562): importing one submodule does not load
MuJoCo through this package, and the submodules can import each other
without a cycle through it.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Simulation": "cortex_sdk.sim.env", "Observation": "cortex_sdk.sim.env", "StepRecord": "cortex_sdk.sim.env",
    "SimConfig": "cortex_sdk.sim.scene", "SCENE_CAMERA": "cortex_sdk.sim.scene",
    "InterventionConfig": "cortex_sdk.sim.interventions",
    "IntegrityConfig": "cortex_sdk.sim.integrity", "SimulationFault": "cortex_sdk.sim.integrity",
    "run_trial": "cortex_sdk.sim.trial", "Controller": "cortex_sdk.sim.trial",
    "make_env": "cortex_sdk.sim.gym_env", "CortexEnv": "cortex_sdk.sim.gym_env",
    "Variation": "cortex_sdk.sim.randomize",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'cortex_sdk.sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # resolved once
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
