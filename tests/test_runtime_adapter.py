"""The third-party adapter: absolute chunks become relative ones at the packet's poses; the documented example runs."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest

from cortex_sdk import registry
from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM
from cortex_sdk.control.actions import to_absolute
from cortex_sdk.control.rotations import matrix_to_rot6d
from cortex_sdk.data.features import camera_names, state_names
from cortex_sdk.errors import ModelError
from cortex_sdk.runtime import SimBackend, observation_packet
from cortex_sdk.runtime.adapter import PeerPolicy, packet_ee_poses, relative_chunk
from cortex_sdk.runtime.serve import PolicyServer, RemotePolicy

DOCS = Path(__file__).resolve().parents[1] / "docs" / "deploy.md"


def _packet(embodiment: str, seed: int = 100000):
    emb = registry.load_embodiment(embodiment)
    backend = SimBackend(emb, registry.load_task("pick_place" if embodiment == "single_ur" else "sorting"))
    try:
        backend.reset(seed)
        obs = backend.observe(render=True)
        return observation_packet(obs, emb.name, camera_names(emb)), np.array(obs.ee_poses)
    finally:
        backend.close()


def _random_relative(rng: np.random.Generator, n_arms: int, horizon: int = 8) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    chunk = np.zeros((horizon, ACTION_DIM))
    for a in range(n_arms):
        s = a * ARM_ACTION_DIM
        chunk[:, s:s + 3] = rng.uniform(-0.05, 0.05, (horizon, 3))
        chunk[:, s + 3:s + 9] = matrix_to_rot6d(Rotation.random(horizon, random_state=rng).as_matrix())
        chunk[:, s + 9] = rng.uniform(0, 1, horizon)
    return chunk


@pytest.mark.parametrize("embodiment", ["single_ur", "dual_ur"])
def test_relative_chunk_inverts_the_anchoring_at_the_packets_poses(embodiment):
    packet, poses = _packet(embodiment)
    np.testing.assert_allclose(packet_ee_poses(packet), poses, atol=1e-6)  # the state carries the poses (float32)
    n_arms = poses.shape[0]
    relative = _random_relative(np.random.default_rng(0), n_arms)
    absolute = to_absolute(relative, packet_ee_poses(packet))  # what a policy trained on `action` predicts
    back = relative_chunk(absolute, packet)
    np.testing.assert_allclose(back, relative, atol=1e-9)
    # The arms' width alone is accepted too, and absent arms' slots come back zero.
    np.testing.assert_allclose(relative_chunk(absolute[:, :ARM_ACTION_DIM * n_arms], packet), back, atol=1e-12)
    # A server without the plugins reads the poses by a dataset's state names: the same chunk.
    names = state_names(registry.load_embodiment(embodiment))
    np.testing.assert_allclose(relative_chunk(absolute, packet, names), back, atol=1e-12)
    assert not back[:, ARM_ACTION_DIM * n_arms:].any()
    with pytest.raises(ModelError, match=r"must be \(H, "):
        relative_chunk(absolute[:, :7], packet)
    with pytest.raises(ModelError, match="NaN"):
        relative_chunk(np.full_like(absolute, np.nan), packet)


def test_a_served_peer_reaches_the_world_target_it_predicts():
    """Targets fixed in the world, re-anchored at every packet: a wrong anchoring would drift or overshoot."""
    packet, poses = _packet("single_ur")
    goal = poses.copy()
    goal[0, :3, 3] += (0.03, -0.02, 0.04)

    def predict(_packet):
        return np.concatenate([goal[0, :3, 3], matrix_to_rot6d(goal[0, :3, :3]), [0.0]])[None].repeat(12, axis=0)

    from cortex_sdk.runtime import DeployConfig, deploy

    emb, task = registry.load_embodiment("single_ur"), registry.load_task("pick_place")
    backend = SimBackend(emb, task)
    with PolicyServer(PeerPolicy(predict, {"name": "fixed target"}), port=0) as server:
        client = RemotePolicy(server.url)
        assert client.health() == {"ok": True, "name": "fixed target", "served": 0, "errors": 0,
                                   "remote": server.url}
        report = deploy(backend, client, DeployConfig(seed=100000, seconds=2.0))
        client.close()
        assert server.errors == 0 and server.served >= 5
    end = backend.ee_poses()[0]
    backend.close()
    assert report["decisions"] >= 5
    assert np.linalg.norm(end[:3, 3] - goal[0, :3, 3]) < 0.005
    assert np.linalg.norm(end[:3, :3] - goal[0, :3, :3]) < 0.02


def test_the_documented_example_runs():
    text = DOCS.read_text()
    section = text.split("## Serving a third-party policy", 1)[1].split("\n## ", 1)[0]
    (example,) = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(example, str(DOCS), "exec"), {"__name__": "docs_example"})
    served, miss = re.fullmatch(r"served (\d+) chunks; the tool ended ([\d.]+) mm from its target\n",
                                printed.getvalue()).groups()
    assert int(served) >= 5 and float(miss) < 5.0
