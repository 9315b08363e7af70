"""Reading foreign LeRobot v3.0 datasets (AV1 and H.264 video), importing them, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cortex_cli.main import main as cli
from cortex_sdk.data import FeatureMap, open_dataset
from cortex_sdk.data.video import encode_video
from cortex_sdk.errors import CorruptDatasetError, DatasetError, DatasetVersionError

from test_data_helpers import camera_frame

FPS = 10
LENGTHS = [12, 9, 14]
FOREIGN_MAP = {"state": "observation.joint_pos", "action": "action.joint_target",
               "cameras": {"front": "observation.images.front", "side": "observation.images.side"}}


def _episode_frames(e: int, n: int, size: int) -> np.ndarray:
    return np.stack([camera_frame(e, i, size, size) for i in range(n)])


def make_foreign(root: Path) -> dict:
    """A v3.0 dataset laid out the way LeRobot writes one, with non-standard state/action keys.

    Episodes 0 and 1 share data file 0 and video file 0 (episode 1 starts at
    12 / fps s); episode 2 has file 1 of each. ``front`` is AV1 (LeRobot's
    default codec), ``side`` H.264.
    """
    rng = np.random.default_rng(3)
    cams = {"front": (64, "libsvtav1"), "side": (32, "libx264")}
    features = {
        "observation.images.front": {"dtype": "video", "shape": [64, 64, 3], "names": ["height", "width", "channels"],
                                     "info": {"video.codec": "av1", "video.fps": FPS}},
        "observation.images.side": {"dtype": "video", "shape": [32, 32, 3], "names": ["height", "width", "channel"]},
        "observation.joint_pos": {"dtype": "float32", "shape": [7], "names": [f"j{i}" for i in range(7)]},
        "observation.joint_vel": {"dtype": "float32", "shape": [7], "names": None},
        "action.joint_target": {"dtype": "float32", "shape": [7], "names": {"motors": [f"m{i}" for i in range(7)]}},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {"codebase_version": "v3.0", "robot_type": "koch", "total_episodes": 3, "total_frames": sum(LENGTHS),
            "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
            "fps": FPS, "splits": {"train": "0:3"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features}
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    tasks = pa.table({"task_index": [0, 1], "task": ["fold the towel", "stack the cups"]})
    pq.write_table(tasks, root / "meta/tasks.parquet")
    raw = {"state": [], "action": [], "frames": {c: [] for c in cams}}
    groups = [[0, 1], [2]]  # episodes per data/video file
    start, rows = 0, []
    for file_index, group in enumerate(groups):
        cols = {k: [] for k in ("observation.joint_pos", "observation.joint_vel", "action.joint_target",
                                "next.reward", "timestamp", "frame_index", "episode_index", "index", "task_index")}
        video_t = 0.0
        videos = {c: [] for c in cams}
        for e in group:
            n = LENGTHS[e]
            st, ac = rng.normal(size=(n, 7)).astype(np.float32), rng.normal(size=(n, 7)).astype(np.float32)
            raw["state"].append(st)
            raw["action"].append(ac)
            cols["observation.joint_pos"] += st.tolist()
            cols["observation.joint_vel"] += rng.normal(size=(n, 7)).tolist()
            cols["action.joint_target"] += ac.tolist()
            cols["next.reward"] += [0.0] * n
            cols["timestamp"] += (np.arange(n) / FPS).tolist()
            cols["frame_index"] += list(range(n))
            cols["episode_index"] += [e] * n
            cols["index"] += list(range(start, start + n))
            cols["task_index"] += [e % 2] * n
            row = {"episode_index": e, "tasks": [["fold the towel", "stack the cups"][e % 2]], "length": n,
                   "data/chunk_index": 0, "data/file_index": file_index,
                   "dataset_from_index": start, "dataset_to_index": start + n,
                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                   "stats/observation.joint_pos/mean": st.mean(0).tolist()}
            for c, (size, _) in cams.items():
                frames = _episode_frames(e, n, size)
                raw["frames"][c].append(frames)
                videos[c].append(frames)
                row.update({f"videos/observation.images.{c}/chunk_index": 0,
                            f"videos/observation.images.{c}/file_index": file_index,
                            f"videos/observation.images.{c}/from_timestamp": video_t,
                            f"videos/observation.images.{c}/to_timestamp": video_t + n / FPS})
            video_t += n / FPS
            start += n
            rows.append(row)
        table = pa.table({
            **{k: pa.array(v, pa.list_(pa.float32(), 7)) for k, v in cols.items() if k.startswith(("observation", "action"))},
            "next.reward": pa.array(cols["next.reward"], pa.float32()),
            "timestamp": pa.array(cols["timestamp"], pa.float32()),
            **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")},
        })
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for c, (size, codec) in cams.items():
            encode_video(root / f"videos/observation.images.{c}/chunk-000/file-{file_index:03d}.mp4",
                         np.concatenate(videos[c]), FPS, codec=codec, crf=20 if codec == "libx264" else 30)
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    ep_path.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), ep_path)
    (root / "meta/stats.json").write_text(json.dumps({
        "observation.joint_pos": {"mean": np.concatenate(raw["state"]).mean(0).tolist(),
                                  "std": np.concatenate(raw["state"]).std(0).tolist()},
        "action.joint_target": {"mean": np.concatenate(raw["action"]).mean(0).tolist(),
                                "std": np.concatenate(raw["action"]).std(0).tolist()},
    }))
    return raw


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    root = tmp_path_factory.mktemp("foreign") / "koch"
    return root, make_foreign(root)


def test_foreign_dataset_needs_a_map_when_roles_are_ambiguous(foreign):
    root, _ = foreign
    with pytest.raises(DatasetError, match="which feature is the state") as exc:
        open_dataset(root)
    assert "observation.joint_pos" in str(exc.value) and "--map" in str(exc.value)


def test_foreign_av1_and_h264_videos_read_at_their_offsets(foreign):
    root, raw = foreign
    r = open_dataset(root, FeatureMap.from_json(FOREIGN_MAP))
    assert r.num_episodes == 3 and r.tasks == ["fold the towel", "stack the cups"]
    for e, (lo, hi) in enumerate(r.bounds):
        np.testing.assert_array_equal(r.column("observation.joint_pos")[lo:hi], raw["state"][e])
        for cam, tol in (("front", 12.0), ("side", 6.0)):
            frames = r.episode_frames(f"observation.images.{cam}", e)
            err = np.abs(frames.astype(int) - raw["frames"][cam][e].astype(int)).mean(axis=(1, 2, 3))
            assert frames.shape[0] == hi - lo and err.max() < tol, (cam, e, err.max())
            # the red channel encodes the episode: episode 1 is read from 1.2 s into file 0, not from its start
            assert abs(float(frames[:, 20:, :, 0].mean()) - 40 * e) < 8


def test_import_foreign_dataset_with_the_cli(foreign, tmp_path, capsys):
    root, raw = foreign
    map_path = tmp_path / "map.json"
    map_path.write_text(json.dumps(FOREIGN_MAP))
    out = tmp_path / "imported"
    assert cli(["data", "import", str(root), "--map", str(map_path), "--out", str(out), "--embodiment", "koch"]) == 0
    r = open_dataset(out)
    assert r.info["codebase_version"] == "v3.0" and r.num_episodes == 3
    assert r.feature_map.state == "observation.state" and sorted(r.feature_map.cameras) == ["front", "side"]
    assert r.features["observation.state"]["names"] == [f"j{i}" for i in range(7)]
    assert r.features["action"]["names"] == [f"m{i}" for i in range(7)]
    np.testing.assert_array_equal(r.column("action")[r.bounds[2, 0]:r.bounds[2, 1]], raw["action"][2])
    np.testing.assert_array_equal(r.column("task_index"), np.repeat([0, 1, 0], LENGTHS))
    frames = r.episode_frames("observation.images.side", 1)
    assert np.abs(frames.astype(int) - raw["frames"]["side"][1].astype(int)).mean() < 8
    assert {e["embodiment"] for e in r.episodes} == {"koch"} and r.episodes[0]["success"] is None
    capsys.readouterr()
    assert cli(["data", "info", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 3 and summary["frames"] == sum(LENGTHS) and summary["success_rate"] is None
    assert summary["tasks"] == ["fold the towel", "stack the cups"]


def _v21_layout(root: Path) -> None:
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps({
        "codebase_version": "v2.1", "fps": 30, "total_episodes": 1, "total_frames": 3, "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet", "features": {}}))
    (root / "meta/episodes.jsonl").write_text('{"episode_index": 0, "tasks": ["x"], "length": 3}\n')
    (root / "meta/tasks.jsonl").write_text('{"task_index": 0, "task": "x"}\n')


def test_v21_layout_fails_with_what_was_found_and_what_to_do(tmp_path, capsys):
    _v21_layout(tmp_path / "old")
    with pytest.raises(DatasetVersionError, match=r"'v2.1'.*convert") as exc:
        open_dataset(tmp_path / "old")
    assert "convert_dataset_v21_to_v30" in str(exc.value)
    (tmp_path / "old/meta/info.json").unlink()
    with pytest.raises(DatasetVersionError, match="pre-v3.0 LeRobot layout"):
        open_dataset(tmp_path / "old")
    assert cli(["data", "info", str(tmp_path / "old")]) == 2
    assert "error:" in capsys.readouterr().err


def test_corrupt_parquet_names_the_file(foreign, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(foreign[0], root)
    bad = root / "data/chunk-000/file-001.parquet"
    bad.write_bytes(b"PAR1 this is not a parquet file")
    with pytest.raises(CorruptDatasetError, match="file-001.parquet") as exc:
        open_dataset(root, FeatureMap.from_json(FOREIGN_MAP))
    assert "not a readable parquet file" in str(exc.value)


def test_missing_episode_columns_and_info_keys_fail_clearly(foreign, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(foreign[0], root)
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(ep_path)
    pq.write_table(table.drop(["dataset_from_index"]), ep_path)
    with pytest.raises(CorruptDatasetError, match=r"lacks episode column\(s\) \['dataset_from_index'\]"):
        open_dataset(root, FeatureMap.from_json(FOREIGN_MAP))
    info = json.loads((root / "meta/info.json").read_text())
    del info["data_path"]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(CorruptDatasetError, match=r"lacks required key\(s\) \['data_path'\]"):
        open_dataset(root)
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="not a numeric feature"):
        open_dataset(foreign[0], FeatureMap.from_json({**FOREIGN_MAP, "state": "observation.images.side"}))
