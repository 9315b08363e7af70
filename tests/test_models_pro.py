"""PRO: composite score, advantage and indicator against hand-computed values; frozen mode; pretraining."""

from __future__ import annotations

import pytest
import torch

from cortex_sdk.errors import ModelError
from cortex_sdk.models import PRO, PROTargets, advantage, composite_score, indicator, preset


def test_composite_score_advantage_indicator_by_hand() -> None:
    dp = torch.tensor([[0.30, 0.10, -0.05]])
    rho = torch.tensor([[0.20, 0.05, 0.50]])
    d = torch.tensor([[0.60, 0.90, 0.10]])
    lam, beta = 2.0, 0.5
    s = composite_score(dp, rho, d, lam, beta)
    # S = dp - 2 rho + 0.5 d
    expected = torch.tensor([[0.30 - 0.40 + 0.30, 0.10 - 0.10 + 0.45, -0.05 - 1.00 + 0.05]])
    assert torch.allclose(s, expected)  # [0.20, 0.45, -1.00]
    best, adv = advantage(s)
    assert best.tolist() == [1]
    assert adv.item() == pytest.approx(0.45 - (0.20 + 0.45 - 1.00) / 3)  # 0.5666...
    assert indicator(adv, 0.5).item() == 1.0
    assert indicator(adv, 0.6).item() == 0.0
    assert indicator(torch.tensor([0.5]), 0.5).item() == 0.0  # strict: adv must exceed eps
    # Per-sample thresholds and k = 1 (advantage 0, indicator 0 for eps >= 0).
    assert indicator(torch.tensor([0.2, 0.2]), torch.tensor([0.1, 0.3])).tolist() == [1.0, 0.0]
    best1, adv1 = advantage(torch.tensor([[0.7]]))
    assert best1.item() == 0 and adv1.item() == 0.0 and indicator(adv1, 0.0).item() == 0.0


def test_pro_heads_and_score_match_their_definitions() -> None:
    cfg = preset("tiny")
    pro = PRO(cfg)
    g = torch.Generator().manual_seed(0)
    z_t = torch.randn(2, cfg.latent_dim, generator=g)
    seq = torch.randn(2, 3, 4, cfg.latent_dim, generator=g)
    scores, out = pro.score(z_t, seq, risk_weight=1.5, completion_weight=0.25)
    assert scores.shape == out.risk.shape == out.termination.shape == out.progress.shape == (2, 3)
    assert torch.allclose(out.progress, pro.value(seq[:, :, -1]) - pro.value(z_t)[:, None])
    assert torch.allclose(scores, out.progress - 1.5 * out.risk + 0.25 * out.termination)
    assert ((out.risk > 0) & (out.risk < 1)).all() and ((out.termination > 0) & (out.termination < 1)).all()
    # A single rollout (B, H, d_z) gives the same heads as the same rollout as k = 1.
    single = pro(z_t, seq[:, 1])
    assert torch.allclose(single.risk, out.risk[:, 1], atol=1e-6)
    with pytest.raises(ModelError, match="z_seq"):
        pro(z_t, seq[0])
    with pytest.raises(ModelError, match="rollout length"):
        pro(z_t, torch.randn(2, cfg.wm_horizon + 1, cfg.latent_dim))


def test_frozen_pro_gets_no_gradient_and_does_not_change() -> None:
    cfg = preset("tiny")
    pro = PRO(cfg)
    pro.freeze()
    assert pro.frozen and not pro.training
    assert all(not p.requires_grad for p in pro.parameters())
    pro.train()  # a parent's train() must not wake it
    assert not pro.training
    before = {k: v.clone() for k, v in pro.state_dict().items()}
    # Gradient flows *through* frozen PRO into its input (the world model's candidates), never into PRO.
    seq = torch.randn(2, 2, 3, cfg.latent_dim, requires_grad=True)
    z_t = torch.randn(2, cfg.latent_dim)
    opt = torch.optim.SGD([seq] + list(pro.parameters()), lr=10.0)
    for _ in range(3):
        scores, _ = pro.score(z_t, seq, 1.0, 0.5)
        loss = -scores.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert seq.grad is not None and seq.grad.abs().sum() > 0
    assert all(p.grad is None for p in pro.parameters())
    for k, v in pro.state_dict().items():
        assert torch.equal(v, before[k]), k
    pro.unfreeze()
    assert pro.training is False and all(p.requires_grad for p in pro.parameters())


def test_pro_pretraining_learns_risk_and_value() -> None:
    """Rollouts whose latents drift along +e0 succeed, along -e0 fail; V tracks progress = last coordinate."""
    torch.manual_seed(0)
    cfg = preset("tiny", latent_dim=8, wm_horizon=3)
    pro = PRO(cfg)
    opt = torch.optim.Adam(pro.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)

    def batch(n: int) -> tuple[torch.Tensor, torch.Tensor, PROTargets]:
        good = (torch.rand(n, generator=g) < 0.5).float()
        direction = 2 * good - 1
        z_t = 0.3 * torch.randn(n, 8, generator=g)
        steps = torch.arange(1, 4).float()
        seq = z_t[:, None] + 0.1 * torch.randn(n, 3, 8, generator=g)
        seq[:, :, 0] += direction[:, None] * 0.5 * steps
        z_all = torch.cat([z_t[:, None], seq], 1)
        progress = torch.sigmoid(z_all[:, :, 0])
        return z_t, seq, PROTargets(progress=progress, failure=1 - good, success=good)

    first = None
    for step in range(300):
        z_t, seq, targets = batch(128)
        losses = pro.loss(z_t, seq, targets)
        first = first if first is not None else {k: v.item() for k, v in losses.items()}
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    z_t, seq, targets = batch(512)
    with torch.no_grad():
        out = pro(z_t, seq)
        final = pro.loss(z_t, seq, targets)
    assert final["total"].item() < 0.3 * first["total"]
    accuracy = ((out.risk > 0.5).float() == targets.failure).float().mean().item()
    assert accuracy > 0.95
    # Progress head: good rollouts gain value, bad ones lose it.
    assert (out.progress[targets.success == 1] > 0).float().mean() > 0.9
    assert (out.progress[targets.success == 0] < 0).float().mean() > 0.9
