import mujoco
import numpy as np

from cortex_cli.main import main
from cortex_humanoid import LEG_JOINTS, Humanoid
from cortex_sdk.control.actions import encode_action


def test_cortex_plugins_check_passes(capsys):
    assert main(["plugins", "check", "humanoid"]) == 0
    assert "all checks passed" in capsys.readouterr().out


def test_fixed_base_arms_and_waist_with_grippers():
    emb = Humanoid()
    names = emb.joint_names
    assert len(names) == 17 and names[:3] == ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
    assert not set(LEG_JOINTS) & set(names)
    model = emb.mujoco_spec().compile()
    assert model.nq == 17 + 4  # arms and waist, plus two fingers per gripper; no free joint
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "left_rubber_hand") < 0
    for side in ("left", "right"):
        assert model.actuator(f"{side}_gripper").id >= 0


def test_home_grippers_point_down_inside_the_workspace():
    emb = Humanoid()
    for T in emb.ee_poses(emb.home_configuration):
        assert T[2, 2] < -0.99
        assert emb.limits.workspace.contains(T[:3, 3])


def test_reaching_forward_uses_the_waist():
    emb = Humanoid()
    mapper = emb.action_mapper()
    q0 = emb.home_configuration
    start = emb.ee_poses(q0)
    goal = start.copy()
    goal[:, 0, 3] = 0.29  # both hands near the front of the workspace
    q, ok = mapper.solve_pose(q0, goal)
    assert ok
    assert abs(q[2] - q0[2]) > 0.02  # waist pitch took part
    traj = mapper.map_chunk(q0, np.stack([encode_action(start, goal, [1.0, 1.0])] * 12))
    assert np.all(np.isfinite(traj.waypoints)) and traj.gripper[-1].tolist() == [1.0, 1.0]


def _torso_gap(emb, q):
    """Closest distance (m) between the left arm's body-clearance geoms and the torso at q."""
    model = emb.kinematic_model()
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    (arm, body), _ = emb.body_collision_groups()
    fromto = np.zeros(6)
    return min(mujoco.mj_geomDistance(model, data, a, b, 0.5, fromto) for a in arm for b in body)


def test_ik_keeps_the_arm_off_the_torso():
    import dataclasses

    goals = [(0.05, -0.05, 0.02), (0.05, 0.0, 0.2), (0.1, -0.2, 0.05)]  # left hand across or in front of the body
    config = Humanoid.default_config()
    # The control case also drops the shoulder-roll limits (which alone keep the upper arm out of the torso here).
    unlimited_roll = {n: r for n, r in config.position.items() if "shoulder_roll" not in n}
    for changes, check in ((dict(), lambda gap: gap >= 0.01),
                           (dict(body_links=(), position=unlimited_roll), lambda gap: gap < 0.0)):
        emb = Humanoid(dataclasses.replace(config, **changes))
        mapper = emb.action_mapper()
        q0 = emb.home_configuration
        for xyz in goals:
            goal = emb.ee_poses(q0)
            goal[0, :3, 3] = xyz
            q, _ = mapper.solve_pose(q0, goal)
            gap = _torso_gap(Humanoid(), q)
            assert check(gap), (changes, xyz, gap)  # without the limit the upper arm enters the torso


def test_joint_limits_keep_the_shoulder_and_wrist_links_apart():
    """At the shoulder-roll limit (any raised shoulder pitch) the roll link stays off the torso; at the
    wrist-pitch limits (any wrist yaw) the wrist's roll and yaw links stay apart: contacts the IK's clearances
    do not cover, which pressed with 580-1200 N in humanoid pick_place before these limits."""
    emb = Humanoid()
    model = emb.kinematic_model()
    data = mujoco.MjData(model)
    names, lim = emb.joint_names, emb.limits.joints
    fromto = np.zeros(6)

    def geoms(body):
        return [g for g in range(model.ngeom) if model.body(model.geom_bodyid[g]).name == body]

    def gap(q, a, b):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        return min(mujoco.mj_geomDistance(model, data, i, j, 0.5, fromto) for i in geoms(a) for j in geoms(b))

    q0 = emb.home_configuration
    for side, sign in (("left", 1.0), ("right", -1.0)):
        roll = names.index(f"{side}_shoulder_roll_joint")
        pitch = names.index(f"{side}_shoulder_pitch_joint")
        wrist_pitch, wrist_yaw = names.index(f"{side}_wrist_pitch_joint"), names.index(f"{side}_wrist_yaw_joint")
        limit_roll = lim.lower[roll] if sign > 0 else lim.upper[roll]
        for p in np.arange(-2.5, 0.01, 0.1):
            q = q0.copy()
            q[pitch], q[roll] = p, limit_roll
            assert gap(q, f"{side}_shoulder_roll_link", "torso_link") > 0.003, (side, p)
        for y in np.linspace(lim.lower[wrist_yaw], lim.upper[wrist_yaw], 13):
            for wp in (lim.lower[wrist_pitch], lim.upper[wrist_pitch]):
                q = q0.copy()
                q[wrist_pitch], q[wrist_yaw] = wp, y
                assert gap(q, f"{side}_wrist_roll_link", f"{side}_wrist_yaw_link") > 0.003, (side, wp, y)
