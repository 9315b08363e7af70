"""One seeded trial: reset the simulation, let a controller act until success or the time limit, record it.

This is the evaluation protocol's unit of work in simulation, apart from the
simulated robot itself (:class:`~cortex_sdk.sim.env.Simulation`): the trial
resets with its seed, asks the controller for a chunk, executes
``SimConfig.replan_ticks`` rows of it (interventions, applied inside the
simulation, end a chunk early), and repeats until the task's
:meth:`~cortex_sdk.contract.Task.outcome` reports success or robot time
reaches the limit, or the integrity monitor reports a simulation fault
(:mod:`cortex_sdk.sim.integrity`: the record's ``fault``, never a success).
Success is the simulation's :meth:`~cortex_sdk.sim.env.Simulation.outcome`:
the task's strict check, held without a break for
:data:`~cortex_sdk.sim.success.HOLD_S` (checked every tick, so the trial
ends at the first chunk boundary after the hold completes). The result is the protocol's
:class:`~cortex_sdk.evaluation.records.TrialRecord`.

A controller is any callable ``controller(obs) -> chunk`` returning a
canonical action chunk ``(H, ACTION_DIM)``; ``controller_factory(sim)``
builds it after the reset, so a scripted expert can read the scene it will
solve.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from cortex_sdk.errors import ConfigError
from cortex_sdk.evaluation.records import TrialRecord

if TYPE_CHECKING:
    from cortex_sdk.sim.env import Observation, Simulation, StepRecord

Controller = Callable[["Observation"], np.ndarray]


def check_trial_settings(seed: int, time_limit_s: float | None) -> None:
    """Raise :class:`ConfigError` for a seed that is not an integer >= 0 or a non-finite/non-positive limit."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"trial seed {seed!r} must be an integer >= 0")
    if time_limit_s is not None and not (math.isfinite(time_limit_s) and time_limit_s > 0):
        raise ConfigError(f"time limit {time_limit_s!r} s must be a finite number > 0 (or None for the task's)")


def run_trial(
    sim: Simulation,
    controller_factory: Callable[[Simulation], Controller],
    seed: int,
    time_limit_s: float | None = None,
    on_step: Callable[[Observation | None, StepRecord], Any] | None = None,
    method: str = "controller",
) -> TrialRecord:
    """Reset with ``seed``, then let the controller act until success or the time limit.

    A negative seed or a time limit that is not a finite number > 0 is refused up front: NumPy
    rejects the one deep inside reset, and the other never ends the trial. Each controller call
    is timed (the record's ``ms_per_decision``); ``method`` names the controller in the record.
    """
    check_trial_settings(seed, time_limit_s)
    wall = time.perf_counter()
    limit = time_limit_s or sim.task.thresholds.time_limit_s
    obs = sim.reset(seed)
    controller = controller_factory(sim)
    decision_s: list[float] = []
    events: dict[str, int] = {}
    outcome = sim.outcome()
    while not outcome.success and sim.time < limit and sim.fault is None:
        start = time.perf_counter()
        chunk = controller(obs)
        decision_s.append(time.perf_counter() - start)
        result = sim.execute(chunk, on_step=(lambda r: on_step(None, r)) if on_step else None,
                             ticks=sim.config.replan_ticks)
        for e in result.trajectory.events:
            events[e.kind] = events.get(e.kind, 0) + 1
        obs = sim.observe()
        outcome = sim.outcome()
    # A faulted simulation proves nothing about the controller: no success, the fault on the record.
    fault = None if sim.fault is None else str(sim.fault)
    return TrialRecord(
        method=method, task=sim.task.name, embodiment=sim.embodiment.name, seed=seed,
        success=bool(outcome.success) and fault is None, fault=fault,
        credit=float(outcome.credit), completion_time_s=float(min(sim.time, limit)), interventions=list(sim.interventions),
        decisions=len(decision_s), ms_per_decision=1e3 * sum(decision_s) / len(decision_s) if decision_s else None,
        safety_events=events, detail=outcome.detail, wall_time_s=time.perf_counter() - wall,
        randomization=sim.variation.to_dict() if sim.variation is not None else None,
    )
