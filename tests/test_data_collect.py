"""`cortex collect`: real MuJoCo episodes of the scripted expert, real spawn workers, a real LeRobot v3.0 dataset."""

from __future__ import annotations

import os
import shutil
from collections import Counter

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from cortex_sdk import registry  # noqa: E402
from cortex_sdk.contract import ACTION_DIM, Intervention, InterventionCause  # noqa: E402
from cortex_sdk.control.actions import to_relative  # noqa: E402
from cortex_sdk.control.rotations import rot6d_to_matrix, rotation_error  # noqa: E402
from cortex_sdk.data import open_dataset  # noqa: E402
from cortex_sdk.data.collect import CollectConfig, collect  # noqa: E402
from cortex_sdk.data.episode import _failure_index, plan_episodes  # noqa: E402
from cortex_sdk.data.features import FAILURE_CAUSES, ee_poses_from_state, state_names  # noqa: E402
from cortex_sdk.errors import ConfigError, DatasetError, UnknownPluginError  # noqa: E402
from cortex_sdk.sim.telemetry import CHANNELS, StepTelemetry  # noqa: E402

TIME_LIMIT_S = 3.0
SEED = 5  # failure rate 0.5 from seed 5 plans: clean, wrong_bin, rushed_approach


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "ds"
    config = CollectConfig(task="pick_place", embodiment="single_ur", episodes=3, out=str(out), failure_rate=0.5,
                           workers=2, seed=SEED, time_limit_s=TIME_LIMIT_S)
    result = collect(config, progress=False)
    return config, result


def test_plan_is_seeded_per_episode_and_independent_of_workers():
    task = registry.load_task("pick_place")
    base = dict(task="pick_place", embodiment="single_ur", episodes=40, out="unused", failure_rate=0.5, seed=7)
    one = plan_episodes(CollectConfig(**base, workers=1), task.failure_modes)
    four = plan_episodes(CollectConfig(**base, workers=4), task.failure_modes)
    assert one == four
    assert [p.seed for p in one] == list(range(7, 47))
    injected = [p.failure for p in one if p.failure]
    assert 8 < len(injected) < 32 and set(injected) <= set(task.failure_modes)
    # A longer run starts with the same episodes: episode i does not depend on how many follow.
    assert plan_episodes(CollectConfig(**{**base, "episodes": 10}), task.failure_modes) == one[:10]
    assert all(p.failure is None for p in plan_episodes(CollectConfig(**{**base, "failure_rate": 0.0}), task.failure_modes))
    assert all(p.failure for p in plan_episodes(CollectConfig(**{**base, "failure_rate": 1.0}), task.failure_modes))


def test_bad_configuration_fails_with_the_field_and_the_fix(tmp_path):
    with pytest.raises(ConfigError, match="failure_rate"):
        CollectConfig(task="pick_place", embodiment="single_ur", episodes=1, out="x", failure_rate=1.5)
    with pytest.raises(ConfigError, match="episodes"):
        CollectConfig(task="pick_place", embodiment="single_ur", episodes=0, out="x")
    with pytest.raises(ConfigError, match="defines no failure modes"):
        plan_episodes(CollectConfig(task="t", embodiment="e", episodes=1, out="x", failure_rate=0.1), ())
    with pytest.raises(UnknownPluginError):
        collect(CollectConfig(task="no_such_task", embodiment="single_ur", episodes=1, out=str(tmp_path / "a")))


def test_failure_label_of_a_tick():
    from cortex_sdk.sim.env import StepRecord

    def record(drop=(), intervention=None):
        tele = StepTelemetry(gripper_object_contact=[False], grasp=[-1], drop=list(drop))
        return StepRecord(time_s=0.0, progress=0.0, subtask=0, telemetry=tele, joint_command=np.zeros(6),
                          gripper_command=np.zeros(1), intervention=intervention)

    labels = ("none", *FAILURE_CAUSES)
    assert _failure_index(record()) == 0
    assert labels[_failure_index(record(drop=[0]))] == "drop"
    hit = Intervention(InterventionCause.COLLISION, 1.0, "arm hit the table", "re-homed")
    assert labels[_failure_index(record(drop=[0], intervention=hit))] == "collision"  # the counted event wins


def test_collected_dataset_has_the_documented_features(collected):
    config, result = collected
    assert result.errors == [] and result.missing == [] and not result.interrupted
    reader = open_dataset(config.out)
    assert reader.num_episodes == 3 and reader.info["codebase_version"] == "v3.0"
    feats = reader.features
    emb = registry.load_embodiment("single_ur")
    for cam in ("arm_wrist_camera", "scene"):
        assert feats[f"observation.images.{cam}"]["dtype"] == "video"
        assert feats[f"observation.images.{cam}"]["shape"] == [96, 96, 3]
    assert feats["observation.state"]["shape"] == [2 * 6 + 9 + 1]
    assert feats["observation.state"]["names"] == state_names(emb)
    assert feats["observation.force"]["shape"] == [6]
    assert feats["action"]["shape"] == [ACTION_DIM]
    # The state observation mode's privileged object poses: the item's position and 6D rotation.
    env = feats["observation.environment_state"]
    assert env["shape"] == [9] and env["names"][:3] == ["item.x", "item.y", "item.z"]
    poses = reader.column("observation.environment_state")
    start = reader.bounds[0][0]
    assert np.linalg.norm(poses[start, 3:6]) == pytest.approx(1.0, abs=1e-5)  # a unit rotation column
    # The state follows the item: within the 3 s the clean episode's grasp lifts it out of the source bin
    # (3.7 cm by 3 s; the rushed episode's press on it now trips the protective stop before it travels).
    assert np.ptp(poses[:, 2]) > 0.02
    for channel in (*CHANNELS, "grasp", "drop"):
        assert feats[f"telemetry.{channel}"]["shape"] == [1]
        assert np.all(np.isfinite(reader.column(f"telemetry.{channel}")))
    assert feats["subtask_index"]["info"]["labels"] == ["grasp", "transport", "place"]
    assert feats["failure"]["info"]["labels"] == ["none", *FAILURE_CAUSES]
    progress = reader.column("progress")
    assert np.all((progress >= 0) & (progress <= 1)) and progress.max() > 0.1  # the gripper approached the item
    assert reader.info["robot_type"] == "single_ur"
    # The nominal scene (no --randomize): no variation recorded.
    assert [e["cortex/randomization"] for e in reader.episodes] == [None] * 3
    # Camera frames decode and show a scene, not a blank image.
    frames = reader.episode_frames("observation.images.scene", 0)
    assert frames.shape == (reader.episodes[0]["length"], 96, 96, 3) and frames.std() > 10


def test_frames_match_executed_ticks_and_outcomes_are_recorded(collected):
    config, result = collected
    reader = open_dataset(config.out)
    planned = {p.index: p.failure for p in plan_episodes(config, registry.load_task("pick_place").failure_modes)}
    assert Counter(planned.values()) == Counter([None, "wrong_bin", "rushed_approach"])
    for e in result.episodes:
        assert e.failure == planned[e.index] and e.seed == SEED + e.index
        assert e.frames == round(e.sim_time_s * 30)  # one frame per executed 30 Hz tick
        assert TIME_LIMIT_S * 30 <= e.frames < TIME_LIMIT_S * 30 + 12  # ran to the limit, then ended its chunk
    recorded = Counter((ep["failure_cause"], ep["length"], ep["success"], ep["interventions"]) for ep in reader.episodes)
    summaries = Counter((e.failure, e.frames, e.success, len(e.interventions)) for e in result.episodes)
    assert recorded == summaries
    for ep in reader.episodes:
        assert ep["embodiment"] == "single_ur" and 0.0 <= ep["credit"] <= 1.0 and ep["success"] is not None
    frame_index = reader.column("frame_index")
    for ep in reader.episodes:
        assert np.array_equal(frame_index[ep["dataset_from_index"]:ep["dataset_to_index"]], np.arange(ep["length"]))


def test_actions_are_absolute_targets(collected):
    config, _ = collected
    reader = open_dataset(config.out)
    actions = reader.column("action")
    state = reader.column("observation.state")
    names = reader.features["observation.state"]["names"]
    for ep in reader.episodes:
        start = ep["dataset_from_index"]
        poses = ee_poses_from_state(state[start], names)
        assert poses.shape == (1, 4, 4)
        relative = to_relative(actions[start:start + 12].astype(np.float64), poses)
        step = np.linalg.norm(relative[0, :3])
        # One 30 Hz tick from the measured pose: at most 4 cm even for the 3x rushed approach.
        assert step < (0.045 if ep["failure_cause"] == "rushed_approach" else 0.02)
        assert np.rad2deg(rotation_error(rot6d_to_matrix(relative[0, 3:9]), np.eye(3))) < 10
        # Absolute, not relative: the stored target sits where the end effector is, far from the origin.
        assert np.linalg.norm(actions[start, :3] - poses[0, :3, 3]) < 0.045 < np.linalg.norm(actions[start, :3])
        assert np.all(actions[start:ep["dataset_to_index"], 10:] == 0)  # the absent second arm slot stays zero
    # Along an episode the targets move (the expert approaches the item), and the robot follows them.
    ep = reader.episodes[0]
    a, s = actions[ep["dataset_from_index"]:ep["dataset_to_index"]], state[ep["dataset_from_index"]:ep["dataset_to_index"]]
    ee = ee_poses_from_state(s, names)[:, 0, :3, 3]
    assert np.linalg.norm(a[-1, :3] - a[0, :3]) > 0.05
    # ... with the stream's lag: the last pose lies on the recent target path.
    assert min(np.linalg.norm(ee[-1] - a[-k, :3]) for k in range(1, 31)) < 0.02


def test_foreign_state_names_give_a_clear_error():
    with pytest.raises(DatasetError, match="ee.x"):
        ee_poses_from_state(np.zeros(6), [f"q{i}" for i in range(6)])


def test_cli_appends_and_prints_the_summary(collected, tmp_path, capsys):
    from cortex_cli.main import main

    config, _ = collected
    root = tmp_path / "ds"
    shutil.copytree(config.out, root)
    rc = main(["collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "1", "--seed", "3",
               "--time-limit", "12", "--workers", "1", "--out", str(root), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "collected 1 of 1 episodes of pick_place on single_ur" in out
    assert "success   100.0% of 1 episodes" in out  # the clean expert places the item within 12 s
    assert "dataset   4 episodes" in out
    reader = open_dataset(root)
    assert reader.num_episodes == 4
    assert reader.episodes[3]["success"] is True and reader.episodes[3]["failure_cause"] is None
    assert reader.summary()["success_rate"] == pytest.approx(0.25)
    # Appending with different features is refused before any worker starts.
    rc = main(["collect", "--task", "pick_place", "--embodiment", "single_ur", "--episodes", "1",
               "--camera-size", "64", "--out", str(root), "--no-progress"])
    assert rc == 2 and "record into a new directory" in capsys.readouterr().err.lower()


PLANNED = 400
"""Episodes the killed collections plan: 2 s episodes at 32 px take about 0.4 s each, so 40 could all finish
between the first episode and the signal (seen in a clean-clone CI run); 400 cannot."""


def _alive(pid: str) -> bool:
    """Whether process ``pid`` still runs (a zombie, exited but not yet reaped, does not)."""
    try:
        return "zombie" not in open(f"/proc/{pid}/status").read().lower()
    except FileNotFoundError:
        return False


def _collection_at_work(out):
    """A `cortex collect` subprocess of :data:`PLANNED` short episodes into ``out``, once its first episode is
    recorded: ``(process, its two worker pids)``."""
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-c", "from cortex_cli.main import main; raise SystemExit(main())", "collect", "--task", "pick_place",
           "--embodiment", "single_ur", "--episodes", str(PLANNED), "--workers", "2", "--time-limit", "2", "--camera-size",
           "32", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and len(list(out.glob(".cortex/staging/*/ep-*/episode.json"))) < 1:
        time.sleep(0.5)
    if proc.poll() is not None:
        raise AssertionError(proc.communicate()[0])
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    # The two spawned workers; multiprocessing's resource tracker, also a child, tidies up after the parent.
    workers = [pid for pid in children if "spawn_main" in open(f"/proc/{pid}/cmdline").read()]
    if len(workers) != 2:
        proc.kill()
        raise AssertionError(f"expected 2 workers among {children}")
    return proc, workers


def test_a_killed_collection_stops_its_workers_and_keeps_the_finished_episodes(tmp_path):
    """`kill PID` (SIGTERM) on `cortex collect` stops it as a Ctrl-C does: the workers stop, the finished
    episodes are published, and no orphaned worker goes on writing into the dataset."""
    import signal

    out = tmp_path / "ds"
    proc, workers = _collection_at_work(out)
    try:
        proc.send_signal(signal.SIGTERM)
        output = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, output
    assert not [pid for pid in workers if _alive(pid)]  # the parent joined them: gone, not reparented and recording
    dataset = open_dataset(out)
    assert 1 <= dataset.num_episodes < PLANNED


def test_workers_of_a_collection_killed_outright_stop_after_their_episode(tmp_path):
    """SIGKILL gives `cortex collect` no chance to stop its workers: each notices it is orphaned before its next
    episode and stops, instead of recording into a dataset nobody will publish."""
    import signal
    import time

    out = tmp_path / "ds"
    proc, workers = _collection_at_work(out)
    try:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and any(_alive(pid) for pid in workers):
            time.sleep(0.5)
        left = [pid for pid in workers if _alive(pid)]
        for pid in left:
            os.kill(int(pid), signal.SIGKILL)
        assert not left, "orphaned workers kept running"
    finally:
        if proc.poll() is None:
            proc.kill()
    recorded = len(list(out.glob(".cortex/staging/*/ep-*/episode.json")))
    assert recorded < PLANNED  # they stopped long before the plan's end


def test_a_collection_whose_workers_all_die_raises_and_names_the_likely_cause(tmp_path):
    """A script calling collect() with workers > 1 outside a ``__main__`` guard: each spawned worker re-runs the
    script and dies before its first episode. Nothing is recorded, so collect raises (a recipe would otherwise train
    on an empty dataset) and says what the usual cause is."""
    import subprocess
    import sys

    script = tmp_path / "unguarded.py"
    script.write_text(
        "from cortex_sdk.data.collect import CollectConfig, collect\n"
        f"collect(CollectConfig(task='pick_place', embodiment='single_ur', episodes=2, out={str(tmp_path / 'ds')!r}, "
        "workers=2, time_limit_s=1.0, camera_size=32), progress=False)\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "SimulationError: no episode was recorded" in proc.stderr and "__main__" in proc.stderr, proc.stderr[-2000:]
    assert not list((tmp_path / "ds").glob("data/**/*.parquet"))  # nothing published
