"""The planner: shapes, one pass per stage whatever k, batched == alone, determinism, reactive mode."""

from __future__ import annotations

import pytest
import torch

from cortex_sdk.contract import Subtask, Thresholds
from cortex_sdk.errors import ConfigError, ModelError
from cortex_sdk.planning import Planner, PlannerConfig
from models_helpers import observations, tiny_model


@pytest.fixture(scope="module")
def model():
    return tiny_model(seed=1)


@pytest.mark.parametrize("k", [1, 2, 30])
def test_decision_shapes(model, k: int) -> None:
    cfg = model.config
    d = Planner(model, PlannerConfig(k=k, device="cpu")).decide(observations(model, batch=3),
                                                               generator=torch.Generator().manual_seed(0))
    assert d.chunk.shape == (3, cfg.action_horizon, 20)
    assert d.candidates.shape == (3, k, cfg.wm_horizon, cfg.latent_dim)
    for t in (d.scores, d.progress, d.risk, d.termination):
        assert t.shape == (3, k)
    assert d.chosen.shape == d.advantage.shape == d.indicator.shape == d.subtask.shape == (3,)
    assert torch.equal(d.chosen, d.scores.argmax(-1))
    assert torch.allclose(d.scores, d.progress - 1.0 * d.risk + 0.5 * d.termination, atol=1e-6)
    assert torch.allclose(d.advantage, d.scores.max(-1).values - d.scores.mean(-1), atol=1e-6)
    assert torch.equal(d.indicator, (d.advantage > 0.0).float())
    if k == 1:
        assert torch.equal(d.advantage, torch.zeros(3)) and torch.equal(d.indicator, torch.zeros(3))
    assert set(d.timings_ms) == {"encoder", "context", "world_model", "pro", "policy", "total"}
    assert all(v >= 0 for v in d.timings_ms.values())
    assert torch.isfinite(d.chunk).all()
    assert d.to_dict()["chunk"][0][0][0] == pytest.approx(d.chunk[0, 0, 0].item())


@pytest.mark.parametrize("k", [1, 30])
def test_one_pass_per_stage_whatever_k(model, k: int) -> None:
    calls: dict[str, list[int]] = {}

    def hook(name):
        def record(module, args, output):
            first = args[0]
            calls.setdefault(name, []).append(first.batch_size if hasattr(first, "batch_size") else
                                              (len(first) if isinstance(first, list) else first.shape[0]))
        return record

    modules = {"text": model.text, "encoder": model.encoder, "context": model.context,
               "wm_velocity": model.world_model.velocity, "pro": model.pro, "policy_velocity": model.policy.velocity}
    handles = [m.register_forward_hook(hook(name)) for name, m in modules.items()]
    try:
        Planner(model, PlannerConfig(k=k, wm_steps=3, action_steps=5, device="cpu")).decide(
            observations(model, batch=2), generator=torch.Generator().manual_seed(0))
    finally:
        for h in handles:
            h.remove()
    assert calls["text"] == [2] and calls["encoder"] == [2] and calls["context"] == [2]
    assert calls["wm_velocity"] == [2 * k] * 3  # one batched integration: 3 Euler steps over all B*k sequences
    assert calls["pro"] == [2]  # one vectorised scoring call for all candidates
    assert calls["policy_velocity"] == [2] * 5


def test_candidate_in_batch_equals_candidate_alone(model) -> None:
    cfg = model.config
    obs = observations(model, batch=2)
    g = torch.Generator().manual_seed(5)
    wm_noise = torch.randn(2, 30, cfg.wm_horizon, cfg.latent_dim, generator=g)
    action_noise = torch.randn(2, cfg.action_horizon, 20, generator=g)
    batched = Planner(model, PlannerConfig(k=30, device="cpu")).decide(obs, wm_noise=wm_noise, action_noise=action_noise)
    one = Planner(model, PlannerConfig(k=1, device="cpu"))
    for j in (0, 7, 29):
        alone = one.decide(obs, wm_noise=wm_noise[:, j:j + 1], action_noise=action_noise)
        assert torch.allclose(alone.candidates[:, 0], batched.candidates[:, j], atol=1e-5)
        assert torch.allclose(alone.scores[:, 0], batched.scores[:, j], atol=1e-5)
    # A sample of the observation batch alone gives the same candidates as inside the batch.
    single = Planner(model, PlannerConfig(k=30, device="cpu")).decide(obs.select(1), wm_noise=wm_noise[1:],
                                                                     action_noise=action_noise[1:])
    assert torch.allclose(single.candidates[0], batched.candidates[1], atol=1e-5)
    assert torch.allclose(single.chunk[0], batched.chunk[1], atol=1e-5)


def test_same_seed_same_decision(model) -> None:
    planner = Planner(model, PlannerConfig(k=8, device="cpu"))
    obs = observations(model, batch=2)
    a = planner.decide(obs, generator=torch.Generator().manual_seed(11))
    b = planner.decide(obs, generator=torch.Generator().manual_seed(11))
    c = planner.decide(obs, generator=torch.Generator().manual_seed(12))
    assert torch.equal(a.chunk, b.chunk) and torch.equal(a.candidates, b.candidates) and torch.equal(a.chosen, b.chosen)
    assert not torch.equal(a.candidates, c.candidates)


def test_random_selection_keeps_the_candidates_and_drops_pros_choice(model) -> None:
    """selection = "random" (the cortex_random_select ablation): the same candidates as the PRO-best
    planner from the same seed, a chosen index that is not always the argmax, reported advantage of
    the chosen one, and the same decision again from the same seed."""
    obs = observations(model, batch=16)
    best = Planner(model, PlannerConfig(k=8, device="cpu")).decide(obs, generator=torch.Generator().manual_seed(3))
    random = Planner(model, PlannerConfig(k=8, device="cpu", selection="random"))
    a = random.decide(obs, generator=torch.Generator().manual_seed(3))
    b = random.decide(obs, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.candidates, best.candidates) and torch.equal(a.scores, best.scores)
    assert torch.equal(best.chosen, best.scores.argmax(-1)) and not torch.equal(a.chosen, best.chosen)
    assert torch.allclose(a.advantage, a.scores.gather(1, a.chosen[:, None])[:, 0] - a.scores.mean(-1))
    assert torch.equal(a.chosen, b.chosen) and torch.equal(a.chunk, b.chunk)
    with pytest.raises(ConfigError, match="selection"):
        PlannerConfig(selection="worst")


def test_goal_guidance_interpolates_between_the_null_and_the_chosen_future() -> None:
    """goal_guidance w (a head trained with goal_dropout): w = 1 is the plain goal-conditioned chunk,
    w = 0 the chunk of the same head given the null rollout token z* = 0 whatever the candidates, and
    the velocity is affine in w, so with zero starting noise and one Euler step the chunk is too."""
    model = tiny_model(seed=2, goal_dropout=0.5)
    obs = observations(model, batch=4)

    def chunk(w: float, steps: int | None = None):
        planner = Planner(model, PlannerConfig(k=4, device="cpu", goal_guidance=w, action_temperature=0.0,
                                               action_steps=steps))
        return planner.decide(obs, generator=torch.Generator().manual_seed(5))

    plain = Planner(model, PlannerConfig(k=4, device="cpu", action_temperature=0.0)).decide(
        obs, generator=torch.Generator().manual_seed(5))
    assert torch.equal(chunk(1.0).chunk, plain.chunk)
    null = chunk(0.0)
    z_t, s_t = null.latent, null.context
    direct = model.encoder.direct_observation(obs) if model.config.direct_dim else None
    reference = model.policy.sample(z_t, s_t, obs.embodiment, goal=torch.zeros_like(z_t), indicator=1.0,
                                    noise=torch.zeros_like(null.chunk), observation=direct)
    assert torch.allclose(null.chunk, reference, atol=1e-6)
    assert not torch.allclose(null.chunk, plain.chunk, atol=1e-4)
    one, zero, half = (chunk(w, steps=1).chunk for w in (1.0, 0.0, 0.5))
    assert torch.allclose(half, 0.5 * (one + zero), atol=1e-5)


def test_the_recovery_temperature_acts_only_after_an_intervention(model) -> None:
    """action_temperature 0 with recovery_temperature 1: until the run's first intervention each chunk is
    the deterministic one (temperature 0); after it the head samples as at temperature 1, so a re-homed
    robot does not replay the chunks that stopped it. Without a recovery temperature the count changes
    nothing. (Same generator seed throughout: the world model's candidates are sampled from it too.)"""
    obs = observations(model, batch=2)

    def chunk(seed: int, interventions: int, **settings) -> torch.Tensor:
        planner = Planner(model, PlannerConfig(k=2, device="cpu", **settings))
        return planner.decide(obs, generator=torch.Generator().manual_seed(seed), interventions=interventions).chunk

    recovering = dict(action_temperature=0.0, recovery_temperature=1.0)
    deterministic, sampled = chunk(0, 0, action_temperature=0.0), chunk(0, 0, action_temperature=1.0)
    assert not torch.allclose(deterministic, sampled, atol=1e-4)
    assert torch.equal(chunk(0, 0, **recovering), deterministic)
    assert torch.equal(chunk(0, 1, **recovering), sampled) and torch.equal(chunk(0, 4, **recovering), sampled)
    assert torch.equal(chunk(0, 3, action_temperature=0.0), deterministic)
    assert PlannerConfig(action_temperature=0.0, recovery_temperature=1.0).temperature(2) == 1.0
    assert PlannerConfig(action_temperature=0.5).temperature(2) == 0.5
    with pytest.raises(ConfigError, match="recovery_temperature"):
        PlannerConfig(recovery_temperature=1.5)


def test_goal_guidance_needs_a_head_that_knows_the_null_token(model) -> None:
    with pytest.raises(ConfigError, match="goal_dropout"):
        Planner(model, PlannerConfig(device="cpu", goal_guidance=0.5))
    with pytest.raises(ConfigError, match="goal_guidance"):
        PlannerConfig(goal_guidance=-1.0)
    with pytest.raises(ConfigError, match="goal_dropout"):
        tiny_model(goal_dropout=1.0)


def test_shorter_horizon_is_a_prefix_and_chunk_prefix(model) -> None:
    cfg = model.config
    obs = observations(model, batch=1)
    g = torch.Generator().manual_seed(2)
    noise = torch.randn(1, 4, cfg.wm_horizon, cfg.latent_dim, generator=g)
    act = torch.randn(1, cfg.action_horizon, 20, generator=g)
    full = Planner(model, PlannerConfig(k=4, device="cpu")).decide(obs, wm_noise=noise, action_noise=act)
    short = Planner(model, PlannerConfig(k=4, wm_horizon=2, action_horizon=6, device="cpu")).decide(
        obs, wm_noise=noise, action_noise=act)
    assert short.candidates.shape[2] == 2
    assert torch.allclose(short.candidates, full.candidates[:, :, :2])
    assert short.chunk.shape[1] == 6
    with pytest.raises(ConfigError, match="wm_horizon"):
        Planner(model, PlannerConfig(wm_horizon=cfg.wm_horizon + 1, device="cpu"))


def test_chunk_respects_the_embodiment_mask(model) -> None:
    d = Planner(model, PlannerConfig(device="cpu")).decide(observations(model, embodiment="single_ur"),
                                                          generator=torch.Generator().manual_seed(0))
    assert torch.equal(d.chunk[..., 10:], torch.zeros_like(d.chunk[..., 10:]))
    assert d.chunk[..., :10].abs().sum() > 0


def test_reactive_mode_runs_without_world_model_or_pro() -> None:
    reactive = tiny_model(reactive=True)
    d = Planner(reactive, PlannerConfig(device="cpu")).decide(observations(reactive),
                                                             generator=torch.Generator().manual_seed(0))
    assert d.chunk.shape == (2, reactive.config.action_horizon, 20)
    assert d.candidates is None and d.scores is None and d.chosen is None
    assert d.timings_ms["world_model"] == 0.0 and d.timings_ms["pro"] == 0.0
    with pytest.raises(ModelError, match="reactive"):
        reactive.policy.conditioning(d.latent, d.context, goal=d.latent, indicator=1.0,
                                     observation=torch.zeros(2, reactive.config.direct_dim), embodiment="dual_ur")


def test_eps_follows_the_predicted_subtask(model) -> None:
    thresholds = Thresholds(eps={"reach": 0.0, "grasp": 10.0}, risk_weight=2.0, completion_weight=0.1, k=6)
    cfg = PlannerConfig.from_thresholds(thresholds, (Subtask("reach"), Subtask("grasp")), device="cpu")
    assert cfg.k == 6 and cfg.eps == (0.0, 10.0) and cfg.risk_weight == 2.0
    d = Planner(model, cfg).decide(observations(model, batch=3), generator=torch.Generator().manual_seed(0))
    eps = torch.tensor(cfg.eps)[d.subtask]
    assert torch.equal(d.indicator, (d.advantage > eps).float())
    assert (d.subtask < 2).all()
    with pytest.raises(ConfigError, match="no eps"):
        PlannerConfig.from_thresholds(thresholds, (Subtask("reach"), Subtask("lift")))


def test_bad_inputs_fail_clearly(model) -> None:
    planner = Planner(model, PlannerConfig(device="cpu"))
    with pytest.raises(ModelError, match="camera 'top'"):
        planner.decide(observations(model, cameras=("top",)))
    with pytest.raises(ModelError, match="embodiment 'spot'"):
        planner.decide(observations(model, embodiment="spot"))
    with pytest.raises(ModelError, match="noise"):
        planner.decide(observations(model), wm_noise=torch.zeros(2, 3, 1, 1))
    with pytest.raises(ConfigError, match="planner.k"):
        PlannerConfig(k=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (CPU is the default path)")
def test_cuda_bfloat16_decision_tracks_cpu(model) -> None:
    cfg = model.config
    obs = observations(model, batch=2)
    g = torch.Generator().manual_seed(0)
    wm_noise = torch.randn(2, 4, cfg.wm_horizon, cfg.latent_dim, generator=g)
    act = torch.randn(2, cfg.action_horizon, 20, generator=g)
    cpu = Planner(model, PlannerConfig(k=4, device="cpu")).decide(obs, wm_noise=wm_noise, action_noise=act)
    gpu = Planner(model, PlannerConfig(k=4, device="cuda")).decide(obs, wm_noise=wm_noise.cuda(), action_noise=act.cuda())
    model.to("cpu")
    assert gpu.chunk.dtype == torch.float32 and torch.isfinite(gpu.chunk).all()
    assert torch.allclose(gpu.latent.cpu(), cpu.latent, atol=0.1)


def test_a_planner_from_a_tasks_thresholds_imagines_that_tasks_k_futures(model) -> None:
    """The task's planning budget reaches the planner (`cortex eval` / `deploy` without --k): pick_place plans
    with 4 candidates, a task that keeps the contract's default with 2."""
    from cortex_sdk import registry
    from cortex_sdk.contract import PLANNING_BUDGET

    for name, k in (("pick_place", 4), ("screws", PLANNING_BUDGET)):
        task = registry.load_task(name)
        cfg = PlannerConfig.from_thresholds(task.thresholds, task.subtasks, device="cpu")
        d = Planner(model, cfg).decide(observations(model, batch=2), generator=torch.Generator().manual_seed(0))
        assert d.candidates.shape[1] == d.scores.shape[1] == k, name
