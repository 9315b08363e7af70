"""Flow matching: flow-time statistics, the interpolation/Euler maths, and learning a 2-D mixture
through both the world-model and the action-head code paths."""

from __future__ import annotations

import pytest
import torch

from cortex_sdk.errors import ConfigError, ModelError
from cortex_sdk.models import FlowPolicy, FlowTime, WorldModel, euler, interpolate, preset, target_velocity
from cortex_sdk.models.flow import data_velocity, velocity_loss


@pytest.fixture(autouse=True)
def one_thread():
    """Small networks on a shared 2-core machine: one thread avoids spin-wait thrashing."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


CENTERS = torch.tensor([[-2.0, 0.0], [2.0, 1.0]])
RIGHT_WEIGHT = 0.3
SPREAD = 0.3


def mixture(n: int, g: torch.Generator) -> torch.Tensor:
    """70 % around (-2, 0), 30 % around (2, 1), isotropic std 0.3."""
    idx = (torch.rand(n, generator=g) < RIGHT_WEIGHT).long()
    return CENTERS[idx] + SPREAD * torch.randn(n, 2, generator=g)


def assert_mixture_moments(x: torch.Tensor) -> None:
    right = x[:, 0] > 0
    expected_mean = (1 - RIGHT_WEIGHT) * CENTERS[0] + RIGHT_WEIGHT * CENTERS[1]
    assert torch.allclose(x.mean(0), expected_mean, atol=0.2), x.mean(0)
    assert abs(right.float().mean().item() - RIGHT_WEIGHT) < 0.06
    assert torch.allclose(x[right].mean(0), CENTERS[1], atol=0.2)
    assert torch.allclose(x[~right].mean(0), CENTERS[0], atol=0.2)
    for part in (x[right], x[~right]):
        assert (part.std(0) < 2.0 * SPREAD).all() and (part.std(0) > 0.4 * SPREAD).all(), part.std(0)


@pytest.mark.parametrize("alpha,beta,t_min", [(1.0, 1.5, 0.001), (1.0, 3.0, 0.0), (2.0, 5.0, 0.0)])
def test_flow_time_matches_beta_moments(alpha: float, beta: float, t_min: float) -> None:
    ft = FlowTime(alpha, beta, t_min)
    t = ft.sample(200_000, generator=torch.Generator().manual_seed(0))
    assert t.min() >= t_min and t.max() <= 1.0
    assert abs(t.mean().item() - ft.mean) < 0.004
    assert abs(t.var().item() - ft.variance) < 0.002
    # CDF of Beta(1, b) is 1 - (1 - x)^b: check one quantile where it is closed-form.
    if alpha == 1.0:
        x = 0.3
        cdf = 1 - (1 - (x - t_min) / (1 - t_min)) ** beta
        assert abs((t <= x).float().mean().item() - cdf) < 0.005


def test_flow_time_is_reproducible_and_validated() -> None:
    ft = FlowTime(1.0, 1.5, 0.001)
    a = ft.sample(10, generator=torch.Generator().manual_seed(3))
    b = ft.sample(10, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    with pytest.raises(ConfigError, match="alpha and beta"):
        FlowTime(0.0, 1.0)
    with pytest.raises(ConfigError, match="t_min"):
        FlowTime(1.0, 1.0, 1.0)


def test_interpolation_endpoints_and_velocity() -> None:
    g = torch.Generator().manual_seed(0)
    x, eps = torch.randn(4, 3, generator=g), torch.randn(4, 3, generator=g)
    assert torch.equal(interpolate(x, eps, torch.zeros(4)), eps)  # t = 0 is noise
    assert torch.equal(interpolate(x, eps, torch.ones(4)), x)  # t = 1 is data
    t = torch.tensor([0.25, 0.5, 0.75, 0.1])
    xt = interpolate(x, eps, t)
    assert torch.allclose(xt, t[:, None] * x + (1 - t[:, None]) * eps)
    # The straight path's derivative d x_t / dt is the target velocity.
    h = 1e-3
    fd = (interpolate(x, eps, t + h) - interpolate(x, eps, t)) / h
    assert torch.allclose(fd, target_velocity(x, eps), atol=1e-3)
    with pytest.raises(ModelError, match="same shape"):
        interpolate(x, eps[:, :2], t)


def test_euler_is_exact_on_the_straight_path_and_counts_calls() -> None:
    g = torch.Generator().manual_seed(1)
    x, eps = torch.randn(5, 2, generator=g), torch.randn(5, 2, generator=g)
    calls = []

    def v(xt: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(t.clone())
        return x - eps  # the exact velocity of the straight path

    out = euler(v, eps, steps=3)
    assert torch.allclose(out, x, atol=1e-6)
    assert len(calls) == 3 and torch.allclose(torch.stack([c[0] for c in calls]), torch.tensor([0.0, 1 / 3, 2 / 3]))
    # dx/dt = x has solution e^t x0; Euler with n steps gives (1 + 1/n)^n x0.
    ones = torch.ones(1, 1)
    assert torch.allclose(euler(lambda xt, t: xt, ones, 4), ones * (1.25**4))
    with pytest.raises(ModelError, match="steps"):
        euler(v, eps, 0)


def test_data_velocity_lands_on_the_estimate_and_matches_the_path_velocity() -> None:
    g = torch.Generator().manual_seed(2)
    x, eps = torch.randn(4, 3, 2, generator=g), torch.randn(4, 3, 2, generator=g)
    t = torch.tensor([0.0, 0.3, 0.6, 0.9])
    # A perfect clean-data estimate gives the straight path's velocity x - eps at every t < 1 - gap.
    v = data_velocity(x, interpolate(x, eps, t), t, min_gap=0.05)
    assert torch.allclose(v, target_velocity(x, eps), atol=1e-5)
    # Euler with a constant estimate ends exactly on it when min_gap <= 1 / steps.
    out = euler(lambda xt, tt: data_velocity(x, xt, tt, min_gap=0.1), eps, steps=10)
    assert torch.allclose(out, x, atol=1e-5)
    with pytest.raises(ModelError, match="min_gap"):
        data_velocity(x, eps, t, min_gap=0.0)


def test_masked_velocity_loss_ignores_masked_out_entries() -> None:
    pred = torch.tensor([[1.0, 5.0]])
    target = torch.tensor([[0.0, 0.0]])
    assert velocity_loss(pred, target, torch.tensor([[1.0, 0.0]])).item() == pytest.approx(1.0)
    assert velocity_loss(pred, target).item() == pytest.approx(13.0)


def _train(model: torch.nn.Module, loss_fn, steps: int, lr: float = 3e-3) -> list[float]:
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    losses = []
    for _ in range(steps):
        loss = loss_fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return losses


def test_world_model_learns_a_2d_mixture() -> None:
    """Futures z_{t+1} ~ mixture and z_{t+2} = z_{t+1} + (0, 1): both steps' moments after a short run."""
    torch.manual_seed(0)
    cfg = preset("tiny", latent_dim=2, context_dim=8, wm_horizon=2, wm_dim=64)
    wm = WorldModel(cfg)
    g = torch.Generator().manual_seed(0)
    batch = 256
    z_t, s_t = torch.zeros(batch, 2), torch.zeros(batch, 8)
    offset = torch.tensor([0.0, 1.0])

    def loss_fn() -> torch.Tensor:
        x = mixture(batch, g)
        return wm.loss(z_t, s_t, torch.stack([x, x + offset], 1), generator=g)

    losses = _train(wm, loss_fn, steps=800)
    assert sum(losses[-50:]) / 50 < sum(losses[:50]) / 50
    with torch.no_grad():
        samples = wm.sample(torch.zeros(1, 2), torch.zeros(1, 8), k=4000, steps=10, generator=g)[0]
    assert samples.shape == (4000, 2, 2)
    assert_mixture_moments(samples[:, 0])
    assert_mixture_moments(samples[:, 1] - offset)


def test_action_head_learns_a_2d_mixture() -> None:
    """Chunk of one action, mixture in its first two dims (single-arm mask): moments after a short run."""
    torch.manual_seed(0)
    cfg = preset("tiny", latent_dim=2, context_dim=8, action_horizon=1, policy_observation=False)
    policy = FlowPolicy(cfg)
    g = torch.Generator().manual_seed(0)
    batch = 256
    z_t, s_t = torch.zeros(batch, 2), torch.zeros(batch, 8)

    def loss_fn() -> torch.Tensor:
        actions = torch.zeros(batch, 1, 20)
        actions[:, 0, :2] = mixture(batch, g)
        return policy.loss(z_t, s_t, actions, "single_ur", goal=torch.zeros(batch, 2), indicator=1.0, generator=g)

    losses = _train(policy, loss_fn, steps=2000)
    assert sum(losses[-50:]) / 50 < sum(losses[:50]) / 50
    n = 4000
    with torch.no_grad():
        chunk = policy.sample(torch.zeros(n, 2), torch.zeros(n, 8), "single_ur", goal=torch.zeros(n, 2),
                              indicator=1.0, steps=10, generator=g)
    assert chunk.shape == (n, 1, 20)
    assert_mixture_moments(chunk[:, 0, :2])
    assert torch.equal(chunk[:, 0, 10:], torch.zeros(n, 10))  # absent second arm: exactly zero
