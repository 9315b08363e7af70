"""URDF assembly and model agreement: Pinocchio and MuJoCo give the same end-effector poses."""

import mujoco
import numpy as np
import pytest

from cortex_dual_ur import DualUR
from cortex_humanoid import Humanoid
from cortex_single_ur import SingleUR
from cortex_sdk.errors import URDFError
from cortex_sdk.robots.urdf import FixedFrame, URDFPart, assemble_urdf, find_urdf, load_pinocchio

EMBODIMENTS = {"single_ur": SingleUR, "dual_ur": DualUR, "humanoid": Humanoid}


@pytest.fixture(scope="module", params=sorted(EMBODIMENTS))
def emb(request):
    return EMBODIMENTS[request.param]()


def _random_q(emb, rng, n):
    lim = emb.limits.joints
    return rng.uniform(lim.lower, lim.upper, size=(n, lim.size))


def _mj_ee(model, data, emb, q):
    for name, value in zip(emb.joint_names, q):
        data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, data)
    out = []
    for arm in emb.arms:
        b = model.body(arm.ee_frame).id
        T = np.eye(4)
        T[:3, :3] = data.xmat[b].reshape(3, 3)
        T[:3, 3] = data.xpos[b]
        out.append(T)
    return np.stack(out)


def test_pinocchio_and_mujoco_agree_on_ee_poses(emb):
    """Both the IK kinematic model and the full simulation model, 50 random configurations each."""
    rng = np.random.default_rng(1)
    models = [emb.kinematic_model(), emb.mujoco_spec().compile()]
    worst_p = worst_r = 0.0
    for model in models:
        data = mujoco.MjData(model)
        for q in _random_q(emb, rng, 50):
            T_pin = emb.ee_poses(q)
            T_mj = _mj_ee(model, data, emb, q)
            worst_p = max(worst_p, np.abs(T_pin[:, :3, 3] - T_mj[:, :3, 3]).max())
            worst_r = max(worst_r, np.abs(T_pin[:, :3, :3] - T_mj[:, :3, :3]).max())
    assert worst_p < 1e-6, worst_p
    assert worst_r < 1e-6, worst_r


def test_joint_order_is_shared(emb):
    model = emb.kinematic_model()
    assert tuple(model.joint(i).name for i in range(model.njnt)) == emb.joint_names
    assert tuple(emb.pinocchio_model().names[1:]) == emb.joint_names


def test_home_tcp_inside_workspace_box(emb):
    for T in emb.ee_poses(emb.home_configuration):
        assert emb.limits.workspace.contains(T[:3, 3]), T[:3, 3]


def test_prefixed_parts_share_one_world():
    ur = "ur_description/urdf/ur5_robot.urdf"
    text = assemble_urdf(
        [URDFPart(ur, prefix="a_", base_xyz=(0, 0.5, 0), frames=(FixedFrame("a_tip", "tool0", (0, 0, 0.1)),)),
         URDFPart(ur, prefix="b_", base_xyz=(0, -0.5, 0))]
    )
    model = load_pinocchio(text)
    assert model.nq == 12 and model.existFrame("a_tip") and model.existFrame("b_tool0")
    assert "package://" not in text


def test_assembly_errors_name_the_problem():
    with pytest.raises(URDFError, match="does not exist"):
        find_urdf("ur_description/urdf/no_such_robot.urdf")
    with pytest.raises(URDFError, match="locked joint 'knee'"):
        assemble_urdf([URDFPart("ur_description/urdf/ur5_robot.urdf", locked_joints=("knee",))])
    with pytest.raises(URDFError, match="share a prefix"):
        assemble_urdf([URDFPart("ur_description/urdf/ur5_robot.urdf")] * 2)


def test_sim_model_has_servos_grippers_cameras_sensors(emb):
    model = emb.mujoco_spec().compile()
    for name in emb.joint_names:
        act = model.actuator(name)
        assert model.actuator_biastype[act.id] == mujoco.mjtBias.mjBIAS_AFFINE  # a position servo
    for arm in emb.arms:
        assert model.actuator(arm.gripper.actuator).id >= 0
        assert model.camera(arm.camera.name).id >= 0
        for s in (*arm.gripper.touch_sensors, f"{arm.force_torque_sensor}_force", f"{arm.force_torque_sensor}_torque"):
            assert model.sensor(s).id >= 0
    assert np.all(model.body_gravcomp[1:] == 1.0)
