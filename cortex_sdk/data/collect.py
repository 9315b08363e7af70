r"""Scripted-expert collection: seeded episodes with injected failures, recorded as LeRobot v3.0.

``cortex collect --task T --embodiment E --episodes N`` runs the task's
scripted expert in the MuJoCo simulation and records every 30 Hz tick.
With ``--policy CHECKPOINT [--estimator EST]`` a learned policy acts instead
and the dataset records its own rollouts, with the simulation's object poses:
the states a deployed policy visits, which expert demonstrations never show
(what ``cortex pretrain-estimator`` needs to see, DAgger-style).

:mod:`cortex_sdk.data.episode` plans and records each episode,
:mod:`cortex_sdk.data.features` names what a frame holds; this module runs
the workers.

Workers
-------
``workers`` processes (``spawn`` start method: MuJoCo and EGL state must not
be forked) each build their own :class:`~cortex_sdk.sim.env.Simulation` and
:class:`~cortex_sdk.data.writer.DatasetWriter` (own writer id) on the same
root and take episodes from a shared queue. Each finished episode is
committed on disk by its worker, so a worker that dies loses only the
episode it was recording, and Ctrl-C keeps every finished episode. When the
workers are done (or gone) the parent publishes what is committed, in
seed order whichever worker finished first, so the same seeds give the same
dataset (:func:`~cortex_sdk.data.repair.repair`, which also drops the
unfinished episodes of dead workers). Recording into an existing Cortex dataset with
the same features appends to it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import queue
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

from cortex_sdk.config import Config, require
from cortex_sdk.contract import Embodiment, Task
from cortex_sdk.data.episode import EpisodePlan, EpisodeSummary, plan_episodes, record_episode
from cortex_sdk.data.features import camera_names, collection_spec, scene_object_names
from cortex_sdk.data.features import (  # noqa: F401  (their old public paths, kept for user scripts)
    FAILURE_CAUSES,
    action_names,
    ee_poses_from_state,
    state_names,
)
from cortex_sdk.errors import ConfigError, DatasetError, SimulationError


@dataclasses.dataclass
class CollectConfig(Config):
    """One collection run (see the module docstring)."""

    task: str
    embodiment: str
    episodes: int
    out: str
    failure_rate: float = 0.0
    """Probability that an episode injects one of the task's failure modes."""
    workers: int = 1
    seed: int = 0
    """Episode i resets with seed ``seed + i``."""
    time_limit_s: float | None = None
    """Seconds per episode; None uses the task's ``thresholds.time_limit_s``."""
    camera_size: int = 96
    """Square camera resolution (pixels) of every recorded camera."""
    action_noise: float = 0.0
    """m: DART-style noise injection. Half of the expert's chunks are executed shifted by a random
    translation (per arm, N(0, action_noise^2) per axis, the same for the whole chunk) while the dataset
    records the expert's own chunk: the demonstrations then show how the expert recovers from small
    deviations, the states a cloned policy drifts into and clean demonstrations never visit."""
    policy: str | None = None
    """A finetune checkpoint (``RUN/cortex`` or ``RUN/reactive``) that acts instead of the scripted expert: the
    dataset records the policy's own rollouts (DAgger-style data, e.g. for ``cortex pretrain-estimator``,
    whose labels, the object poses, the simulation knows wherever the policy goes). It acts every
    ``SimConfig.replan_ticks`` ticks without planning latency or crossfade, like the expert it replaces."""
    estimator: str | None = None
    """With ``policy``: an estimator checkpoint through which a state-mode policy sees the scene (as
    ``cortex eval --estimator``; default: the one attached to the checkpoint, if any); the recorded
    ``observation.environment_state`` stays the simulation's."""
    privileged_state: bool = False
    """With ``policy``: plan from the simulation's object poses even where the checkpoint carries an estimator."""
    k: int | None = None
    """With ``policy``: candidate futures per decision (default: the task's; ignored by a reactive checkpoint)."""
    temperature: float = 0.0
    """With ``policy``: the action-noise temperature (0, the evaluation default: the flow's mean path)."""
    randomize: str = "none"
    """Robustness variation per episode (:mod:`cortex_sdk.sim.randomize`): ``none``, ``light`` or ``full``; what
    each episode drew is its ``cortex/randomization`` in ``meta/episodes``."""

    def __post_init__(self) -> None:
        require(isinstance(self.episodes, int) and self.episodes >= 1,
                f"collect.episodes = {self.episodes!r} must be an integer >= 1")
        require(0.0 <= self.failure_rate <= 1.0, f"collect.failure_rate = {self.failure_rate} must be in [0, 1]")
        require(isinstance(self.workers, int) and 1 <= self.workers <= 256,
                f"collect.workers = {self.workers!r} must be an integer in 1..256")
        require(self.seed >= 0, f"collect.seed = {self.seed} must be >= 0")
        require(self.time_limit_s is None or (math.isfinite(self.time_limit_s) and self.time_limit_s > 0),
                f"collect.time_limit_s = {self.time_limit_s} must be a finite number > 0 (or omitted for the "
                "task's limit); an infinite episode never ends")
        require(16 <= self.camera_size <= 1024 and self.camera_size % 2 == 0,
                f"collect.camera_size = {self.camera_size} must be an even number in 16..1024")
        require(bool(str(self.out).strip()), "collect.out is empty; give the dataset directory")
        require(0.0 <= self.action_noise <= 0.05, f"collect.action_noise = {self.action_noise} m must lie in [0, 0.05]")
        from cortex_sdk.sim.randomize import check_level

        check_level(self.randomize, "collect.randomize")
        if self.policy is None:
            require(self.estimator is None and self.k is None and not self.privileged_state,
                    "collect.estimator, collect.privileged_state and collect.k apply to a policy's rollouts; give "
                    "collect.policy (--policy)")
        else:
            require(self.failure_rate == 0.0, f"collect.failure_rate = {self.failure_rate}: failure modes are the "
                    "scripted expert's; a policy's rollouts fail on their own (use --failure-rate 0)")
            require(self.k is None or (isinstance(self.k, int) and self.k >= 1), f"collect.k = {self.k!r} must be >= 1")
            require(math.isfinite(self.temperature) and self.temperature >= 0,
                    f"collect.temperature = {self.temperature} must be a finite number >= 0")


@dataclasses.dataclass
class CollectResult:
    """A collection run: the episodes recorded, what went wrong, and the dataset after finalizing."""

    config: CollectConfig
    episodes: list[EpisodeSummary]
    errors: list[str]
    """One line per episode or worker that failed (worker, episode, reason)."""
    missing: list[int]
    """Planned episodes never recorded (interrupted, or no worker left to run them)."""
    interrupted: bool
    wall_s: float
    info: dict[str, Any]
    """``meta/info.json`` of the dataset after finalizing (every run's episodes)."""

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)

    @property
    def success_rate(self) -> float | None:
        return sum(e.success for e in self.episodes) / len(self.episodes) if self.episodes else None

    def failure_causes(self) -> dict[str, int]:
        causes: dict[str, int] = {}
        for e in self.episodes:
            if e.failure:
                causes[e.failure] = causes.get(e.failure, 0) + 1
        return causes

    def interventions(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for e in self.episodes:
            for c in e.interventions:
                counts[c] = counts.get(c, 0) + 1
        return counts

    def frames_per_s_per_worker(self) -> float:
        """Recorded frames per second of episode wall time, averaged over the workers' own clocks."""
        busy = sum(e.wall_s for e in self.episodes)
        return self.frames / busy if busy > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "config": self.config.to_dict(),
            "episodes": len(self.episodes),
            "frames": self.frames,
            "success_rate": self.success_rate,
            "failure_causes": self.failure_causes(),
            "interventions": self.interventions(),
            "errors": list(self.errors),
            "missing_episodes": list(self.missing),
            "interrupted": self.interrupted,
            "wall_s": round(self.wall_s, 3),
            "frames_per_s": round(self.frames / self.wall_s, 1) if self.wall_s > 0 else 0.0,
            "frames_per_s_per_worker": round(self.frames_per_s_per_worker(), 1),
            "dataset": {"root": self.config.out, "episodes": self.info.get("total_episodes", 0),
                        "frames": self.info.get("total_frames", 0)},
            "per_episode": [e.to_dict() for e in self.episodes],
        }


# --------------------------------------------------------------------------- workers


def _build(config: CollectConfig) -> tuple[Embodiment, Task]:
    from cortex_sdk import registry

    task, embodiment = registry.check_pairing(config.task, config.embodiment)
    return embodiment, task


def _worker_main(worker: int, config_data: dict[str, Any], jobs: Any, results: Any) -> None:
    """A collection worker process: own simulation, own writer, episodes from ``jobs`` until a None."""
    # A Ctrl-C reaches the parent and its workers alike; the parent relays it when only it got one.
    parent = os.getppid()
    try:
        from cortex_sdk.data.writer import DatasetWriter
        from cortex_sdk.sim.env import Simulation
        from cortex_sdk.sim.scene import SimConfig

        config = CollectConfig.from_dict(config_data)
        embodiment, task = _build(config)
        # The state observation mode also records the object poses (observation.environment_state).
        sim = Simulation(embodiment, task, SimConfig(render=True, camera_width=config.camera_size,
                                                     camera_height=config.camera_size, observation_mode="state",
                                                     randomize=config.randomize))
        writer = DatasetWriter(config.out)  # the parent created the dataset; its spec is on disk
        expected = collection_spec(embodiment, task, config.camera_size, sim.object_names).features()
        if writer.spec.features() != expected or set(sim.cameras) != set(camera_names(embodiment)):
            raise DatasetError(f"{config.out} holds features that differ from this collection's; "
                               "record into a new directory")
        controller_factory = None if config.policy is None else _policy_controller_factory(config, embodiment, task)
    except KeyboardInterrupt:
        results.put(("exit", worker))
        return
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which decides
        results.put(("fatal", worker, _describe(exc)))
        return
    try:
        while True:
            if os.getppid() != parent:
                break  # orphaned (the parent was killed outright): nobody would publish what we record
            item = jobs.get()
            if item is None:
                break
            plan = EpisodePlan(**item)
            results.put(("start", worker, plan.index))
            try:
                summary = record_episode(sim, writer, plan, config.time_limit_s, config.action_noise,
                                         controller_factory)
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001 - one bad episode must not stop the others
                results.put(("error", worker, plan.index, _describe(exc)))
                if writer.recording:  # its cancel failed: go on under a fresh writer id
                    writer = DatasetWriter(config.out)
                continue
            summary.worker = worker
            results.put(("done", worker, summary.to_dict()))
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    results.put(("exit", worker))


def _policy_controller_factory(config: CollectConfig, embodiment: Embodiment, task: Task) -> Callable[[Any], Any]:
    """``sim -> controller`` of ``config.policy``: the checkpoint's planner, re-seeded with each episode's seed."""
    import torch

    from cortex_sdk.runtime.policy import LocalPolicy, policy_controller

    torch.set_num_threads(1)  # one worker per core, as cortex eval's
    policy = LocalPolicy.from_checkpoint(config.policy, task, k=config.k, action_temperature=config.temperature,
                                         estimator=config.estimator, privileged_state=config.privileged_state)
    cameras = camera_names(embodiment)

    def factory(sim: Any) -> Any:
        policy.generator.manual_seed(int(sim.seed))  # decisions depend on the episode's seed, not the worker
        return policy_controller(policy, embodiment.name, cameras)

    return factory


def _describe(exc: BaseException) -> str:
    from cortex_sdk.errors import CortexError

    if isinstance(exc, CortexError):
        return f"{type(exc).__name__}: {exc}"
    return "".join(traceback.format_exception(exc)).rstrip()


class _Progress:
    """tqdm bar on stderr: episodes done and the success rate so far."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="collect", unit="ep", file=sys.stderr, dynamic_ncols=True)

    def update(self, done: list[EpisodeSummary], errors: int) -> None:
        if self.bar is None:
            return
        rate = sum(e.success for e in done) / len(done) if done else 0.0
        self.bar.set_postfix(success=f"{rate:.0%}", frames=sum(e.frames for e in done), errors=errors, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def collect(config: CollectConfig, progress: bool = True,
            on_episode: Callable[[EpisodeSummary], Any] | None = None) -> CollectResult:
    """Collect ``config.episodes`` scripted-expert episodes into ``config.out`` (module docstring).

    Raises :class:`~cortex_sdk.errors.CortexError` subclasses for bad
    configuration, and :class:`~cortex_sdk.errors.SimulationError` when no
    worker could start or no episode was recorded; per-episode failures are returned in
    :attr:`CollectResult.errors` instead, beside the episodes that worked.
    A Ctrl-C stops the workers, publishes the finished episodes and returns
    with :attr:`CollectResult.interrupted` set (the CLI then exits 130).
    """
    import multiprocessing as mp

    from cortex_sdk.data.repair import repair
    from cortex_sdk.data.writer import DatasetWriter

    wall = time.perf_counter()
    embodiment, task = _build(config)
    if config.policy is not None:  # a bad checkpoint fails here, before the dataset exists
        from cortex_sdk.runtime.policy import check_policy_checkpoint, resolve_estimator

        estimator = resolve_estimator(config.policy, config.estimator, config.privileged_state)
        config = dataclasses.replace(config, estimator=None if estimator is None else str(estimator))
        check_policy_checkpoint(config.policy, embodiment.name, estimator=config.estimator)
    plans = plan_episodes(config, task.failure_modes)
    spec = collection_spec(embodiment, task, config.camera_size, scene_object_names(embodiment, task))
    # Creating the dataset here checks an existing one for the same features before any work starts.
    DatasetWriter(config.out, spec)
    os.environ.setdefault("MUJOCO_GL", "egl")  # inherited by the spawned workers

    ctx = mp.get_context("spawn")
    jobs, results = ctx.Queue(), ctx.Queue()
    n_workers = min(config.workers, len(plans))
    for plan in plans:
        jobs.put(dataclasses.asdict(plan))
    for _ in range(n_workers):
        jobs.put(None)
    procs = {w: ctx.Process(target=_worker_main, args=(w, config.to_dict(), jobs, results),
                            name=f"cortex-collect-{w}", daemon=True) for w in range(n_workers)}
    for p in procs.values():
        p.start()

    done: list[EpisodeSummary] = []
    errors: list[str] = []
    fatal: list[str] = []
    died: list[int] = []  # workers that exited without saying so
    in_flight: dict[int, int | None] = {w: None for w in procs}
    exited: set[int] = set()
    finished: set[int] = set()
    bar = _Progress(len(plans), progress)
    interrupted = False

    def handle(msg: tuple) -> None:
        kind, w = msg[0], msg[1]
        if kind == "start":
            in_flight[w] = msg[2]
        elif kind == "done":
            summary = EpisodeSummary(**msg[2])
            done.append(summary)
            finished.add(summary.index)
            in_flight[w] = None
            bar.update(done, len(errors))
            if on_episode is not None:
                on_episode(summary)
        elif kind == "error":
            errors.append(f"worker {w}, episode {msg[2]} (seed {config.seed + msg[2]}): {msg[3]}")
            finished.add(msg[2])
            in_flight[w] = None
            bar.update(done, len(errors))
        elif kind == "fatal":
            fatal.append(f"worker {w} could not start: {msg[2]}")
            exited.add(w)
        elif kind == "exit":
            exited.add(w)

    def drain() -> None:
        while True:
            try:
                handle(results.get_nowait())
            except queue.Empty:
                return

    def terminate(signum: int, frame: Any) -> None:  # `kill PID` stops the run as a Ctrl-C does
        raise KeyboardInterrupt

    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, terminate) if in_main_thread else None
    try:
        while len(exited) < len(procs):
            try:
                handle(results.get(timeout=0.25))
                continue
            except queue.Empty:
                pass
            for w, p in procs.items():
                if w not in exited and not p.is_alive():
                    drain()  # its last messages may still be in the pipe
                    if w in exited:
                        continue
                    exited.add(w)
                    lost = in_flight[w]
                    where = f" while recording episode {lost} (seed {config.seed + lost})" if lost is not None else ""
                    errors.append(f"worker {w} died (exit code {p.exitcode}){where}; its finished episodes are kept")
                    died.append(w)
                    if lost is not None:
                        finished.add(lost)
                        in_flight[w] = None
    except KeyboardInterrupt:
        interrupted = True
        for w, p in procs.items():  # relay to workers that did not get the terminal's SIGINT
            if p.is_alive() and p.pid is not None:
                try:
                    os.kill(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)
        deadline = time.monotonic() + 20.0
        try:
            for p in procs.values():
                p.join(timeout=max(0.1, deadline - time.monotonic()))
        except KeyboardInterrupt:  # a second Ctrl-C: stop waiting
            interrupted = True
        for p in procs.values():
            if p.is_alive():
                p.terminate()
                p.join(timeout=5.0)
        try:
            drain()
        except (OSError, ValueError, EOFError):
            pass
        bar.close()
        jobs.cancel_join_thread()
        results.cancel_join_thread()
    errors = fatal + errors
    if not done and fatal and not interrupted:
        raise SimulationError(f"no collection worker could start; {fatal[0]}")
    info = repair(config.out)  # publish committed episodes; drop those the workers left unfinished
    if not done and errors and not interrupted:
        # Nothing recorded: a caller (the recipe) must not go on to train on an empty dataset.
        raise SimulationError(
            f"no episode was recorded into {config.out}: {errors[0]}"
            + (f" ({len(errors) - 1} more)" if len(errors) > 1 else "")
            + ("; workers that die before their first episode are often a script that calls collect() with "
               "workers > 1 outside an `if __name__ == \"__main__\":` guard (the workers re-run it)" if died else ""))
    done.sort(key=lambda e: e.index)
    missing = [p.index for p in plans if p.index not in finished]
    return CollectResult(config=config, episodes=done, errors=errors, missing=missing, interrupted=interrupted,
                         wall_s=time.perf_counter() - wall, info=info)


__all__ = [
    "CollectConfig",
    "CollectResult",
    "EpisodePlan",
    "EpisodeSummary",
    "FAILURE_CAUSES",
    "action_names",
    "camera_names",
    "collect",
    "collection_spec",
    "ee_poses_from_state",
    "plan_episodes",
    "record_episode",
    "state_names",
]
