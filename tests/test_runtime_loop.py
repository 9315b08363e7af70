"""The deploy loop in simulation: decisions logged, late and invalid chunks held on and counted."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from cortex_cli.main import main
from cortex_sdk import registry
from cortex_sdk.data.features import camera_names, state_names
from cortex_sdk.runtime import DeployConfig, LocalPolicy, SimBackend, chunk_problem, deploy, read_log, summarize
from cortex_sdk.runtime.log import DecisionLog
from cortex_sdk.runtime.loop import Deployment

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup():
    emb = registry.load_embodiment("single_ur")
    task = registry.load_task("pick_place")
    return emb, task


def _policy(emb, task, seed=0):
    return LocalPolicy.untrained("tiny", camera_names(emb), emb.name, len(emb.arms), len(state_names(emb)), task,
                                 seed=seed, k=3)


class _Wrapped:
    """A real planner behind a wrapper: health and close pass through to it."""

    policy: LocalPolicy

    def health(self):
        return self.policy.health()

    def close(self):
        pass


class Faulty(_Wrapped):
    """A real planner whose chosen decisions are corrupted (NaN) or delayed: fault injection, not a stand-in."""

    def __init__(self, policy, nan_at=(), slow_at=(), delay_s=0.6):
        self.policy, self.nan_at, self.slow_at, self.delay_s = policy, set(nan_at), set(slow_at), delay_s
        self.calls = 0

    def plan(self, packet):
        index = self.calls
        self.calls += 1
        result = self.policy.plan(packet)
        if index in self.nan_at:
            result.chunk[3, 1] = np.nan
        if index in self.slow_at:
            time.sleep(self.delay_s)
        return result


def test_seeded_deploy_completes_and_logs_every_decision(setup, tmp_path):
    emb, task = setup
    backend = SimBackend(emb, task)
    home = np.asarray(emb.home_configuration, dtype=float)
    commands = []
    log = tmp_path / "run.jsonl"
    report = deploy(backend, _policy(emb, task), DeployConfig(seed=3, seconds=2.0), log_path=log,
                    cameras=camera_names(emb), on_tick=lambda d: commands.append(d.backend.sim.joint_positions))
    backend.close()
    records = read_log(log)
    decisions = [r for r in records if r["type"] == "decision"]
    assert records[0]["type"] == "start" and records[-1]["type"] == "end" and records[-1]["ticks"] == 60
    assert report["decisions"] == len(decisions) >= 5
    loaded = [d for d in decisions if d["outcome"] == "loaded"]
    assert loaded, "no chunk was executed"
    for d in decisions:
        assert len(d["scores"]) == 3 and len(d["candidates"]) == 3 and 0 <= d["chosen"] < 3
        assert d["scores"][d["chosen"]] == max(d["scores"])
        assert {"encoder", "world_model", "pro", "policy", "inference"} <= set(d["timings_ms"])
        assert d["ready_tick"] > d["obs_tick"]
    for d in loaded:
        assert d["start_tick"] >= d["ready_tick"] and d["e2e_ms"] == pytest.approx(d["offset"] * 1000 / 30, abs=1e-3)
    # Planning overlapped execution: every decision after the first was requested while a chunk was running.
    # (A hold, e.g. a deadline miss on a loaded machine, leaves the robot at rest: its next request has no deadline.)
    holds = sum(1 for r in records if r["type"] == "event" and r["kind"] == "hold")
    assert sum(d["due_tick"] is not None for d in decisions[1:]) >= len(decisions) - 1 - holds
    # The robot moved and never left its joint limits.
    q = np.array(commands)
    lim = emb.limits.joints
    assert np.abs(q - home).max() > 1e-3
    assert np.all(q >= lim.lower - 1e-6) and np.all(q <= lim.upper + 1e-6)
    assert summarize(log)["decisions"] == report["decisions"]


def test_nan_chunk_is_held_on_and_counted(setup, tmp_path):
    emb, task = setup
    backend = SimBackend(emb, task)
    velocities = []
    report = deploy(backend, Faulty(_policy(emb, task), nan_at=(2,)), DeployConfig(seconds=2.0),
                    log_path=tmp_path / "nan.jsonl", cameras=camera_names(emb),
                    on_tick=lambda d: velocities.append((d.tick, d.backend.sim.data.qvel[:6].copy(),
                                                         d.backend.sim.joint_positions)))
    backend.close()
    records = read_log(tmp_path / "nan.jsonl")
    bad = [r for r in records if r["type"] == "decision" and r["index"] == 2][0]
    assert bad["outcome"] == "invalid" and "NaN" in bad["problem"]
    holds = [r for r in records if r["type"] == "event" and r["kind"] == "hold"]
    # One hold for the NaN chunk; any others are genuine deadline misses of this (shared, loaded) machine.
    assert [h["why"] for h in holds].count("invalid") == 1 and report["outcomes"]["invalid"] == 1
    assert report["holds"].get("late", 0) == report["deadline_misses"]
    # No NaN ever reached the robot, and it kept executing valid chunks afterwards.
    assert all(np.all(np.isfinite(q)) for _, _, q in velocities)
    assert report["outcomes"]["loaded"] >= 3


def test_late_chunk_holds_and_counts_a_deadline_miss(setup, tmp_path):
    emb, task = setup
    backend = SimBackend(emb, task)
    speeds = {}
    report = deploy(backend, Faulty(_policy(emb, task), slow_at=(2,), delay_s=0.8), DeployConfig(seconds=3.0),
                    log_path=tmp_path / "late.jsonl", cameras=camera_names(emb),
                    on_tick=lambda d: speeds.__setitem__(d.tick, float(np.abs(d.backend.sim.data.qvel[:6]).max())))
    backend.close()
    records = read_log(tmp_path / "late.jsonl")
    late = [r for r in records if r["type"] == "decision" and r["index"] == 2][0]
    assert late["late"] and late["ready_tick"] > late["due_tick"]
    # 0.8 s of planning is 24 ticks of robot time, whatever the simulation's own speed.
    assert late["ready_tick"] - late["obs_tick"] >= 24
    hold = [r for r in records if r["type"] == "event" and r["kind"] == "hold"]
    # Held when the chunk ran out, and again (still) when the late chunk turned out stale.
    whys = {h["tick"]: h["why"] for h in hold}
    assert whys[late["due_tick"]] == "late" and whys[late["ready_tick"]] == "stale"
    assert report["deadline_misses"] == sum(d["late"] for d in records if d["type"] == "decision") >= 1
    # The late chunk was stale on arrival (24 ticks > 12 actions): the robot held still, then replanned.
    assert late["outcome"] == "stale"
    assert speeds[late["ready_tick"]] < 0.02, "the robot was still moving at the end of the hold"
    per_min = 60 * report["deadline_misses"] / report["robot_seconds"]
    assert summarize(tmp_path / "late.jsonl")["deadline_misses_per_min"] == pytest.approx(per_min, rel=1e-3)


def test_chunk_problem_names_what_is_wrong():
    ok = np.zeros((4, 20))
    ok[:, 3:9] = [1, 0, 0, 0, 1, 0]
    assert chunk_problem(ok, 1, 0.4) is None
    far = ok.copy()
    far[2, 0] = 0.5
    assert "0.500 m translation" in chunk_problem(far, 1, 0.4)
    flat = ok.copy()
    flat[1, 3:9] = 0
    assert "degenerate" in chunk_problem(flat, 1, 0.4)
    assert "shape" in chunk_problem(np.zeros((3, 5)), 1, 0.4)


def test_cli_deploy_then_summary(tmp_path, capsys):
    log = tmp_path / "cli.jsonl"
    assert main(["deploy", "--embodiment", "single_ur", "--task", "pick_place", "--seconds", "1", "--k", "2",
                 "--log", str(log), "--viewer", "--json"]) == 0
    captured = capsys.readouterr()
    assert "no display" in captured.err and "freshly initialised" in captured.err
    assert main(["deploy", "summary", str(log), "--json"]) == 0
    import json

    summary = json.loads(capsys.readouterr().out)
    assert summary["k"] == 2 and summary["decisions"] >= 2 and summary["robot_seconds"] == pytest.approx(1.0, abs=0.05)
    assert main(["deploy", "summary", str(tmp_path / "missing.jsonl")]) == 2
    assert "does not exist" in capsys.readouterr().err


class Broken:
    """A planner that cannot plan (e.g. a server that went away)."""

    def plan(self, packet):
        raise RuntimeError("planner lost")

    def health(self):
        return {"ok": True, "k": None, "checkpoint": None}

    def close(self):
        pass


def test_failing_planner_holds_then_stops_with_the_reason(setup, tmp_path):
    from cortex_sdk.errors import CortexError

    emb, task = setup
    backend = SimBackend(emb, task)
    with pytest.raises(CortexError, match="3 decisions in a row failed.*planner lost"):
        deploy(backend, Broken(), DeployConfig(seconds=2.0), log_path=tmp_path / "broken.jsonl")
    backend.close()
    records = read_log(tmp_path / "broken.jsonl")
    assert [r["outcome"] for r in records if r["type"] == "decision"] == ["error"] * 3
    assert [r["why"] for r in records if r["type"] == "event"] == ["error"] * 3


def test_crossfade_hands_over_linearly_and_switches_the_gripper_once():
    from cortex_sdk.control.actions import crossfade

    old, new = np.zeros((5, 10)), np.zeros((5, 10))
    old[:, 3:9] = new[:, 3:9] = [1, 0, 0, 0, 1, 0]
    new[:, 0] = 0.05
    old[:, 9], new[:, 9] = 0.0, 1.0
    out = crossfade(old, new, 1)
    assert np.allclose(out[:, 0], 0.05 * np.arange(1, 6) / 6)  # w_i = (i + 1) / (n + 1)
    assert list(out[:, 9]) == [0, 0, 1, 1, 1]  # discrete: never half-closed


def test_a_new_chunk_is_crossfaded_into_the_running_one(setup):
    """Each chunk loaded while another runs blends the rows both cover; ``blend="none"`` blends none."""
    emb, task = setup
    blended = {}
    for blend in ("none", "crossfade"):
        backend = SimBackend(emb, task)
        log = DecisionLog()
        Deployment(backend, _policy(emb, task), DeployConfig(seed=2, seconds=3.0, blend=blend), log).run()
        backend.close()
        loaded = [r for r in log.records if r["type"] == "decision" and r.get("outcome") == "loaded"]
        assert len(loaded) >= 5
        # A chunk planned at rest (the first, or the first after a hold: on a loaded machine a decision can
        # miss its deadline) or ready only at its deadline has nothing running left to blend with; every other
        # arrives with rows of the running one still to go.
        blended[blend] = [(r["due_tick"] is None or r["ready_tick"] >= r["due_tick"], r.get("blended", 0))
                          for r in loaded]
    assert not any(n for _, n in blended["none"])
    assert blended["crossfade"][0] == (True, 0), blended
    assert all(n == 0 if rest else 1 <= n <= 6 for rest, n in blended["crossfade"]), blended
    assert sum(not rest for rest, _ in blended["crossfade"]) >= 4, blended


def test_the_loop_shortens_the_gil_switch_interval_while_it_runs_and_restores_it(setup):
    """The planner thread's torch ops each need the GIL back from the tick loop: a short switch interval while
    the loop runs (runtime.loop.PLANNER_SWITCH_INTERVAL_S), the caller's own after it, also when the run fails."""
    import sys

    from cortex_sdk.errors import CortexError
    from cortex_sdk.runtime.loop import PLANNER_SWITCH_INTERVAL_S

    emb, task = setup
    before = sys.getswitchinterval()
    seen = set()
    backend = SimBackend(emb, task)
    deploy(backend, _policy(emb, task), DeployConfig(seed=3, seconds=0.3), cameras=camera_names(emb),
           on_tick=lambda d: seen.add(sys.getswitchinterval()))
    assert len(seen) == 1 and seen.pop() == pytest.approx(PLANNER_SWITCH_INTERVAL_S) and PLANNER_SWITCH_INTERVAL_S < before
    assert sys.getswitchinterval() == before

    class Broken(Faulty):
        def plan(self, packet):
            raise RuntimeError("planner down")

    with pytest.raises(CortexError, match="in a row failed"):
        deploy(backend, Broken(_policy(emb, task)), DeployConfig(seed=3, seconds=5.0), cameras=camera_names(emb))
    backend.close()
    assert sys.getswitchinterval() == before


class IntoTheTable(_Wrapped):
    """A real planner whose chunks are replaced by a straight drive down (gripper open), so that the
    simulation's protective stop must re-home the arm; it records each packet's intervention count."""

    def __init__(self, policy):
        self.policy, self.counts = policy, []

    def plan(self, packet):
        self.counts.append(packet["interventions"])
        result = self.policy.plan(packet)
        result.chunk[:] = 0.0
        result.chunk[:, 2] = -0.03 * np.arange(1, result.chunk.shape[0] + 1)
        result.chunk[:, 3:9] = (1, 0, 0, 0, 1, 0)
        return result


def test_each_packet_carries_the_interventions_the_run_has_had(setup, tmp_path):
    """The planner's recovery temperature needs to know that the robot was re-homed: every packet sent
    after the n-th intervention says n, and the first ones 0."""
    emb, task = setup
    backend = SimBackend(emb, task)
    policy = IntoTheTable(_policy(emb, task))
    deploy(backend, policy, DeployConfig(seed=5, seconds=8.0), log_path=tmp_path / "stops.jsonl",
           cameras=camera_names(emb))
    backend.close()
    records = read_log(tmp_path / "stops.jsonl")
    stops = [r["tick"] for r in records if r["type"] == "event" and r["kind"] == "intervention"]
    decisions = [r for r in records if r["type"] == "decision"]
    assert len(stops) >= 2, "driving into the table must trigger interventions"
    assert decisions and len(policy.counts) >= len(decisions)  # the last request may still be in flight at the end
    for decision in decisions:
        assert policy.counts[decision["index"]] == sum(tick <= decision["obs_tick"] for tick in stops)
    assert policy.counts[0] == 0 and max(policy.counts) >= 2
