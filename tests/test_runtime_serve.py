"""Remote inference on loopback: round trip equals local planning, bad messages get errors, the server keeps serving."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from websockets.sync.client import connect

from cortex_sdk import registry
from cortex_sdk.data.features import camera_names, state_names
from cortex_sdk.errors import ConfigError, ModelError
from cortex_sdk.runtime import DeployConfig, LocalPolicy, SimBackend, deploy, observation_packet
from cortex_sdk.runtime.serve import PolicyServer, RemotePolicy, decode_packet, encode_packet

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def world():
    emb = registry.load_embodiment("single_ur")
    task = registry.load_task("pick_place")
    backend = SimBackend(emb, task)
    backend.reset(5)
    obs = backend.observe(render=True)
    packet = observation_packet(obs, emb.name, camera_names(emb))
    yield emb, task, backend, packet
    backend.close()


def _policy(emb, task):
    return LocalPolicy.untrained("tiny", camera_names(emb), emb.name, len(emb.arms), len(state_names(emb)), task,
                                 seed=11, k=2)


def test_round_trip_matches_local_planning_and_survives_bad_messages(world):
    emb, task, _, packet = world
    with PolicyServer(_policy(emb, task), "127.0.0.1", 0) as server:
        client = RemotePolicy(server.url)
        health = client.health()
        assert health["ok"] and health["k"] == 2 and health["served"] == 0
        remote = client.plan(packet)
        local = _policy(emb, task).plan(packet)  # same weights and seed, same packet
        np.testing.assert_allclose(remote.chunk, local.chunk, rtol=0, atol=1e-6)
        assert remote.chosen == local.chosen and remote.chunk.shape == (12, 20)
        assert remote.timings_ms["server_inference"] > 0
        # the count the recovery temperature reads survives the wire
        assert decode_packet(json.loads(json.dumps(encode_packet({**packet, "interventions": 3}))))["interventions"] == 3

        with connect(server.url) as raw:
            for bad, needle in [
                ("not json at all", "not JSON"),
                (json.dumps([1, 2]), "JSON object"),
                (json.dumps({"type": "teleport"}), "unknown request type"),
                (json.dumps({"type": "plan", "observation": {"images": {"scene": {"shape": [96, 96, 3],
                                                                                   "dtype": "uint8", "data": "!!"}}}}),
                 "base64"),
                (json.dumps({"type": "plan", "observation": {"images": {}, "embodiment": "single_ur",
                                                             "instruction": "x", "state": [float("nan")]}}), "finite"),
                (b"\x00\x01", "binary"),
            ]:
                raw.send(bad)
                reply = json.loads(raw.recv(timeout=10))
                assert reply["type"] == "error" and needle in reply["error"], (bad, reply)
            raw.send(json.dumps({"type": "health", "id": 7}))
            assert json.loads(raw.recv(timeout=10))["ok"]

        # An error reply reaches the client as a typed error; the connection and server carry on.
        broken = dict(packet, embodiment="no_such_robot")
        with pytest.raises(ModelError, match="policy server"):
            client.plan(broken)
        again = client.plan(packet)
        assert np.all(np.isfinite(again.chunk))
        health = client.health()
        assert health["served"] == 2 and health["errors"] >= 7
        client.close()


def test_deploy_through_the_server(world, tmp_path):
    emb, task, _, _ = world
    backend = SimBackend(emb, task)
    with PolicyServer(_policy(emb, task), "127.0.0.1", 0) as server:
        report = deploy(backend, RemotePolicy(server.url), DeployConfig(seconds=1.0), log_path=tmp_path / "r.jsonl",
                        cameras=camera_names(emb))
    backend.close()
    assert report["decisions"] >= 2 and report["outcomes"].get("loaded", 0) >= 1
    lines = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert lines[0]["policy"]["remote"] == server.url
    assert all("server_inference" in r["timings_ms"] for r in lines if r["type"] == "decision")


def test_unreachable_server_is_a_clear_error():
    with pytest.raises(ConfigError, match="must start with ws://"):
        RemotePolicy("http://127.0.0.1:1")
    with pytest.raises(ConfigError, match="cannot reach the policy server"):
        RemotePolicy("ws://127.0.0.1:1", timeout_s=1).health()


def test_cortex_serve_command_serves_the_shipped_checkpoint(world):
    import subprocess
    import sys
    from pathlib import Path

    _, _, _, packet = world
    checkpoint = Path(__file__).resolve().parent.parent / "scripts" / "demo_checkpoint" / "pick_place_single_ur_state"
    proc = subprocess.Popen([sys.executable, "-m", "cortex_cli.main", "serve", "--checkpoint", str(checkpoint),
                             "--port", "0"], stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert "serving" in line, line
        url = line.split(" on ")[-1].split(";")[0].strip()
        assert url.startswith("ws://127.0.0.1:")
        client = RemotePolicy(url, timeout_s=30)
        health = client.health()
        assert health["checkpoint"] == str(checkpoint) and health["task"] == "pick_place"
        assert health["k"] == registry.load_task("pick_place").thresholds.k == 4  # no --k: the task's own budget
        # The demo dataset's 200 episodes from seed 0: what `cortex eval --remote` keeps its seeds disjoint from.
        assert (health["train_seeds"]["start"], health["train_seeds"]["stop"]) == (0, 200)
        result = client.plan(packet)
        assert result.chunk.shape == (12, 20) and np.all(np.isfinite(result.chunk))
        assert len(result.scores) == health["k"]
        # The trained policy's relative actions are small (centimetres), unlike an untrained model's.
        assert np.abs(result.chunk[:, :3]).max() < 0.2
        client.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


# --------------------------------------------------------------------------- bad values, strict JSON, bounds


def _strict(reply: str) -> dict:
    """A reply parsed as strict JSON: a bare NaN or Infinity fails the test."""
    def refuse(name):
        raise AssertionError(f"reply holds a bare {name}: {reply[:200]}")
    return json.loads(reply, parse_constant=refuse)


def test_values_beyond_float32_are_refused_and_replies_are_strict_json(world):
    emb, task, _, packet = world
    from cortex_sdk.runtime.serve import encode_packet

    obs = encode_packet(packet)
    with PolicyServer(_policy(emb, task), "127.0.0.1", 0) as server, connect(server.url) as raw:
        for bad, needle in [
            ({**obs, "state": [1e308] * len(obs["state"])}, "not finite in float32"),  # was a plan reply full of NaN
            ({**obs, "force": [3.5e38] + [0.0] * 5}, "not finite in float32"),
            ({**obs, "environment_state": [-1e39] * 9}, "not finite in float32"),
            ({**obs, "interventions": -1}, "'interventions' must be a count"),
            ({**obs, "interventions": "two"}, "'interventions' must be a count"),
        ]:
            raw.send(json.dumps({"type": "plan", "id": 1, "observation": bad}))
            reply = _strict(raw.recv(timeout=30))
            assert reply["type"] == "error" and needle in reply["error"] and reply["id"] == 1, reply
        for text, needle in [('{"type": "plan", "observation": {"state": [NaN]}}', "NaN, which JSON does not allow"),
                             ('{"type": "plan", "observation": {"state": [-Infinity]}}', "-Infinity"),
                             ('{"type": "plan", "observation": {"state": [1e400]}}', "not finite in float64"),
                             (json.dumps({"type": "plan", "observation": {"state": list(range(70000))}}),
                              "more than 65536 numbers"),
                             (json.dumps({"type": "health", "id": {"nested": [1]}}), "'id' must be"),
                             ("[" * 100000 + "]" * 100000, "nests too deeply")]:
            raw.send(text)
            reply = _strict(raw.recv(timeout=30))
            assert reply["type"] == "error" and needle in reply["error"], (text[:60], reply)
        raw.send(json.dumps({"type": "plan", "observation": obs}))
        assert _strict(raw.recv(timeout=30))["type"] == "plan"  # the same connection still plans


def test_a_non_finite_chunk_is_an_error_reply_never_nan(world):
    emb, task, _, packet = world
    policy = _policy(emb, task)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.fill_(float("nan"))
    with PolicyServer(policy, "127.0.0.1", 0) as server:
        client = RemotePolicy(server.url, timeout_s=30)
        with pytest.raises(ModelError, match="non-finite chunk or score.*nothing was sent"):
            client.plan(packet)
        assert client.health()["served"] == 0
        client.close()


TOKEN = "s3cret-token-for-tests-0123"


def test_a_wrong_or_missing_token_is_refused_before_any_model_work(world, monkeypatch):
    from websockets.exceptions import InvalidStatus

    emb, task, _, packet = world
    policy = _policy(emb, task)
    calls = []
    plan = policy.plan
    monkeypatch.setattr(policy, "plan", lambda p: calls.append(1) or plan(p))
    with PolicyServer(policy, "127.0.0.1", 0, token=TOKEN) as server:
        for headers in (None, {"Authorization": "Bearer wrong-token-of-enough-length"}, {"Authorization": TOKEN}):
            with pytest.raises(InvalidStatus) as info:
                connect(server.url, additional_headers=headers, open_timeout=10)
            assert info.value.response.status_code == 401
        with pytest.raises(ConfigError, match="refused the token sent.*--token"):
            RemotePolicy(server.url, token="another-token-0123456789").plan(packet)
        monkeypatch.delenv("CORTEX_SERVE_TOKEN", raising=False)
        with pytest.raises(ConfigError, match="needs a token"):
            RemotePolicy(server.url).health()
        assert calls == [] and server.served == 0 and server.refused == 5
        # The right token, given or from the environment, plans.
        assert RemotePolicy(server.url, token=TOKEN, timeout_s=30).plan(packet).chunk.shape == (12, 20)
        monkeypatch.setenv("CORTEX_SERVE_TOKEN", TOKEN)
        assert RemotePolicy(server.url, timeout_s=30).health()["ok"]
        assert calls == [1]


def test_listening_beyond_loopback_needs_a_token_or_insecure(world):
    emb, task, _, _ = world
    policy = _policy(emb, task)
    for host in ("0.0.0.0", "", "::"):
        with pytest.raises(ConfigError, match="not loopback.*--token TOKEN.*--insecure"):
            PolicyServer(policy, host, 0)
    assert not PolicyServer(policy, "0.0.0.0", 0, token=TOKEN).loopback  # constructed, never started here
    PolicyServer(policy, "0.0.0.0", 0, insecure=True)
    assert PolicyServer(policy, "localhost", 0).loopback and PolicyServer(policy, "127.0.0.2", 0).loopback
    with pytest.raises(ConfigError, match="at least 16"):
        PolicyServer(policy, "0.0.0.0", 0, token="short")
    for port in (-1, 70000):
        with pytest.raises(ConfigError, match="not a TCP port"):
            PolicyServer(policy, "127.0.0.1", port)
    with pytest.raises(ConfigError, match="neither an IP address nor a name"):
        PolicyServer(policy, "999.1.1.1", 0)


def test_more_clients_than_the_bound_get_503(world):
    from cortex_sdk.runtime.serve import MAX_CONNECTIONS

    emb, task, _, _ = world
    import contextlib
    import time

    with PolicyServer(_policy(emb, task), "127.0.0.1", 0) as server:
        with contextlib.ExitStack() as held:
            for _ in range(MAX_CONNECTIONS):
                held.enter_context(connect(server.url))
            # The server counts a client when its handler thread starts, just after the handshake the
            # client returned from: wait until all are counted, or the next one can race past the gate.
            deadline = time.monotonic() + 10
            while server.connections < MAX_CONNECTIONS and time.monotonic() < deadline:
                time.sleep(0.01)
            assert server.connections == MAX_CONNECTIONS
            with pytest.raises(ConfigError, match="HTTP 503"):
                RemotePolicy(server.url).health()
        deadline = time.monotonic() + 10
        while server.connections and time.monotonic() < deadline:
            time.sleep(0.05)
        assert RemotePolicy(server.url).health()["ok"]


@pytest.mark.parametrize("argv, needle", [
    (["--host", "0.0.0.0"], "not loopback"),
    (["--port", "-1"], "must be in 0..65535"),
    (["--port", "70000"], "must be in 0..65535"),
    (["--host", "999.1.1.1"], "not a valid IP address"),
    (["--host", "0.0.0.0", "--token", "short"], "at least 16"),
    (["--threads", "0"], "--threads: 0 must be an integer >= 1"),
])
def test_cortex_serve_refuses_bad_settings_in_one_line(argv, needle, capsys):
    from cortex_cli.main import main

    try:
        code = main(["serve", "--checkpoint", "no/such/checkpoint", *argv])
    except SystemExit as exc:  # flag values are refused by argparse (cli/cortex_cli/args.py)
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and needle in err, err


def test_cortex_deploy_remote_sends_its_token(world, tmp_path, capsys, monkeypatch):
    from cortex_cli.main import main

    emb, task, _, _ = world
    monkeypatch.delenv("CORTEX_SERVE_TOKEN", raising=False)
    with PolicyServer(_policy(emb, task), "127.0.0.1", 0, token=TOKEN) as server:
        base = ["deploy", "--embodiment", "single_ur", "--task", "pick_place", "--remote", server.url,
                "--seconds", "0.5", "--log", str(tmp_path / "d.jsonl"), "--json"]
        assert main([*base, "--token", "not-the-servers-token-000"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and "HTTP 401" in err and "--token" in err, err
        assert server.served == 0
        assert main([*base, "--token", TOKEN]) == 0
        assert json.loads(capsys.readouterr().out)["decisions"] >= 1 and server.served >= 1
