"""The flow-matching action head fits a conditional chunk at the tiny preset (issue #8/#10 regression).

Before, the network predicted the flow velocity ``x - eps``: it had to carry
the 240 noise values of ``x_t`` through a 64-wide trunk, could not, and its
samples ignored the conditioning (on three recorded pick_place episodes the
sampled chunks had the error of the marginal, normalised MSE 0.8 ~ the
variance, while a linear map of the same conditioning explained 89 %). The
head now predicts the clean chunk and integrates ``(x_hat - x_t) / (1 - t)``.
"""

from __future__ import annotations

import dataclasses

import torch

from cortex_sdk.contract import ACTION_DIM
from cortex_sdk.models.config import ModelConfig, preset
from cortex_sdk.models.policy import FlowPolicy


def _task(config: ModelConfig, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(n, config.latent_dim, generator=g)
    s = torch.randn(n, config.context_dim, generator=g)
    mix = torch.randn(config.latent_dim + config.context_dim, config.action_horizon * 10, generator=g)
    x = torch.zeros(n, config.action_horizon, ACTION_DIM)
    x[..., :10] = torch.tanh(torch.cat([z, s], 1) @ mix / 8.0).reshape(n, config.action_horizon, 10)
    x[..., :10] = (x[..., :10] - x[..., :10].mean(0)) / x[..., :10].std(0)
    return z, s, x


def _fit(parameterization: str, steps: int = 800) -> float:
    config = dataclasses.replace(preset("tiny", embodiments={"single_ur": 1}, reactive=True, policy_observation=False),
                                 action_parameterization=parameterization)
    torch.manual_seed(0)
    policy = FlowPolicy(config)
    z, s, x = _task(config, 512)
    emb = ["single_ur"] * 64
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        j = torch.randint(0, len(z), (64,), generator=g)
        loss = policy.loss(z[j], s[j], x[j], emb, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    with torch.no_grad():
        sample = policy.sample(z[:256], s[:256], ["single_ur"] * 256, generator=torch.Generator().manual_seed(2))
    assert torch.all(sample[..., 10:] == 0)  # absent arm slots stay exactly zero
    return float((sample - x[:256])[..., :10].square().mean() / x[:256, :, :10].var())


def test_the_tiny_action_head_follows_its_conditioning():
    data = _fit("data")
    velocity = _fit("velocity")
    assert data < 0.2, data
    assert data < 0.5 * velocity, (data, velocity)


def test_records_without_the_field_keep_the_velocity_head():
    record = preset("tiny").to_dict()
    record.pop("action_parameterization")
    assert ModelConfig.from_dict(record).action_parameterization == "velocity"
    assert ModelConfig.from_dict(preset("tiny").to_dict()).action_parameterization == "data"
    assert preset("tiny").action_parameterization == "data"


def test_a_discrete_gripper_command_snaps_to_the_levels_of_the_data():
    from cortex_sdk.training.data import ActionNormalizer

    norm = ActionNormalizer(torch.zeros(ACTION_DIM), torch.ones(ACTION_DIM), {9: [0.2353, 1.0]})
    chunk = torch.zeros(4, ACTION_DIM)
    chunk[:, 9] = torch.tensor([0.05, 0.6, 0.62, 1.1])
    chunk[:, 0] = 0.3
    out = norm.snap_gripper(chunk)
    assert out[:, 9].tolist() == [0.2353, 0.2353, 1.0, 1.0] or torch.allclose(out[:, 9], torch.tensor([0.2353, 0.2353, 1.0, 1.0]))
    assert torch.equal(out[:, :9], chunk[:, :9]) and torch.equal(out[:, 10:], chunk[:, 10:])
    again = ActionNormalizer.from_dict(norm.to_dict())
    assert again.gripper_levels == {9: [0.2353, 1.0]}
    assert ActionNormalizer.from_dict({"shift": [0.0] * ACTION_DIM, "scale": [1.0] * ACTION_DIM}).gripper_levels == {}
