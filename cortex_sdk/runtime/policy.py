r"""Observation packets in, relative canonical chunks out: the policy side of the deploy loop.

A *packet* is what the robot computer sends the planner once per decision,
as plain NumPy (locally) or JSON (over ``cortex serve``)::

    embodiment   str                      the embodiment plugin's name
    instruction  str                      the task prompt l_t
    state        (S,) float               Observation.state_vector() (raw, unnormalised)
    force        (6 n_arms,) float | None wrist force/torque (raw)
    images       {camera: (H, W, 3) uint8} one frame per camera
    environment_state  (9 n_objects,) float | None   privileged object poses (simulation only;
                                          read by a ``state``-mode checkpoint, ignored otherwise)

A ``state``-mode checkpoint deploys from images when it has an object-state estimator
(``estimator=``, or the one attached to the checkpoint: :func:`resolve_estimator`,
:mod:`cortex_sdk.models.estimator`): the estimate from the estimator's camera and the
robot state replaces the packet's ``environment_state`` (which may then be absent, as on a robot) before
anything is normalised; the estimate is kept in :attr:`LocalPolicy.last_estimate` and returned as
:attr:`PlanResult.estimate` (the decision log's ``estimate``).

:meth:`LocalPolicy.plan` normalises state and force with the checkpoint's
dataset statistics (``x_n = (x - shift) / scale``, exactly as training read
them), resizes images to the model's side by area averaging (the training
loader's :func:`~cortex_sdk.training.data.observation_batch`), runs one
:meth:`~cortex_sdk.planning.Planner.decide` and un-normalises the sampled
chunk, ``a = a_n * scale_a + shift_a`` (a gripper that the demonstrations only
opened and closed, at a few levels, gets the nearest of those levels:
:meth:`~cortex_sdk.training.data.ActionNormalizer.snap_gripper`): a chunk of RELATIVE canonical actions
``(H_act, ACTION_DIM)`` anchored at the end-effector poses of the packet's
observation (:mod:`cortex_sdk.control.actions`).

A freshly initialised model (tests, benchmarks) has no dataset statistics:
state and force pass through unchanged and :func:`untrained_action_normalizer`
maps its N(0, 1) samples to small motions (about 2 cm and 1 degree per
action), so the loop, not a policy, is what such a run exercises.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM, MAX_ARMS, Task
from cortex_sdk.control.actions import IDENTITY_ROT6D
from cortex_sdk.data.format import ENV_STATE_KEY, FORCE_KEY, STATE_KEY
from cortex_sdk.errors import ConfigError, ModelError
from cortex_sdk.models.config import ModelConfig
from cortex_sdk.models.estimator import POSE_WIDTH, ObjectStateEstimator
from cortex_sdk.models.model import CortexModel
from cortex_sdk.planning import Planner, PlannerConfig
from cortex_sdk.training.data import ActionNormalizer, observation_batch


@dataclasses.dataclass
class PlanResult:
    """One decision as the deploy loop sees it."""

    chunk: np.ndarray
    """(H_act, ACTION_DIM) relative canonical actions, anchored at the packet's observation."""
    chosen: int | None
    scores: list[float] | None
    candidates: list[dict[str, float]] | None
    """Per candidate: score S_j and its parts dp_j, rho_j, d_j (None when reactive)."""
    advantage: float | None
    indicator: float | None
    subtask: int
    timings_ms: dict[str, float]
    """Planner stages plus ``inference`` (packet -> chunk, the server-side time over ``cortex serve``)."""
    estimate: list[float] | None = None
    """The object poses the policy planned from, when an object-state estimator gave them (None: the
    packet's own ``environment_state``, or none read)."""

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["chunk"] = self.chunk.tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PlanResult":
        fields = {f.name for f in dataclasses.fields(cls)}
        required = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING}
        missing = sorted(required - set(data))
        if missing:
            raise ModelError(f"plan reply lacks {missing}; the server speaks another protocol version")
        values = {k: data[k] for k in fields if k in data}
        values["chunk"] = np.asarray(data["chunk"], dtype=np.float64)
        return cls(**values)


def check_estimator(config: ModelConfig, inputs: dict[str, tuple[np.ndarray, np.ndarray]],
                    estimator: ObjectStateEstimator) -> None:
    """Raise unless ``estimator`` can feed a model of ``config`` whose input statistics are ``inputs``: the
    model reads object state, and the estimate is as wide as the ``environment_state`` it was trained on."""
    width = POSE_WIDTH * estimator.config.objects
    if not config.object_state_dim:
        raise ModelError("an object-state estimator was given, but this checkpoint reads no object state "
                         "(a vision checkpoint); drop --estimator, or pair it with a `--obs state` checkpoint")
    trained = inputs.get(ENV_STATE_KEY)
    if trained is not None and trained[0].shape[-1] != width:
        raise ModelError(f"the estimator predicts {width} environment-state values but the checkpoint was "
                         f"trained on {trained[0].shape[-1]}; train the estimator on the same task's data")


def check_policy_checkpoint(path: str | Path, embodiment: str | None = None, weights: str = "ema",
                            estimator: str | Path | None = None) -> tuple[Any, Any]:
    """Load the finetune checkpoint at ``path`` once (digests, finite weights, the record's settings) and raise
    :class:`~cortex_sdk.errors.ConfigError` unless it acts for ``embodiment`` (any, when None) and, with ``estimator``, can
    plan from that estimator's poses; returns ``(model, checkpoint)``. Callers run it before they write
    anything, so a bad checkpoint fails once, up front, not in every worker."""
    from cortex_sdk.training.estimator import load_estimator
    from cortex_sdk.training.loading import load_action_normalizer, load_input_normalization, load_model

    model, ckpt = load_model(path, weights)
    load_action_normalizer(ckpt)
    info = ckpt.info
    if info.kind != "finetune":
        raise ConfigError(f"{path} is a {info.kind!r} checkpoint; a policy is a finetune checkpoint "
                          "(RUN/cortex or RUN/reactive of `cortex train`)")
    if embodiment is not None and info.embodiments and embodiment not in info.embodiments:
        raise ConfigError(f"{path} was trained on {', '.join(info.embodiments)}, not {embodiment!r}; "
                          "run it on the embodiment it was trained for")
    if estimator is not None:
        check_estimator(model.config, load_input_normalization(ckpt, (ENV_STATE_KEY,)), load_estimator(estimator))
    return model, ckpt


def resolve_estimator(checkpoint: str | Path, estimator: str | Path | None = None,
                      privileged_state: bool = False) -> Path | None:
    """The object-state estimator a policy checkpoint plans with: ``estimator`` when given, else the one attached
    to the checkpoint (``RUN/cortex/estimator``, :func:`~cortex_sdk.training.estimator.attach_estimator`).
    None means the simulation's object poses: asked for with ``privileged_state``, or no estimator is attached
    (a vision checkpoint, or a state one trained without)."""
    from cortex_sdk.training.estimator import attached_estimator

    if estimator is not None and privileged_state:
        raise ConfigError("--estimator and --privileged-state contradict each other: the first plans from the "
                          "camera's estimate, the second from the simulation's poses; drop one")
    if estimator is not None:
        return Path(estimator)
    return None if privileged_state else attached_estimator(checkpoint)


def untrained_action_normalizer() -> ActionNormalizer:
    """Shift/scale for a model without training data: N(0, 1) samples -> small relative motions."""
    shift = torch.zeros(ACTION_DIM)
    scale = torch.ones(ACTION_DIM)
    for a in range(MAX_ARMS):
        s = a * ARM_ACTION_DIM
        scale[s:s + 3] = 0.02
        shift[s + 3:s + 9] = torch.tensor(IDENTITY_ROT6D)
        scale[s + 3:s + 9] = 0.02
        shift[s + 9], scale[s + 9] = 0.5, 0.5
    return ActionNormalizer(shift, scale)


class LocalPolicy:
    """A :class:`~cortex_sdk.planning.Planner` behind the packet interface (see the module docstring).

    Args:
        model: the Cortex model (trained, or freshly initialised).
        planner: planner settings (k, ODE steps, lambda, beta, eps).
        actions: the checkpoint's action normaliser (or :func:`untrained_action_normalizer`).
        inputs: feature key -> ``(shift, scale)`` of ``observation.state`` / ``observation.force``;
            missing keys pass through unnormalised.
        seed: seed of the planner's generator (decisions are reproducible given the packets).
        description: what to report in health checks (checkpoint path, preset).
    """

    def __init__(self, model: CortexModel, planner: PlannerConfig | None = None,
                 actions: ActionNormalizer | None = None,
                 inputs: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                 seed: int = 0, description: dict[str, Any] | None = None,
                 estimator: ObjectStateEstimator | None = None) -> None:
        self.model = model.eval()
        self.planner = Planner(model, planner)
        self.actions = actions or untrained_action_normalizer()
        self.inputs = {k: (np.asarray(s, np.float32), np.asarray(c, np.float32)) for k, (s, c) in (inputs or {}).items()}
        self.generator = torch.Generator(device=self.planner.device).manual_seed(int(seed))
        self.description = {"preset": model.config.preset, "k": self.planner.config.k,
                            "cameras": list(model.config.cameras), "embodiments": sorted(model.config.embodiments),
                            **(description or {})}
        self.estimator = None if estimator is None else estimator.eval()
        if estimator is not None:
            check_estimator(model.config, self.inputs, estimator)
            self.description["estimator_camera"] = estimator.config.camera
        self.last_estimate: np.ndarray | None = None
        """The estimator's last ``environment_state`` (None without an estimator)."""
        self.on_decision: Any = None
        """Called as ``on_decision(decision)`` with each :class:`~cortex_sdk.planning.Decision` on the planner
        thread, before :meth:`plan` returns (the imagined-futures view keeps its candidates); None: nothing."""

    @property
    def plans_from_privileged_state(self) -> bool:
        """Whether the model reads object poses and no estimator supplies them: it then plans from the
        packets' ``environment_state``, which only a simulation sends."""
        return bool(self.model.config.object_state_dim) and self.estimator is None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_checkpoint(cls, path: str | Path, task: Task | None = None, seed: int = 0, weights: str = "ema",
                        estimator: str | Path | None = None, privileged_state: bool = False,
                        **planner_overrides: Any) -> "LocalPolicy":
        """A finetune checkpoint's model, its normalisers, and planner settings from ``task``.

        ``estimator``: an estimator checkpoint (``cortex pretrain-estimator``) whose estimate replaces the
        packets' privileged ``environment_state`` (a ``state``-mode checkpoint deployed from images); by
        default the one attached to the checkpoint, if any, unless ``privileged_state``
        (:func:`resolve_estimator`).

        ``weights`` picks the EMA weights (``"ema"``, the default) or the raw ones (``"model"``); a
        checkpoint without the chosen file is refused, never silently swapped
        (:func:`~cortex_sdk.training.loading.check_weights`). The choice is in :attr:`description`.
        """
        from cortex_sdk.training import load_action_normalizer, load_model
        from cortex_sdk.training.loading import load_input_normalization

        model, ckpt = load_model(path, weights)
        actions = load_action_normalizer(ckpt)
        inputs = load_input_normalization(ckpt, (STATE_KEY, FORCE_KEY, ENV_STATE_KEY))
        overrides = {k: v for k, v in planner_overrides.items() if v is not None}
        config = (PlannerConfig.from_thresholds(task.thresholds, task.subtasks, **overrides) if task is not None
                  else PlannerConfig(**overrides))
        net = None
        estimator = resolve_estimator(path, estimator, privileged_state)
        if estimator is not None:
            from cortex_sdk.training.estimator import load_estimator

            net = load_estimator(estimator)
        return cls(model, config, actions, inputs, seed,
                   {"checkpoint": str(path), "task": ckpt.record.get("task"), "weights": weights, "step": ckpt.step,
                    "cameras_trained": ckpt.record.get("dataset", {}).get("cameras"),
                    "estimator": None if estimator is None else str(estimator)}, estimator=net)

    def estimate(self, packet: dict[str, Any]) -> np.ndarray:
        """The estimator's ``environment_state`` for one packet (raw, world frame)."""
        assert self.estimator is not None
        camera = self.estimator.config.camera
        image = packet["images"].get(camera)
        if image is None:
            raise ModelError(f"the object-state estimator reads camera {camera!r}, which the packet lacks "
                             f"(it has {sorted(packet['images'])}); send that camera's frames")
        # A copy: a served packet's frame is a read-only view of the request buffer, which torch warns about.
        images = torch.from_numpy(np.array(image, dtype=np.uint8)).permute(2, 0, 1)[None]
        state = torch.from_numpy(np.asarray(packet["state"], dtype=np.float32).reshape(1, -1))
        with torch.no_grad():
            return self.estimator(images, state)[0].numpy()

    @classmethod
    def untrained(cls, preset_name: str, cameras: tuple[str, ...], embodiment: str, n_arms: int, state_width: int,
                  task: Task | None = None, seed: int = 0, **planner_overrides: Any) -> "LocalPolicy":
        """A freshly initialised ``preset_name`` model sized for one embodiment (tests and benchmarks)."""
        from cortex_sdk.models.config import preset

        base = preset(preset_name)
        config = preset(preset_name, cameras=tuple(base.cameras) + tuple(c for c in cameras if c not in base.cameras),
                        state_dim=max(base.state_dim, state_width),
                        embodiments={**base.embodiments, embodiment: n_arms})
        torch.manual_seed(seed)
        model = CortexModel(config)
        overrides = {k: v for k, v in planner_overrides.items() if v is not None}
        planner = (PlannerConfig.from_thresholds(task.thresholds, task.subtasks, **overrides) if task is not None
                   else PlannerConfig(**overrides))
        return cls(model, planner, None, None, seed, {"checkpoint": None, "untrained": True})

    # ------------------------------------------------------------------ one decision
    @property
    def dtype(self) -> np.dtype:
        """The NumPy dtype the model reads its inputs in."""
        return torch.empty((), dtype=next(self.model.parameters()).dtype).numpy().dtype

    def _normalise(self, key: str, x: np.ndarray) -> torch.Tensor:
        x = np.asarray(x, dtype=np.float32).reshape(1, -1)
        if key in self.inputs:
            shift, scale = self.inputs[key]
            if shift.shape[-1] != x.shape[1]:
                raise ModelError(f"packet {key} has {x.shape[1]} values but the checkpoint was trained on "
                                 f"{shift.shape[-1]}; deploy on the embodiment it was trained for")
            with np.errstate(over="ignore", invalid="ignore"):
                x = (x - shift) / scale
            if not np.all(np.isfinite(x)):
                raise ModelError(f"packet {key} is not finite once normalised with the checkpoint's statistics "
                                 "(values far outside the training data); send the robot's real readings")
        return torch.from_numpy(x)

    def batch(self, packet: dict[str, Any]):
        """The :class:`~cortex_sdk.models.encoder.ObservationBatch` of one packet (validated)."""
        check_packet(packet, self.dtype)
        if self.estimator is not None:
            self.last_estimate = self.estimate(packet)
            packet = {**packet, "environment_state": self.last_estimate}
        fields: dict[str, Any] = {STATE_KEY: self._normalise(STATE_KEY, packet["state"]),
                                  "embodiment": [packet["embodiment"]], "task": [packet["instruction"]]}
        if packet.get("force") is not None:
            fields[FORCE_KEY] = self._normalise(FORCE_KEY, packet["force"])
        if self.model.config.object_state_dim:
            if packet.get("environment_state") is None:
                raise ModelError("this checkpoint reads the object state (observation_mode "
                                 f"{self.model.config.observation_mode!r}), but the packet has no environment_state; "
                                 "deploy it in the simulation, or train a vision checkpoint for this robot")
            fields[ENV_STATE_KEY] = self._normalise(ENV_STATE_KEY, packet["environment_state"])
        if self.model.config.observation_mode == "state":
            packet = {**packet, "images": {}}
        known = set(self.model.config.cameras)
        for name, image in packet["images"].items():
            if name in known:
                fields["observation.images." + name] = torch.from_numpy(np.array(image, dtype=np.uint8)).permute(2, 0, 1)[None]
        if packet["images"] and not any(k.startswith("observation.images.") for k in fields):
            raise ModelError(f"none of the packet's cameras {sorted(packet['images'])} is known to the model "
                             f"(it knows {sorted(known)}); deploy on the embodiment it was trained for")
        return observation_batch(fields, self.model.config)

    def plan(self, packet: dict[str, Any]) -> PlanResult:
        """Packet -> :class:`PlanResult` (module docstring)."""
        start = time.perf_counter()
        decision = self.planner.decide(self.batch(packet), generator=self.generator,
                                       interventions=int(packet.get("interventions") or 0))
        if self.on_decision is not None:
            self.on_decision(decision)
        chunk = self.actions.snap_gripper(self.actions.unnormalize(decision.chunk[0])).double().cpu().numpy()
        timings = dict(decision.timings_ms)
        timings["inference"] = (time.perf_counter() - start) * 1e3
        candidates = scores = chosen = adv = ind = None
        if decision.scores is not None:
            scores = decision.scores[0].tolist()
            candidates = [{"score": s, "progress": p, "risk": r, "termination": d} for s, p, r, d in zip(
                scores, decision.progress[0].tolist(), decision.risk[0].tolist(), decision.termination[0].tolist())]
            chosen, adv, ind = int(decision.chosen[0]), float(decision.advantage[0]), float(decision.indicator[0])
        estimate = None if self.estimator is None else [float(x) for x in self.last_estimate]
        return PlanResult(chunk=chunk, chosen=chosen, scores=scores, candidates=candidates, advantage=adv,
                          indicator=ind, subtask=int(decision.subtask[0]), timings_ms=timings, estimate=estimate)

    def health(self) -> dict[str, Any]:
        return {"ok": True, "device": str(self.planner.device), **self.description}

    def close(self) -> None:
        pass


def _finite_in(arr: np.ndarray, dtype: Any) -> np.ndarray:
    """Which values of ``arr`` stay finite once cast to ``dtype`` (1e308 is finite in float64, inf in float32)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.isfinite(arr.astype(dtype))


def check_packet(packet: Any, dtype: Any = np.float32) -> None:
    """Raise :class:`~cortex_sdk.errors.ModelError` naming what is wrong with an observation packet.

    Numbers are checked finite after the cast to ``dtype``, the dtype the model
    reads them in (float32): checking in float64 and casting afterwards let
    ``1e308`` through as infinity, and the model's reply came back NaN.
    """
    if not isinstance(packet, dict):
        raise ModelError(f"an observation packet must be an object, got {type(packet).__name__}")
    for key, kind in (("embodiment", str), ("instruction", str), ("images", dict)):
        if not isinstance(packet.get(key), kind):
            raise ModelError(f"observation packet field {key!r} must be a {kind.__name__}, "
                             f"got {type(packet.get(key)).__name__}")
    for key in ("state", "force", "environment_state"):
        value = packet.get(key)
        if value is None and key != "state":
            continue
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ModelError(f"observation packet field {key!r} must be a list of numbers") from None
        if arr.ndim != 1 or arr.size == 0:
            raise ModelError(f"observation packet field {key!r} must be a non-empty flat list of finite numbers, "
                             f"got shape {arr.shape}")
        finite = _finite_in(arr, dtype)
        if not np.all(finite):
            bad = np.flatnonzero(~finite)
            raise ModelError(
                f"observation packet field {key!r} holds {bad.size} value(s) that are not finite in "
                f"{np.dtype(dtype).name} (first at index {int(bad[0])}: {float(arr[bad[0]]):.3g}; "
                f"|x| must stay below {float(np.finfo(dtype).max):.3g}); send finite numbers"
            )
    count = packet.get("interventions")
    if count is not None and (isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0):
        raise ModelError(f"observation packet field 'interventions' must be a count >= 0 (the run's interventions so "
                         f"far) or absent, got {count!r}")
    for name, image in packet["images"].items():
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ModelError(f"camera {name!r}: expected an (H, W, 3) uint8 image, got "
                             f"{getattr(image, 'shape', type(image).__name__)} {getattr(image, 'dtype', '')}")
        if min(image.shape[:2]) < 16:
            raise ModelError(f"camera {name!r}: image {image.shape[:2]} is smaller than 16 px; render larger")


def policy_controller(policy: Any, embodiment: str, cameras: tuple[str, ...] | None = None) -> Any:
    """A controller ``obs -> chunk`` of ``policy`` (anything with ``plan(packet)``), for code that drives the
    simulation chunk by chunk (``cortex collect --policy``, :func:`~cortex_sdk.sim.trial.run_trial`).

    Each call plans from the observation's packet and returns the chunk; unlike the deploy loop it has no
    planning latency and no crossfade (the caller executes the chunk's first rows, then asks again).
    """

    def controller(obs: Any) -> np.ndarray:
        return policy.plan(observation_packet(obs, embodiment, cameras)).chunk

    return controller


def observation_packet(obs: Any, embodiment: str, cameras: tuple[str, ...] | None = None,
                       interventions: int = 0) -> dict[str, Any]:
    """The packet of a simulated (or real) :class:`~cortex_sdk.sim.env.Observation`; ``interventions``: the
    run's interventions so far (:attr:`~cortex_sdk.planning.PlannerConfig.recovery_temperature`)."""
    images = {k: v for k, v in obs.images.items() if cameras is None or k in cameras}
    env = obs.environment_vector() if hasattr(obs, "environment_vector") else None
    return {"embodiment": embodiment, "instruction": obs.instruction, "state": obs.state_vector(),
            "force": np.asarray(obs.force_torque, dtype=np.float32).reshape(-1), "images": images,
            "environment_state": None if env is None or not env.size else env, "interventions": int(interventions)}

