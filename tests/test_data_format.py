"""Writing datasets: every feature round-trips, and the layout is valid LeRobot v3.0."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cortex_sdk.contract import Outcome
from cortex_sdk.data import DatasetWriter, finalize, open_dataset
from cortex_sdk.data import format as fmt
from cortex_sdk.errors import DatasetError

from test_data_helpers import camera_frame, record_episodes, small_spec

LENGTHS = [20, 27, 16]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "ds"
    raw = record_episodes(root, LENGTHS)
    return root, raw


def test_every_feature_round_trips(recorded):
    root, raw = recorded
    r = open_dataset(root)
    assert r.num_episodes == 3 and r.num_frames == sum(LENGTHS)
    for e, (lo, hi) in enumerate(r.bounds):
        np.testing.assert_allclose(r.column("observation.state")[lo:hi], raw["state"][e], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(r.column("action")[lo:hi], raw["action"][e], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(r.column("observation.force")[lo:hi], raw["force"][e], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(r.column("progress")[lo:hi], raw["progress"][e], atol=1e-6)
        np.testing.assert_array_equal(r.column("subtask_index")[lo:hi], raw["subtask"][e])
        np.testing.assert_array_equal(r.column("failure")[lo:hi], raw["failure"][e])
        np.testing.assert_allclose(r.column("telemetry.drop")[lo:hi], (raw["failure"][e] == 1).astype(float))
        np.testing.assert_array_equal(r.column("frame_index")[lo:hi], np.arange(hi - lo))
        np.testing.assert_allclose(r.column("timestamp")[lo:hi], np.arange(hi - lo) / 30.0, atol=1e-6)
        # H.264 is lossy: frames come back close to what was recorded, in the right order.
        frames = r.episode_frames("observation.images.wrist", e)
        assert frames.shape == (hi - lo, 32, 32, 3)
        err = np.abs(frames.astype(int) - raw["frames"]["wrist"][e].astype(int)).mean(axis=(1, 2, 3))
        assert err.max() < 6.0
    ep = r.episodes
    assert [e["success"] for e in ep] == [True, False, True]
    assert [e["credit"] for e in ep] == [1.0, 0.25, 1.0]
    assert [e["failure_cause"] for e in ep] == [None, "drop", None]
    assert [e["interventions"] for e in ep] == [0, 0, 1] and ep[2]["intervention_causes"] == ["collision"]
    assert {e["embodiment"] for e in ep} == {"single_ur"} and r.info["robot_type"] == "single_ur"
    assert r.tasks == ["task 0", "task 1"]
    np.testing.assert_array_equal(r.column("task_index"), np.repeat([0, 1, 0], LENGTHS))
    assert r.features["failure"]["info"]["labels"] == ["none", "drop", "collision"]
    s = r.summary()
    assert s["success_rate"] == pytest.approx(2 / 3) and s["failure_causes"] == {"drop": 1}
    assert s["failure_event_frames"] == {"drop": 1}


def test_embedded_images_round_trip_losslessly(tmp_path):
    spec = small_spec(image_storage="image", cameras={"top": [16, 24]}, telemetry=[], force=False)
    w = DatasetWriter(tmp_path / "img", spec)
    w.start_episode("look")
    frames = [camera_frame(1, i, 16, 24) for i in range(5)]
    for i, img in enumerate(frames):
        w.add_frame({"observation.images.top": img, "observation.state": np.zeros(6), "action": np.ones(10),
                     "progress": 0.1 * i, "subtask_index": 0, "failure": 0})
    w.end_episode(None)
    w.finalize()
    r = open_dataset(tmp_path / "img")
    assert r.features["observation.images.top"]["dtype"] == "image"
    np.testing.assert_array_equal(r.frames("observation.images.top", [0, 1, 2, 3, 4]), np.stack(frames))
    np.testing.assert_array_equal(r.episode_frames("observation.images.top", 0), np.stack(frames))
    with pytest.raises(DatasetError, match="'action' is not a camera feature.*column"):
        r.episode_frames("action", 0)  # not "an image cannot be decoded ... re-export": the data is fine
    assert r.episodes[0]["success"] is None
    col = pq.read_table(tmp_path / "img" / "data/chunk-000/file-000.parquet").schema.field("observation.images.top")
    assert [f.name for f in col.type] == ["bytes", "path"]  # the HF datasets Image layout LeRobot reads


def test_layout_is_lerobot_v3(recorded):
    root, _ = recorded
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    for key in ("robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size", "data_files_size_in_mb",
                "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features"):
        assert key in info
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, sum(LENGTHS), 2)
    assert info["splits"] == {"train": "0:3"}
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][key]["shape"] == [1]
    vinfo = info["features"]["observation.images.wrist"]["info"]
    assert vinfo["video.codec"] == "h264" and vinfo["video.height"] == 32 and vinfo["video.pix_fmt"] == "yuv420p"

    # Episodes: contiguous offsets, file locations, video timestamps back to back in one file.
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in ep] == [0, 1, 2]
    assert [e["length"] for e in ep] == LENGTHS
    starts = np.cumsum([0, *LENGTHS])
    assert [e["dataset_from_index"] for e in ep] == starts[:-1].tolist()
    assert [e["dataset_to_index"] for e in ep] == starts[1:].tolist()
    assert all(e["data/chunk_index"] == 0 and e["data/file_index"] == 0 for e in ep)
    assert all(e["meta/episodes/chunk_index"] == 0 and e["meta/episodes/file_index"] == 0 for e in ep)
    key = "videos/observation.images.wrist"
    assert [e[f"{key}/from_timestamp"] for e in ep] == pytest.approx((starts[:-1] / 30).tolist())
    assert [e[f"{key}/to_timestamp"] for e in ep] == pytest.approx((starts[1:] / 30).tolist())
    assert ep[0]["tasks"] == ["task 0"]
    for stat in fmt.STAT_KEYS:
        assert f"stats/action/{stat}" in ep[0]
    assert np.asarray(ep[0]["stats/observation.images.wrist/mean"]).shape == (3, 1, 1)

    # The video holds every frame of every episode at pts = n / fps.
    with av.open(str(root / "videos/observation.images.wrist/chunk-000/file-000.mp4")) as c:
        s = c.streams.video[0]
        pts = [round(float(f.pts * s.time_base) * 30) for f in c.decode(s)]
    assert pts == list(range(sum(LENGTHS)))

    # Data: one row per frame in index order, one row group per episode.
    data = pq.ParquetFile(root / "data/chunk-000/file-000.parquet")
    assert data.metadata.num_row_groups == 3
    table = data.read()
    assert table.column("index").to_pylist() == list(range(sum(LENGTHS)))
    assert table.column("episode_index").to_pylist() == np.repeat([0, 1, 2], LENGTHS).tolist()
    action_type = table.schema.field("action").type  # what HF datasets' Sequence(length=10) writes
    assert pa.types.is_fixed_size_list(action_type) and action_type.list_size == 10
    assert action_type.value_type == pa.float32()
    assert "observation.images.wrist" not in table.column_names  # video frames live in the MP4

    # Tasks: task_index column with the task as pandas index, as LeRobot reads it.
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0, 1]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    # Stats: LeRobot's keys, dataset counts, statistics of the real values.
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats["action"]) == set(fmt.STAT_KEYS)
    assert stats["action"]["count"] == [sum(LENGTHS)]
    assert np.asarray(stats["observation.images.wrist"]["mean"]).shape == (3, 1, 1)
    r = open_dataset(root)
    np.testing.assert_allclose(stats["action"]["mean"], r.column("action").mean(0), atol=1e-5)
    np.testing.assert_allclose(stats["action"]["std"], r.column("action").std(0), atol=1e-5)
    np.testing.assert_allclose(stats["action"]["min"], r.column("action").min(0), atol=1e-6)


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and ".cortex" not in p.parts}


def test_finalize_is_idempotent_and_a_later_run_appends(tmp_path):
    root = tmp_path / "ds"
    raw = record_episodes(root, [12, 9])
    before = _hashes(root)
    finalize(root)
    finalize(root)
    assert _hashes(root) == before

    # A new process (a new writer) appends: indices continue, new data/video files, old ones untouched.
    more = record_episodes(root, [7, 11], spec=None, seed=5, first_episode=2, writer=DatasetWriter(root))
    r = open_dataset(root)
    assert r.num_episodes == 4 and r.num_frames == 39
    assert r.bounds.tolist() == [[0, 12], [12, 21], [21, 28], [28, 39]]
    assert [e["data/file_index"] for e in r.episodes] == [0, 0, 1, 1]
    assert [e["videos/observation.images.wrist/from_timestamp"] for e in r.episodes] == pytest.approx([0, 12 / 30, 0, 7 / 30])
    np.testing.assert_allclose(r.column("action")[21:28], more["action"][0], atol=1e-6)
    np.testing.assert_allclose(r.column("action")[0:12], raw["action"][0], atol=1e-6)
    after = _hashes(root)
    assert after["data/chunk-000/file-000.parquet"] == before["data/chunk-000/file-000.parquet"]
    assert json.loads((root / "meta/stats.json").read_text())["action"]["count"] == [39]
    frames = r.episode_frames("observation.images.wrist", 3)
    assert frames.shape[0] == 11 and abs(int(frames[0, 0, 0, 0]) - 120) < 8  # R encodes episode 3


def test_bad_frames_and_specs_fail_clearly(tmp_path):
    w = DatasetWriter(tmp_path / "ds", small_spec())
    with pytest.raises(DatasetError, match="no episode recording"):
        w.add_frame({})
    w.start_episode("t")
    with pytest.raises(DatasetError, match="missing features"):
        w.add_frame({"observation.state": np.zeros(6)})
    good = {"observation.images.wrist": camera_frame(0, 0), "observation.state": np.zeros(6), "action": np.zeros(10),
            "observation.force": np.zeros(6), "telemetry.contact_force_max": 0.0, "telemetry.collision": 0.0,
            "telemetry.grasp": 0.0, "telemetry.drop": 0.0, "progress": 0.0, "subtask_index": 0, "failure": 0}
    with pytest.raises(DatasetError, match="expected shape"):
        w.add_frame({**good, "action": np.zeros(9)})
    with pytest.raises(DatasetError, match="NaN"):
        w.add_frame({**good, "progress": float("nan")})
    with pytest.raises(DatasetError, match="uint8"):
        w.add_frame({**good, "observation.images.wrist": np.zeros((32, 32, 3), np.float32)})
    with pytest.raises(DatasetError, match="failure_causes"):
        w.add_frame({**good, "failure": "melted"})
    w.add_frame(good)
    w.end_episode(Outcome(True, 1.0))
    with pytest.raises(DatasetError, match="differs"):
        DatasetWriter(tmp_path / "ds", small_spec(state_names=["x"]))


def test_two_writers_stage_into_one_dataset(tmp_path):
    """Parallel collection workers: separate writer ids, one finalize publishes all of them."""
    root = tmp_path / "ds"
    a = DatasetWriter(root, small_spec(), writer_id="worker-a")
    b = DatasetWriter(root, small_spec(), writer_id="worker-b")
    record_episodes(root, [6], writer=a, finalize=False)
    record_episodes(root, [9], writer=b, finalize=False, first_episode=1)
    record_episodes(root, [7], writer=a, finalize=False, first_episode=2)
    b.finalize()
    r = open_dataset(root)
    assert [e["length"] for e in r.episodes] == [6, 9, 7]  # in commit order
    assert [e["cortex/uid"].split("/")[0] for e in r.episodes] == ["worker-a", "worker-b", "worker-a"]
    a.finalize()
    assert open_dataset(root).num_frames == 22


def test_seeded_episodes_publish_in_seed_order_whichever_worker_commits_first(tmp_path):
    """Two collections of the same seeds are the same dataset: workers that finish in another order
    must not reorder the episodes (and so the train/validation split and the batches of the recipe)."""
    root = tmp_path / "ds"
    a = DatasetWriter(root, small_spec(), writer_id="worker-a")
    b = DatasetWriter(root, small_spec(), writer_id="worker-b")
    record_episodes(root, [6], writer=b, finalize=False, first_episode=1, seeds=[11])
    record_episodes(root, [9, 5], writer=a, finalize=False, seeds=[12, 10])
    record_episodes(root, [4], writer=b, finalize=False, first_episode=3)  # unseeded (e.g. teleoperated): last
    a.finalize()
    r = open_dataset(root)
    assert [e["cortex/seed"] for e in r.episodes[:3]] == [10, 11, 12]
    assert [e["length"] for e in r.episodes] == [5, 6, 9, 4]
    assert r.episodes[3]["cortex/seed"] is None
