"""peers/train_lerobot.py: the LeRobot train config gives ACT / Diffusion Policy the observations of Cortex's modes.

LeRobot itself lives in .venv-peers (`make peers`), not in this suite's environment; what is checked here is
the config it is handed, built from the features a collection records.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("train_lerobot", ROOT / "peers" / "train_lerobot.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The meta/info.json that `cortex collect` writes for pick_place on single_ur (its real spec and objects)."""
    from cortex_sdk import registry
    from cortex_sdk.data.features import collection_spec
    from cortex_sdk.sim.env import Simulation
    from cortex_sdk.sim.scene import SimConfig

    embodiment, task = registry.load_embodiment("single_ur"), registry.load_task("pick_place")
    sim = Simulation(embodiment, task, SimConfig(render=False, observation_mode="state"))
    try:
        spec = collection_spec(embodiment, task, 96, sim.object_names)
    finally:
        sim.close()
    root = tmp_path_factory.mktemp("peers") / "data"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "features": spec.features()}))
    return root


def test_state_mode_reads_state_and_object_poses_and_no_camera(dataset, tmp_path):
    config = _module().train_config(dataset, "act", "state", tmp_path / "out", "cpu")
    features = json.loads((dataset / "meta" / "info.json").read_text())["features"]
    inputs = config["policy"]["input_features"]
    assert set(inputs) == {"observation.state", "observation.environment_state"}
    assert inputs["observation.environment_state"] == {
        "type": "ENV", "shape": features["observation.environment_state"]["shape"]}
    assert config["policy"]["output_features"]["action"]["shape"] == features["action"]["shape"] == [20]
    assert config["dataset"]["root"] == str(dataset.resolve()) and config["wandb"] == {"enable": False}


def test_vision_mode_reads_state_and_cameras_never_the_object_poses(dataset, tmp_path):
    config = _module().train_config(dataset, "diffusion", "vision", tmp_path / "out", "cpu")
    inputs = config["policy"]["input_features"]
    cameras = {k for k in inputs if k.startswith("observation.images.")}
    assert cameras and "observation.environment_state" not in inputs
    assert all(inputs[k]["type"] == "VISUAL" and inputs[k]["shape"][0] == 3 for k in cameras)
    assert config["policy"]["pretrained_backbone_weights"] is None  # no download at run time
