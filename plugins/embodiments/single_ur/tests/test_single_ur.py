import numpy as np

from cortex_cli.main import main
from cortex_single_ur import SingleUR
from cortex_sdk import registry


def test_cortex_plugins_check_passes(capsys):
    assert main(["plugins", "check", "single_ur"]) == 0
    assert "all checks passed" in capsys.readouterr().out


def test_registry_loads_the_plugin():
    emb = registry.load_embodiment("single_ur")
    assert isinstance(emb, SingleUR) and len(emb.arms) == 1
    assert emb.arms[0].ee_frame == "arm_tcp" and emb.arms[0].joints[0] == "shoulder_pan_joint"


def test_home_points_the_gripper_down_above_the_table():
    emb = SingleUR()
    T = emb.ee_poses(emb.home_configuration)[0]
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-6)  # approach axis straight down
    assert 0.25 < T[2, 3] < 0.45 and emb.limits.workspace.contains(T[:3, 3])
    assert np.all(emb.limits.joints.velocity <= np.pi)
