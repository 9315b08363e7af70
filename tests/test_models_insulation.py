"""Knowledge insulation: stage 1 keeps world-model and action-head gradients out of encoder and context;
stage 2 lets them through; PRO stays frozen in both; world-model targets never receive gradient."""

from __future__ import annotations

import pytest
import torch

from cortex_sdk.errors import ConfigError
from models_helpers import observations, tiny_model


def _grads(module: torch.nn.Module) -> float:
    return sum(p.grad.abs().sum().item() for p in module.parameters() if p.grad is not None)


def _joint_loss(model, obs, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    z, l = model.encode(obs)
    s, _ = model.context(z, l)
    b, cfg = z.shape[0], model.config
    z_future = torch.randn(b, cfg.wm_horizon, cfg.latent_dim, generator=g, requires_grad=True)
    actions = torch.randn(b, cfg.action_horizon, 20, generator=g)
    l_wm = model.world_model.loss(z, s, z_future, generator=g)
    l_fm = model.policy.loss(z, s, actions, obs.embodiment, goal=z_future[:, cfg.goal_step - 1], indicator=1.0,
                             generator=g, observation=model.encoder.direct_observation(obs))
    return l_fm + 0.5 * l_wm, z_future


def test_stage_one_blocks_gradients_into_encoder_and_context() -> None:
    model = tiny_model().set_stage(1)
    loss, z_future = _joint_loss(model, observations(model))
    loss.backward()
    for part in (model.text, model.encoder, model.context):
        assert _grads(part) == 0.0
    assert _grads(model.world_model) > 0 and _grads(model.policy) > 0
    assert z_future.grad is None  # targets are always detached
    assert all(p.grad is None for p in model.pro.parameters())


def test_stage_two_trains_encoder_and_context_end_to_end() -> None:
    model = tiny_model().set_stage(2)
    loss, z_future = _joint_loss(model, observations(model))
    loss.backward()
    for part in (model.text, model.encoder, model.context, model.world_model, model.policy):
        assert _grads(part) > 0
    assert z_future.grad is None
    assert model.pro.frozen and all(p.grad is None for p in model.pro.parameters())


def test_stage_one_optimizer_step_leaves_encoder_and_pro_unchanged() -> None:
    model = tiny_model().set_stage(1)
    obs = observations(model)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    for step in range(2):
        loss, _ = _joint_loss(model, obs, seed=step)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert not any(k.startswith(("encoder.", "text.", "context.", "pro.")) for k in changed)
    assert any(k.startswith("world_model.") for k in changed) and any(k.startswith("policy.") for k in changed)


def test_stage_is_validated_and_the_reactive_model_has_no_planning_parts() -> None:
    model = tiny_model()
    with pytest.raises(ConfigError, match="stage"):
        model.set_stage(3)
    reactive = tiny_model(reactive=True)
    assert reactive.world_model is None and reactive.pro is None
    counts = reactive.parameter_counts()
    assert counts["world_model"] == counts["pro"] == 0
    assert counts["total"] == sum(p.numel() for p in reactive.parameters())


def test_each_embodiment_has_its_own_adapter_and_copy_adapter_seeds_one() -> None:
    model = tiny_model(seed=2)
    cfg, policy = model.config, model.policy
    g = torch.Generator().manual_seed(0)
    z, s = torch.randn(2, cfg.latent_dim, generator=g), torch.randn(2, cfg.context_dim, generator=g)
    goal, noise = torch.randn(2, cfg.latent_dim, generator=g), torch.randn(2, cfg.action_horizon, 20, generator=g)
    state = torch.randn(2, cfg.direct_dim, generator=g)
    with torch.no_grad():
        dual = policy.sample(z, s, "dual_ur", goal=goal, indicator=1.0, noise=noise, observation=state)
        humanoid = policy.sample(z, s, "humanoid", goal=goal, indicator=1.0, noise=noise, observation=state)
        assert not torch.allclose(dual, humanoid)
        policy.copy_adapter("dual_ur", "humanoid")
        assert torch.equal(policy.sample(z, s, "humanoid", goal=goal, indicator=1.0, noise=noise, observation=state),
                           dual)
