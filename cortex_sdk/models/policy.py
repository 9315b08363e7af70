"""Flow-matching action head with per-embodiment adapters (the Action Mapping Module).

Conditioning (the paper's Eq. for ``c_t``)::

    c_t = [s_t; z_t; W_z z*; W_I I_t]          (reactive ablation: c_t = [s_t; z_t])

``z*`` is the selected rollout's latent at the end of the action chunk
(``ModelConfig.goal_step``; step 1 at the default stride of one latent per
chunk). Why one latent rather than the whole rollout: the chunk's job is to
realise the near future of the chosen branch; the rest of the rollout already
did its work in selection, and a single token keeps H_wm an inference-time
setting (any H_wm >= goal_step gives the policy the same kind of input).

Flow matching over the chunk ``x`` ``(H_act, C)``, ``C = ACTION_DIM``::

    tau ~ Beta(1.0, 1.5), tau <- 0.001 + 0.999 tau,  eps ~ N(0, I)
    x_tau = tau x + (1 - tau) eps,  u = x - eps
    L_FM = || m * (v(x_tau, tau, c_t, e) - u) ||^2 / |m|       (m: the embodiment's action mask)

With ``ModelConfig.action_parameterization = "data"`` (the default) the network
outputs an estimate ``x_hat`` of the clean chunk instead, trained with
``|| m * (x_hat - x) ||^2 / |m|``, and sampling integrates
:func:`cortex_sdk.models.flow.data_velocity` (why: the flow module's docstring).

Velocity network: a shared residual normed-MLP trunk over
``[W_x vec(x_tau) + W_t emb(tau) + W_c c_t]``, then the embodiment's adapter, a
small per-embodiment residual MLP over the concatenated ``[trunk features;
conditioning embedding]`` ending in a per-embodiment output layer. Absent
arms are masked: their velocity is zero and sampling starts them at zero, so
sampled chunks are exactly zero there. One model serves every embodiment in
``ModelConfig.embodiments``; a batch may mix them.

Knowledge insulation: ``insulated = True`` (stage 1) detaches ``s_t, z_t``
inside :meth:`FlowPolicy.loss`; ``z*`` is always detached (in training it is
an encoded real future, a target like the world model's).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM
from cortex_sdk.errors import ModelError
from cortex_sdk.models import flow
from cortex_sdk.models.config import ModelConfig
from cortex_sdk.models.layers import NormedLinear, PerEmbodimentLinear


class _Residual(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.layer = NormedLinear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layer(x)


class ActionAdapter(nn.Module):
    """Per-embodiment head: residual per-embodiment layers then a per-embodiment output map."""

    def __init__(self, num_embodiments: int, in_dim: int, out_dim: int, layers: int) -> None:
        super().__init__()
        self.hidden = nn.ModuleList(PerEmbodimentLinear(num_embodiments, in_dim, in_dim) for _ in range(layers))
        self.norms = nn.ModuleList(nn.LayerNorm(in_dim) for _ in range(layers))
        self.act = nn.Mish()
        self.out = PerEmbodimentLinear(num_embodiments, in_dim, out_dim)

    def forward(self, x: Tensor, ids: Tensor) -> Tensor:
        for layer, norm in zip(self.hidden, self.norms):
            x = x + self.act(norm(layer(x, ids)))
        return self.out(x, ids)


class PolicyVelocity(nn.Module):
    """``v_theta(x_tau, tau, c_t, e)``: ``(B, H_act, C) -> (B, H_act, C)`` (masked)."""

    def __init__(self, config: ModelConfig, cond_dim: int, num_embodiments: int) -> None:
        super().__init__()
        d = config.policy_dim
        self.chunk = config.action_horizon * ACTION_DIM
        self.time_dim = d
        self.in_proj = nn.Linear(self.chunk, d)
        self.time_proj = nn.Linear(d, d)
        self.cond_proj = NormedLinear(cond_dim, d)
        self.trunk = nn.Sequential(*(_Residual(d) for _ in range(config.policy_layers)))
        self.adapter = ActionAdapter(num_embodiments, 2 * d, self.chunk, config.adapter_layers)

    def forward(self, x: Tensor, tau: Tensor, cond: Tensor, ids: Tensor, mask: Tensor) -> Tensor:
        b = x.shape[0]
        c = self.cond_proj(cond)
        h = self.in_proj(x.reshape(b, -1)) + self.time_proj(flow.time_embedding(tau, self.time_dim).to(x.dtype)) + c
        h = self.trunk(h)
        v = self.adapter(torch.cat([h, c], -1), ids).reshape(x.shape)
        return v * mask


class FlowPolicy(nn.Module):
    """The action head ``pi_theta(a_{t:t+H_act-1} | z_t, s_t, z*, I_t)`` (see the module docstring)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.reactive = config.reactive
        self.flow_time = flow.FlowTime(config.action_flow_alpha, config.action_flow_beta, config.action_flow_t_min)
        self.embodiment_index = {name: i for i, name in enumerate(config.embodiment_names)}
        masks = torch.zeros(len(self.embodiment_index), ACTION_DIM)
        for name, i in self.embodiment_index.items():
            masks[i, : ARM_ACTION_DIM * config.embodiments[name]] = 1.0
        self.register_buffer("action_masks", masks, persistent=False)
        d = config.context_dim
        cond_dim = config.context_dim + config.latent_dim
        if config.direct_dim:  # W_r [r_t; o^obj], per embodiment: state layouts differ between robots
            self.observation_proj = PerEmbodimentLinear(len(self.embodiment_index), config.direct_dim, d)
            cond_dim += d
        if not self.reactive:
            self.goal_proj = nn.Linear(config.latent_dim, d, bias=False)  # W_z
            self.indicator_proj = nn.Linear(1, d, bias=False)  # W_I
            cond_dim += 2 * d
        self.velocity = PolicyVelocity(config, cond_dim, len(self.embodiment_index))
        self.insulated = True
        """Stage 1 of knowledge insulation: conditioning detached in :meth:`loss`."""

    def embodiment_ids(self, embodiment: str | Sequence[str], batch: int) -> Tensor:
        names = [embodiment] * batch if isinstance(embodiment, str) else list(embodiment)
        if len(names) != batch:
            raise ModelError(f"policy got {len(names)} embodiment names for a batch of {batch}")
        try:
            ids = [self.embodiment_index[n] for n in names]
        except KeyError as exc:
            raise ModelError(f"embodiment {exc.args[0]!r} has no action adapter (known: {sorted(self.embodiment_index)}); "
                             "add it to ModelConfig.embodiments") from None
        return torch.tensor(ids, dtype=torch.long, device=self.action_masks.device)

    def action_mask(self, embodiment: str | Sequence[str], batch: int) -> Tensor:
        """``(B, 1, C)`` float mask: 1 on the embodiment's arms."""
        return self.action_masks[self.embodiment_ids(embodiment, batch)][:, None, :]

    def conditioning(self, z_t: Tensor, s_t: Tensor, goal: Tensor | None = None,
                     indicator: Tensor | float | None = None, observation: Tensor | None = None,
                     embodiment: str | Sequence[str] | None = None) -> Tensor:
        """``c_t = [s_t; z_t; W_r r_t; W_z z*; W_I I_t]`` (or ``[s_t; z_t; W_r r_t]`` when reactive).

        ``W_r r_t`` is there when ``config.policy_observation``: ``observation`` is
        :meth:`~cortex_sdk.models.encoder.ObservationEncoder.direct_observation`, read by the
        embodiment's own linear map.
        """
        cfg = self.config
        b = z_t.shape[0]
        if z_t.shape != (b, cfg.latent_dim) or s_t.shape != (b, cfg.context_dim):
            raise ModelError(f"policy takes z_t (B, {cfg.latent_dim}) and s_t (B, {cfg.context_dim}); "
                             f"got {tuple(z_t.shape)} and {tuple(s_t.shape)}")
        parts = [s_t, z_t]
        if cfg.direct_dim:
            if observation is None or observation.shape != (b, cfg.direct_dim):
                raise ModelError(f"this policy reads the observation vector (B, {cfg.direct_dim}) beside z_t "
                                 f"(model.policy_observation); got "
                                 f"{None if observation is None else tuple(observation.shape)}: pass "
                                 "observation=model.encoder.direct_observation(obs)")
            parts.append(self.observation_proj(observation.to(z_t.dtype), self.embodiment_ids(embodiment, b)))
        if self.reactive:
            if goal is not None or indicator is not None:
                raise ModelError("a reactive policy is conditioned on s_t and z_t only; pass no rollout or indicator")
            return torch.cat(parts, -1)
        if goal is None or indicator is None:
            raise ModelError("a planning policy needs the rollout token z* (B, d_z) and the indicator I_t; "
                             "use a model with reactive=True for the reactive ablation")
        if goal.shape != (b, cfg.latent_dim):
            raise ModelError(f"rollout token z* must be ({b}, {cfg.latent_dim}), got {tuple(goal.shape)}")
        ind = torch.as_tensor(indicator, dtype=z_t.dtype, device=z_t.device)
        ind = ind.expand(b).reshape(b, 1) if ind.dim() == 0 else ind.reshape(b, 1)
        return torch.cat([*parts, self.goal_proj(goal), self.indicator_proj(ind)], -1)

    def loss(self, z_t: Tensor, s_t: Tensor, actions: Tensor, embodiment: str | Sequence[str], *,
             goal: Tensor | None = None, indicator: Tensor | float | None = None, noise: Tensor | None = None,
             flow_time: Tensor | None = None, generator: torch.Generator | None = None,
             observation: Tensor | None = None, weight: Tensor | None = None) -> Tensor:
        """``L_FM`` for ground-truth chunks ``actions`` ``(B, H_act, ACTION_DIM)`` (masked to the embodiment's arms).

        ``weight`` ``(B,)`` in [0, 1] weighs samples (0 leaves a sample out: e.g. frames of a failed
        demonstration that a behaviour-cloning head must not imitate).
        """
        b = z_t.shape[0]
        shape = (b, self.config.action_horizon, ACTION_DIM)
        if tuple(actions.shape) != shape:
            raise ModelError(f"action chunk has shape {tuple(actions.shape)}; expected {shape} (B, H_act, ACTION_DIM)")
        if self.insulated:
            z_t, s_t = z_t.detach(), s_t.detach()
        # z* is a target-space latent (the encoded real future here, a world-model sample at inference):
        # always detached, like the world model's targets.
        goal = goal.detach() if goal is not None else None
        cond = self.conditioning(z_t, s_t, goal, indicator, observation, embodiment)
        ids = self.embodiment_ids(embodiment, b)
        mask = self.action_masks[ids][:, None, :]
        loss_mask = mask if weight is None else mask * weight.to(mask).reshape(b, 1, 1)
        x = actions.to(z_t.dtype)
        if noise is None:
            gen_dev = generator.device if generator is not None else x.device
            noise = torch.randn(shape, generator=generator, device=gen_dev).to(x)
        if flow_time is None:
            flow_time = self.flow_time.sample(b, generator=generator, device=x.device)
        x_tau = flow.interpolate(x, noise, flow_time)
        out = self.velocity(x_tau, flow_time, cond, ids, mask)
        if self.config.action_parameterization == "data":
            return flow.velocity_loss(out, x * mask, loss_mask)  # ||x_hat - x||^2
        return flow.velocity_loss(out, flow.target_velocity(x, noise), loss_mask)

    def flow_velocity(self, x: Tensor, tau: Tensor, cond: Tensor, ids: Tensor, mask: Tensor) -> Tensor:
        """``v(x_tau, tau)`` for integration: the network's velocity, or ``(x_hat - x_tau) / max(1 - tau, gap)``."""
        out = self.velocity(x, tau, cond, ids, mask)
        if self.config.action_parameterization != "data":
            return out
        return flow.data_velocity(out, x, tau, self.config.action_min_gap) * mask

    def sample(self, z_t: Tensor, s_t: Tensor, embodiment: str | Sequence[str], *, goal: Tensor | None = None,
               indicator: Tensor | float | None = None, steps: int | None = None, noise: Tensor | None = None,
               generator: torch.Generator | None = None, observation: Tensor | None = None,
               guidance: float = 1.0) -> Tensor:
        """An action chunk ``(B, H_act, ACTION_DIM)`` by Euler integration from noise (absent arms exactly 0).

        ``noise`` may be all zeros: the deterministic sample from the mean of the noise distribution.
        ``guidance`` ``w`` integrates ``v = v(c_null) + w (v(c) - v(c_null))``, ``c_null`` the conditioning
        with the null rollout token ``z* = 0``: 1 is the plain conditional (one pass), 0 the head's
        reactive conditional. Only a head trained with ``goal_dropout`` knows ``c_null``."""
        b = z_t.shape[0]
        shape = (b, self.config.action_horizon, ACTION_DIM)
        cond = self.conditioning(z_t, s_t, goal, indicator, observation, embodiment)
        if guidance != 1.0:
            if not self.config.knows_null_goal:
                raise ModelError(f"goal guidance {guidance} needs a planning head trained with goal_dropout > 0 "
                                 "(it never saw the null rollout token); use guidance 1 or retrain with "
                                 "--objective goal_dropout=0.5")
            null = self.conditioning(z_t, s_t, torch.zeros_like(goal), indicator, observation, embodiment)
        ids = self.embodiment_ids(embodiment, b)
        mask = self.action_masks[ids][:, None, :].to(z_t.dtype)
        if noise is None:
            gen_dev = generator.device if generator is not None else z_t.device
            noise = torch.randn(shape, generator=generator, device=gen_dev).to(z_t)
        elif tuple(noise.shape) != shape:
            raise ModelError(f"action noise has shape {tuple(noise.shape)}; expected {shape}")
        steps = self.config.action_steps if steps is None else steps
        if guidance == 1.0:
            velocity = lambda x, tau: self.flow_velocity(x, tau, cond, ids, mask)  # noqa: E731
        else:
            def velocity(x: Tensor, tau: Tensor) -> Tensor:
                v_null = self.flow_velocity(x, tau, null, ids, mask)
                return v_null + guidance * (self.flow_velocity(x, tau, cond, ids, mask) - v_null)
        return flow.euler(velocity, noise.to(z_t.dtype) * mask, steps)

    def copy_adapter(self, source: str, target: str) -> None:
        """Initialise ``target``'s adapter from ``source``'s (onboarding a new robot from a trained one)."""
        src, dst = self.embodiment_ids([source, target], 2).tolist()
        modules = [*self.velocity.adapter.modules(), *([self.observation_proj] if self.config.direct_dim else [])]
        with torch.no_grad():
            for module in modules:
                if isinstance(module, PerEmbodimentLinear):
                    module.weight[dst] = module.weight[src]
                    module.bias[dst] = module.bias[src]
