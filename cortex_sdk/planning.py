"""One plan-and-act decision as a single batched tensor program.

Per decision (B observations, k candidates each)::

    l_t        = text(instruction)                          1 text pass
    z_t        = f_enc(o_t, l_t)                            1 encoder pass
    s_t, sub   = f_hl(z_t, l_t)                             1 context pass
    Z          = WM.sample(z_t, s_t, k)   (B, k, H_wm, d_z) 1 batched integration (B*k sequences per step)
    S, parts   = PRO(z_t, Z)              (B, k)            1 vectorised scoring
    j*         = argmax_j S ; adv = S_j* - mean_j S ; I_t = 1[adv > eps(sub)]
                 (selection "random": j* drawn uniformly, the cortex_random_select ablation)
    chunk      = policy.sample(z_t, s_t, z* = Z[j*, goal_step], I = 1)   1 batched integration
                 (goal_guidance w != 1: v_null + w (v - v_null), a second conditioning with z* = 0)

At inference the policy is conditioned on ``I = 1`` (the paper: "at
inference, I_t is fixed to 1"); the computed indicator is still reported.
``eps(s_t)`` is the task's threshold of the subtask the context head
predicts (argmax over the task's subtasks). The reactive ablation (a model
built with ``reactive=True``) runs text, encoder, context and policy only.

Determinism: every random draw comes from the ``torch.Generator`` passed to
:meth:`Planner.decide` (world-model noise first, then action noise), so the
same seed gives the same decision; noise can also be passed explicitly.
No operation couples the k candidates, so a candidate computed in the batch
equals the same candidate computed alone with the same noise.

Device: CPU by default (``device = "auto"`` picks CUDA when present), and on
CUDA the networks run under bfloat16 autocast (``autocast = True``);
results are returned in float32.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import Tensor

from cortex_sdk.config import Config, require
from cortex_sdk.contract import COMPLETION_WEIGHT, PLANNING_BUDGET, RISK_WEIGHT, Subtask, Thresholds
from cortex_sdk.errors import ConfigError, ModelError
from cortex_sdk.models.encoder import ObservationBatch
from cortex_sdk.models.model import CortexModel
from cortex_sdk.models.pro import advantage, indicator

STAGES = ("encoder", "context", "world_model", "pro", "policy")


@dataclasses.dataclass
class PlannerConfig(Config):
    """Inference-time settings of the planner (none of them changes training)."""

    k: int = PLANNING_BUDGET
    """Candidate futures per decision (the paper evaluates with k = 2, sweeps 1..30)."""
    wm_horizon: int | None = None
    """World-model steps per candidate (None: the model's trained wm_horizon)."""
    wm_steps: int | None = None
    """Euler steps of world-model sampling (None: model.wm_steps)."""
    action_steps: int | None = None
    """Euler steps of action sampling (None: model.action_steps)."""
    action_horizon: int | None = None
    """Actions of the chunk to return (a prefix; None: the whole trained chunk)."""
    action_temperature: float = 1.0
    """Scale of the action head's starting noise: 1 samples the learned distribution, 0 integrates
    from the noise mean (a deterministic chunk, no decision-to-decision jitter)."""
    recovery_temperature: float | None = None
    """The action temperature once the run has had an intervention (None: ``action_temperature`` throughout;
    :meth:`temperature`). A re-homed robot facing a scene the stop left as it was gets the inputs it had
    before, so at temperature 0 it replays the chunks that stopped it; sampling after the first stop breaks
    the replay and leaves the run's first attempt deterministic. The deploy loop counts the interventions
    and sends the count in each packet (``interventions``)."""
    risk_weight: float = RISK_WEIGHT
    """lambda in S = dp - lambda * rho + beta * d."""
    completion_weight: float = COMPLETION_WEIGHT
    """beta in S = dp - lambda * rho + beta * d."""
    eps: tuple[float, ...] = (0.0,)
    """Advantage threshold per subtask index; one value applies to every subtask."""
    selection: str = "pro"
    """Which candidate the head acts on: ``pro`` the PRO-best (the paper's), ``random`` one drawn
    uniformly (the ``cortex_random_select`` ablation: the same model and candidates with PRO's
    choice taken away, so that comparing the two isolates what the choice is worth)."""
    goal_guidance: float = 1.0
    """``w`` in ``v = v_null + w (v_goal - v_null)`` when the head samples its chunk: 1 acts on the chosen
    future as trained (one pass), 0 ignores it (the head's own reactive conditional), between them trusts
    it partly, above 1 extrapolates. Other values than 1 need a head trained with ``goal_dropout``."""
    device: str = "auto"
    """"auto" (CUDA when available, else CPU), "cpu", "cuda" or "cuda:N"."""
    autocast: bool = True
    """bfloat16 autocast on CUDA (ignored on CPU)."""

    def __post_init__(self) -> None:
        self.eps = tuple(float(e) for e in self.eps)
        require(isinstance(self.k, int) and 1 <= self.k <= 256, f"planner.k = {self.k!r} must be an integer in 1..256")
        for field in ("wm_horizon", "wm_steps", "action_steps", "action_horizon"):
            value = getattr(self, field)
            require(value is None or (isinstance(value, int) and value >= 1),
                    f"planner.{field} = {value!r} must be None or an integer >= 1")
        require(0.0 <= self.action_temperature <= 1.0,
                f"planner.action_temperature = {self.action_temperature} must lie in [0, 1]")
        require(self.recovery_temperature is None or 0.0 <= self.recovery_temperature <= 1.0,
                f"planner.recovery_temperature = {self.recovery_temperature} must be None or lie in [0, 1]")
        require(self.risk_weight >= 0, f"planner.risk_weight (lambda) = {self.risk_weight} must be >= 0")
        require(self.completion_weight >= 0, f"planner.completion_weight (beta) = {self.completion_weight} must be >= 0")
        require(math.isfinite(self.goal_guidance) and 0.0 <= self.goal_guidance <= 4.0,
                f"planner.goal_guidance = {self.goal_guidance} must lie in [0, 4]")
        require(self.selection in ("pro", "random"),
                f"planner.selection = {self.selection!r} must be 'pro' (the PRO-best candidate) or 'random'")
        require(len(self.eps) >= 1 and all(e >= 0 for e in self.eps),
                f"planner.eps = {self.eps} must hold at least one threshold, each >= 0")
        require(self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
                f"planner.device = {self.device!r} must be 'auto', 'cpu' or 'cuda[:N]'")

    def temperature(self, interventions: int = 0) -> float:
        """The action temperature of a decision made after ``interventions`` interventions in its run."""
        if interventions > 0 and self.recovery_temperature is not None:
            return self.recovery_temperature
        return self.action_temperature

    @classmethod
    def from_thresholds(cls, thresholds: Thresholds, subtasks: Sequence[Subtask], **overrides: Any) -> "PlannerConfig":
        """Planner settings from a task plugin: lambda, beta, k, H_wm and eps in subtask order."""
        missing = [s.name for s in subtasks if s.name not in thresholds.eps]
        if missing:
            raise ConfigError(f"task thresholds give no eps for subtasks {missing}; add them to thresholds.eps")
        values = dict(k=thresholds.k, wm_horizon=thresholds.wm_horizon, risk_weight=thresholds.risk_weight,
                      completion_weight=thresholds.completion_weight,
                      eps=tuple(thresholds.eps[s.name] for s in subtasks))
        values.update(overrides)
        return cls(**values)


@dataclasses.dataclass
class Decision:
    """Everything one decision produced (leading axis: the B observations)."""

    chunk: Tensor
    """``(B, H_act, ACTION_DIM)`` canonical action chunk to execute."""
    latent: Tensor
    """``z_t`` ``(B, d_z)``."""
    context: Tensor
    """``s_t`` ``(B, d_s)``."""
    subtask: Tensor
    """``(B,)`` subtask index predicted by the context head (picks eps)."""
    candidates: Tensor | None
    """``(B, k, H_wm, d_z)`` imagined futures (None when reactive)."""
    scores: Tensor | None
    """``(B, k)`` composite scores S_j."""
    progress: Tensor | None
    """``(B, k)`` dp_j."""
    risk: Tensor | None
    """``(B, k)`` rho_j."""
    termination: Tensor | None
    """``(B, k)`` d_j."""
    chosen: Tensor | None
    """``(B,)`` index j* of the selected candidate."""
    advantage: Tensor | None
    """``(B,)`` S_j* - mean_j S_j."""
    indicator: Tensor | None
    """``(B,)`` 1[adv > eps(s_t)] as computed (the policy itself was conditioned on I = 1)."""
    timings_ms: dict[str, float]
    """Wall time per stage (encoder includes the text pass) and ``total``."""

    def to_dict(self) -> dict[str, Any]:
        """Plain lists and floats (for JSON telemetry)."""
        out: dict[str, Any] = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            out[field.name] = value.tolist() if isinstance(value, Tensor) else value
        return out


class Planner:
    """Runs :class:`Decision` steps of a :class:`CortexModel` (see the module docstring)."""

    def __init__(self, model: CortexModel, config: PlannerConfig | None = None) -> None:
        self.model = model
        self.config = config or PlannerConfig()
        cfg, mcfg = self.config, model.config
        if cfg.wm_horizon is not None and cfg.wm_horizon > mcfg.wm_horizon:
            raise ConfigError(f"planner.wm_horizon = {cfg.wm_horizon} exceeds the trained model.wm_horizon = "
                              f"{mcfg.wm_horizon}; lower it")
        self.wm_horizon = cfg.wm_horizon or mcfg.wm_horizon
        if not mcfg.reactive and self.wm_horizon < mcfg.goal_step:
            raise ConfigError(f"planner.wm_horizon = {self.wm_horizon} is shorter than the policy's rollout token step "
                              f"{mcfg.goal_step} (end of the action chunk); raise it")
        if cfg.action_horizon is not None and cfg.action_horizon > mcfg.action_horizon:
            raise ConfigError(f"planner.action_horizon = {cfg.action_horizon} exceeds the trained chunk "
                              f"{mcfg.action_horizon}; lower it")
        if cfg.goal_guidance != 1.0 and not mcfg.knows_null_goal:
            raise ConfigError(f"planner.goal_guidance = {cfg.goal_guidance} needs a Cortex head trained with "
                              "goal_dropout > 0 (finetune --objective goal_dropout=0.5); this checkpoint's "
                              f"model has goal_dropout = {mcfg.goal_dropout}{' and is reactive' if mcfg.reactive else ''}")
        if cfg.device == "auto":
            self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        else:
            if cfg.device.startswith("cuda") and not torch.cuda.is_available():
                raise ConfigError(f"planner.device = {cfg.device!r} but CUDA is not available; use 'auto' or 'cpu'")
            self.device = torch.device(cfg.device)
        self.model.to(self.device)

    @property
    def reactive(self) -> bool:
        return self.model.config.reactive

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.device.type == "cuda" and self.config.autocast:
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @contextlib.contextmanager
    def _timed(self, timings: dict[str, float], stage: str) -> Iterator[None]:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        start = time.perf_counter()
        yield
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        timings[stage] = (time.perf_counter() - start) * 1e3

    def _eps(self, subtask_logits: Tensor) -> tuple[Tensor, Tensor]:
        eps = torch.tensor(self.config.eps, dtype=torch.float32, device=subtask_logits.device)
        n = min(len(self.config.eps), subtask_logits.shape[1])
        subtask = subtask_logits[:, :n].argmax(-1) if len(self.config.eps) > 1 else subtask_logits.argmax(-1)
        return subtask, (eps[subtask] if len(self.config.eps) > 1 else eps[0].expand(subtask.shape[0]))

    @torch.inference_mode()
    def decide(self, obs: ObservationBatch, *, generator: torch.Generator | None = None,
               wm_noise: Tensor | None = None, action_noise: Tensor | None = None,
               interventions: int = 0) -> Decision:
        """One decision for a batch of observations (see the module docstring).

        ``interventions``: how many the run has had so far; it picks the action temperature
        (:meth:`PlannerConfig.temperature`)."""
        cfg, model = self.config, self.model
        obs = obs.to(self.device)
        timings: dict[str, float] = {}
        total_start = time.perf_counter()
        with self._autocast():
            with self._timed(timings, "encoder"):
                z_t, l_t = model.encode(obs)
            with self._timed(timings, "context"):
                s_t, subtask_logits = model.context(z_t, l_t)
            subtask, eps = self._eps(subtask_logits.float())
            b = z_t.shape[0]
            candidates = scores = parts = chosen = adv = ind = goal = None
            if not self.reactive:
                assert model.world_model is not None and model.pro is not None
                with self._timed(timings, "world_model"):
                    candidates = model.world_model.sample(z_t, s_t, cfg.k, cfg.wm_steps, horizon=self.wm_horizon,
                                                          noise=wm_noise, generator=generator)
                with self._timed(timings, "pro"):
                    scores, parts = model.pro.score(z_t, candidates, cfg.risk_weight, cfg.completion_weight)
                    chosen = None
                    if cfg.selection == "random":  # drawn after the world-model noise, before the action noise
                        gen_dev = generator.device if generator is not None else z_t.device
                        chosen = torch.randint(0, cfg.k, (b,), generator=generator, device=gen_dev).to(z_t.device)
                    chosen, adv = advantage(scores.float(), chosen)
                    ind = indicator(adv, eps)
                goal = candidates[torch.arange(b, device=z_t.device), chosen, model.config.goal_step - 1]
            else:
                timings["world_model"] = timings["pro"] = 0.0
            with self._timed(timings, "policy"):
                direct = model.encoder.direct_observation(obs) if model.config.direct_dim else None
                temperature = cfg.temperature(interventions)
                if action_noise is None and temperature != 1.0:
                    shape = (b, model.config.action_horizon, model.policy.action_masks.shape[1])
                    gen_dev = generator.device if generator is not None else z_t.device
                    action_noise = temperature * torch.randn(shape, generator=generator, device=gen_dev).to(z_t)
                chunk = model.policy.sample(z_t, s_t, obs.embodiment, goal=goal,
                                            indicator=None if self.reactive else 1.0,
                                            steps=cfg.action_steps, noise=action_noise, generator=generator,
                                            observation=direct,
                                            guidance=1.0 if self.reactive else cfg.goal_guidance)
        if cfg.action_horizon is not None:
            chunk = chunk[:, : cfg.action_horizon]
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        timings["total"] = (time.perf_counter() - total_start) * 1e3
        f32 = lambda t: None if t is None else t.float()  # noqa: E731
        return Decision(
            chunk=chunk.float(), latent=z_t.float(), context=s_t.float(), subtask=subtask,
            candidates=f32(candidates), scores=f32(scores),
            progress=None if parts is None else parts.progress.float(),
            risk=None if parts is None else parts.risk.float(),
            termination=None if parts is None else parts.termination.float(),
            chosen=chosen, advantage=f32(adv), indicator=f32(ind), timings_ms=timings,
        )


def decide(model: CortexModel, obs: ObservationBatch, config: PlannerConfig | None = None, *,
           generator: torch.Generator | None = None) -> Decision:
    """Convenience: one decision with a throw-away :class:`Planner`."""
    if not isinstance(model, CortexModel):
        raise ModelError(f"decide() needs a CortexModel, got {type(model).__name__}")
    return Planner(model, config).decide(obs, generator=generator)
