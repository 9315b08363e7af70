"""`cortex eval --remote`: a policy served over the remote-inference protocol, evaluated like a local checkpoint.

Real parts throughout: a real :class:`PolicyServer` on loopback serving the shipped demo checkpoint (or a freshly
initialised model), a real websocket client per trial, real MuJoCo trials through the deploy runtime.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cortex_sdk import registry
from cortex_sdk.data.features import camera_names, state_names
from cortex_sdk.errors import ConfigError
from cortex_sdk.evaluation import EvalConfig, protocol, run_evaluation
from cortex_sdk.evaluation.report import results_twin
from cortex_sdk.runtime import LocalPolicy, loop
from cortex_sdk.runtime.serve import TOKEN_ENV, PolicyServer

torch.set_num_threads(1)

DEMO = Path(__file__).resolve().parents[1] / "scripts" / "demo_checkpoint" / "pick_place_single_ur_state"
SEED = 100_000
CHARGED_S = 0.4
"""Latency charged for every decision in the comparison (12 ticks): the loop charges the measured wall latency
in robot time, and the two paths' latencies (30-60 ms here, the server's adds the socket) would otherwise fall
into different 33 ms ticks on a loaded machine and the trajectories part for that reason alone. It must exceed
every real decision: 0.15 s did not, once, with the suite sharing 2 cores with training (0.205 s)."""


@pytest.fixture
def fixed_latency(monkeypatch):
    """Charge :data:`CHARGED_S` per decision instead of the measured wall time (the decision itself is real)."""
    measured = loop._plan_timed

    def charged(policy, packet):
        result, error, latency = measured(policy, packet)
        assert latency < CHARGED_S * 0.9, f"a decision took {latency:.3f} s, too close to the charged {CHARGED_S} s"
        return result, error, CHARGED_S

    monkeypatch.setattr(loop, "_plan_timed", charged)


def _decisions(log: str) -> list[dict]:
    keep = ("index", "obs_tick", "ready_tick", "start_tick", "outcome", "chosen", "scores", "subtask", "skip")
    return [{k: r.get(k) for k in keep} for r in map(json.loads, Path(log).read_text().splitlines())
            if r.get("type") == "decision"]


def _untrained_server(**description) -> PolicyServer:
    emb, task = registry.load_embodiment("single_ur"), registry.load_task("pick_place")
    policy = LocalPolicy.untrained("tiny", camera_names(emb), emb.name, len(emb.arms), len(state_names(emb)), task,
                                   seed=3, k=1)
    policy.description.update(description)
    return PolicyServer(policy, "127.0.0.1", 0)


def test_a_served_checkpoint_repeats_the_local_trial_exactly(tmp_path, fixed_latency, monkeypatch):
    # A fresh in-process worker: a policy cached by an earlier evaluation in this process (same k, another
    # temperature) would otherwise act for the local path.
    monkeypatch.setattr(protocol, "_WORKER", {})
    common = dict(task="pick_place", embodiment="single_ur", trials=1, seed_start=SEED, time_limit_s=6.0,
                  videos=False, workers=1)
    local = run_evaluation(EvalConfig(out=str(tmp_path / "local"), checkpoint=str(DEMO), ks=(1,),
                                      action_temperature=0.0, **common), progress=False)
    # The server's planner starts its random stream at the trial's seed, as the local path reseeds its own.
    served = LocalPolicy.from_checkpoint(DEMO, registry.load_task("pick_place"), seed=SEED, k=1,
                                         action_temperature=0.0)
    served.description["train_seeds"] = {"start": 0, "stop": 200, "source": "demo dataset"}
    with PolicyServer(served, "127.0.0.1", 0) as server:
        remote = run_evaluation(EvalConfig(out=str(tmp_path / "remote"), method="remote", remote=server.url,
                                           **common), progress=False)
        # Every decision crossed the socket (one more may have been in flight when the trial ended).
        assert server.served - remote["trials"][0]["decisions"] in (0, 1)
    (lt,), (rt,) = local["trials"], remote["trials"]
    assert rt["method"] == "remote" and lt["method"] == "cortex"
    assert lt["decisions"] >= 10  # a real run: the comparison covers many chunks, not one
    different = {k: (lt[k], rt[k]) for k in lt if k not in ("method", "k", "log", "video", "wall_time_s")
                 and lt[k] != rt[k]}
    assert not different, different
    assert _decisions(lt["log"]) == _decisions(rt["log"])
    # What the server said it is, and the training seeds it stated, are in the results.
    assert remote["remote"]["url"] == server.url
    assert remote["remote"]["health"]["checkpoint"] == str(DEMO) and remote["remote"]["health"]["k"] == 1
    assert (remote["training_seeds"]["start"], remote["training_seeds"]["stop"]) == (0, 200)
    assert json.loads((tmp_path / "remote" / "results.json").read_text())["remote"]["url"] == server.url


def test_seeds_overlapping_the_stated_training_seeds_are_refused(tmp_path):
    with _untrained_server(train_seeds={"start": 0, "stop": 200}) as server:
        config = EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path / "e"), method="remote",
                            remote=server.url, trials=4, seed_start=198)
        with pytest.raises(ConfigError, match=r"overlap the training episodes' seeds \[0, 200\).*--seed-start >= 200"):
            run_evaluation(config, progress=False)
        assert not (tmp_path / "e").exists() and server.served == 0  # refused before any trial
    with _untrained_server(train_seeds={"start": 5}) as server:
        with pytest.raises(ConfigError, match="train_seeds .* must be"):
            run_evaluation(EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path / "m"),
                                      method="remote", remote=server.url, trials=1), progress=False)


def test_a_server_that_states_no_training_seeds_is_recorded_as_unchecked(tmp_path, capsys):
    with _untrained_server() as server:
        results = run_evaluation(EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), trials=1,
                                            method="remote", remote=server.url, time_limit_s=0.5, videos=False))
    assert results["training_seeds"]["checked"] is False
    assert "could not be checked" in results["training_seeds"]["why"]
    assert "could not be checked" in capsys.readouterr().err
    assert results["remote"]["health"]["untrained"] is True
    # The results twin of docs/results takes such a run, with no training seeds to report for it.
    twin = results_twin({"lerobot_act": tmp_path})
    assert twin["methods"]["lerobot_act"]["train_seeds"] is None and twin["train_seeds"] is None


def test_remote_settings_are_checked(tmp_path):
    base = dict(task="pick_place", embodiment="single_ur", out=str(tmp_path))
    with pytest.raises(ConfigError, match="one worker"):
        EvalConfig(**base, method="remote", remote="ws://127.0.0.1:1", workers=2)
    with pytest.raises(ConfigError, match="drop --checkpoint"):
        EvalConfig(**base, method="remote", remote="ws://127.0.0.1:1", checkpoint=str(DEMO))
    with pytest.raises(ConfigError, match="needs the policy server's URL"):
        EvalConfig(**base, method="remote")
    with pytest.raises(ConfigError, match="does not combine"):
        EvalConfig(**base, method="expert", remote="ws://127.0.0.1:1")
    with pytest.raises(ConfigError, match="cannot reach the policy server"):
        run_evaluation(EvalConfig(**base, method="remote", remote="ws://127.0.0.1:1"), progress=False)
    with _untrained_server(embodiments=["dual_ur"]) as server:
        with pytest.raises(ConfigError, match="serves dual_ur, not 'single_ur'"):
            run_evaluation(EvalConfig(**base, method="remote", remote=server.url), progress=False)


def test_cli_eval_remote_sends_its_token_and_keeps_it_out_of_the_results(tmp_path, capsys, monkeypatch):
    from cortex_cli.main import main

    token = "a-shared-token-of-24-chars"
    monkeypatch.setenv(TOKEN_ENV, "token-restored-after")  # the CLI sets it; the fixture restores it
    with _untrained_server() as server:
        server.token = token
        base = ["eval", "--task", "pick_place", "--embodiment", "single_ur", "--remote", server.url,
                "--trials", "1", "--time-limit", "0.5", "--no-videos", "--quiet"]
        assert main(base + ["--k", "2", "--out", str(tmp_path / "k")]) == 2
        assert "drop --k" in capsys.readouterr().err
        assert main(base[:5] + ["--baseline", "expert", "--token", token, "--out", str(tmp_path / "e")]) == 2
        assert "--token is the --remote server's" in capsys.readouterr().err
        assert main(base + ["--token", "wrong-token-of-20-chars", "--out", str(tmp_path / "w")]) == 2
        assert "refused the token" in capsys.readouterr().err
        assert main(base + ["--token", token, "--out", str(tmp_path / "ok"), "--json"]) == 0
        printed = json.loads(capsys.readouterr().out)
    assert printed["method"] == "remote" and len(printed["trials"]) == 1
    assert token not in (tmp_path / "ok" / "results.json").read_text()
