"""Recorded expert actions through the deploy path reproduce the expert (issue #8/#10 regression).

No learning: a "policy" that answers each decision with the training window of
the recorded episode at the decision's tick (relative to the end-effector pose
at that tick, normalised and un-normalised by the training normaliser) runs in
the real deploy loop (``Deployment``, ``SimBackend``, the mapper, MuJoCo) from
the episode's seed. Before the fix the loop restarted the IK of every chunk
from the measured joints, which lag the running plan by several ticks; the
recorded targets then looked several ticks away, the velocity-limited IK traded
position for orientation and the arm moved the wrong way (back and forth above
the table, never reaching the item). A second cause (11 of 20 seeds replayed
before it was fixed): each chunk was made absolute at the measured pose, which
lags the running plan's targets by centimetres while moving, so every chunk
boundary stepped the target by the lag difference and the lag grew. It started
with the first chunk, which skipped the rows of the ticks it took to plan while
the robot rested; now a chunk planned at rest starts at its row 0
(runtime/loop.py, *At rest*).
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from cortex_sdk import registry  # noqa: E402
from cortex_sdk.control.actions import to_absolute, to_relative  # noqa: E402
from cortex_sdk.data.collect import CollectConfig, collect  # noqa: E402
from cortex_sdk.models.config import preset  # noqa: E402
from cortex_sdk.runtime import DeployConfig, SimBackend  # noqa: E402
from cortex_sdk.runtime.log import DecisionLog  # noqa: E402
from cortex_sdk.runtime.loop import Deployment  # noqa: E402
from cortex_sdk.runtime.policy import PlanResult  # noqa: E402
from cortex_sdk.training.data import TrainingData  # noqa: E402

SEED = 3
"""A clean pick_place episode (the expert places the item in about 6 s). One seed is enough for the
mid-plan test below: it checks that a chunk loaded again continues the same IK path, a deterministic
property of the mapper that no seed can pass by luck."""


@pytest.fixture(scope="module")
def backend():
    b = SimBackend(registry.load_embodiment("single_ur"), registry.load_task("pick_place"))
    yield b
    b.close()


def test_a_chunk_loaded_mid_plan_continues_it(backend):
    """The expert's chunk, cut after 6 ticks and loaded again from there, follows the same IK path."""
    sim, task = backend.sim, backend.task
    obs = backend.reset(SEED)
    chunk = np.asarray(task.expert(sim, sim.rng, None)(obs), dtype=float)
    first = backend.command(chunk)
    absolute = to_absolute(chunk, obs.ee_poses)
    cut = 6
    for _ in range(cut):
        backend.step()
    again = backend.command(to_relative(absolute[cut - 1:], backend.ee_poses()), skip=1)
    ahead = min(again.horizon, first.horizon - cut)
    assert ahead >= 3
    gap = np.linalg.norm(again.reached[:ahead, 0, :3, 3] - first.reached[cut:cut + ahead, 0, :3, 3], axis=-1)
    # Restarting from the measured joints missed the continuation by 3-4 cm at its first tick.
    assert gap.max() < 2e-3, gap


class _Replay:
    """Answers a decision at tick ``t`` with the recorded training window at ``t`` (no learning)."""

    def __init__(self, data: TrainingData, episode: int) -> None:
        self.data, (self.start, self.end) = data, data.reader.bounds[episode]
        self.normalizer = data.action_normalizer(1e-3)
        self.tick = 0

    def plan(self, packet):
        t = min(self.start + self.tick, self.end - 1)
        rel = self.data.relative_actions(torch.tensor([t]))[0]
        chunk = self.normalizer.unnormalize(self.normalizer.normalize(rel)).double().numpy()
        return PlanResult(chunk=chunk, chosen=None, scores=None, candidates=None, advantage=None, indicator=None,
                          subtask=0, timings_ms={})

    def health(self):
        return {"k": None}

    def close(self):
        pass


class _TickedDeployment(Deployment):
    def _submit(self, pool):
        self.policy.tick = self.tick  # the decision's observation tick (one decision in flight at a time)
        super()._submit(pool)


REPLAY_SEEDS = (0, 1, 3, 4, 7, 10)
"""Seeds 1, 4, 7 and 10 failed the replay before a chunk planned at rest started at its row 0."""


@pytest.mark.slow
def test_recorded_actions_through_the_deploy_path_reproduce_the_expert(tmp_path, backend):
    out = tmp_path / "ds"
    collected = []
    for seed in REPLAY_SEEDS:
        result = collect(CollectConfig(task="pick_place", embodiment="single_ur", episodes=1, out=str(out),
                                       failure_rate=0.0, seed=seed, time_limit_s=15.0), progress=False)
        collected.append(result.episodes[0])
    assert all(e.success for e in collected)
    data = TrainingData(out, preset("tiny"), 0.0, 0)
    assert data.reader.num_episodes == len(REPLAY_SEEDS)
    reproduced = []
    for episode, expert in enumerate(collected):
        log = DecisionLog()
        _TickedDeployment(backend, _Replay(data, episode), DeployConfig(seed=expert.seed, seconds=15.0), log).run()
        end = next(r for r in log.records if r["type"] == "end")
        loaded = [r for r in log.records if r["type"] == "decision" and r.get("outcome") == "loaded"]
        assert loaded and all(r["offset"] >= 1 for r in loaded)
        reproduced.append(end["success"] and end["completion_time_s"] < 1.2 * expert.sim_time_s + 1.0)
    # Measured 19 of 20 over seeds 0-19 (11 of 20 before; `benchmarks/policy.py`, seed 5 fails): a rate, so
    # one unlucky seed cannot hide a regression.
    assert sum(reproduced) >= len(REPLAY_SEEDS) - 1, reproduced
