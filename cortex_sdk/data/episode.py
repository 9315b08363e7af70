r"""One collected episode: its plan (seed, injected failure) and :func:`record_episode`.

Episodes
--------
Episode ``i`` of a run resets the scene with seed ``seed + i``. With
probability ``failure_rate`` it injects a failure mode drawn uniformly from
``task.failure_modes``; that draw comes from its own generator seeded with
``(seed + i, FAILURE_STREAM)``, so which episodes fail, and how, does not
depend on the number of workers. An episode runs chunk by chunk until the
task reports success or the time limit (the task's
``thresholds.time_limit_s`` unless overridden) has passed; the last chunk
is played out, so an episode may overrun the limit by less than one chunk.

Each executed tick becomes one frame (:mod:`cortex_sdk.data.features` lists
the features): the observation *before* the tick, the absolute targets the
expert commanded at it, and the labels of what executing it did.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM
from cortex_sdk.control.actions import absolute_targets, to_absolute
from cortex_sdk.data import format as fmt
from cortex_sdk.data.features import DROP_CAUSE, FAILURE_CAUSES
from cortex_sdk.errors import ConfigError, SimulationError

if TYPE_CHECKING:  # collect.py imports this module
    from cortex_sdk.data.collect import CollectConfig

FAILURE_STREAM = 0xFA11
"""Second seed word of the generator that decides an episode's injected failure."""


@dataclasses.dataclass(frozen=True)
class EpisodePlan:
    """What episode ``index`` of a run does: its reset seed and the failure it injects (or None)."""

    index: int
    seed: int
    failure: str | None


@dataclasses.dataclass
class EpisodeSummary:
    """What one recorded episode was."""

    index: int
    seed: int
    failure: str | None
    frames: int
    success: bool
    credit: float
    detail: str
    interventions: list[str]
    """Causes of the counted interventions, in order."""
    event_frames: dict[str, int]
    """Frames per ``failure`` label (drops and interventions)."""
    sim_time_s: float
    wall_s: float
    worker: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def plan_episodes(config: CollectConfig, failure_modes: Sequence[str]) -> list[EpisodePlan]:
    """Seeds and injected failures of every episode of ``config`` (independent of the worker count)."""
    if config.failure_rate > 0 and not failure_modes:
        raise ConfigError(
            f"task {config.task!r} defines no failure modes, so failure_rate {config.failure_rate} cannot be met; "
            "use --failure-rate 0"
        )
    plans = []
    for i in range(config.episodes):
        seed = config.seed + i
        rng = np.random.default_rng((seed, FAILURE_STREAM))
        failure = None
        if rng.random() < config.failure_rate:
            failure = str(failure_modes[int(rng.integers(len(failure_modes)))])
        plans.append(EpisodePlan(index=i, seed=seed, failure=failure))
    return plans


def _failure_index(record: Any) -> int:
    """Label of one executed tick: a counted intervention's cause wins over a drop."""
    if record.intervention is not None:
        return FAILURE_CAUSES.index(record.intervention.cause.value) + 1
    if record.telemetry.drop:
        return FAILURE_CAUSES.index(DROP_CAUSE) + 1
    return 0


def _frame(obs: Any, action: np.ndarray, record: Any) -> dict[str, Any]:
    from cortex_sdk.sim.telemetry import CHANNELS

    tele = record.telemetry
    frame: dict[str, Any] = {fmt.CAMERA_PREFIX + cam: img for cam, img in obs.images.items()}
    frame[fmt.STATE_KEY] = obs.state_vector()
    frame[fmt.FORCE_KEY] = obs.force_torque.reshape(-1)
    env = obs.environment_vector()
    if env is not None and env.size:
        frame[fmt.ENV_STATE_KEY] = env
    frame[fmt.ACTION_KEY] = action
    for channel, value in zip(CHANNELS, tele.vector()):
        frame[fmt.TELEMETRY_PREFIX + channel] = value
    frame[fmt.TELEMETRY_PREFIX + "grasp"] = float(any(g >= 0 for g in tele.grasp))
    frame[fmt.TELEMETRY_PREFIX + "drop"] = float(bool(tele.drop))
    frame[fmt.PROGRESS_KEY] = record.progress
    frame[fmt.SUBTASK_KEY] = record.subtask
    frame[fmt.FAILURE_KEY] = _failure_index(record)
    return frame


def _perturbed(chunk: np.ndarray, n_arms: int, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """``chunk`` with each arm's translations shifted by one N(0, sigma^2 I) offset (rotations, gripper kept)."""
    out = np.array(chunk, dtype=float, copy=True)
    for a in range(n_arms):
        s = a * ARM_ACTION_DIM
        out[:, s:s + 3] += rng.normal(0.0, sigma, 3)
    return out


def record_episode(sim: Any, writer: Any, plan: EpisodePlan, time_limit_s: float | None = None,
                   action_noise: float = 0.0,
                   controller_factory: Callable[[Any], Callable[[Any], np.ndarray]] | None = None) -> EpisodeSummary:
    """Run the task's expert for one planned episode in ``sim`` and record it with ``writer``.

    ``controller_factory(sim)``, called after the reset, replaces the expert with another controller
    ``obs -> chunk`` (a learned policy: :func:`cortex_sdk.runtime.policy.policy_controller`); the frames
    then record what that controller commanded. The episode is committed (crash-safe) when this
    returns; on an exception it is cancelled and nothing of it is kept.
    """
    wall = time.perf_counter()
    task = sim.task
    limit = time_limit_s or task.thresholds.time_limit_s
    obs = sim.reset(plan.seed)
    if set(obs.images) != set(sim.cameras):
        raise SimulationError("the simulation renders no camera frames; build it with SimConfig(render=True)")
    controller = (task.expert(sim, sim.rng, plan.failure) if controller_factory is None
                  else controller_factory(sim))
    writer.start_episode(task=sim.instruction, embodiment=sim.embodiment.name)
    events: dict[str, int] = {}
    frames = 0
    noise = np.random.default_rng([plan.seed, 0xDA27])  # its own stream: the scene's randomisation is untouched
    n_arms = len(sim.embodiment.arms)
    try:
        outcome = sim.outcome()
        while not outcome.success and sim.time < limit:
            chunk = controller(obs)
            before = [obs]  # the observation before each executed tick (plus the one after the last)

            def after_tick(_record, before=before):
                before.append(sim.observe(render=True))

            perturb = action_noise > 0 and noise.random() < 0.5
            executed = _perturbed(chunk, n_arms, noise, action_noise) if perturb else chunk
            result = sim.execute(executed, on_step=after_tick, ticks=sim.config.replan_ticks)
            actions = absolute_targets(result.trajectory.targets, result.trajectory.gripper, ACTION_DIM)
            if perturb:  # the label is what the expert asked for, not the shifted chunk that ran
                width = n_arms * ARM_ACTION_DIM
                intended = to_absolute(np.asarray(chunk, dtype=float)[:, :width], obs.ee_poses)
                rows = min(len(actions), len(intended))
                actions[:rows, :width] = intended[:rows]
            for t, record in enumerate(result.steps):
                frame = _frame(before[t], actions[t], record)
                if frame[fmt.FAILURE_KEY]:
                    label = FAILURE_CAUSES[frame[fmt.FAILURE_KEY] - 1]
                    events[label] = events.get(label, 0) + 1
                writer.add_frame(frame)
                frames += 1
            obs = before[-1]
            outcome = sim.outcome()
    except BaseException:
        try:
            writer.cancel_episode()
        except Exception:  # noqa: BLE001 - keep the original error; repair drops the folder later
            pass
        raise
    writer.end_episode(outcome, interventions=list(sim.interventions), failure_cause=plan.failure, seed=plan.seed,
                       randomization=None if sim.variation is None else sim.variation.to_dict())
    return EpisodeSummary(
        index=plan.index, seed=plan.seed, failure=plan.failure, frames=frames, success=bool(outcome.success),
        credit=float(outcome.credit), detail=outcome.detail,
        interventions=[i.cause.value for i in sim.interventions], event_frames=events,
        sim_time_s=float(sim.time), wall_s=time.perf_counter() - wall,
    )


__all__ = ["FAILURE_STREAM", "EpisodePlan", "EpisodeSummary", "plan_episodes", "record_episode"]
