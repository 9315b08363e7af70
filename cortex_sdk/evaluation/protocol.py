r"""The paper's evaluation protocol in simulation: seeded trials, one method at a time.

A **method** is what acts:

* ``cortex``: a finetune checkpoint planning with ``k`` candidate futures per
  decision, run through the deploy runtime exactly as ``cortex deploy`` runs
  it (:class:`~cortex_sdk.runtime.policy.LocalPolicy` on a
  :class:`~cortex_sdk.runtime.backends.SimBackend`, the 30 Hz loop with the
  planner's latency charged in robot time), so the evaluation measures what
  deployment does;
* ``reactive``: the reactive ablation checkpoint (``cortex train``'s
  ``reactive`` output) through the same runtime; it has no world model, so
  ``k`` does not apply;
* ``remote``: any policy served over the remote-inference protocol
  (:mod:`cortex_sdk.runtime.serve`: ``cortex serve``, or a third-party policy
  behind :class:`~cortex_sdk.runtime.serve.PolicyServer`) through the same
  runtime, with :class:`~cortex_sdk.runtime.serve.RemotePolicy` in place of
  the local planner: same seeds, simulation and interventions, and the
  server's latency (network included) charged in robot time like the local
  planner's. What the server says it is (its ``health`` reply) is recorded
  in the results. The server samples with its own settings (k, temperature,
  weights) and its own random stream, which runs on across trials (the
  protocol has no reset); one trial from a freshly started server repeats a
  local trial exactly;
* ``expert``: the task's scripted expert through
  :func:`~cortex_sdk.sim.trial.run_trial` (optionally with one of the task's
  injected failure modes).

Trial ``i`` resets the scene with seed ``seed_start + i`` for every method
and every ``k`` (paired comparisons). Evaluation seeds must be disjoint from
the seeds of the checkpoint's training episodes (:func:`training_seeds`):
the collector resets episode ``i`` with ``collect.seed + i``, so a dataset of
``E`` episodes used seeds ``[seed, seed + E)``; overlap is a
:class:`~cortex_sdk.errors.ConfigError`. A remote policy states its training
seeds in its health reply (``"train_seeds": {"start": a, "stop": b}``, stop
exclusive; ``cortex serve`` sends its checkpoint's); a server that does not
is evaluated, and the results record that the check could not be made
(``training_seeds.checked = false``). With ``--estimator`` the estimator's training episodes
(one range per dataset it trained on, :func:`estimator_training_seeds`) must be disjoint too.

Human interventions are detected and remedied inside the simulation
(collision, deadlock, unrecoverable state; :mod:`cortex_sdk.sim.interventions`)
and counted here per trial under their cause. Success and fractional credit
are the task plugin's :meth:`~cortex_sdk.contract.Task.outcome`.

Trials run in ``workers`` spawned processes (``workers = 1`` runs them in
this process); each worker builds its simulation and policy once and reuses
them across its trials. A remote evaluation runs one worker: the server
answers one request at a time, so parallel trials would queue behind each
other and each would be charged the others' inference as its own latency.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cortex_sdk.config import Config, require
from cortex_sdk.errors import ConfigError
from cortex_sdk.evaluation.records import TrialRecord
from cortex_sdk.evaluation.report import write_outputs

METHODS = ("cortex", "cortex_random_select", "reactive", "expert", "remote")
PLANNING_METHODS = ("cortex", "cortex_random_select")
"""The methods that plan with k candidate futures (a plan-and-act checkpoint; ``--k`` sweeps apply)."""
DEFAULT_SEED_START = 100_000
"""Far above any collection run's seeds (``cortex collect`` starts at 0 by default)."""


@dataclasses.dataclass
class EvalConfig(Config):
    """One evaluation: a method on a task and embodiment, ``trials`` seeded trials per ``k``."""

    task: str
    embodiment: str
    out: str
    method: str = "cortex"
    """``cortex`` (plan-and-act checkpoint), ``cortex_random_select`` (the same checkpoint acting on a
    random candidate instead of PRO's best: :attr:`~cortex_sdk.planning.PlannerConfig.selection`),
    ``reactive`` (reactive checkpoint), ``expert`` (scripted) or ``remote`` (a policy server at ``remote``)."""
    checkpoint: str | None = None
    remote: str | None = None
    """``remote`` only: the policy server's URL, e.g. ``ws://127.0.0.1:8765`` (its token, if it needs one:
    the ``CORTEX_SERVE_TOKEN`` environment variable, kept out of the results)."""
    trials: int = 16
    ks: tuple[int, ...] | None = None
    """Planning budgets to sweep (``cortex`` and ``cortex_random_select``); None: the task's default k."""
    workers: int = 1
    seed_start: int = DEFAULT_SEED_START
    time_limit_s: float | None = None
    """Robot seconds per trial (None: the task's time limit)."""
    camera_size: int = 96
    videos: bool = True
    """Keep a scene-camera MP4 of every failed trial (successful trials' videos are deleted)."""
    failure: str | None = None
    """``expert`` only: inject this failure mode of the task into the scripted expert."""
    lead_ticks: int = 6
    blend: str = "crossfade"
    """How each new chunk takes over from the running one (:class:`~cortex_sdk.runtime.DeployConfig`)."""
    action_temperature: float = 1.0
    """Scale of the action head's starting noise (:class:`~cortex_sdk.planning.PlannerConfig`; 0: deterministic)."""
    recovery_temperature: float | None = None
    """The action temperature after a trial's first intervention (None: ``action_temperature`` throughout;
    :attr:`~cortex_sdk.planning.PlannerConfig.recovery_temperature`)."""
    goal_guidance: float = 1.0
    """How far the Cortex head trusts the chosen imagined future (:attr:`~cortex_sdk.planning.PlannerConfig.goal_guidance`;
    other values than 1 need a head trained with ``goal_dropout``)."""
    threads: int = 1
    """Torch threads per worker."""
    weights: str = "ema"
    """Which weights of the checkpoint act: ``ema`` (default) or ``model`` (the raw ones); never swapped silently."""
    randomize: str = "none"
    """Robustness variation per trial (:mod:`cortex_sdk.sim.randomize`): ``none``, ``light`` or ``full``."""
    estimator: str | None = None
    """An object-state estimator checkpoint (``cortex pretrain-estimator``): a ``state``-mode policy then reads
    the object poses it estimates from the camera, never the simulation's privileged ones. By default the one
    attached to the checkpoint (``RUN/cortex/estimator``), if any (:func:`~cortex_sdk.runtime.policy.resolve_estimator`)."""
    privileged_state: bool = False
    """Plan from the simulation's object poses even where the checkpoint carries an estimator (the pipeline's
    upper bound; results record ``privileged_object_state``)."""

    def __post_init__(self) -> None:
        require(self.method in METHODS, f"eval.method = {self.method!r} must be one of {', '.join(METHODS)}")
        require(self.trials >= 1, f"eval.trials = {self.trials} must be >= 1")
        require(self.workers >= 1, f"eval.workers = {self.workers} must be >= 1")
        require(self.seed_start >= 0, f"eval.seed_start = {self.seed_start} must be >= 0")
        require(self.time_limit_s is None or (math.isfinite(self.time_limit_s) and self.time_limit_s > 0),
                f"eval.time_limit_s = {self.time_limit_s} must be a finite number > 0")
        require(self.camera_size >= 16, f"eval.camera_size = {self.camera_size} must be >= 16 px")
        require(self.threads >= 1, "eval.threads must be >= 1")
        require(self.weights in ("ema", "model"), f"eval.weights = {self.weights!r} must be 'ema' or 'model'")
        from cortex_sdk.sim.randomize import check_level

        check_level(self.randomize, "eval.randomize")
        if self.ks is not None:
            self.ks = tuple(int(k) for k in self.ks)
            require(len(self.ks) > 0 and all(k >= 1 for k in self.ks),
                    f"eval.ks = {self.ks} must be planning budgets >= 1, e.g. 1,2,4,8")
            require(len(set(self.ks)) == len(self.ks), f"eval.ks = {self.ks} repeats a value")
        require(self.goal_guidance == 1.0 or self.method in PLANNING_METHODS,
                f"eval.goal_guidance = {self.goal_guidance} applies to planning methods "
                f"({', '.join(PLANNING_METHODS)}), not {self.method!r}")
        if self.method == "remote":
            require(self.remote is not None, "method 'remote' needs the policy server's URL (--remote ws://HOST:PORT)")
            require(self.checkpoint is None, "a remote policy's weights live on its server; drop --checkpoint")
            require(self.ks is None, "a remote server plans with its own k; drop --k (set it on the server)")
            require(self.failure is None, "--failure injects a failure into the scripted expert only")
            require(self.workers == 1, f"eval.workers = {self.workers}: a remote evaluation runs one worker, since "
                                       "the server answers one request at a time and parallel trials would be "
                                       "charged each other's inference as latency; use --workers 1")
        elif self.remote is not None:
            raise ConfigError(f"--remote evaluates a served policy; it does not combine with method {self.method!r}")
        elif self.method == "expert":
            require(self.checkpoint is None, "the expert baseline acts without a checkpoint; drop --checkpoint")
            require(self.ks is None, "k is a planning budget; the scripted expert does not plan (drop --k)")
        else:
            require(self.checkpoint is not None,
                    f"method {self.method!r} needs a finetune checkpoint (--checkpoint runs/<run>/{self.method})")
            require(self.failure is None, "--failure injects a failure into the scripted expert only")
        require(self.estimator is None or self.method not in ("expert", "remote"),
                f"--estimator feeds a local checkpoint's object state; it does not apply to method {self.method!r}")
        require(not self.privileged_state or self.method not in ("expert", "remote"),
                f"--privileged-state feeds a local checkpoint's object state; it does not apply to method {self.method!r}")
        require(not (self.privileged_state and self.estimator is not None),
                "--estimator and --privileged-state contradict each other: the first plans from the camera's "
                "estimate, the second from the simulation's poses; drop one")
        if self.method == "reactive":
            require(self.ks is None, "the reactive baseline has no world model, so k does not apply (drop --k)")

    @property
    def seeds(self) -> list[int]:
        return [self.seed_start + i for i in range(self.trials)]


# --------------------------------------------------------------------------- seeds


def training_seeds(checkpoint: str | Path) -> dict[str, Any]:
    """The reset seeds of a checkpoint's training episodes: ``{"start", "stop", "source"}`` (stop exclusive).

    Read from the dataset's per-episode ``cortex/seed`` where it records them. Older datasets
    record only their episode count, and the seeds follow from the collection's first seed:
    ``RUN/recipe.json`` (``cortex train``) when it sits beside the dataset, else ``cortex
    collect``'s default first seed, 0.
    """
    from cortex_sdk.training.checkpoint import Checkpoint

    dataset = Checkpoint.open(checkpoint).info.dataset
    return dataset_seeds(dataset.root, dataset.episodes)


def dataset_seeds(root: str | Path | None, episodes: int) -> dict[str, Any]:
    """The reset seeds of the ``episodes`` episodes of the dataset at ``root`` (:func:`training_seeds`)."""
    root = Path(root) if root else None
    if root is not None and (root / "meta" / "info.json").is_file():
        from cortex_sdk.data.reader import DatasetReader

        seeds = [e.get("cortex/seed") for e in DatasetReader(root).episodes]
        if seeds and all(s is not None for s in seeds):  # recorded per episode since collection records them
            return {"start": int(min(seeds)), "stop": int(max(seeds)) + 1, "source": f"{root} (cortex/seed)"}
    recipe = root.parent / "recipe.json" if root is not None else None
    if recipe is not None and recipe.is_file():
        cfg = json.loads(recipe.read_text()).get("config", {})
        start = int(cfg.get("seed", 0))
        return {"start": start, "stop": start + episodes, "source": str(recipe)}
    return {"start": 0, "stop": episodes,
            "source": "cortex collect's default first seed (0); no recipe.json beside the dataset"}


def estimator_training_seeds(estimator: str | Path) -> list[dict[str, Any]]:
    """The reset seeds of an estimator's training episodes, one range per dataset it trained on
    (demonstrations and a policy's rollouts are usually far apart), as :func:`training_seeds` reads them."""
    from cortex_sdk.training.checkpoint import Checkpoint

    dataset = Checkpoint.open(estimator, "estimator").record.get("dataset", {})
    roots = dataset.get("roots") or [dataset.get("root")]
    if len(roots) == 1:
        return [dataset_seeds(roots[0], int(dataset.get("episodes", 0)))]
    # Several datasets record no per-dataset episode count; each must name its seeds itself.
    return [dataset_seeds(root, 0) for root in roots]


def remote_training_seeds(health: dict[str, Any], url: str) -> dict[str, Any]:
    """The training seeds a policy server states in its health reply (module docstring), or a record that it
    states none: ``{"checked": False, "why": ...}``. A malformed statement is a :class:`ConfigError`."""
    stated = health.get("train_seeds")
    if stated is None:
        return {"checked": False, "why": f"the health reply of {url} states no train_seeds, so the evaluation seeds "
                                         "could not be checked against the policy's training seeds"}
    ok = (isinstance(stated, dict) and all(isinstance(stated.get(k), int) and not isinstance(stated.get(k), bool)
                                           for k in ("start", "stop")) and 0 <= stated["start"] <= stated["stop"])
    if not ok:
        raise ConfigError(f"the policy server {url} states train_seeds = {stated!r}; it must be "
                          "{'start': FIRST, 'stop': LAST + 1} (integers, stop exclusive), or absent")
    source = stated.get("source")
    return {"start": stated["start"], "stop": stated["stop"],
            "source": f"{url} health reply" + (f" ({source})" if source else "")}


def check_seeds_disjoint(config: EvalConfig, train: dict[str, Any] | None = None,
                         estimator_seeds: list[dict[str, Any]] | None = None) -> dict[str, Any] | None:
    """Raise :class:`ConfigError` when an evaluation seed was a training seed of the policy or its estimator.

    ``train``: the policy's training seeds (:func:`remote_training_seeds`); default: the checkpoint's
    (:func:`training_seeds`). ``estimator_seeds``: the estimator's (default: :func:`estimator_training_seeds`
    of ``config.estimator``). Returns the policy's (None for the expert, which was not trained).
    """
    if train is None:
        if config.checkpoint is None:
            return None
        train = training_seeds(config.checkpoint)
    if not train.get("checked", True):
        return train
    lo, hi = config.seed_start, config.seed_start + config.trials
    ranges = [(train, config.checkpoint or config.remote)]
    if config.estimator is not None:
        if estimator_seeds is None:
            estimator_seeds = estimator_training_seeds(config.estimator)
        ranges += [(r, config.estimator) for r in estimator_seeds]

    def overlaps(start: int, seeds: dict[str, Any]) -> bool:
        return start < seeds["stop"] and seeds["start"] < start + config.trials

    for seeds, owner in ranges:
        if overlaps(lo, seeds):
            clear = not any(overlaps(DEFAULT_SEED_START, r) for r, _ in ranges)
            fix = DEFAULT_SEED_START if clear else max(r["stop"] for r, _ in ranges)
            raise ConfigError(
                f"evaluation seeds [{lo}, {hi}) overlap the training episodes' seeds [{seeds['start']}, "
                f"{seeds['stop']}) of {owner} (from {seeds['source']}); pick --seed-start >= {seeds['stop']} "
                f"clear of every training range, e.g. {fix}")
    return train


def remote_health(config: EvalConfig) -> dict[str, Any]:
    """The policy server's health reply, asked once before any trial (an unreachable server, a refused token or
    a server that does not serve this embodiment fails here, before ``out`` exists)."""
    from cortex_sdk.runtime.serve import RemotePolicy

    client = RemotePolicy(config.remote)
    try:
        health = client.health()
    finally:
        client.close()
    served = health.get("embodiments")
    if isinstance(served, list) and served and config.embodiment not in served:
        raise ConfigError(f"the policy server {config.remote} serves {', '.join(map(str, served))}, not "
                          f"{config.embodiment!r}; evaluate it on an embodiment it serves")
    return health


# --------------------------------------------------------------------------- one trial (in a worker)

_WORKER: dict[str, Any] = {}
"""Per-process cache: plugins, simulation/backend and policies, built once per worker."""


def _cached(key: str, build: Callable[[], Any]) -> Any:
    if key not in _WORKER:
        _WORKER[key] = build()
    return _WORKER[key]


def _plugins(config: EvalConfig):
    from cortex_sdk import registry

    task = _cached("task", lambda: registry.load_task(config.task))
    embodiment = _cached("embodiment", lambda: registry.load_embodiment(config.embodiment))
    return task, embodiment


def _video_path(config: EvalConfig, method: str, k: int | None, seed: int) -> Path:
    tag = method if k is None else f"{method}_k{k}"
    return Path(config.out) / "videos" / f"{tag}_seed{seed}.mp4"


def _expert_trial(config: EvalConfig, seed: int) -> TrialRecord:
    from cortex_sdk.sim.env import Simulation
    from cortex_sdk.sim.scene import SCENE_CAMERA, SimConfig
    from cortex_sdk.sim.trial import run_trial

    task, embodiment = _plugins(config)
    sim = _cached("sim", lambda: Simulation(embodiment, task, SimConfig(render=False, randomize=config.randomize)))
    writer = on_step = None
    video = _video_path(config, "expert", None, seed) if config.videos else None
    if video is not None:
        from cortex_sdk.data.video import VideoEncoder

        video.parent.mkdir(parents=True, exist_ok=True)
        writer = VideoEncoder(video, fps=round(sim.config.control_hz), height=240, width=320)

        def on_step(_obs, _record):
            writer.add(sim.render(SCENE_CAMERA, 320, 240))

    try:
        record = run_trial(sim, lambda s: task.expert(s, s.rng, config.failure), seed=seed,
                           time_limit_s=config.time_limit_s, on_step=on_step, method="expert")
    finally:
        if writer is not None:
            writer.close()
    if video is not None and record.success:
        video.unlink(missing_ok=True)
        video = None
    record.video = None if video is None else str(video)
    return record


def _policy_trial(config: EvalConfig, k: int | None, seed: int) -> TrialRecord:
    import torch

    from cortex_sdk.data.features import camera_names
    from cortex_sdk.runtime import DeployConfig, LocalPolicy, SimBackend, deploy

    torch.set_num_threads(config.threads)
    task, embodiment = _plugins(config)
    backend = _cached("backend", lambda: SimBackend(embodiment, task, camera_size=config.camera_size,
                                                    randomize=config.randomize))
    if config.method == "remote":
        from cortex_sdk.runtime.serve import RemotePolicy

        policy = RemotePolicy(config.remote)  # its own connection, closed with the trial
    else:
        policy = _cached(f"policy:{k}", lambda: LocalPolicy.from_checkpoint(
            config.checkpoint, task, seed=seed, k=k, action_temperature=config.action_temperature,
            recovery_temperature=config.recovery_temperature,
            weights=config.weights, estimator=config.estimator, privileged_state=config.privileged_state,
            selection="random" if config.method == "cortex_random_select" else None,
            goal_guidance=None if config.method == "reactive" else config.goal_guidance))
        policy.generator.manual_seed(seed)  # each trial's decisions depend on its seed only, not the worker's history
    tag = config.method if k is None else f"{config.method}_k{k}"
    log = Path(config.out) / "logs" / f"{tag}_seed{seed}.jsonl"
    log.parent.mkdir(parents=True, exist_ok=True)
    video = _video_path(config, config.method, k, seed) if config.videos else None
    if video is not None:
        video.parent.mkdir(parents=True, exist_ok=True)
    deploy_config = DeployConfig(seed=seed, seconds=config.time_limit_s, lead_ticks=config.lead_ticks, blend=config.blend,
                                 video=None if video is None else str(video))
    try:
        report = deploy(backend, policy, deploy_config, log_path=log, cameras=camera_names(embodiment),
                        describe={"evaluation": config.method})
    finally:
        if config.method == "remote":
            policy.close()
    if video is not None and report.get("success"):
        video.unlink(missing_ok=True)
        video = None
    latency = report["latency_ms"]["mean"]
    return TrialRecord(
        method=config.method, k=k, seed=seed, task=task.name, embodiment=embodiment.name, success=bool(report["success"]), credit=float(report["credit"]),
        completion_time_s=float(report["completion_time_s"]),
        interventions=list(backend.sim.interventions), decisions=int(report["decisions"]),
        ms_per_decision=None if latency is None else float(latency), deadline_misses=int(report["deadline_misses"]),
        detail=str(report.get("detail", "")), wall_time_s=float(report.get("wall_s", 0.0)),
        video=None if video is None else str(video), log=str(log),
        randomization=None if backend.sim.variation is None else backend.sim.variation.to_dict(),
        estimate_error=report.get("estimate_error"))


_PER_RUN = ("out", "trials", "seed_start", "workers", "videos")
"""EvalConfig fields that do not change what the cached plugins, simulation and policies are."""


def _run_spec(spec: tuple[dict[str, Any], int | None, int]) -> dict[str, Any]:
    """Worker entry point: ``(config dict, k, seed)`` -> trial record dict (plain data crosses processes)."""
    config_dict, k, seed = spec
    config = EvalConfig.from_dict(config_dict)
    # One process may run several evaluations (workers = 1): what it built for another one is not reused.
    builds = {name: value for name, value in config_dict.items() if name not in _PER_RUN}
    if _WORKER.get("builds") != builds:
        _WORKER.clear()
        _WORKER["builds"] = builds
    record = _expert_trial(config, seed) if config.method == "expert" else _policy_trial(config, k, seed)
    return record.to_dict()


def _worker_init(threads: int) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(threads)


# --------------------------------------------------------------------------- the whole evaluation


def code_version() -> dict[str, Any] | None:
    """The git commit of the SDK checkout and its uncommitted paths (None outside a git checkout)."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        status = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if commit.returncode != 0:
        return None
    return {"commit": commit.stdout.strip(), "uncommitted": [line[3:] for line in status.stdout.splitlines()]}


def resolve_ks(config: EvalConfig) -> list[int | None]:
    """The planning budgets to run: the sweep, the task's default k (cortex, cortex_random_select), or None
    (no planning)."""
    if config.method not in PLANNING_METHODS:
        return [None]
    if config.ks is not None:
        return list(config.ks)
    from cortex_sdk import registry

    return [int(registry.load_task(config.task).thresholds.k)]


def check_method(config: EvalConfig) -> bool:
    """The plugins exist and fit, and a checkpoint is of the kind the method says (planning vs reactive).

    Returns whether the policy will plan from the simulation's object poses (a ``--obs state`` checkpoint
    with no estimator, given or attached; ``config.estimator`` is resolved already, :func:`with_estimator`):
    privileged information no robot has, which the results then record."""
    from cortex_sdk import registry

    task, embodiment = registry.check_pairing(config.task, config.embodiment)
    task.check_failure(config.failure)
    if config.checkpoint is None:
        return False
    from cortex_sdk.runtime.policy import check_policy_checkpoint

    # Loaded once here so that a bad checkpoint fails before `out` exists, not in every worker after it was made.
    model, ckpt = check_policy_checkpoint(config.checkpoint, embodiment.name, config.weights, config.estimator)
    info = ckpt.info
    if info.reactive and config.method in PLANNING_METHODS:
        raise ConfigError(f"{config.checkpoint} is a reactive checkpoint: it has no candidate futures to choose among; "
                          "evaluate it with --baseline reactive")
    if not info.reactive and config.method == "reactive":
        raise ConfigError(f"{config.checkpoint} is a plan-and-act checkpoint, not the reactive baseline; "
                          "drop --baseline reactive, or pass RUN/reactive")
    if config.goal_guidance != 1.0 and not model.config.knows_null_goal:
        raise ConfigError(f"--goal-guidance {config.goal_guidance} needs a Cortex head finetuned with goal_dropout > 0; "
                          f"{config.checkpoint} never saw the null rollout token: drop --goal-guidance, or "
                          "finetune with --objective goal_dropout=0.5")
    return bool(model.config.object_state_dim) and config.estimator is None


def check_planner(config: EvalConfig, ks: list[int | None]) -> None:
    """Each planning budget and the temperature as the planner will take them, checked before any trial runs
    (a budget the planner refuses would otherwise fail in every worker after ``out`` was made)."""
    from cortex_sdk.planning import PlannerConfig

    for k in ks:
        PlannerConfig(**({} if k is None else {"k": k}), action_temperature=config.action_temperature,
                      recovery_temperature=config.recovery_temperature, goal_guidance=config.goal_guidance)


def with_estimator(config: EvalConfig) -> EvalConfig:
    """``config`` with ``estimator`` resolved: the one given, else the one attached to the checkpoint, else None
    (:func:`~cortex_sdk.runtime.policy.resolve_estimator`), so that the checks and the results name the
    estimator every trial plans with."""
    if config.checkpoint is None or config.method in ("expert", "remote"):
        return config
    from cortex_sdk.runtime.policy import resolve_estimator

    estimator = resolve_estimator(config.checkpoint, config.estimator, config.privileged_state)
    return dataclasses.replace(config, estimator=None if estimator is None else str(estimator))


def run_evaluation(config: EvalConfig, progress: bool = True) -> dict[str, Any]:
    """Run every (k, seed) trial, write ``OUT/results.json``, ``OUT/table.md`` and the plots; return the results."""
    code = code_version()  # at the start: the code this process imported, not what the tree holds by the end
    config = with_estimator(config)
    privileged = check_method(config)
    health = remote_health(config) if config.method == "remote" else None
    estimator_seeds = None if config.estimator is None else estimator_training_seeds(config.estimator)
    train = check_seeds_disjoint(config, None if health is None else remote_training_seeds(health, config.remote),
                                 estimator_seeds)
    if train is not None and not train.get("checked", True) and progress:
        print(f"warning: {train['why']}", file=sys.stderr, flush=True)
    ks = resolve_ks(config)
    check_planner(config, ks)
    if privileged and progress:  # said once every setting has been accepted, beside nothing else on stderr
        print(f"note: {config.checkpoint} reads object state and has no estimator (none given or attached, or "
              "--privileged-state), so it plans from the simulation's object poses; pass --estimator EST to act "
              "from the camera", file=sys.stderr, flush=True)
    out = Path(config.out)  # created only once every setting has been accepted
    out.mkdir(parents=True, exist_ok=True)
    specs = [(config.to_dict(), k, seed) for k in ks for seed in config.seeds]
    wall = time.perf_counter()
    records: list[dict[str, Any]] = []

    def done(record: dict[str, Any]) -> None:
        records.append(record)
        if progress:
            k = "" if record["k"] is None else f" k={record['k']}"
            print(f"[{len(records)}/{len(specs)}] {record['method']}{k} seed {record['seed']}: "
                  f"{'success' if record['success'] else 'failure'}, credit {record['credit']:.2f}, "
                  f"{record['completion_time_s']:.1f} s, {record['intervention_count']} interventions",
                  file=sys.stderr, flush=True)

    workers = min(config.workers, len(specs))
    if workers == 1:
        _worker_init(config.threads)
        for spec in specs:
            done(_run_spec(spec))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_worker_init, initargs=(config.threads,)) as pool:
            for record in pool.imap_unordered(_run_spec, specs):
                done(record)
    order = {k: i for i, k in enumerate(ks)}
    records.sort(key=lambda r: (order[r["k"]], r["seed"]))
    meta = {"task": config.task, "embodiment": config.embodiment, "method": config.method,
            "checkpoint": config.checkpoint, "weights": None if config.checkpoint is None else config.weights,
            "estimator": config.estimator, "privileged_object_state": privileged,
            "seeds": [config.seed_start, config.seed_start + config.trials],
            "training_seeds": train,
            "estimator_training_seeds": estimator_seeds,
            "code": code,
            "remote": None if health is None else {"url": config.remote, "health": health},
            "workers": workers, "wall_s": round(time.perf_counter() - wall, 2),
            "config": config.to_dict()}
    return write_outputs(meta, [TrialRecord.from_dict(r) for r in records], out)
