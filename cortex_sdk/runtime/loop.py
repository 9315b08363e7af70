r"""The 30 Hz plan-and-act loop: planning the next chunk overlaps executing the current one.

Time base
---------
Everything is counted in the robot's control ticks (``dt = 1/30 s``). Tick
``n`` is one :meth:`Backend.step`. A decision is requested at tick
``obs_tick`` from the observation at the start of that tick, on a planner
thread, while the robot keeps executing; control never waits on the model.

* The request goes out when the current chunk has ``lead_ticks`` or fewer
  ticks left, so its **deadline** is ``due_tick`` = the tick at which that
  chunk runs out (no deadline when the robot is at rest: the first decision
  of a run, and the first after a hold or an intervention).
* The decision is **ready** at ``ready_tick``. With ``real_time`` pacing
  (ticks paced to the wall clock) that is the first tick start at which the
  planner thread has finished. Without pacing the simulation runs as fast as
  it can, faster or slower than the wall clock, so the planner's measured
  wall latency ``L`` is converted to robot time:
  ``ready_tick = obs_tick + ceil(L / dt)``; if the simulation reaches
  ``due_tick`` before the planner has finished, the loop waits (in wall time
  only: no tick passes) to learn ``L``. Both modes therefore charge the
  planner exactly what it would cost a robot running at 30 Hz.
* **Deadline miss**: ``ready_tick > due_tick``. The chunk ran out with no
  successor: the robot **holds** (a jerk-limited stop at its current pose
  through the same safety layer, gripper unchanged) until the late chunk
  arrives, and the event is logged.
* The chunk's actions are time-indexed from ``obs_tick`` (row ``i`` targets
  the end of tick ``obs_tick + i``), so a chunk loaded at ``start_tick``
  executes from row ``d = start_tick - obs_tick``; its targets are made
  absolute at the observation's end-effector poses (but see *At rest*) and
  relative again at the poses at ``start_tick``
  (:mod:`cortex_sdk.control.actions`), and the backend
  gets the whole chunk with ``skip = d`` (its IK continues the running plan,
  or follows the skipped rows from rest: :meth:`SimBackend.command`). A chunk with
  ``d >= H`` is stale: the robot holds and replans.
* **At rest**: a chunk planned while the robot rested (no deadline: the first
  decision, the first after a hold or an intervention) that arrives with
  nothing moved starts at its row 0: its observation still holds. Skipping the
  rows of the ticks it took to plan would start the stream behind the
  demonstrations' timing, and every later chunk, made absolute at the measured
  (lagging) pose, inherits that lag and adds to it: recorded expert actions
  replayed so drifted by 4 to 9 cm and missed the item in 9 of 20 pick_place
  episodes; starting at row 0 they succeed in 20 of 20. (Anchoring each chunk
  at the running plan's target instead of the measured pose also replays 20 of
  20, but a learned policy then loses its feedback through row 0: 2 of 8
  against 5 of 8 validation trials of a state-mode policy, so it is not done.)
* **Blend**: over the ticks both cover, the new chunk's targets are crossfaded
  from the running chunk's (``DeployConfig.blend``).
* **Invalid chunk**: wrong shape, NaN/inf, a degenerate rotation, or a
  translation beyond the mapper's ``max_translation``: it is not executed;
  the robot holds and replans. The mapper's own clamps and clips on a valid
  chunk are logged with the decision (``safety``).
* **End-to-end latency** ``e2e_ms = (start_tick - obs_tick) * dt``: from the
  observation to the first tick commanded by its chunk, in robot time (with
  ``real_time`` pacing also as wall time, ``e2e_wall_ms``).

An intervention (simulation) re-homes the robot: the current chunk and any
decision in flight (planned from a scene that no longer exists) are dropped.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cortex_sdk.config import Config, require
from cortex_sdk.contract import ARM_ACTION_DIM
from cortex_sdk.control.actions import crossfade, to_absolute, to_relative
from cortex_sdk.control.rotations import DEGENERATE_EPS, rot6d_degeneracy
from cortex_sdk.errors import CortexError
from cortex_sdk.models.estimator import estimate_error
from cortex_sdk.runtime.backends import Backend
from cortex_sdk.runtime.log import DecisionLog, summarize
from cortex_sdk.runtime.policy import PlanResult, observation_packet

VIDEO_SIZE = (320, 240)

PLANNER_SWITCH_INTERVAL_S = 5e-4
"""Python's GIL switch interval while a deployment runs (the default is 5 ms). The planner thread dispatches
hundreds of small torch ops per decision, each needing the GIL back from the tick loop (IK, physics, telemetry
in Python); at 5 ms a hand-over, decisions of the demo checkpoint that take 15 ms alone took 50 ms (p50, real
time) beside the loop, 29 ms at 0.5 ms (pick_place seed 100000, runs/s17_switch.log)."""


class Policy(Protocol):
    """Anything that turns an observation packet into a :class:`PlanResult` (local planner or server client)."""

    def plan(self, packet: dict[str, Any]) -> PlanResult: ...
    def health(self) -> dict[str, Any]: ...
    def close(self) -> None: ...


@dataclasses.dataclass
class DeployConfig(Config):
    """Settings of one deployment run (the loop; the planner's own settings live in PlannerConfig)."""

    seed: int = 0
    seconds: float | None = None
    """Robot seconds to run (None: the task's time limit); the run also ends at task success."""
    lead_ticks: int = 6
    """Request the next chunk when the current one has this many ticks left (its planning budget)."""
    start_at_rest: bool = True
    """A chunk planned while the robot rested, and arriving with nothing moved, starts at its row 0
    (its observation still holds) instead of skipping the rows of the ticks it took to plan."""
    blend: str = "crossfade"
    """How a new chunk takes over the rows it shares with the running one: ``crossfade`` hands over
    linearly over the overlap (:func:`~cortex_sdk.control.actions.crossfade`, in the spirit of ACT's
    temporal ensembling); ``none`` replaces them at once."""
    real_time: bool = False
    """Pace ticks to the wall clock (30 Hz); otherwise run as fast as the simulation allows."""
    stop_on_success: bool = True
    max_planner_errors: int = 3
    """Consecutive failed decisions (e.g. an unreachable server) after which the run stops."""
    video: str | None = None
    """Write the scene camera to this MP4 (sim backend)."""
    viewer: bool = False
    """Open the MuJoCo viewer (needs a display)."""

    def __post_init__(self) -> None:
        require(self.seconds is None or (math.isfinite(self.seconds) and self.seconds > 0),
                f"deploy.seconds = {self.seconds} must be a finite number > 0")
        require(isinstance(self.lead_ticks, int) and self.lead_ticks >= 1,
                f"deploy.lead_ticks = {self.lead_ticks!r} must be an integer >= 1")
        require(self.max_planner_errors >= 1, "deploy.max_planner_errors must be >= 1")
        require(self.blend in ("crossfade", "none"), f"deploy.blend = {self.blend!r} must be 'crossfade' or 'none'")


@dataclasses.dataclass
class _Pending:
    index: int
    obs_tick: int
    due_tick: int | None
    ee_poses: np.ndarray
    wall_obs: float
    future: concurrent.futures.Future
    ready_tick: int | None = None
    latency_s: float | None = None
    discarded: bool = False
    object_state: np.ndarray | None = None
    """The simulation's true object poses at ``obs_tick`` (None on a robot), to log an estimate's error."""


def _plan_timed(policy: Policy, packet: dict[str, Any]) -> tuple[PlanResult | None, str | None, float]:
    start = time.perf_counter()
    try:
        return policy.plan(packet), None, time.perf_counter() - start
    except Exception as exc:  # noqa: BLE001 - a failed decision is logged and held on, never fatal mid-motion
        return None, f"{type(exc).__name__}: {exc}", time.perf_counter() - start


def _compact(value: float) -> str:
    """Millimetre precision for plausible values, ``%.3g`` beyond (1e308 is not printed as 309 digits)."""
    return f"{value:.3f}" if abs(value) < 1e3 else f"{value:.3g}"


def chunk_problem(chunk: Any, n_arms: int, max_translation: float) -> str | None:
    """Why ``chunk`` must not be executed (None when it may): shape, NaN/inf, degenerate rotation, translation."""
    arr = np.asarray(chunk)
    width = ARM_ACTION_DIM * n_arms
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] < width or not np.issubdtype(arr.dtype, np.number):
        return f"chunk has shape {arr.shape}, expected (H >= 1, >= {width}) numbers"
    arms = arr[:, :width].astype(float).reshape(arr.shape[0], n_arms, ARM_ACTION_DIM)
    if not np.all(np.isfinite(arms)):
        rows = sorted({int(i) for i in np.argwhere(~np.isfinite(arms))[:, 0]})
        return f"chunk holds NaN/inf at rows {rows}"
    if np.any(rot6d_degeneracy(arms[..., 3:9]) < DEGENERATE_EPS):
        return "chunk holds a degenerate 6D rotation"
    worst = float(np.abs(arms[..., 0:3]).max())
    if worst > max_translation:
        return f"chunk asks for a {_compact(worst)} m translation, beyond the mapper's limit of {max_translation} m"
    return None


def open_viewer(backend: Backend) -> Any:
    """A passive MuJoCo viewer on the simulation, or None (with a message saying why) where none can open."""
    sim = getattr(backend, "sim", None)
    if sim is None:
        print("viewer: only the sim backend has a scene to show; continuing without one", file=sys.stderr)
        return None
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print("viewer: no display here (neither DISPLAY nor WAYLAND_DISPLAY is set), so the MuJoCo viewer cannot "
              "open; continuing without it. Use --video out.mp4 to see the run.", file=sys.stderr)
        return None
    try:
        import mujoco.viewer

        return mujoco.viewer.launch_passive(sim.model, sim.data)
    except Exception as exc:  # noqa: BLE001 - a viewer problem must not stop the robot
        print(f"viewer: could not open the MuJoCo viewer ({exc}); continuing without it", file=sys.stderr)
        return None


class Deployment:
    """One run of the loop (module docstring): ``Deployment(backend, policy, config).run()``."""

    def __init__(self, backend: Backend, policy: Policy, config: DeployConfig | None = None,
                 log: DecisionLog | None = None, cameras: tuple[str, ...] | None = None,
                 describe: dict[str, Any] | None = None,
                 on_tick: Callable[["Deployment"], Any] | None = None) -> None:
        self.backend = backend
        self.policy = policy
        self.config = config or DeployConfig()
        self.log = log or DecisionLog()
        self.cameras = cameras
        self.describe = describe or {}
        self.on_tick = on_tick
        self.n_arms = len(backend.embodiment.arms)
        self.dt = backend.control_dt
        self.tick = 0
        self.decisions = 0
        self.chunk_end: int | None = None
        self.running: tuple[int, np.ndarray] | None = None
        """The running chunk as (tick of its row 0, absolute targets), for the blend of the next one."""
        self.pending: _Pending | None = None
        self.errors_in_row = 0
        self.interventions = 0
        """Interventions so far in this run, sent with each packet (``PlannerConfig.recovery_temperature``)."""
        self.last_problem: str | None = None
        self.overruns = 0
        self.frame: np.ndarray | None = None
        """The scene-camera frame last written to the video (``VIDEO_SIZE``), for ``on_tick`` (None without video)."""
        estimator = getattr(getattr(policy, "estimator", None), "config", None)
        self.half_turn_symmetric = getattr(estimator, "half_turn_symmetric", True)
        """How a logged estimate's yaw error is counted (the local estimator's own convention; remote: the SDK's)."""

    # ------------------------------------------------------------------ decisions
    def _submit(self, pool: concurrent.futures.ThreadPoolExecutor) -> None:
        obs = self.backend.observe(render=True)
        packet = observation_packet(obs, self.backend.embodiment.name, self.cameras, interventions=self.interventions)
        future = pool.submit(_plan_timed, self.policy, packet)
        self.pending = _Pending(self.decisions, self.tick, self.chunk_end, np.array(obs.ee_poses), time.perf_counter(),
                                future, object_state=packet.get("environment_state"))
        self.decisions += 1

    def _resolve(self) -> None:
        """Fix the pending decision's ready tick once it is known (module docstring)."""
        p = self.pending
        if p is None or p.ready_tick is not None:
            return
        if self.config.real_time:
            if p.future.done():
                p.latency_s = p.future.result()[2]
                p.ready_tick = max(self.tick, p.obs_tick + 1)
            return
        if not p.future.done():
            # Robot time may not run ahead of the planner: wait (wall time only) while the decision could
            # still be ready by this tick, i.e. while less wall time than (tick - obs_tick) * dt has passed.
            budget = (self.tick - p.obs_tick) * self.dt - (time.perf_counter() - p.wall_obs)
            if budget <= 0 or not concurrent.futures.wait([p.future], timeout=budget).done:
                return
        p.latency_s = p.future.result()[2]
        p.ready_tick = p.obs_tick + max(1, math.ceil(p.latency_s / self.dt - 1e-9))

    def _hold(self, why: str, detail: str) -> None:
        traj = self.backend.hold()
        self.chunk_end = self.running = None
        self.log.write({"type": "event", "kind": "hold", "why": why, "tick": self.tick, "detail": detail,
                        "safety": sorted(traj.kinds())})

    def _arrive(self) -> None:
        p = self.pending
        assert p is not None and p.ready_tick is not None
        self.pending = None
        result, error, latency = p.future.result()
        late = p.due_tick is not None and p.ready_tick > p.due_tick
        offset = self.tick - p.obs_tick
        record: dict[str, Any] = {
            "type": "decision", "index": p.index, "obs_tick": p.obs_tick, "due_tick": p.due_tick,
            "ready_tick": p.ready_tick, "start_tick": None, "latency_ms": round(latency * 1e3, 3), "late": late,
            "e2e_ms": None,
        }
        if result is not None:
            record.update(chosen=result.chosen, scores=result.scores, candidates=result.candidates,
                          advantage=result.advantage, indicator=result.indicator, subtask=result.subtask,
                          timings_ms=result.timings_ms, horizon=int(np.asarray(result.chunk).shape[0]))
            if result.estimate is not None:  # the object poses an estimator gave the policy
                record["estimate"] = [round(x, 5) for x in result.estimate]
                if p.object_state is not None:  # a simulation knows the truth: log how far off the estimate is
                    record["estimate_error"] = estimate_error(result.estimate, p.object_state, p.ee_poses[0][:3, 3],
                                                              half_turn_symmetric=self.half_turn_symmetric)
        if p.discarded:
            record["outcome"] = "discarded"
            self.log.write(record)
            return
        problem = error if result is None else chunk_problem(result.chunk, self.n_arms, self._max_translation())
        if problem is None and offset >= np.asarray(result.chunk).shape[0]:
            problem = f"stale: arrived {offset} ticks after its observation, beyond its {result.chunk.shape[0]} actions"
        if problem is not None:
            kind = "error" if result is None else ("stale" if problem.startswith("stale") else "invalid")
            record.update(outcome=kind, problem=problem)
            self.log.write(record)
            self.errors_in_row = self.errors_in_row + 1 if result is None else 0
            self.last_problem = problem
            self._hold(kind, problem)
            return
        self.errors_in_row = 0
        chunk = np.asarray(result.chunk, dtype=float)
        skip, row0_tick = offset, p.obs_tick
        if p.due_tick is None and self.config.start_at_rest and self._still(p.ee_poses):
            # Nothing moved while the robot waited for this chunk: its observation still holds, so it starts
            # at its row 0 now. Skipping the rows of the waiting ticks would start the stream behind the
            # demonstrations' timing, a lag every later chunk inherits.
            skip, row0_tick = 0, self.tick
        absolute = to_absolute(chunk, p.ee_poses)
        blended = self._blend(row0_tick, absolute)
        traj = self.backend.command(to_relative(absolute, self.backend.ee_poses()), skip=skip)
        self.chunk_end = self.tick + traj.horizon
        self.running = (row0_tick, absolute)
        if blended:
            record["blended"] = blended
        record.update(outcome="loaded", start_tick=self.tick, offset=offset, skip=skip,
                      e2e_ms=round(offset * self.dt * 1e3, 3), safety=sorted(traj.kinds()))
        if self.config.real_time:
            record["e2e_wall_ms"] = round((time.perf_counter() - p.wall_obs) * 1e3, 3)
        self.log.write(record)

    def _still(self, poses: np.ndarray, tolerance: float = 1e-3) -> bool:
        """Whether every end-effector is within ``tolerance`` m of ``poses`` (nothing moved since)."""
        now = np.asarray(self.backend.ee_poses())
        return bool(np.max(np.abs(now[:, :3, 3] - np.asarray(poses)[:, :3, 3])) < tolerance)

    def _blend(self, obs_tick: int, absolute: np.ndarray) -> int:
        """Crossfade ``absolute`` (rows from ``obs_tick``) in place with the running chunk over the ticks
        both still cover, from now to the running chunk's end; returns the number of rows blended."""
        if self.config.blend == "none" or self.running is None or self.chunk_end is None:
            return 0
        old_start, old = self.running
        first, last = self.tick, min(self.chunk_end, old_start + len(old), obs_tick + len(absolute))
        if last <= first:
            return 0
        rows = slice(first - obs_tick, last - obs_tick)
        absolute[rows] = crossfade(old[first - old_start:last - old_start], absolute[rows], self.n_arms)
        return last - first

    def _max_translation(self) -> float:
        return float(getattr(self.backend, "max_translation", math.inf))

    # ------------------------------------------------------------------ the run
    def run(self) -> dict[str, Any]:
        """Reset, then tick until success or the time limit; returns the summary (and logs an ``end`` record)."""
        cfg, backend = self.config, self.backend
        wall0 = time.perf_counter()
        task = getattr(backend, "task", None)
        limit = cfg.seconds or (task.thresholds.time_limit_s if task is not None else 60.0)
        ticks_total = int(round(limit / self.dt))
        health = self.policy.health()
        self.log.write({"type": "start", "backend": backend.name, "embodiment": backend.embodiment.name,
                        "task": getattr(task, "name", None), "seed": cfg.seed, "tick_s": self.dt,
                        "lead_ticks": cfg.lead_ticks, "pacing": "real_time" if cfg.real_time else "as_fast_as_possible",
                        "seconds": limit, "k": health.get("k"), "checkpoint": health.get("checkpoint"),
                        "policy": health, **self.describe})
        backend.reset(cfg.seed)
        video = viewer = None
        if cfg.video:
            from cortex_sdk.data.video import VideoEncoder

            video = VideoEncoder(cfg.video, fps=round(1.0 / self.dt), height=VIDEO_SIZE[1], width=VIDEO_SIZE[0])
        if cfg.viewer:
            viewer = open_viewer(backend)
        success, outcome = False, None
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="cortex-planner")
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(PLANNER_SWITCH_INTERVAL_S)
        next_tick = time.perf_counter()
        try:
            while self.tick < ticks_total:
                self._resolve()
                if self.pending is not None and self.pending.ready_tick is not None \
                        and self.tick >= self.pending.ready_tick:
                    self._arrive()
                if self.errors_in_row >= cfg.max_planner_errors:
                    raise CortexError(f"{self.errors_in_row} decisions in a row failed (last: {self.last_problem}); "
                                      "check the planner or server and rerun")
                if self.chunk_end is not None and self.tick >= self.chunk_end:
                    self.chunk_end = self.running = None
                    if self.pending is not None:
                        self._hold("late", f"chunk ran out at tick {self.tick}; decision {self.pending.index} "
                                           f"(due tick {self.pending.due_tick}) not ready")
                if self.pending is None and (self.chunk_end is None or self.chunk_end - self.tick <= cfg.lead_ticks):
                    self._submit(pool)
                step = backend.step()
                self.tick += 1
                if step.intervention is not None:
                    iv = step.intervention
                    self.interventions += 1
                    self.log.write({"type": "event", "kind": "intervention", "tick": self.tick,
                                    "cause": iv.cause.value, "detail": iv.detail, "remedy": iv.remedy})
                    self.chunk_end = self.running = None
                    if self.pending is not None:
                        self.pending.discarded = True
                if video is not None:
                    from cortex_sdk.sim.scene import SCENE_CAMERA

                    self.frame = backend.render(SCENE_CAMERA, *VIDEO_SIZE)
                    video.add(self.frame)
                if viewer is not None:
                    if not viewer.is_running():
                        break
                    viewer.sync()
                if self.on_tick is not None:
                    self.on_tick(self)
                outcome = backend.outcome()
                if outcome.success and not success:
                    success = True
                    self.log.write({"type": "event", "kind": "success", "tick": self.tick})
                    if cfg.stop_on_success:
                        break
                if cfg.real_time:
                    # A robot cannot run ticks faster to catch up: an overrun tick shifts the schedule.
                    next_tick += self.dt
                    lag = next_tick - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)
                    else:
                        self.overruns += 1
                        next_tick = time.perf_counter()
        finally:
            if self.pending is not None:
                self.pending.future.cancel()
            pool.shutdown(wait=True)
            sys.setswitchinterval(switch_interval)
            if video is not None:
                video.close()
            if viewer is not None:
                viewer.close()
        outcome = outcome or backend.outcome()
        end = {"type": "end", "ticks": self.tick, "success": bool(outcome.success), "credit": float(outcome.credit),
               "completion_time_s": round(self.tick * self.dt, 3), "detail": outcome.detail,
               "wall_s": round(time.perf_counter() - wall0, 3), "tick_overruns": self.overruns}
        self.log.write(end)
        report = summarize(self.log.records)
        report["tick_overruns"] = self.overruns
        if cfg.video:
            report["video"] = str(Path(cfg.video))
        if self.log.path is not None:
            report["log"] = str(self.log.path)
        return report


def deploy(backend: Backend, policy: Policy, config: DeployConfig | None = None, log_path: str | Path | None = None,
           **kwargs: Any) -> dict[str, Any]:
    """Run one deployment and return its summary (see :class:`Deployment`)."""
    log = DecisionLog(log_path)
    try:
        return Deployment(backend, policy, config, log, **kwargs).run()
    finally:
        log.close()
