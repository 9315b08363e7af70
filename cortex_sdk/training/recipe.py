"""The one-command recipe: collect, pretrain the encoder, pretrain PRO, finetune (and with ``--reactive`` the baseline).

``cortex train --task T --embodiment E --out RUN`` lays out::

    RUN/data        scripted-expert episodes, some with injected failures, DART noise (cortex collect)
    RUN/encoder     pretrain-encoder checkpoint
    RUN/pro         pretrain-pro checkpoint (PRO frozen from here on)
    RUN/cortex      finetune checkpoint, stage 1 then stage 2 (the plan-and-act model)
    RUN/reactive    with ``reactive``: the ablation, same data, encoder, head and budget, no world model / PRO
    RUN/estimator   ``--obs state`` only: the object-state estimator (cortex pretrain-estimator), attached to
                    every head (``RUN/cortex/estimator``, :func:`~cortex_sdk.training.estimator.attach_estimator`),
                    so that they deploy from the camera by default. With ``rollout_episodes``, trained on
                    RUN/data and RUN/rollouts:
    RUN/rollouts    RUN/cortex's own rollouts (cortex collect --policy), planned on the simulation's object
                    poses, on seeds from :data:`ROLLOUT_SEED_START`: the states the policy visits, which the
                    demonstrations never show
    RUN/estimator_round1, RUN/rollouts_camera
                    with ``camera_rollout_episodes``, a second DAgger round: the estimator of RUN/data and
                    RUN/rollouts (round 1), then RUN/cortex's rollouts planned from the camera through it (the
                    states the deployed pair visits, its own misses included; the seeds follow round 1's), and
                    RUN/estimator trained on all three
    RUN/cortex_best, RUN/reactive_best
                    with ``select_trials``: the snapshot (or final weights) of each head that succeeded
                    most on validation seeds (:mod:`cortex_sdk.training.selection`)
    RUN/recipe.json what ran, how long each part took, peak memory, and the headline results

Every part resumes: a part whose checkpoint is complete is skipped, a cut
one continues from its last save, so rerunning the same command after a
crash finishes the job.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import time
from pathlib import Path
from typing import Any

from cortex_sdk.config import Config, require
from cortex_sdk.training.config import FinetuneConfig, TrainConfig
from cortex_sdk.training.selection import SelectionConfig, select_checkpoint
from cortex_sdk.training.stages import finetune, fitting_overrides, pretrain_encoder, pretrain_pro


@dataclasses.dataclass
class RecipeConfig(Config):
    """Sizes of the recipe (docs/training.md says what each measured run used and cost on 2 CPU cores)."""

    task: str
    embodiment: str
    out: str
    preset: str = "tiny"
    observation: str = "state"
    """``state`` (the default): the heads read the robot state and the object poses, which RUN/estimator
    estimates from the wrist camera at deployment (the simulation's poses label the training data only);
    ``vision``: the heads read the encoder's image latents end to end (pick_place/single_ur: at most
    2 of 16, docs/training.md)."""
    episodes: int | None = None
    """Demonstrations to collect. None: the embodiment's ``recipe_episodes``, else :data:`RECIPE_EPISODES`
    (resolved on construction, so ``recipe.json`` records the count that ran)."""
    failure_rate: float = 0.1
    """Failures teach PRO and the world model; the reactive head clones the successful episodes only."""
    workers: int = 2
    action_noise: float = 0.0
    """m: DART noise injection during collection (:class:`~cortex_sdk.data.collect.CollectConfig`). Off by
    default since the protective stop: the stiff position-controlled arm shifted by 1 cm at a grasp presses
    the bin or the item past 150 N, and with 0.01 only 43 of 200 pick_place/single_ur demonstrations
    succeeded (139 of the 181 without an injected failure ended in protective stops; 0.01 upward-only
    along z still failed 5 of 12), against 20 of 20 expert trials without noise."""
    camera_size: int = 96
    time_limit_s: float | None = 20.0
    """Seconds per episode: caps failed episodes, which otherwise run to the task's limit (40 s for pick_place)."""
    encoder_steps: int = 1500
    pro_steps: int = 400
    finetune_steps: int = 10000
    """Head training on cached latents: 10 000 x 256 samples are about 60 epochs of 200 episodes."""
    batch_size: int = 32
    """Batch of encoder and PRO pretraining."""
    finetune_batch_size: int = 256
    """Batch of the finetune runs (head training on cached latents affords large ones)."""
    finetune_stage: str = "1"
    """Knowledge-insulation stages of the finetune runs: ``1`` keeps the pretrained encoder frozen and
    trains every head on its cached latents (fast: no image pass); ``both`` adds stage 2 end to end."""
    head_failures: str = "drop"
    """How the Cortex head's loss sees failed episodes (:attr:`FinetuneConfig.head_failures`, which
    records what it measured): ``drop`` (left out, as the reactive head) or ``indicator`` (with
    ``I_t = 0``, the paper's)."""
    goal_dropout: float = FinetuneConfig.goal_dropout
    """Fraction of the Cortex head's samples trained with the null rollout token
    (:attr:`FinetuneConfig.goal_dropout`, which records what it measured)."""
    lr: float = 3e-4
    reactive: bool = False
    """Also train the reactive baseline (same data, encoder, head and budget) for the ablation (``cortex train
    --reactive``). Off by default so that the recipe fits its 30 minutes on 2 cores: in ``runs/r17`` the head took
    361 of 2056 s."""
    estimator_steps: int = 6000
    """State mode only: steps of the object-state estimator trained on the same data (0 skips it). With it
    the state heads plan from the camera (pick_place/single_ur: 196 s of training; reactive 0.94, Cortex
    0.88 of 50 evaluation seeds, docs/results/pick_place.md)."""
    rollout_episodes: int = 120
    """State mode with the estimator: episodes of RUN/cortex's own rollouts, planned on the simulation's object
    poses, after which ``RUN/estimator`` trains on the demonstrations and the rollouts together (0:
    ``RUN/estimator`` sees the demonstrations only). Measured on pick_place/single_ur (docs/results/pick_place.md):
    120 rollouts took the Cortex head from 0.88 to 0.98 from the camera. With ``runs/r16``'s reactive head, 120
    rollouts on the simulation's poses gave the estimate near the item 0.26 cm closed loop and 17/20 validation
    trials, against 0.42 cm and 15/20 with 60 (and 0.45 cm, 14/20 with 60 through an estimator trained on the
    demonstrations first, a stage the recipe no longer runs)."""
    camera_rollout_episodes: int = 0
    """State mode with the estimator and ``rollout_episodes``: a second DAgger round of this many episodes of
    RUN/cortex planned from the camera through the first round's estimator (RUN/estimator_round1), after which
    RUN/estimator trains on the demonstrations and both rounds of rollouts (0: one round)."""
    select_trials: int = 0
    """Checkpoint selection: validation trials per candidate (0 skips it). Each head then keeps
    :attr:`select_snapshots` snapshots and the one that succeeds most in the simulation, EMA or raw
    weights, on seeds from :data:`~cortex_sdk.training.selection.VALIDATION_SEED_START` becomes
    ``RUN/<head>_best``."""
    select_snapshots: int = 4
    """Snapshots kept per head for selection, evenly spaced (the final weights are a candidate too)."""
    select_temperature: float = 0.0
    """Action temperature of the validation trials: as the evaluation that follows (the reports use 0)."""
    seed: int = 0
    progress: bool = True
    model: tuple[str, ...] | None = None
    """``ModelConfig`` overrides (``KEY=VALUE``) for the encoder, hence every part; ``state_dim`` and
    ``force_dim`` are widened to the dataset's by themselves. None: the recipe's, :func:`default_model`
    (a 256-wide, 3-layer action head unless the embodiment says otherwise); ``()``: the preset's own head."""

    def __post_init__(self) -> None:
        if self.episodes is None:
            self.episodes = default_episodes(self.embodiment)
        for name in ("episodes", "encoder_steps", "pro_steps", "finetune_steps", "batch_size", "finetune_batch_size",
                     "workers", "select_snapshots"):
            require(getattr(self, name) >= 1, f"recipe.{name} = {getattr(self, name)} must be >= 1")
        require(self.estimator_steps >= 0, f"recipe.estimator_steps = {self.estimator_steps} must be >= 0 (0: none)")
        require(self.rollout_episodes >= 0,
                f"recipe.rollout_episodes = {self.rollout_episodes} must be >= 0 (0: no rollouts)")
        require(self.seed + self.episodes <= ROLLOUT_SEED_START or self.rollout_episodes == 0,
                f"recipe.seed + episodes = {self.seed + self.episodes} reaches the rollout seeds "
                f"({ROLLOUT_SEED_START} on); lower recipe.seed or set rollout_episodes=0")
        require(self.camera_rollout_episodes >= 0,
                f"recipe.camera_rollout_episodes = {self.camera_rollout_episodes} must be >= 0 (0: one round)")
        require(self.camera_rollout_episodes == 0 or self.rollout_episodes > 0,
                "recipe.camera_rollout_episodes needs rollout_episodes > 0 (the first round's estimator plans them)")
        require(self.select_trials >= 0, f"recipe.select_trials = {self.select_trials} must be >= 0 (0: no selection)")
        require(self.select_temperature >= 0, f"recipe.select_temperature = {self.select_temperature} must be >= 0")
        require(self.observation in ("vision", "state"),
                f"recipe.observation = {self.observation!r} must be 'vision' or 'state'")
        self.finetune_stage = str(self.finetune_stage)
        # FinetuneConfig's own checks of stage and head_failures, before collection starts.
        FinetuneConfig(stage=self.finetune_stage, head_failures=self.head_failures, goal_dropout=self.goal_dropout)


RECIPE_EPISODES = 200
"""Demonstrations the recipe collects unless the embodiment names its own ``recipe_episodes`` (pick_place/single_ur:
0.95 from the camera with 200, docs/results/pick_place.md)."""


def default_episodes(embodiment: str) -> int:
    """The recipe's demonstration count on ``embodiment``: its ``recipe_episodes``, else :data:`RECIPE_EPISODES`."""
    from cortex_sdk import registry
    from cortex_sdk.errors import PluginValidationError

    own = type(registry.load_embodiment(embodiment)).recipe_episodes
    if own is None:
        return RECIPE_EPISODES
    if isinstance(own, bool) or not isinstance(own, int) or own < 1:
        raise PluginValidationError(f"embodiment {embodiment!r}: recipe_episodes {own!r} is not a positive whole "
                                    "number of demonstrations; fix the plugin's recipe_episodes (or leave it None)")
    return own


RECIPE_MODEL = ("policy_dim=256", "policy_layers=3")
"""The recipe's ``ModelConfig`` overrides on every embodiment: a 256-wide, 3-layer action head on the ``tiny``
preset (the heads of docs/results/pick_place.md); an embodiment's ``recipe_model`` follows (:func:`default_model`)."""


def default_model(embodiment: str) -> tuple[str, ...]:
    """The recipe's model overrides on ``embodiment``: :data:`RECIPE_MODEL`, then the embodiment's
    ``recipe_model`` (the last of a key wins)."""
    from cortex_sdk import registry
    from cortex_sdk.errors import ConfigError, PluginValidationError
    from cortex_sdk.models.config import ModelConfig

    own = tuple(type(registry.load_embodiment(embodiment)).recipe_model)
    try:
        ModelConfig().override(list(own))
    except ConfigError as exc:
        raise PluginValidationError(f"embodiment {embodiment!r}: recipe_model {own} is not a list of ModelConfig "
                                    f"overrides ({exc}); fix the plugin's recipe_model") from exc
    return (*RECIPE_MODEL, *own)


def recipe_model(config: RecipeConfig) -> list[str]:
    """The model overrides ``config`` trains with: its own ``model``, or :func:`default_model` when it has none."""
    return list(default_model(config.embodiment) if config.model is None else config.model)


def _train(config: RecipeConfig, steps: int, batch_size: int | None = None, keep: int = 0) -> TrainConfig:
    """The loop settings of a part; ``keep`` snapshots, evenly spaced before the end, for selection."""
    return TrainConfig(steps=steps, batch_size=batch_size or config.batch_size, lr=config.lr, seed=config.seed,
                       save_every=max(50, steps // 10), val_every=max(50, steps // 10), progress=config.progress,
                       warmup_steps=min(100, steps // 10), keep_every=-(-steps // (keep + 1)) if keep else 0)


ROLLOUT_SEED_START = 400_000
"""First reset seed of the recipe's policy rollouts: clear of the demonstrations' seeds (from ``seed``), of
validation (:data:`~cortex_sdk.training.selection.VALIDATION_SEED_START`) and of evaluation (100000 on)."""


def peak_rss_mb() -> float:
    """Peak resident memory so far (MB) of this process or of its largest finished child (the
    collection workers), whichever is larger: Linux reports ``ru_maxrss`` in kB."""
    peaks = (resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return round(max(peaks) / 1024, 1)


def _done(out: Path, steps: int) -> bool:
    record = out / "record.json"
    return record.is_file() and json.loads(record.read_text())["state"]["step"] >= steps


def check_reused_data(data: Path, config: RecipeConfig) -> None:
    """A ``RUN/data`` this recipe did not collect is trained on as it is, so refuse one it would not have
    written: another embodiment, or another episode count (a copy, or a stopped collection whose episodes stay
    beside a copy: session 22's runs/r27 trained on 206 episodes where 200 were meant)."""
    from cortex_sdk.data.reader import open_dataset
    from cortex_sdk.errors import DatasetError

    reader = open_dataset(data)
    robot = reader.info.get("robot_type")
    if robot and robot != config.embodiment:
        raise DatasetError(f"{data} was recorded on {robot!r}, not {config.embodiment!r}; remove it to collect again "
                           "or choose a new --out")
    if reader.num_episodes != config.episodes:
        raise DatasetError(f"{data} holds {reader.num_episodes} episodes but recipe.episodes is {config.episodes}; "
                           "this recipe did not write it as it stands. Remove it to collect again, or pass "
                           f"--set episodes={reader.num_episodes} to train on it as it is")


def run_recipe(config: RecipeConfig) -> dict[str, Any]:
    """Run (or finish) every part of the recipe; returns and writes ``RUN/recipe.json``."""
    from cortex_sdk.data.collect import CollectConfig, collect

    run = Path(config.out)
    run.mkdir(parents=True, exist_ok=True)
    summary_path = run / "recipe.json"
    summary: dict[str, Any] = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    summary["config"] = config.to_dict()
    overrides = recipe_model(config)
    summary["model"] = overrides  # the overrides in effect (defaults, the embodiment's, the run's)
    seconds: dict[str, float] = summary.setdefault("seconds", {})
    peak: dict[str, float] = summary.setdefault("peak_rss_mb", {})

    def part(name: str, fn, steps: int | None = None) -> Any:
        out = run / name
        if steps is not None and _done(out, steps):
            return json.loads((out / "record.json").read_text())["results"]
        start = time.perf_counter()
        result = fn(out, (out / "record.json").is_file())
        seconds[name] = round(seconds.get(name, 0.0) + time.perf_counter() - start, 1)
        peak[name] = peak_rss_mb()  # cumulative: the process's peak up to the end of this part
        summary_path.write_text(json.dumps(summary, indent=2, default=str) + "\n")
        return result

    data = run / "data"
    if (data / "meta" / "info.json").is_file():
        if "data" not in seconds:  # not this recipe's own collection
            check_reused_data(data, config)
    else:
        part("data", lambda out, _: collect(CollectConfig(
            task=config.task, embodiment=config.embodiment, episodes=config.episodes, out=str(out),
            failure_rate=config.failure_rate, workers=config.workers, seed=config.seed,
            time_limit_s=config.time_limit_s, camera_size=config.camera_size, action_noise=config.action_noise),
            progress=config.progress).to_dict())
    model = [*fitting_overrides(data, config.preset, config.observation), *overrides]  # explicit overrides win
    enc = part("encoder", lambda out, resume: pretrain_encoder(
        data, out, preset_name=config.preset, model_overrides=model, train=_train(config, config.encoder_steps),
        resume=resume), config.encoder_steps)
    pro = part("pro", lambda out, resume: pretrain_pro(
        data, run / "encoder", out, train=_train(config, config.pro_steps), resume=resume), config.pro_steps)
    keep = config.select_snapshots if config.select_trials else 0
    cortex = part("cortex", lambda out, resume: finetune(
        data, config.task, out, encoder=run / "encoder", pro=run / "pro", embodiment=config.embodiment,
        train=_train(config, config.finetune_steps, config.finetune_batch_size, keep),
        objective=FinetuneConfig(stage=config.finetune_stage, head_failures=config.head_failures,
                                 goal_dropout=config.goal_dropout), resume=resume),
        config.finetune_steps)
    summary["results"] = {"encoder": enc.get("final_val"), "pro_heldout": pro.get("pro_heldout"),
                          "cortex_val": cortex.get("final_val"),
                          "pro_heldout_after_finetune": cortex.get("pro_heldout_finetuned_encoder")}
    if config.reactive:
        reactive = part("reactive", lambda out, resume: finetune(
            data, config.task, out, encoder=run / "encoder", embodiment=config.embodiment,
            train=_train(config, config.finetune_steps, config.finetune_batch_size, keep),
            objective=FinetuneConfig(stage=config.finetune_stage, reactive=True),
            resume=resume), config.finetune_steps)
        summary["results"]["reactive_val"] = reactive.get("final_val")
    if config.observation == "state" and config.estimator_steps:
        from cortex_sdk.training.estimator import EstimatorTrainConfig, train_estimator

        estimator_train = EstimatorTrainConfig(steps=config.estimator_steps, seed=config.seed)

        def rollouts(name: str, episodes: int, first_seed: int, estimator: Path | None) -> Path:
            """RUN/cortex's own rollouts: on the simulation's poses, or from the camera through ``estimator``."""
            if not (run / name / "meta" / "info.json").is_file():
                part(name, lambda out, _: collect(CollectConfig(
                    task=config.task, embodiment=config.embodiment, episodes=episodes, out=str(out),
                    workers=config.workers, seed=first_seed, time_limit_s=config.time_limit_s,
                    camera_size=config.camera_size, policy=str(run / "cortex"),
                    estimator=None if estimator is None else str(estimator), privileged_state=estimator is None),
                    progress=config.progress).to_dict())
            return run / name

        sources = [data]
        if config.rollout_episodes:
            sources.append(rollouts("rollouts", config.rollout_episodes, ROLLOUT_SEED_START + config.seed, None))
        if config.camera_rollout_episodes:
            part("estimator_round1", lambda out, _: train_estimator(list(sources), out, train=estimator_train)["results"],
                 config.estimator_steps)
            sources.append(rollouts("rollouts_camera", config.camera_rollout_episodes,
                                    ROLLOUT_SEED_START + config.seed + config.rollout_episodes, run / "estimator_round1"))
        estimator = part("estimator", lambda out, _: train_estimator(sources, out, train=estimator_train)["results"],
                         config.estimator_steps)
        summary["results"]["estimator_val"] = estimator.get("validation")
        summary["results"]["estimator_camera_check"] = estimator.get("camera_check")
    if config.select_trials:
        selection = summary.setdefault("selection", {})
        for head in ("cortex", "reactive") if config.reactive else ("cortex",):
            if (run / f"{head}_best" / "record.json").is_file() and head in selection:
                continue  # done on an earlier run of the same command
            chosen = part(f"{head}_best", lambda out, _, head=head: select_checkpoint(SelectionConfig(
                task=config.task, embodiment=config.embodiment, checkpoint=str(run / head), out=str(out),
                trials=config.select_trials, workers=config.workers,
                action_temperature=config.select_temperature), progress=False))
            selection[head] = chosen
            summary_path.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    if (run / "estimator" / "record.json").is_file():
        from cortex_sdk.training.estimator import attach_estimator

        heads = [h for h in ("cortex", "reactive", "cortex_best", "reactive_best") if (run / h / "record.json").is_file()]
        for head in heads:  # each head then plans from the camera wherever it is copied
            attach_estimator(run / head, run / "estimator")
        summary["attached_estimator"] = heads
    summary["total_seconds"] = round(sum(seconds.values()), 1)
    summary_path.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return summary
