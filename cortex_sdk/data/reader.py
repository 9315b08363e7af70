"""Reading any LeRobot v3.0 dataset, ours or not.

:func:`open_dataset` checks the layout (version, required keys, episode
offsets against the frame index) and fails with a typed error that names
the file and the fix. Numeric columns are loaded once into memory (they are
small); camera frames are decoded on demand from MP4 (H.264, AV1, MPEG-4)
or from PNG/JPEG bytes embedded in parquet.

A :class:`FeatureMap` says which keys are the cameras, the state and the
action. It is inferred where that is unambiguous (``observation.images.*``,
``observation.state``, ``action``) and otherwise given as a small JSON file::

    {"cameras": {"wrist": "observation.images.cam_wrist"},
     "state": "observation.joint_pos", "action": "action.joint_target",
     "force": "observation.effort"}
"""

from __future__ import annotations

import dataclasses
import json
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from cortex_sdk.data import format as fmt
from cortex_sdk.data.arrow import decode_image, to_numpy
from cortex_sdk.data import video as vid
from cortex_sdk.data.stats import STATS_PREFIX, stats_from_json, stats_from_row
from cortex_sdk.errors import CorruptDatasetError, DatasetError


@dataclasses.dataclass(frozen=True)
class FeatureMap:
    """Which dataset keys play the roles the SDK needs.

    ``cameras`` maps a camera name to a visual feature key; ``telemetry``
    maps a channel name to a feature key.
    """

    cameras: dict[str, str]
    state: str
    action: str
    force: str | None = None
    telemetry: dict[str, str] = dataclasses.field(default_factory=dict)
    progress: str | None = None
    environment_state: str | None = None
    """Privileged scene state (object poses) for the ``state`` observation mode; None when not recorded."""

    @classmethod
    def from_json(cls, source: str | Path | dict) -> "FeatureMap":
        if isinstance(source, dict):
            data = source
        else:
            path = Path(source)
            try:
                data = json.loads(path.read_text())
            except FileNotFoundError:
                raise DatasetError(f"feature map {path} does not exist; check the --map path") from None
            except json.JSONDecodeError as exc:
                raise DatasetError(f"feature map {path} is not valid JSON ({exc}); fix the file") from None
        allowed = {"cameras", "state", "action", "force", "telemetry", "progress", "environment_state"}
        unknown = sorted(set(data) - allowed)
        if unknown or "state" not in data or "action" not in data:
            raise DatasetError(
                f"feature map has keys {sorted(data)}; it needs 'state' and 'action' and may have "
                f"{sorted(allowed - {'state', 'action'})} (unknown: {unknown})"
            )
        return cls(cameras=dict(data.get("cameras", {})), state=data["state"], action=data["action"],
                   force=data.get("force"), telemetry=dict(data.get("telemetry", {})), progress=data.get("progress"),
                   environment_state=data.get("environment_state"))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def check(self, features: dict[str, dict]) -> None:
        """Every mapped key must exist with a sensible dtype."""
        problems = []
        for name, key in self.cameras.items():
            if key not in features or features[key]["dtype"] not in fmt.VISUAL_DTYPES:
                problems.append(f"camera {name!r} -> {key!r} is not a video/image feature")
        for role, key in [("state", self.state), ("action", self.action), ("force", self.force),
                          ("progress", self.progress), ("environment_state", self.environment_state), *[(f"telemetry {c!r}", k) for c, k in self.telemetry.items()]]:
            if key is None:
                continue
            if key not in features or features[key]["dtype"] not in fmt.NUMERIC_DTYPES:
                problems.append(f"{role} -> {key!r} is not a numeric feature")
        if problems:
            numeric = sorted(k for k, f in features.items() if f["dtype"] in fmt.NUMERIC_DTYPES)
            visual = sorted(fmt.visual_keys(features))
            raise DatasetError(
                "feature map does not fit the dataset: " + "; ".join(problems)
                + f". The dataset has numeric features {numeric} and camera features {visual}"
            )


def infer_feature_map(features: dict[str, dict]) -> FeatureMap:
    """Guess the roles from LeRobot's standard key names; fail where a guess would be arbitrary."""
    cams = {}
    for key in fmt.visual_keys(features):
        name = key[len(fmt.CAMERA_PREFIX):] if key.startswith(fmt.CAMERA_PREFIX) else key.rsplit(".", 1)[-1]
        cams[name] = key
    reserved = set(fmt.DEFAULT_FEATURES)
    numeric = [k for k, f in features.items() if f["dtype"] in fmt.NUMERIC_DTYPES and k not in reserved]

    def pick(standard: str, prefix: str, role: str) -> str:
        if standard in features:
            return standard
        candidates = [k for k in numeric if k.startswith(prefix) and features[k]["dtype"].startswith("float")]
        if len(candidates) == 1:
            return candidates[0]
        raise DatasetError(
            f"cannot tell which feature is the {role}: no {standard!r}, and candidates {candidates} "
            f"(numeric features: {numeric}); give a map, e.g. --map MAP.json with "
            f'{{"state": "...", "action": "...", "cameras": {{"wrist": "..."}}}}'
        )

    state = pick(fmt.STATE_KEY, "observation.", "state")
    action = pick(fmt.ACTION_KEY, "action", "action")
    force = fmt.FORCE_KEY if fmt.FORCE_KEY in features else None
    telemetry = {k[len(fmt.TELEMETRY_PREFIX):]: k for k in numeric if k.startswith(fmt.TELEMETRY_PREFIX)}
    progress = fmt.PROGRESS_KEY if fmt.PROGRESS_KEY in features else None
    env = fmt.ENV_STATE_KEY if fmt.ENV_STATE_KEY in features else None
    return FeatureMap(cameras=cams, state=state, action=action, force=force, telemetry=telemetry, progress=progress,
                      environment_state=env)


_EPISODE_REQUIRED = ("episode_index", "length", "dataset_from_index", "dataset_to_index",
                     "data/chunk_index", "data/file_index")


class DatasetReader:
    """A LeRobot v3.0 dataset on disk (see :func:`open_dataset`).

    Attributes: ``info`` (``meta/info.json``), ``fps``, ``features``,
    ``tasks`` (task_index -> instruction), ``episodes`` (one dict per
    episode from ``meta/episodes``, ``stats/*`` columns left out),
    ``episode_stats`` (those, per episode), ``stats`` (``meta/stats.json``),
    ``bounds`` (``[E, 2]`` frame ranges ``[from, to)`` in dataset index).
    """

    def __init__(self, root: str | Path, feature_map: FeatureMap | None = None, video_cache_episodes: int = 8,
                 roles: bool = True) -> None:
        """``roles=False`` skips inferring the :class:`FeatureMap` (``feature_map`` is then None): what
        :func:`~cortex_sdk.data.verify.verify_dataset` uses, since which feature is the state is not a
        question of the files' integrity."""
        self.root = Path(root)
        self.info = fmt.load_info(self.root)
        self.unfinalized_episodes = len([p for p in (self.root / fmt.STAGING_DIR).glob("*/ep-*")
                                         if not p.name.endswith(".partial")])
        if self.unfinalized_episodes and not self.info["total_episodes"]:
            raise DatasetError(
                f"{self.root} holds {self.unfinalized_episodes} recorded episode(s) that were never finalized; "
                f"run `cortex data repair {self.root}` (or DatasetWriter.finalize()) to publish them"
            )
        self.fps = int(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.tasks = self._load_tasks()
        self.episodes, self.episode_stats = self._load_episodes()
        self.bounds = np.array([[e["dataset_from_index"], e["dataset_to_index"]] for e in self.episodes], dtype=np.int64)
        stats_path = self.root / fmt.STATS_PATH
        self.stats = stats_from_json(fmt.read_json(stats_path, "dataset stats"), str(stats_path)) \
            if stats_path.exists() else {}
        self._columns = self._load_columns()
        self._check_offsets()
        self.feature_map = feature_map if feature_map is not None or not roles else infer_feature_map(self.features)
        if self.feature_map is not None:
            self.feature_map.check(self.features)
        self._frame_cache: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._frame_cache_size = video_cache_episodes

    # ----------------------------------------------------------------- loading

    def _load_tasks(self) -> list[str]:
        path = self.root / fmt.TASKS_PATH
        if not path.exists():
            legacy = self.root / "meta/tasks.jsonl"
            if legacy.exists():
                raise fmt.DatasetVersionError(
                    f"{self.root} has meta/tasks.jsonl (a v2.x file) instead of {fmt.TASKS_PATH}; convert the "
                    "dataset with LeRobot's v2.1 -> v3.0 converter"
                )
            if self.info["total_episodes"] == 0:
                return []
            raise CorruptDatasetError(f"{path} is missing; every v3.0 dataset has it, restore the file "
                                      f"(`cortex data repair {self.root}` rebuilds it for a Cortex recording)")
        table = fmt.read_parquet(path)
        names = table.column_names
        task_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
        if "task_index" not in names or task_col is None:
            raise CorruptDatasetError(f"{path} has columns {names}; expected 'task_index' and 'task' (the index)")
        return fmt.task_list(table, task_col, path)

    def _load_episodes(self) -> tuple[list[dict[str, Any]], list[dict[str, dict[str, np.ndarray]]]]:
        paths = sorted((self.root / fmt.EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        if not paths:
            if (self.root / "meta/episodes.jsonl").exists():
                raise fmt.DatasetVersionError(
                    f"{self.root} has meta/episodes.jsonl (v2.x) and no {fmt.EPISODES_DIR}/; convert it to v3.0"
                )
            if self.info["total_episodes"] == 0:
                return [], []
            raise CorruptDatasetError(
                f"{self.root / fmt.EPISODES_DIR} holds no parquet files but info.json lists "
                f"{self.info['total_episodes']} episodes; run `cortex data repair {self.root}` or restore meta/"
            )
        tables = [fmt.read_parquet(p) for p in paths]
        required = list(_EPISODE_REQUIRED)
        for key in fmt.video_keys(self.features):
            required += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        rows = []
        for p, t in zip(paths, tables):
            missing = [c for c in required if c not in t.column_names]
            if missing:
                raise CorruptDatasetError(
                    f"{p} lacks episode column(s) {missing} (found {t.column_names}); this is not a complete "
                    "LeRobot v3.0 episodes file, re-export the dataset with LeRobot >= 3.0"
                )
            rows.extend(t.to_pylist())
        rows.sort(key=lambda r: r["episode_index"])
        if [r["episode_index"] for r in rows] != list(range(len(rows))):
            raise CorruptDatasetError(f"{self.root / fmt.EPISODES_DIR}: episode_index values are not 0..N-1")
        episodes, stats = [], []
        for r in rows:
            episodes.append({k: v for k, v in r.items() if not k.startswith(STATS_PREFIX)})
            stats.append(stats_from_row(r))
        return episodes, stats

    def _data_files(self) -> list[Path]:
        seen = []
        for e in self.episodes:
            p = self.root / self.info["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
            if not seen or seen[-1] != p:
                if p in seen:
                    raise CorruptDatasetError(f"episodes of {p} are not contiguous in meta/episodes; re-export the dataset")
                seen.append(p)
        return seen

    def _load_columns(self) -> dict[str, np.ndarray]:
        keys = [k for k, f in self.features.items() if f["dtype"] in fmt.NUMERIC_DTYPES]
        parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        for path in self._data_files():
            table = fmt.read_parquet(path)
            missing = [k for k in keys if k not in table.column_names]
            if missing:
                raise CorruptDatasetError(
                    f"{path} lacks column(s) {missing} that meta/info.json declares (found {table.column_names}); "
                    "restore the file or fix info.json's features"
                )
            for k in keys:
                parts[k].append(to_numpy(table.column(k), k, self.features[k], path))
        n_total = self.bounds[-1, 1] if len(self.bounds) else 0
        cols = {}
        for k in keys:
            shape = list(self.features[k]["shape"])
            arr = np.concatenate(parts[k]) if parts[k] else np.zeros((0,) if shape == [1] else (0, *shape))
            cols[k] = arr
        if "index" in cols and len(cols["index"]) and (cols["index"][0] != 0 or len(cols["index"]) != n_total):
            raise CorruptDatasetError(
                f"{self.root}: data files hold {len(cols['index'])} frames starting at index {int(cols['index'][0])}; "
                f"meta/episodes says {n_total} starting at 0; run `cortex data repair` or restore the data files"
            )
        return cols

    def _check_offsets(self) -> None:
        idx = self._columns["index"].reshape(-1)
        epi = self._columns["episode_index"].reshape(-1)
        if not np.array_equal(idx, np.arange(len(idx))):
            raise CorruptDatasetError(f"{self.root}: the 'index' column is not 0..N-1 in file order; re-export")
        for e, (lo, hi) in enumerate(self.bounds):
            if hi - lo != self.episodes[e]["length"] or not np.all(epi[lo:hi] == e):
                raise CorruptDatasetError(
                    f"{self.root}: episode {e} spans rows [{lo}, {hi}) in meta/episodes (length "
                    f"{self.episodes[e]['length']}) but the data rows there belong to other episodes; repair meta/"
                )

    # ----------------------------------------------------------------- access

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return int(self.bounds[-1, 1]) if len(self.bounds) else 0

    @property
    def camera_keys(self) -> list[str]:
        return fmt.visual_keys(self.features)

    def column(self, key: str) -> np.ndarray:
        """A numeric feature over the whole dataset, ``[N, *shape]`` (``[N]`` for shape ``[1]``)."""
        if key not in self._columns:
            raise DatasetError(f"{key!r} is not a numeric feature of {self.root}; it has {sorted(self._columns)}")
        return self._columns[key]

    def episode_of(self, index: np.ndarray | int) -> np.ndarray:
        """Episode index of each dataset index."""
        return np.searchsorted(self.bounds[:, 1], np.asarray(index), side="right")

    def _check_camera(self, key: str) -> None:
        if key not in self.features or self.features[key]["dtype"] not in fmt.VISUAL_DTYPES:
            raise DatasetError(f"{key!r} is not a camera feature; cameras are {self.camera_keys} (numeric features: "
                               f"column({key!r})[lo:hi] with lo, hi = bounds[episode])")

    def frames(self, key: str, indices: np.ndarray | list[int]) -> np.ndarray:
        """Camera ``key`` at dataset ``indices`` as ``[n, H, W, 3]`` uint8."""
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        self._check_camera(key)
        if np.any(indices < 0) or np.any(indices >= self.num_frames):
            raise DatasetError(f"frame indices must lie in [0, {self.num_frames}); got {indices.min()}..{indices.max()}")
        out = np.empty((len(indices), *self.features[key]["shape"]), dtype=np.uint8)
        eps = self.episode_of(indices)
        for e in np.unique(eps):
            sel = eps == e
            frames = self.episode_frames(key, int(e))
            out[sel] = frames[indices[sel] - self.bounds[e, 0]]
        return out

    def episode_frames(self, key: str, episode: int) -> np.ndarray:
        """Every frame of camera ``key`` in ``episode``, ``[T, H, W, 3]`` uint8 (a small LRU cache)."""
        self._check_camera(key)
        cache_key = (key, episode)
        if cache_key in self._frame_cache:
            self._frame_cache.move_to_end(cache_key)
            return self._frame_cache[cache_key]
        lo, hi = self.bounds[episode]
        ep = self.episodes[episode]
        if self.features[key]["dtype"] == "video":
            path = self.root / self.info["video_path"].format(
                video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"], file_index=ep[f"videos/{key}/file_index"])
            if not path.exists():
                raise CorruptDatasetError(f"video {path} listed for episode {episode} is missing; restore it")
            ts = self._columns["timestamp"].reshape(-1)[lo:hi].astype(np.float64) + float(ep[f"videos/{key}/from_timestamp"])
            frames = vid.decode_frames(path, ts, self.fps)
        else:
            path = self.root / self.info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
            table = fmt.read_parquet(path, columns=[key, "index"])
            first = int(table.column("index")[0].as_py())
            col = table.column(key).slice(int(lo) - first, int(hi - lo)).to_pylist()
            frames = np.stack([decode_image(v, path, key) for v in col])
        expected = tuple(self.features[key]["shape"])
        if frames.shape[1:] != expected:
            raise CorruptDatasetError(f"{key} frames of episode {episode} have shape {frames.shape[1:]}, info.json says {expected}")
        self._frame_cache[cache_key] = frames
        while len(self._frame_cache) > self._frame_cache_size:
            self._frame_cache.popitem(last=False)
        return frames

    def summary(self) -> dict[str, Any]:
        """What ``cortex data info`` prints: sizes, features, tasks, outcomes."""
        success = [e.get("success") for e in self.episodes if e.get("success") is not None]
        causes: dict[str, int] = {}
        for e in self.episodes:
            if e.get("failure_cause"):
                causes[e["failure_cause"]] = causes.get(e["failure_cause"], 0) + 1
        interventions: dict[str, int] = {}
        for e in self.episodes:
            for c in e.get("intervention_causes") or []:
                interventions[c] = interventions.get(c, 0) + 1
        event_counts: dict[str, int] = {}
        if fmt.FAILURE_KEY in self._columns:
            labels = self.features[fmt.FAILURE_KEY].get("info", {}).get("labels", [])
            col = self._columns[fmt.FAILURE_KEY].reshape(-1)
            for k in np.unique(col[col > 0]):
                name = labels[int(k)] if int(k) < len(labels) else str(int(k))
                event_counts[name] = int((col == k).sum())
        return {
            "root": str(self.root),
            "codebase_version": self.info["codebase_version"],
            "robot_type": self.info.get("robot_type"),
            "fps": self.fps,
            "episodes": self.num_episodes,
            "frames": self.num_frames,
            "embodiments": sorted({e["embodiment"] for e in self.episodes if e.get("embodiment")}),
            "features": {k: {"dtype": f["dtype"], "shape": list(f["shape"])} for k, f in self.features.items()},
            "tasks": list(self.tasks),
            "success_rate": (sum(bool(s) for s in success) / len(success)) if success else None,
            "episodes_with_outcome": len(success),
            "failure_causes": causes,
            "failure_event_frames": event_counts,
            "interventions": interventions,
            "feature_map": self.feature_map.to_dict(),
            "unfinalized_episodes": self.unfinalized_episodes,
        }


def open_dataset(root: str | Path, feature_map: FeatureMap | str | Path | None = None) -> DatasetReader:
    """Open a LeRobot v3.0 dataset (see the module docstring); ``feature_map`` may be a JSON path."""
    if feature_map is not None and not isinstance(feature_map, FeatureMap):
        feature_map = FeatureMap.from_json(feature_map)
    return DatasetReader(root, feature_map)
