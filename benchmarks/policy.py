"""Learned-policy diagnostics of a trained run: does the observation reach the action, and can the deploy path execute it?

    MUJOCO_GL=egl .venv/bin/python benchmarks/policy.py --run runs/pp [--method reactive] [--seeds 20] [--replay 20]

For ``RUN/<method>`` (a finetune checkpoint of ``cortex train``) on its task and embodiment:

- ``item_probe_cm``: a ridge probe from the frozen encoder's latent ``z_t`` to the first task object's
  xy, fitted on the successful training episodes' frames, RMS error on the successful held-out
  episodes' frames (cm).
- ``home_endpoint``: over ``--seeds`` validation seeds (``--seed-start``, disjoint from training and
  evaluation seeds) at the home pose, the correlation per axis of the first chunk's endpoint with the
  scripted expert's, and both spreads (cm). A head that ignores where the item is shows r ~ 0.
- ``chunk_error_cm``: mean position error of the deterministic chunk (temperature 0) against the
  recorded chunk on held-out successful episodes, over all frames and over the grasp subtask's frames.
- ``grasp_error``: the head's precision at the grasp, offline and in closed loop. Offline: the deterministic
  chunk's endpoint against the recorded one (mm, xy) on held-out frames near the grasp (hand within 2 cm in
  xy and 0-4 cm above the first object, gripper open). Closed loop (pick_place only: the expert's grasp point
  is its :func:`~cortex_pick_place.expert.grasp_point`): over ``--seeds`` validation seeds on the
  simulation's poses, the running chunk's commanded position at the head's first close against that point,
  along and across the closing direction (mm), beside walls (the expert's shift over 3 mm) and elsewhere.
  A closed-loop error well above the offline one is covariate shift: the head errs in states the
  demonstrations do not show.
- ``replay``: recorded expert actions of ``--replay`` clean episodes replayed through the deploy loop
  (no learning): the fraction that succeeds. What it cannot reproduce, no policy will.
- ``head_samples_per_s``: the reactive head's training rate on cached latents (batch 256, one thread).

With ``--method cortex`` (a plan-and-act checkpoint), three planning diagnostics on the held-out successful
episodes, per subtask (the task's labels), and their worst or median over subtasks:

- ``goal_error``: the head's chunk error (cm, deterministic) with the rollout token ``z*`` the encoded
  real future (what it trains on with ``FinetuneConfig.goal = real``), one world-model sample, the
  PRO-best of the task's k candidates (what it acts on) and ``z_t`` itself; ``imagined_vs_real`` is
  PRO-best over real, issue 17's aim at most 1.25.
- ``world_model_error_vs_no_change``: at the rollout token's step ``h = goal_step`` (the end of the
  action chunk), ``mean ||z_hat_{t+h} - z_{t+h}|| / mean ||z_t - z_{t+h}||``, where ``z_hat`` is one
  world-model sample and ``z`` the encoder's latents of the recorded frames. Below 1 the world model
  predicts better than "nothing changes"; issue 17's aim is at most 0.5 in every subtask.
- ``candidate_spread_vs_noise_spread``: at each frame, the RMS spread (cm) of the chunk endpoint (arm
  0's position after the last action) over ``k = 8`` candidate futures, each conditioning the head with
  the same action noise, against the spread over 8 action-noise draws (temperature 1) with the first
  candidate alone. Above 1 the choice of future moves the action more than the noise does; the aim is 2.
- ``pro_real_vs_imagined``: PRO's score of the real (successful) future against its k = 8 imagined ones from
  the same ``z_t``; issue 17 asks that reality rank above imagination on average (``advantage`` > 0).

Writes ``benchmarks/results/policy.json`` (with the machine's load: the 2 shared cores are noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "policy.json"


def _corr(a: np.ndarray, b: np.ndarray) -> float | None:
    return None if a.std() < 1e-9 or b.std() < 1e-9 else round(float(np.corrcoef(a, b)[0, 1]), 3)


def item_probe(run: Path, method: str) -> dict:
    """Ridge probe z_t -> first object's xy, train episodes -> held-out episodes."""
    from cortex_sdk.training.data import TrainingData
    from cortex_sdk.training.objectives import FrozenEncoder
    from cortex_sdk.training.loading import load_model
    from cortex_sdk.training.stages import _latent_cache, encoder_digest
    from cortex_sdk.training.distributed import Distributed

    model, c = load_model(run / method)
    data = TrainingData(c.record["dataset"]["root"], model.config, 0.1, 0)
    if data.reader.feature_map.environment_state is None or not data.val_episodes:
        return {"skipped": "no observation.environment_state or no held-out episodes"}
    cache = _latent_cache(data, FrozenEncoder(model), encoder_digest(model), Distributed(0, 1, 0, torch.device("cpu"), None))
    xy = np.asarray(data.reader.column(data.reader.feature_map.environment_state), dtype=np.float64)[:, :2]

    def rows(episodes):
        return np.concatenate([np.arange(*data.reader.bounds[e]) for e in episodes])

    # Successful episodes only: an item knocked off the table lies metres from anywhere a grasp happens,
    # and a few such frames would dominate the error.
    clean = lambda eps: [e for e in eps if data.reader.episodes[e].get("success")]  # noqa: E731
    tr, va = rows(clean(data.train_episodes)), rows(clean(data.val_episodes))
    z = cache.latents.double().numpy()
    feats = lambda idx: np.hstack([z[idx], np.ones((len(idx), 1))])  # noqa: E731
    A = feats(tr)
    w = np.linalg.solve(A.T @ A + 1e-3 * np.eye(A.shape[1]), A.T @ xy[tr])
    err = feats(va) @ w - xy[va]
    return {"rms_cm": round(float(np.sqrt((err ** 2).sum(1).mean())) * 100, 3),
            "item_xy_std_cm": round(float(xy[va].std(0).mean()) * 100, 3), "frames": int(len(va))}


def home_endpoint(run: Path, method: str, seeds: list[int]) -> dict:
    from cortex_sdk import registry
    from cortex_sdk.data.features import camera_names
    from cortex_sdk.runtime import LocalPolicy, SimBackend
    from cortex_sdk.runtime.policy import observation_packet
    from cortex_sdk.training import Checkpoint

    record = Checkpoint.open(run / method).record
    task = registry.load_task(record["task"])
    embodiment = registry.load_embodiment(record["embodiments"][0])
    policy = LocalPolicy.from_checkpoint(run / method, task, action_temperature=0.0)
    backend = SimBackend(embodiment, task)
    ours, expert = [], []
    try:
        for seed in seeds:
            backend.reset(seed)
            obs = backend.observe(render=True)
            ours.append(policy.plan(observation_packet(obs, embodiment.name, camera_names(embodiment))).chunk[-1, :3])
            sim = backend.sim
            expert.append(np.asarray(task.expert(sim, sim.rng, None)(obs))[-1, :3])
    finally:
        backend.close()
    ours, expert = np.array(ours), np.array(expert)
    return {"seeds": [seeds[0], seeds[-1]],
            "corr": {a: _corr(ours[:, i], expert[:, i]) for i, a in enumerate("xyz")},
            "policy_std_cm": {a: round(float(ours[:, i].std()) * 100, 3) for i, a in enumerate("xyz")},
            "expert_std_cm": {a: round(float(expert[:, i].std()) * 100, 3) for i, a in enumerate("xyz")},
            "mean_error_cm": round(float(np.linalg.norm(ours - expert, axis=1).mean()) * 100, 3)}


def _held_out_rows(data) -> tuple:
    """The held-out windows (the training ones if none are held out), their successful episodes, and those
    episodes' frame rows."""
    windows = data.val if data.val is not None else data.train
    clean = [e for e in windows.episodes if data.reader.episodes[e].get("success")]
    return windows, clean, np.concatenate([np.arange(*data.reader.bounds[e]) for e in clean])


def _decided_chunks(planner, actions, data, windows, rows: np.ndarray):
    """``(batch, chunk, truth)`` per batch of 256 frames ``rows``: the planner's deterministic chunk and the
    recorded one, both relative and unnormalised."""
    from cortex_sdk.training.data import observation_batch

    pos = np.searchsorted(windows.index, rows)
    gen = torch.Generator().manual_seed(0)  # the world model's candidates: the same every run
    with torch.no_grad():
        for i in range(0, len(pos), 256):
            batch = windows.__getitems__(pos[i:i + 256].tolist())
            decision = planner.decide(observation_batch(batch, planner.model.config), generator=gen)
            yield batch, actions.unnormalize(decision.chunk), data.relative_actions(batch["index"])


def chunk_error(run: Path, method: str) -> dict:
    from cortex_sdk.planning import Planner, PlannerConfig
    from cortex_sdk.training import load_action_normalizer, load_model
    from cortex_sdk.training.data import TrainingData

    model, c = load_model(run / method)
    actions = load_action_normalizer(c)
    data = TrainingData(c.record["dataset"]["root"], model.config, 0.1, 0)
    planner = Planner(model, PlannerConfig(device="cpu", action_temperature=0.0))
    windows, clean, rows = _held_out_rows(data)
    errors, grasp = [], []
    for batch, chunk, truth in _decided_chunks(planner, actions, data, windows, rows):
        errors.append(torch.linalg.norm(chunk[..., :3] - truth[..., :3], dim=-1).mean(-1))
        grasp.append(batch["subtask_index"] == 0)
    err, grasp_mask = torch.cat(errors), torch.cat(grasp)
    return {"episodes": len(clean), "frames": int(len(err)), "all_cm": round(float(err.mean()) * 100, 3),
            "grasp_cm": round(float(err[grasp_mask].mean()) * 100, 3) if bool(grasp_mask.any()) else None}


def _held_out_latents(run: Path, method: str, max_frames: int, steps: int | None = None):
    """The model, its action normaliser and, for up to ``max_frames`` frames of held-out successful episodes:
    latents ``z_t``, contexts, direct observations, subtask labels, the recorded (relative) action chunk,
    ``future_seq``: the latents ``h * wm_stride`` frames later for ``h = 1..steps`` (default ``goal_step``;
    frames without all of them in their episode are dropped) and ``future``: the one at ``goal_step``."""
    from cortex_sdk.training import load_action_normalizer, load_model
    from cortex_sdk.training.data import TrainingData, observation_batch

    model, c = load_model(run / method)
    model.eval()
    actions = load_action_normalizer(c)
    data = TrainingData(c.record["dataset"]["root"], model.config, 0.1, 0)
    windows = data.val if data.val is not None else data.train
    clean = [e for e in windows.episodes if data.reader.episodes[e].get("success")]
    stride, steps = model.config.wm_stride, steps or model.config.goal_step
    ahead = steps * stride
    out = {k: [] for k in ("z", "s", "direct", "subtask", "future_seq", "truth", "embodiment")}
    with torch.no_grad():
        for e in clean:
            lo, hi = data.reader.bounds[e]
            rows = np.arange(lo, hi)
            pos = np.searchsorted(windows.index, rows)
            keep = (pos < len(windows.index)) & (windows.index[np.minimum(pos, len(windows.index) - 1)] == rows)
            pos = pos[keep]
            if len(pos) <= ahead:
                continue
            batch = windows.__getitems__(pos.tolist())
            obs = observation_batch(batch, model.config)
            z, l_t = model.encode(obs)
            s, _ = model.context(z, l_t)
            direct = model.encoder.direct_observation(obs) if model.config.direct_dim else None
            index = {int(i): j for j, i in enumerate(batch["index"].tolist())}
            src = [j for j, i in enumerate(batch["index"].tolist())
                   if all(int(i) + h * stride in index for h in range(1, steps + 1))]
            dst = [[index[int(batch["index"][j]) + h * stride] for h in range(1, steps + 1)] for j in src]
            out["z"].append(z[src])
            out["s"].append(s[src])
            out["future_seq"].append(z[torch.tensor(dst, dtype=torch.long).reshape(len(src), steps)])
            out["subtask"].append(batch["subtask_index"][src])
            out["truth"].append(data.relative_actions(batch["index"][src]))
            out["direct"].append(None if direct is None else direct[src])
            out["embodiment"] += [list(obs.embodiment_names())[j] for j in src]
    cat = {k: torch.cat(v) for k, v in out.items() if k not in ("direct", "embodiment")}
    cat["direct"] = None if out["direct"][0] is None else torch.cat(out["direct"])
    cat["future"] = cat["future_seq"][:, model.config.goal_step - 1]
    n = len(cat["z"])
    pick = np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)
    sample = {k: (None if v is None else v[pick]) for k, v in cat.items()}
    sample["embodiment"] = [out["embodiment"][i] for i in pick]
    return model, actions, sample, len(clean)


def _per_subtask(values: dict[int, list[float]]) -> dict[str, float]:
    return {str(k): round(float(np.mean(v)), 3) for k, v in sorted(values.items())}


def world_model_error(run: Path, method: str, frames: int = 1500) -> dict:
    """Imagined vs real latent at the chunk's end, against the no-change distance, per subtask."""
    model, _, d, episodes = _held_out_latents(run, method, frames)
    if model.world_model is None:
        return {"skipped": f"{method} has no world model"}
    h = model.config.goal_step
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        imagined = model.world_model.sample(d["z"], d["s"], 1, horizon=h, generator=gen)[:, 0, h - 1]
    err = torch.linalg.norm(imagined - d["future"], dim=-1)
    still = torch.linalg.norm(d["z"] - d["future"], dim=-1)
    ratio, err_by, still_by = {}, {}, {}
    for k in sorted(set(d["subtask"].tolist())):
        m = d["subtask"] == k
        if int(m.sum()) < 10:
            continue
        err_by[k], still_by[k] = [float(err[m].mean())], [float(still[m].mean())]
        ratio[k] = [err_by[k][0] / max(still_by[k][0], 1e-9)]
    return {"episodes": episodes, "frames": int(len(err)), "horizon_frames": h * model.config.wm_stride,
            "ratio_by_subtask": _per_subtask(ratio), "imagined_error_by_subtask": _per_subtask(err_by),
            "no_change_by_subtask": _per_subtask(still_by),
            "worst": round(max(v[0] for v in ratio.values()), 3), "all": round(float(err.mean() / still.mean()), 3)}


def goal_error(run: Path, method: str, frames: int = 1500) -> dict:
    """The Cortex head's chunk error (cm, deterministic sample) on held-out frames of clean episodes with
    ``z*`` the encoded real future (what it trains on), a world-model sample, the PRO-best of the
    task's k candidates (what it acts on), and ``z_t`` itself; ``imagined_vs_real`` is the ratio of the
    PRO-best's error to the real future's (issue 17's aim: at most 1.25). A head trained with
    ``goal_dropout`` also gets ``null_cm``: its error given the null token ``z* = 0``."""
    from cortex_sdk import registry
    from cortex_sdk.planning import PlannerConfig, advantage
    from cortex_sdk.training import Checkpoint

    model, actions, d, episodes = _held_out_latents(run, method, frames)
    if model.world_model is None:
        return {"skipped": f"{method} has no world model"}
    cfg, b = model.config, len(d["z"])
    task = registry.load_task(Checkpoint.open(run / method).record["task"])
    planner = PlannerConfig.from_thresholds(task.thresholds, task.subtasks)
    gen = torch.Generator().manual_seed(0)
    noise = torch.zeros((b, cfg.action_horizon, model.policy.action_masks.shape[1]))
    with torch.no_grad():
        cands = model.world_model.sample(d["z"], d["s"], planner.k, generator=gen)
        scores, _ = model.pro.score(d["z"], cands, planner.risk_weight, planner.completion_weight)
        chosen, _ = advantage(scores.float())
        goals = {"real": d["future"], "imagined": cands[:, 0, cfg.goal_step - 1],
                 "pro_best": cands[torch.arange(b), chosen, cfg.goal_step - 1], "no_change": d["z"]}
        if cfg.goal_dropout:  # a head trained with the null rollout token (FinetuneConfig.goal_dropout)
            goals["null"] = torch.zeros_like(d["z"])
        errors = {}
        for name, goal in goals.items():
            chunk = actions.unnormalize(model.policy.sample(d["z"], d["s"], d["embodiment"], goal=goal, indicator=1.0,
                                                            noise=noise, observation=d["direct"]))
            errors[name] = torch.linalg.norm(chunk[..., :3] - d["truth"][..., :3], dim=-1).mean(-1) * 100
    by_subtask = {name: _per_subtask({int(k): [float(e[d["subtask"] == k].mean())]
                                      for k in sorted(set(d["subtask"].tolist()))}) for name, e in errors.items()}
    return {"k": planner.k, "episodes": episodes, "frames": b,
            **{f"{name}_cm": round(float(e.mean()), 3) for name, e in errors.items()},
            "by_subtask_cm": by_subtask,
            "imagined_vs_real": round(float(errors["pro_best"].mean() / errors["real"].mean()), 3)}


def candidate_spread(run: Path, method: str, k: int = 8, frames: int = 300) -> dict:
    """Endpoint spread over k candidate futures (shared action noise) against k action-noise draws."""
    model, actions, d, episodes = _held_out_latents(run, method, frames)
    if model.world_model is None:
        return {"skipped": f"{method} has no world model"}
    cfg = model.config
    gen = torch.Generator().manual_seed(0)
    b = len(d["z"])
    rep = lambda t: None if t is None else t.repeat_interleave(k, 0)  # noqa: E731
    emb = [e for e in d["embodiment"] for _ in range(k)]
    with torch.no_grad():
        goals = model.world_model.sample(d["z"], d["s"], k, horizon=cfg.goal_step, generator=gen)[:, :, -1]
        shape = (b, cfg.action_horizon, model.policy.action_masks.shape[1])
        shared = torch.randn(shape, generator=gen).repeat_interleave(k, 0)
        by_goal = model.policy.sample(rep(d["z"]), rep(d["s"]), emb, goal=goals.reshape(b * k, -1), indicator=1.0,
                                      noise=shared, observation=rep(d["direct"]))
        own = torch.randn((b * k, *shape[1:]), generator=gen)
        by_noise = model.policy.sample(rep(d["z"]), rep(d["s"]), emb, goal=rep(goals[:, 0]), indicator=1.0,
                                       noise=own, observation=rep(d["direct"]))

    def spread(chunks: torch.Tensor) -> torch.Tensor:
        end = actions.unnormalize(chunks)[:, -1, :3].reshape(b, k, 3)
        return (end - end.mean(1, keepdim=True)).pow(2).sum(-1).mean(1).sqrt() * 100

    cand, noise = spread(by_goal), spread(by_noise)
    ratio, cand_by, noise_by = {}, {}, {}
    for s in sorted(set(d["subtask"].tolist())):
        m = d["subtask"] == s
        if int(m.sum()) < 5:
            continue
        cand_by[s], noise_by[s] = [float(cand[m].mean())], [float(noise[m].mean())]
        ratio[s] = [cand_by[s][0] / max(noise_by[s][0], 1e-9)]
    return {"k": k, "episodes": episodes, "frames": b, "ratio_by_subtask": _per_subtask(ratio),
            "candidate_spread_cm_by_subtask": _per_subtask(cand_by), "noise_spread_cm_by_subtask": _per_subtask(noise_by),
            "median": round(float(np.median([v[0] for v in ratio.values()])), 3),
            "all": round(float(cand.mean() / noise.mean()), 3)}


def pro_real_vs_imagined(run: Path, method: str, k: int = 8, frames: int = 1500) -> dict:
    """PRO's composite score of the real future against the world model's k imagined ones, per subtask.

    On held-out frames of successful episodes, ``S(z_t, z_{t+1..t+H})`` with the encoder's latents of the
    recorded frames (the real future, which succeeded) against ``S`` of k world-model samples from the same
    ``z_t``: ``advantage`` is the mean of ``S(real) - mean_j S(imagined_j)``, ``real_above_fraction`` the share
    of frames where the real future outscores the imagined mean. Issue 17's aim: real above imagined on average
    (advantage > 0). Weights are the task's planner's (``PlannerConfig.from_thresholds``)."""
    from cortex_sdk import registry
    from cortex_sdk.planning import PlannerConfig
    from cortex_sdk.training import Checkpoint

    record = Checkpoint.open(run / method).record
    cfg_steps = record["model"]["wm_horizon"]  # the whole imagined sequence PRO scores
    model, _, d, episodes = _held_out_latents(run, method, frames, steps=cfg_steps)
    if model.world_model is None or model.pro is None:
        return {"skipped": f"{method} has no world model or PRO"}
    task = registry.load_task(record["task"])
    planner = PlannerConfig.from_thresholds(task.thresholds, task.subtasks)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        imagined = model.world_model.sample(d["z"], d["s"], k, generator=gen)
        real, _ = model.pro.score(d["z"], d["future_seq"][:, None], planner.risk_weight, planner.completion_weight)
        fake, _ = model.pro.score(d["z"], imagined, planner.risk_weight, planner.completion_weight)
    gap = real[:, 0].float() - fake.float().mean(1)
    by = {int(t): d["subtask"] == t for t in sorted(set(d["subtask"].tolist())) if int((d["subtask"] == t).sum()) >= 10}
    return {"k": k, "episodes": episodes, "frames": int(len(gap)), "horizon_frames": cfg_steps * model.config.wm_stride,
            "advantage": round(float(gap.mean()), 4), "real_above_fraction": round(float((gap > 0).float().mean()), 3),
            "advantage_by_subtask": _per_subtask({t: [float(gap[m].mean())] for t, m in by.items()}),
            "real_above_fraction_by_subtask": _per_subtask({t: [float((gap[m] > 0).float().mean())] for t, m in by.items()}),
            "score_real": round(float(real.mean()), 4), "score_imagined": round(float(fake.mean()), 4)}


NEAR_GRASP_XY = 0.02
"""Hand-to-object distance in xy (m) under which a frame counts as near the grasp (:func:`grasp_error`)."""
NEAR_GRASP_Z = 0.04
"""Height of the hand above the object's centre (m) under which a frame counts as near the grasp."""


def _near_grasp(reader, rows: np.ndarray) -> np.ndarray:
    """Frames ``rows`` where the first arm's hand is open and near the first object (above it, within
    :data:`NEAR_GRASP_XY` in xy and :data:`NEAR_GRASP_Z` in height)."""
    from cortex_sdk.contract import ARM_ACTION_DIM  # an arm's gripper command is its last action entry

    names = list(reader.features[reader.feature_map.state]["names"])
    x = next(i for i, n in enumerate(names) if n.endswith(".ee.x"))  # the first arm's hand: .ee.x, .ee.y, .ee.z
    ee = np.asarray(reader.column(reader.feature_map.state))[rows, x:x + 3]
    obj = np.asarray(reader.column(reader.feature_map.environment_state))[rows][:, :3]
    gripper = np.asarray(reader.column(reader.feature_map.action))[rows, ARM_ACTION_DIM - 1]
    above = ee[:, 2] - obj[:, 2]
    near = np.linalg.norm(ee[:, :2] - obj[:, :2], axis=1) < NEAR_GRASP_XY
    return near & (above > 0) & (above < NEAR_GRASP_Z) & (gripper < 0.4)


def grasp_error(run: Path, method: str, seeds: list[int], k: int | None = None) -> dict:
    """Offline and closed-loop grasp precision (the module docstring); ``k`` candidates per decision (default:
    the task's)."""
    from cortex_sdk import registry
    from cortex_sdk.data.features import camera_names
    from cortex_sdk.planning import Planner, PlannerConfig
    from cortex_sdk.runtime import DeployConfig, LocalPolicy, SimBackend, deploy
    from cortex_sdk.sim.expert import closing_direction, object_yaw
    from cortex_sdk.training import load_action_normalizer, load_model
    from cortex_sdk.training.data import TrainingData

    model, c = load_model(run / method)
    actions = load_action_normalizer(c)
    data = TrainingData(c.record["dataset"]["root"], model.config, 0.1, 0)
    if data.reader.feature_map.environment_state is None:
        return {"skipped": "no observation.environment_state: the object's pose is unknown"}
    task = registry.load_task(c.record["task"])
    planner = Planner(model, PlannerConfig.from_thresholds(task.thresholds, task.subtasks, device="cpu",
                                                           action_temperature=0.0, **({} if k is None else {"k": k})))
    windows, clean, rows = _held_out_rows(data)
    rows = rows[_near_grasp(data.reader, rows)]
    errors = [torch.linalg.norm(chunk[:, -1, :2] - truth[:, -1, :2], dim=-1) * 1000
              for _, chunk, truth in _decided_chunks(planner, actions, data, windows, rows)]
    offline = torch.cat(errors).numpy()
    out = {"k": planner.config.k, "offline": {"episodes": len(clean), "frames": int(len(offline)),
                       "endpoint_xy_mm": round(float(offline.mean()), 2),
                       "endpoint_xy_p90_mm": round(float(np.percentile(offline, 90)), 2)}}
    if c.record["task"] != "pick_place":
        out["closed_loop"] = {"skipped": "the expert's grasp point is known for pick_place only"}
        return out
    from cortex_pick_place.expert import grasp_point
    from cortex_pick_place.scene import ITEM

    embodiment = registry.load_embodiment(c.record["embodiments"][0])
    trials = []
    # One policy and one backend for every trial, reseeded per trial, as cortex eval runs them.
    policy = LocalPolicy.from_checkpoint(run / method, task, seed=seeds[0], k=k, action_temperature=0.0,
                                         privileged_state=True)
    backend = SimBackend(embodiment, task)
    try:
        for seed in seeds:
            policy.generator.manual_seed(seed)  # each trial's decisions depend on its seed only
            state: dict = {"closed": None, "previous": 0.0}

            def on_tick(deployment, state=state):
                sim = deployment.backend.sim
                obs = sim.observe(render=False)
                command = float(obs.gripper_commands[0])
                if state["closed"] is None and command > 0.4 >= state["previous"]:
                    # The commanded position at this tick (the hand itself when no chunk is running).
                    target = obs.ee_poses[0][:2, 3]
                    if deployment.running is not None:
                        row0, targets = deployment.running
                        target = targets[min(deployment.tick - row0, len(targets) - 1), :2]
                    grasp, d = grasp_point(sim, 0), closing_direction(object_yaw(sim, ITEM.name))
                    error = 1000 * (target - grasp[:2])
                    centre = sim.data.body(ITEM.name).xpos[:2]
                    state["closed"] = {"along_mm": float(error @ d),
                                       "across_mm": float(error @ np.array([-d[1], d[0]])),
                                       "wall_shift_mm": float(1000 * (grasp[:2] - centre) @ d)}
                state["previous"] = command

            report = deploy(backend, policy, DeployConfig(seed=seed), cameras=camera_names(embodiment),
                            on_tick=on_tick)
            trials.append({"seed": seed, "success": bool(report.get("success")), **(state["closed"] or {})})
    finally:
        backend.close()
    closed = [t for t in trials if "along_mm" in t]

    def summary(ts: list[dict]) -> dict:
        along = np.array([t["along_mm"] for t in ts])
        return {"trials": len(ts), "success": sum(t["success"] for t in ts),
                "along_abs_mm": round(float(np.abs(along).mean()), 2) if len(ts) else None,
                "along_rms_mm": round(float(np.sqrt((along ** 2).mean())), 2) if len(ts) else None,
                "across_abs_mm": round(float(np.mean([abs(t["across_mm"]) for t in ts])), 2) if len(ts) else None}

    wall = [t for t in closed if abs(t["wall_shift_mm"]) > 3]
    out["closed_loop"] = {"seeds": [seeds[0], seeds[-1]], "never_closed": len(trials) - len(closed),
                          "all": summary(closed), "beside_walls": summary(wall),
                          "elsewhere": summary([t for t in closed if abs(t["wall_shift_mm"]) <= 3]),
                          "towards_centre_beside_walls_mm": round(float(np.mean(
                              [-t["along_mm"] * np.sign(t["wall_shift_mm"]) for t in wall])), 2) if wall else None,
                          "trials_detail": trials}
    return out


def replay(task_name: str, embodiment_name: str, seeds: list[int], work: Path) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_runtime_replay import _Replay, _TickedDeployment

    from cortex_sdk import registry
    from cortex_sdk.data.collect import CollectConfig, collect
    from cortex_sdk.models.config import preset
    from cortex_sdk.runtime import DeployConfig, SimBackend
    from cortex_sdk.runtime.log import DecisionLog
    from cortex_sdk.training.data import TrainingData

    out = work / "replay"
    episodes = []
    for seed in seeds:
        episodes += collect(CollectConfig(task=task_name, embodiment=embodiment_name, episodes=1, out=str(out),
                                          failure_rate=0.0, seed=seed, time_limit_s=20.0), progress=False).episodes
    data = TrainingData(out, preset("tiny"), 0.0, 0)
    backend = SimBackend(registry.load_embodiment(embodiment_name), registry.load_task(task_name))
    ok = []
    try:
        for index, expert in enumerate(episodes):
            if not expert.success:
                continue
            log = DecisionLog()
            _TickedDeployment(backend, _Replay(data, index), DeployConfig(seed=expert.seed, seconds=20.0), log).run()
            ok.append(bool(next(r for r in log.records if r["type"] == "end")["success"]))
    finally:
        backend.close()
    return {"clean_episodes": len(ok), "success": round(sum(ok) / max(1, len(ok)), 3),
            "failed_seeds": [e.seed for e, s in zip([e for e in episodes if e.success], ok) if not s]}


def head_rate(run: Path, method: str, work: Path) -> float:
    """Samples/s of a 60-step reactive head on ``RUN/encoder``'s cached latents (batch 256)."""
    from cortex_sdk.training import Checkpoint, FinetuneConfig, TrainConfig, finetune
    from cortex_sdk.training.metrics import MetricsLog

    record = Checkpoint.open(run / "encoder").record
    out = work / "head"
    finetune(record["dataset"]["root"], Checkpoint.open(run / method).record["task"], out, encoder=run / "encoder",
             train=TrainConfig(steps=60, batch_size=256, warmup_steps=2, save_every=60, val_batches=0, log_every=10,
                               progress=False, threads=1), objective=FinetuneConfig(stage="1", reactive=True))
    rates = [r["samples_per_s"] for r in MetricsLog(out).read() if r["split"] == "train"][1:]
    return round(float(np.median(rates)), 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a `cortex train` run directory")
    parser.add_argument("--method", default="reactive", help="checkpoint under RUN to diagnose (reactive or cortex)")
    parser.add_argument("--seeds", type=int, default=20, help="validation seeds for the home-pose endpoint")
    parser.add_argument("--seed-start", type=int, default=50000, help="first validation seed")
    parser.add_argument("--k", type=int, default=None, help="candidates per decision for grasp_error (default: the task's)")
    parser.add_argument("--replay", type=int, default=20, help="clean episodes to replay (0: skip)")
    parser.add_argument("--replay-seed-start", type=int, default=0)
    parser.add_argument("--only", default=None, help="comma-separated diagnostics to run (default: all)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    from cortex_sdk.training import Checkpoint

    record = Checkpoint.open(args.run / args.method).record
    task, embodiment = record["task"], record["embodiments"][0]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    results: dict = {"run": str(args.run), "method": args.method, "task": task, "embodiment": embodiment,
                     "observation": record["model"].get("observation_mode", "vision"), "code": commit,
                     "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                                 "torch": torch.__version__, "load_avg": list(os.getloadavg())}}
    timings = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name, fn in (("item_probe_cm", lambda: item_probe(args.run, args.method)),
                         ("home_endpoint", lambda: home_endpoint(
                             args.run, args.method, list(range(args.seed_start, args.seed_start + args.seeds)))),
                         ("chunk_error_cm", lambda: chunk_error(args.run, args.method)),
                         ("grasp_error", lambda: grasp_error(
                             args.run, args.method, list(range(args.seed_start, args.seed_start + args.seeds)), args.k)),
                         ("replay", lambda: replay(task, embodiment, list(range(
                             args.replay_seed_start, args.replay_seed_start + args.replay)), work)
                          if args.replay else {"skipped": True}),
                         ("head_samples_per_s", lambda: head_rate(args.run, args.method, work)),
                         *((("goal_error", lambda: goal_error(args.run, args.method)),
                            ("world_model_error_vs_no_change", lambda: world_model_error(args.run, args.method)),
                            ("candidate_spread_vs_noise_spread", lambda: candidate_spread(args.run, args.method)),
                            ("pro_real_vs_imagined", lambda: pro_real_vs_imagined(args.run, args.method)))
                           if not record["model"].get("reactive", False) else ())):
            if args.only and name not in args.only.split(","):
                continue
            start = time.perf_counter()
            results[name] = fn()
            timings[name] = round(time.perf_counter() - start, 1)
            print(f"{name}: {json.dumps(results[name])}", flush=True)
    results["seconds"] = timings
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
