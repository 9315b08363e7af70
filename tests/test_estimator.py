"""The object-state estimator: its frame maths, its training on real demonstrations, and a state-mode
policy deployed through it (the packet's privileged poses replaced by the estimate)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from cortex_sdk import registry  # noqa: E402
from cortex_sdk.control.rotations import matrix_to_rot6d, rot6d_to_matrix  # noqa: E402
from cortex_sdk.data.collect import CollectConfig, collect  # noqa: E402
from cortex_sdk.data.features import camera_names, state_names  # noqa: E402
from cortex_sdk.data.format import ENV_STATE_KEY  # noqa: E402
from cortex_sdk.data.reader import open_dataset  # noqa: E402
from cortex_sdk.errors import CheckpointMismatchError, ConfigError, CortexError, DatasetError, ModelError  # noqa: E402
from cortex_sdk.models.estimator import (EstimatorConfig, ObjectStateEstimator, estimate_error,  # noqa: E402
                                         fold_yaw, half_turned, symmetric_pose_loss)
from cortex_sdk.runtime import LocalPolicy  # noqa: E402
from cortex_sdk.runtime.policy import PlanResult, observation_packet  # noqa: E402
from cortex_sdk.sim.env import SimConfig, Simulation  # noqa: E402
from cortex_sdk.training.estimator import (CAMERA_RATIO_MIN, EstimatorData, EstimatorTrainConfig,  # noqa: E402
                                           camera_check, camera_warning, end_effector_columns, load_estimator,
                                           regression_loss, train_estimator, validation_report)

DEMO = Path(__file__).resolve().parent.parent / "scripts" / "demo_checkpoint" / "pick_place_single_ur_state"


def _random_rotations(n: int, rng: np.random.Generator) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.from_numpy(rng.normal(size=(n, 3, 3))))
    return q * torch.sign(torch.linalg.det(q))[:, None, None]  # proper rotations


def test_gripper_frame_round_trip_is_exact():
    rng = np.random.default_rng(0)
    net = ObjectStateEstimator(EstimatorConfig(state_dim=12, objects=2))
    n = 16
    state = torch.zeros(n, 12, dtype=torch.float64)
    state[:, :3] = torch.from_numpy(rng.normal(size=(n, 3)))
    state[:, 3:9] = matrix_to_rot6d(_random_rotations(n, rng))
    poses = torch.cat([torch.from_numpy(rng.normal(size=(n, 2, 3))),
                       matrix_to_rot6d(_random_rotations(2 * n, rng)).reshape(n, 2, 6)], -1).flatten(1)
    gripper = net.to_gripper(poses, state)
    assert torch.allclose(net.to_world(gripper, state), poses, atol=1e-9)
    # An object at the end effector is at the gripper frame's origin, with the relative rotation R_ee^T R.
    at_ee = poses.clone().reshape(n, 2, 9)
    at_ee[:, 0, :3] = state[:, :3]
    assert torch.allclose(net.to_gripper(at_ee.flatten(1), state).reshape(n, 2, 9)[:, 0, :3],
                          torch.zeros(n, 3, dtype=poses.dtype), atol=1e-9)


def test_a_half_turned_twin_is_the_same_pose_and_the_estimate_is_folded_into_the_scenes_yaw_range():
    yaws = torch.tensor([-3.0, -1.6, -0.3, 0.0, 1.5, 1.6, 3.1], dtype=torch.float64)
    rotation = torch.zeros(len(yaws), 3, 3, dtype=torch.float64)
    rotation[:, 0, 0], rotation[:, 0, 1], rotation[:, 1, 0], rotation[:, 1, 1] = yaws.cos(), -yaws.sin(), yaws.sin(), yaws.cos()
    rotation[:, 2, 2] = 1.0
    poses = torch.cat([torch.randn(len(yaws), 3, dtype=torch.float64), matrix_to_rot6d(rotation)], -1)
    twin = half_turned(poses)
    assert torch.equal(twin[:, :3], poses[:, :3])
    # R R_z(pi): the same z axis, x and y reversed.
    turned = rot6d_to_matrix(twin[:, 3:])
    assert torch.allclose(turned[..., 2], rotation[..., 2]) and torch.allclose(turned[..., :2], -rotation[..., :2])
    folded = fold_yaw(poses)
    folded_yaw = torch.atan2(folded[:, 4], folded[:, 3])
    assert bool(((folded_yaw >= -torch.pi / 2) & (folded_yaw < torch.pi / 2)).all())
    assert torch.allclose(torch.remainder(folded_yaw - yaws + torch.pi / 2, torch.pi), torch.full_like(yaws, torch.pi / 2))
    # The loss is indifferent to which twin the net predicts, and counts positions in full.
    assert symmetric_pose_loss(twin, poses, twin, regression_loss) == 0.0
    assert symmetric_pose_loss(poses, poses, twin, regression_loss) == 0.0
    assert symmetric_pose_loss(poses + torch.tensor([1.0] + [0.0] * 8, dtype=torch.float64), poses, twin,
                               regression_loss) > 0.0


def _pose(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([x, y, z, c, s, 0.0, -s, c, 0.0])  # 6D columns [R11 R21 R31 R12 R22 R32] of Rz(yaw)


def test_estimate_error_measures_position_yaw_and_reach_and_counts_a_half_turn_as_no_error():
    truth = _pose(0.50, 0.10, 0.04, 80.0)
    estimate = _pose(0.51, 0.10, 0.05, -95.0)  # 1 cm off in x and z; -95 degrees is 85's half-turned twin
    (err,) = estimate_error(estimate, truth, gripper=[0.50, 0.13, 0.30])
    assert err == {"xy_cm": pytest.approx(1.0), "z_cm": pytest.approx(1.0), "yaw_deg": pytest.approx(5.0),
                   "gripper_cm": pytest.approx(3.0)}
    (strict,) = estimate_error(estimate, truth, gripper=[0.50, 0.13, 0.30], half_turn_symmetric=False)
    assert strict["yaw_deg"] == pytest.approx(175.0)
    two = estimate_error(np.concatenate([truth, estimate]), np.concatenate([truth, truth]), gripper=[0, 0, 0])
    assert two[0]["xy_cm"] == 0.0 and two[1]["xy_cm"] == pytest.approx(1.0)
    with pytest.raises(ModelError, match="compare like with like"):
        estimate_error(estimate, np.concatenate([truth, truth]), gripper=[0, 0, 0])


def test_a_deployment_logs_how_far_the_estimate_is_from_the_simulations_poses(tmp_path):
    from cortex_sdk.runtime.backends import SimBackend
    from cortex_sdk.runtime.log import read_log, summarize
    from cortex_sdk.runtime.loop import DeployConfig, deploy

    task, embodiment = registry.load_task("pick_place"), registry.load_embodiment("single_ur")
    policy = LocalPolicy.from_checkpoint(DEMO, task, action_temperature=0.0)  # the attached estimator
    backend = SimBackend(embodiment, task)
    try:
        report = deploy(backend, policy, DeployConfig(seed=50000, seconds=0.5), log_path=tmp_path / "log.jsonl",
                        cameras=camera_names(embodiment))
        truth = backend.sim.observe(render=False).environment_vector()  # the item has not been touched yet
    finally:
        backend.close()
    decisions = [r for r in read_log(tmp_path / "log.jsonl") if r.get("type") == "decision"]
    assert decisions and all("estimate_error" in d for d in decisions)
    for d in decisions:  # each logged error is the estimate against the simulation's pose at that decision
        (err,) = d["estimate_error"]
        assert err["xy_cm"] == pytest.approx(100 * np.linalg.norm(np.subtract(d["estimate"][:2], truth[:2])), abs=2e-3)
    summary = report["estimate_error"]
    assert summary == summarize(tmp_path / "log.jsonl")["estimate_error"]
    assert summary["samples"] == len(decisions) and summary["xy_cm"]["max"] < 5.0  # the shipped estimator, at home


def test_end_effector_columns_are_found_by_name_or_refused():
    names = ["a.pos", "arm.ee.x", "arm.ee.y", "arm.ee.z", *[f"arm.ee.r{i}" for i in (11, 21, 31, 12, 22, 32)]]
    assert end_effector_columns(names) == ((1, 2, 3), (4, 5, 6, 7, 8, 9))
    with pytest.raises(DatasetError, match="end-effector pose columns"):
        end_effector_columns(["a.pos", "b.pos"])


@pytest.fixture(scope="module")
def estimator_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("estimator")
    data = root / "data"
    collect(CollectConfig(task="pick_place", embodiment="single_ur", episodes=4, out=str(data), failure_rate=0.0,
                          seed=0, workers=2, time_limit_s=10.0, camera_size=32), progress=False)
    record = train_estimator(data, root / "estimator", EstimatorConfig(image_size=32),
                             EstimatorTrainConfig(steps=400, val_every=100, val_fraction=0.25))
    return data, root / "estimator", record


def test_the_estimator_learns_where_the_item_is_and_round_trips(estimator_run):
    data, path, record = estimator_run
    v = record["results"]["validation"]
    # On an episode it never saw, better than predicting the training episodes' mean item position.
    assert v["object_xy_rms_cm"] < 0.8 * record["results"]["mean_predictor_xy_rms_cm"], record
    assert set(v["by_gripper_distance_cm"]) <= {"held", "0-5", "5-15", "15-inf"}
    assert v["by_gripper_distance_cm"]["held"]["object_xy_rms_cm"] < v["object_xy_rms_cm"]  # it sees what it holds
    net = load_estimator(path)
    again = load_estimator(path)
    images = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    state = torch.randn(3, net.config.state_dim)
    assert torch.equal(net(images, state), again(images, state))
    assert net.config.camera == "arm_wrist_camera"  # the dataset's wrist camera, chosen by itself
    assert net.config.objects == 1 and net.config.state_dim == len(state_names(registry.load_embodiment("single_ur")))
    with pytest.raises(CheckpointMismatchError, match="'estimator'"):
        load_estimator(DEMO)  # a finetune checkpoint is not an estimator


def test_the_checkpoint_holds_the_final_weights_with_their_validation_curve(estimator_run):
    """No snapshot is picked on a handful of validation episodes (one such pick did not read its camera)."""
    data, path, record = estimator_run
    results = record["results"]
    assert [c["step"] for c in results["validation_curve"]] == [100, 200, 300, 400]
    assert results["validation"]["step"] == 400
    d = EstimatorData.load(data, load_estimator(path).config)
    rows = np.flatnonzero(np.isin(d.episode, record["dataset"]["val_episodes"]))
    again = validation_report(load_estimator(path), d, rows[:: max(1, len(rows) // 3000)])
    assert again["object_xy_rms_cm"] == results["validation"]["object_xy_rms_cm"]
    assert again["object_xy_rms_cm"] == results["validation_curve"][-1]["object_xy_rms_cm"]
    assert set(results["camera_check"]) == {"near_cm", "near_images_shuffled_cm", "ratio", "reads_camera"}


def test_the_camera_check_catches_an_estimator_that_ignores_its_camera(estimator_run):
    data, path, _ = estimator_run
    net = load_estimator(path)
    d = EstimatorData.load(data, net.config)
    rows = np.arange(len(d.episode))
    with torch.no_grad():  # constant image features: only the robot state is left to predict from
        net.trunk.out[0].weight.zero_()
    blind = camera_check(net, d, rows)
    assert blind["ratio"] == 1.0 and not blind["reads_camera"], blind
    line = camera_warning({"camera_check": blind}, "RUN/estimator")
    assert "RUN/estimator" in line and "cortex pretrain-estimator" in line and "attach-estimator" in line
    assert camera_warning({"camera_check": {**blind, "reads_camera": True}}, "RUN/estimator") is None
    assert camera_warning({}, "RUN/estimator") is None  # trained before the check existed
    assert CAMERA_RATIO_MIN > 1.0


def test_a_state_policy_plans_from_the_estimate_without_privileged_poses(estimator_run):
    _, path, _ = estimator_run
    task, embodiment = registry.load_task("pick_place"), registry.load_embodiment("single_ur")
    policy = LocalPolicy.from_checkpoint(DEMO, task, estimator=path, action_temperature=0.0)
    sim = Simulation(embodiment, task, SimConfig(render=True, camera_width=32, camera_height=32,
                                                 observation_mode="state"))
    try:
        obs = sim.reset(seed=7)
        packet = observation_packet(obs, embodiment.name, camera_names(embodiment))
        truth = packet.pop("environment_state")  # what a robot would not have
        policy.generator.manual_seed(0)
        result = policy.plan(packet)
        assert result.chunk.shape[1] == 20 and np.all(np.isfinite(result.chunk))
        assert policy.last_estimate.shape == truth.shape
        assert np.allclose(result.estimate, policy.last_estimate)  # what the decision log records
        assert PlanResult.from_dict(result.to_dict()).estimate == result.estimate  # and what serve sends
        # The estimate is the packet's object state now: the privileged truth, if sent, is ignored.
        policy.generator.manual_seed(0)  # the same imagined futures
        again = policy.plan({**packet, "environment_state": truth + 10.0})
        assert np.allclose(again.chunk, result.chunk, atol=1e-5)
        with pytest.raises(ModelError, match="arm_wrist_camera"):
            policy.plan({**packet, "images": {k: v for k, v in packet["images"].items() if k != "arm_wrist_camera"}})
    finally:
        sim.close()


def test_an_estimator_needs_a_state_checkpoint_and_a_local_method(estimator_run):
    _, path, _ = estimator_run
    embodiment = registry.load_embodiment("single_ur")
    vision = LocalPolicy.untrained("tiny", camera_names(embodiment), embodiment.name, 1, len(state_names(embodiment)))
    with pytest.raises(ModelError, match="reads no object state"):
        LocalPolicy(vision.model, estimator=load_estimator(path))
    from cortex_sdk.evaluation.protocol import EvalConfig

    with pytest.raises(ConfigError, match="--estimator"):
        EvalConfig(task="pick_place", embodiment="single_ur", out="x", method="expert", estimator=str(path))


def test_a_policys_rollouts_record_the_simulations_poses_and_train_the_estimator_beside_the_demonstrations(
        estimator_run, tmp_path):
    data, path, _ = estimator_run
    rollouts = tmp_path / "rollouts"
    config = CollectConfig(task="pick_place", embodiment="single_ur", episodes=1, out=str(rollouts), seed=60000,
                           time_limit_s=3.0, camera_size=32, policy=str(DEMO), estimator=str(path))
    result = collect(config, progress=False)
    assert not result.errors and result.frames >= 6
    reader = open_dataset(rollouts)
    assert reader.num_episodes == 1 and len(reader.column(ENV_STATE_KEY)) == result.frames
    # What the dataset records as the object's pose is the simulation's, not the estimate the policy acted on.
    task, embodiment = registry.load_task("pick_place"), registry.load_embodiment("single_ur")
    sim = Simulation(embodiment, task, SimConfig(render=False, observation_mode="state"))
    try:
        assert np.allclose(reader.column(ENV_STATE_KEY)[0], sim.reset(60000).environment_vector(), atol=1e-6)
    finally:
        sim.close()
    # Demonstrations and rollouts train one estimator, their episodes numbered on.
    record = train_estimator([data, rollouts], tmp_path / "est", EstimatorConfig(image_size=32),
                             EstimatorTrainConfig(steps=20, val_every=10, val_fraction=0.25))
    assert record["dataset"]["episodes"] == 5 and len(record["dataset"]["roots"]) == 2
    # Evaluation seeds must keep clear of the estimator's rollout seeds too, not only the head's.
    from cortex_sdk.evaluation.protocol import EvalConfig, check_seeds_disjoint, estimator_training_seeds

    assert [(r["start"], r["stop"]) for r in estimator_training_seeds(tmp_path / "est")] == [(0, 4), (60000, 60001)]
    evaluation = dict(task="pick_place", embodiment="single_ur", out=str(tmp_path / "eval"), checkpoint=str(DEMO),
                      estimator=str(tmp_path / "est"), trials=2)
    with pytest.raises(ConfigError, match=r"\[60000, 60001\)"):
        check_seeds_disjoint(EvalConfig(**evaluation, seed_start=59999))
    check_seeds_disjoint(EvalConfig(**evaluation, seed_start=100000))


def test_policy_rollouts_refuse_expert_options_and_a_bad_checkpoint_before_writing(estimator_run, tmp_path):
    _, path, _ = estimator_run
    base = dict(task="pick_place", embodiment="single_ur", episodes=1, camera_size=32)
    with pytest.raises(ConfigError, match="failure modes are the scripted expert's"):
        CollectConfig(**base, out=str(tmp_path / "a"), policy=str(DEMO), failure_rate=0.5)
    with pytest.raises(ConfigError, match="--policy"):
        CollectConfig(**base, out=str(tmp_path / "b"), estimator=str(path))
    with pytest.raises(CortexError, match="estimator"):  # an estimator is not a policy
        collect(CollectConfig(**base, out=str(tmp_path / "c"), policy=str(path)), progress=False)
    with pytest.raises(ConfigError, match="not 'dual_ur'"):
        collect(CollectConfig(task="pick_place", embodiment="dual_ur", episodes=1, camera_size=32,
                              out=str(tmp_path / "d"), policy=str(DEMO)), progress=False)
    assert not any((tmp_path / name).exists() for name in "abcd")


def test_eval_knows_when_a_state_checkpoint_would_plan_from_the_simulations_poses(estimator_run, tmp_path):
    from cortex_sdk.evaluation.protocol import EvalConfig, check_method

    _, path, _ = estimator_run
    base = dict(task="pick_place", embodiment="single_ur", out=str(tmp_path / "eval"), checkpoint=str(DEMO), trials=1)
    assert check_method(EvalConfig(**base)) is True  # privileged: results.json says so, stderr warns
    assert check_method(EvalConfig(**base, estimator=str(path))) is False
    assert not (tmp_path / "eval").exists()


def test_an_attached_estimator_travels_with_the_checkpoint_and_is_used_unless_privileged_state_is_asked(
        estimator_run, tmp_path):
    import json
    import shutil

    from cortex_cli.main import main
    from cortex_sdk.evaluation.protocol import EvalConfig, check_method, with_estimator
    from cortex_sdk.runtime.policy import resolve_estimator
    from cortex_sdk.training.estimator import attach_estimator, attached_estimator

    _, path, _ = estimator_run
    policy_dir = tmp_path / "cortex"
    shutil.copytree(DEMO, policy_dir, ignore=shutil.ignore_patterns("estimator", "curves.png"))
    assert attached_estimator(policy_dir) is None
    assert main(["attach-estimator", "--checkpoint", str(policy_dir), "--estimator", str(path)]) == 0
    attached = policy_dir / "estimator"
    assert attached_estimator(policy_dir) == attached and sorted(p.name for p in policy_dir.glob(".estimator*")) == []
    moved = tmp_path / "moved"
    shutil.move(policy_dir, moved)  # it travels with the checkpoint: no path back to the original estimator
    task = registry.load_task("pick_place")
    deployed = LocalPolicy.from_checkpoint(moved, task, action_temperature=0.0)
    assert deployed.description["estimator"] == str(moved / "estimator") and not deployed.plans_from_privileged_state
    images = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    state = torch.randn(2, deployed.estimator.config.state_dim)
    assert torch.equal(deployed.estimator(images, state), load_estimator(path)(images, state))  # the same weights
    assert LocalPolicy.from_checkpoint(moved, task, privileged_state=True).plans_from_privileged_state
    with pytest.raises(ConfigError, match="contradict"):
        resolve_estimator(moved, path, privileged_state=True)
    # Evaluation resolves it up front, so that the seed checks and results.json name what every trial used.
    base = dict(task="pick_place", embodiment="single_ur", out=str(tmp_path / "eval"), checkpoint=str(moved), trials=1)
    resolved = with_estimator(EvalConfig(**base))
    assert resolved.estimator == str(moved / "estimator") and check_method(resolved) is False
    assert check_method(with_estimator(EvalConfig(**base, privileged_state=True))) is True
    with pytest.raises(ConfigError, match="contradict"):
        EvalConfig(**base, estimator=str(path), privileged_state=True)
    assert main(["eval", "--task", "pick_place", "--embodiment", "single_ur", "--checkpoint", str(moved),
                 "--trials", "1", "--seed-start", "100000", "--time-limit", "1", "--camera-size", "32",
                 "--no-videos", "--quiet", "--temperature", "0", "--out", str(tmp_path / "eval")]) == 0
    results = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert results["estimator"] == str(moved / "estimator") and results["privileged_object_state"] is False
    # Attaching again replaces the copy whole; an estimator is not a policy to attach to, and nothing is written.
    attach_estimator(moved, path)
    assert attached_estimator(moved) == moved / "estimator"
    with pytest.raises(CortexError):
        attach_estimator(path, path)
    assert not (path / "estimator").exists()
