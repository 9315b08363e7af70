"""The record of one trial: what :func:`~cortex_sdk.sim.trial.run_trial` returns and ``results.json`` lists.

One record serves every consumer. The simulation fills the outcome
(success, credit, completion time, interventions, decisions and their wall
time); the evaluation protocol adds what only it knows (the method, the
planning budget ``k``, deadline misses of the 30 Hz loop, the video and log
of the trial). Interventions are kept typed
(:class:`~cortex_sdk.contract.Intervention`) and become plain dicts only in
:meth:`TrialRecord.to_dict`, the JSON form.

This module imports nothing of the protocol or the report, so both (and the
simulation) can import it without a cycle.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any

from cortex_sdk.contract import Intervention, InterventionCause


@dataclasses.dataclass
class TrialRecord:
    """One seeded trial under the evaluation protocol (see the module docstring)."""

    seed: int
    success: bool
    credit: float
    completion_time_s: float
    """Robot seconds to success, or to the end of the trial without it."""
    interventions: list[Intervention]
    decisions: int
    detail: str = ""
    wall_time_s: float = 0.0
    method: str = "controller"
    """``cortex``, ``reactive`` or ``expert`` under the protocol; ``controller`` for any other callable."""
    k: int | None = None
    """Planning budget (candidate futures per decision); None where the method does not plan."""
    task: str = ""
    embodiment: str = ""
    ms_per_decision: float | None = None
    """Mean wall time of one decision (policy: packet -> chunk; expert: its controller call)."""
    deadline_misses: int = 0
    safety_events: dict[str, int] = dataclasses.field(default_factory=dict)
    """Stream safety events (clearance guard, limits) by kind, where the trial ran in the simulation."""
    video: str | None = None
    log: str | None = None
    fault: str | None = None
    """A simulation fault that ended the trial (:mod:`cortex_sdk.sim.integrity`): the simulator broke, not the
    controller, so the trial is reported apart from the controller's failures (and never as a success)."""
    randomization: dict[str, Any] | None = None
    """The robustness variation the trial's seed drew (:meth:`cortex_sdk.sim.randomize.Variation.to_dict`);
    None for the nominal scene (``randomize = none``)."""
    estimate_error: dict[str, Any] | None = None
    """How far the object-state estimator's poses were from the simulation's over the trial's decisions
    (:func:`cortex_sdk.runtime.log.summarize`'s ``estimate_error``); None without an estimator."""

    @property
    def interventions_by_cause(self) -> dict[str, int]:
        return count_causes(self.interventions)

    @property
    def success_without_intervention(self) -> bool:
        """Succeeded with no human intervention at all: a rescued success does not count here."""
        return bool(self.success and not self.interventions)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["interventions"] = [i.to_dict() for i in self.interventions]
        d["safety_events"] = dict(self.safety_events)
        d["intervention_count"] = len(self.interventions)
        d["success_without_intervention"] = self.success_without_intervention
        d["interventions_by_cause"] = self.interventions_by_cause
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrialRecord":
        """Inverse of :meth:`to_dict`; derived keys (counts) and unknown keys are ignored."""
        names = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in data.items() if k in names}
        values["interventions"] = [intervention_from_dict(e) for e in data.get("interventions", [])]
        return cls(**values)


def intervention_from_dict(data: dict[str, Any]) -> Intervention:
    """Inverse of :meth:`Intervention.to_dict` (a cause of the protocol, its time, detail and remedy)."""
    return Intervention(cause=InterventionCause(data["cause"]), time_s=float(data.get("time_s", 0.0)),
                        detail=str(data.get("detail", "")), remedy=str(data.get("remedy", "")))


def count_causes(interventions: Iterable[Intervention]) -> dict[str, int]:
    """Intervention count per cause, every cause of the protocol present (zeros included)."""
    counts = {c.value: 0 for c in InterventionCause}
    for event in interventions:
        counts[event.cause.value] += 1
    return counts
