"""Remote inference on loopback: round trip equals local planning, bad messages get errors, the server keeps serving."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from websockets.sync.client import connect

from cortex_sdk import registry
from cortex_sdk.data.collect import camera_names, state_names
from cortex_sdk.errors import ConfigError, ModelError
from cortex_sdk.runtime import DeployConfig, LocalPolicy, SimBackend, deploy, observation_packet
from cortex_sdk.runtime.serve import PolicyServer, RemotePolicy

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
        assert health["checkpoint"] == str(checkpoint) and health["task"] == "pick_place" and health["k"] == 2
        result = client.plan(packet)
        assert result.chunk.shape == (12, 20) and np.all(np.isfinite(result.chunk)) and len(result.scores) == 2
        # The trained policy's relative actions are small (centimetres), unlike an untrained model's.
        assert np.abs(result.chunk[:, :3]).max() < 0.2
        client.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
