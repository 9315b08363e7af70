"""Crash-safe recording of LeRobot v3.0 datasets.

Recording and publishing are two steps:

1. :meth:`DatasetWriter.start_episode` / :meth:`~DatasetWriter.add_frame` /
   :meth:`~DatasetWriter.end_episode` stage each episode in its own folder
   ``.cortex/staging/<writer>/ep-NNNNNN.partial/`` (camera frames are encoded
   to MP4 as they arrive). ``end_episode`` writes the frame table and an
   ``episode.json`` (outcome, statistics, identity), fsyncs them and renames
   the folder to ``ep-NNNNNN``: that rename is the commit. A crash loses at
   most the episode in progress; a killed writer leaves a ``.partial`` folder
   that :func:`repair` removes.
2. :meth:`DatasetWriter.finalize` (also :func:`repair`, or
   ``cortex data repair DIR``) moves committed episodes into the v3.0 layout:
   it assigns episode and frame indices after those already published,
   packs episodes into ``data/chunk-XXX/file-YYY.parquet`` (one row group
   per episode) and ``videos/<key>/chunk-XXX/file-YYY.mp4`` (remuxed back to
   back) up to the size caps, then rewrites ``meta/tasks.parquet``, appends a
   ``meta/episodes`` file, and recomputes ``meta/stats.json`` and
   ``meta/info.json`` from ``meta/episodes``. Files are written new-then-
   renamed, in an order where ``meta/episodes`` is the point of no return;
   each staged episode carries a uid that ``meta/episodes`` records, so
   re-running finalize after a crash at any point neither loses nor
   duplicates an episode, and running it twice changes nothing.

Several writers (parallel collection workers) may stage into one root at the
same time; each has its own writer id, and finalize holds an exclusive lock.
"""

from __future__ import annotations

import dataclasses
import fcntl
import io
import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cortex_sdk.contract import Intervention, Outcome
from cortex_sdk.data import format as fmt
from cortex_sdk.data import video as vid
from cortex_sdk.data.spec import DatasetSpec
from cortex_sdk.data.stats import aggregate_stats, feature_stats, stats_from_json, stats_to_json
from cortex_sdk.errors import CorruptDatasetError, DatasetError

SPEC_PATH = ".cortex/spec.json"
LOCK_PATH = ".cortex/lock"
_OWN_COLUMNS = ("index", "episode_index", "task_index")
"""Columns finalize assigns; staged tables leave them out."""


# --------------------------------------------------------------------------- helpers


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def _locked(root: Path) -> Iterator[None]:
    lock = root / LOCK_PATH
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _arrow_type(ft: Mapping[str, Any]) -> pa.DataType:
    """The parquet column type LeRobot (HF datasets) uses for a feature."""
    dtype, shape = ft["dtype"], list(ft["shape"])
    if dtype == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    if dtype == "string":
        return pa.string()
    base = pa.from_numpy_dtype(np.dtype(dtype))
    if shape == [1]:
        return base
    t = base
    for d in reversed(shape):
        t = pa.list_(t, d)
    return t


def _column(values: np.ndarray, ft: Mapping[str, Any]) -> pa.Array:
    """A numpy ``[T, *shape]`` array as an arrow column of :func:`_arrow_type`."""
    t = _arrow_type(ft)
    arr = np.ascontiguousarray(values, dtype=np.dtype(ft["dtype"]))
    if list(ft["shape"]) == [1]:
        return pa.array(arr.reshape(-1), type=t)
    flat = pa.array(arr.reshape(-1))
    out: pa.Array = flat
    for d in reversed(list(ft["shape"])):
        out = pa.FixedSizeListArray.from_arrays(out, d)
    return out.cast(t)


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _hist_stats(hist: np.ndarray) -> dict[str, np.ndarray]:
    """Exact per-channel statistics (on [0, 1]) from a ``[3, 256]`` histogram of uint8 pixels."""
    levels = np.arange(256, dtype=np.float64) / 255.0
    counts = hist.astype(np.float64)
    n = counts.sum(axis=1, keepdims=True)
    mean = (counts * levels).sum(axis=1) / n[:, 0]
    var = (counts * (levels[None, :] - mean[:, None]) ** 2).sum(axis=1) / n[:, 0]
    present = counts > 0
    lo = np.array([levels[np.argmax(p)] for p in present])
    hi = np.array([levels[255 - np.argmax(p[::-1])] for p in present])
    cdf = np.cumsum(counts, axis=1) / n
    out = {"min": lo, "max": hi, "mean": mean, "std": np.sqrt(var)}
    for key, q in zip(fmt.QUANTILE_KEYS, fmt.QUANTILES):
        out[key] = np.array([levels[min(255, int(np.searchsorted(c, q)))] for c in cdf])
    return {k: v.reshape(3, 1, 1) for k, v in out.items()}


def _default_writer_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _pid_alive(writer_id: str) -> bool:
    """Whether the process that owns ``writer_id`` (host-pid-rand) still runs on this host."""
    parts = writer_id.rsplit("-", 2)
    if len(parts) != 3 or parts[0] != socket.gethostname() or not parts[1].isdigit():
        return False
    try:
        os.kill(int(parts[1]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _make_root(root: Path) -> None:
    """Create the dataset root; a path that is (or lies below) an existing file is a clear error, not an OSError."""
    for path in (root, *root.parents):
        if path.exists() and not path.is_dir():
            raise DatasetError(f"{path} is an existing file, so the dataset directory {root} cannot be made there; "
                               "choose another directory")
        if path.exists():
            break
    root.mkdir(parents=True, exist_ok=True)


def _describe_feature(ft: Mapping[str, Any]) -> str:
    text = f"{ft.get('dtype')} of shape {list(ft.get('shape', []))}"
    names = ft.get("names")
    if isinstance(names, list) and names and names != ["height", "width", "channels"]:
        text += f" named {names[:8]}" + (" ..." if len(names) > 8 else "")
    labels = (ft.get("info") or {}).get("labels")
    return text + (f" labelled {labels}" if labels else "")


def feature_difference(stored: Mapping[str, Mapping[str, Any]], given: Mapping[str, Mapping[str, Any]]) -> str:
    """The first feature where two specs differ, in words: what the dataset has against what was given."""
    for key in list(stored) + [k for k in given if k not in stored]:
        if key not in given:
            return f"feature {key!r} ({_describe_feature(stored[key])}) is absent from the given spec"
        if key not in stored:
            return f"features lack {key!r}, which the given spec adds ({_describe_feature(given[key])})"
        if dict(stored[key]) != dict(given[key]):
            return (f"feature {key!r} is {_describe_feature(stored[key])}, the given spec has "
                    f"{_describe_feature(given[key])}")
    return "features differ from the given spec"


# --------------------------------------------------------------------------- the writer


@dataclasses.dataclass
class _Episode:
    seq: int
    folder: Path
    task: str
    embodiment: str | None
    tasks: list[str] = dataclasses.field(default_factory=list)
    columns: dict[str, list] = dataclasses.field(default_factory=dict)
    encoders: dict[str, vid.VideoEncoder] = dataclasses.field(default_factory=dict)
    hist: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    frames: int = 0


class DatasetWriter:
    """Record episodes into a LeRobot v3.0 dataset at ``root``.

    A new root needs ``spec``; an existing Cortex dataset is appended to (a
    given ``spec`` must then describe the same features). The collection
    loop calls, per episode::

        writer.start_episode(task="put the cube in the bin", embodiment="single_ur")
        for each tick: writer.add_frame({"observation.images.wrist": rgb, "observation.state": q,
                                         "action": a, "observation.force": ft, "telemetry.drop": 0.0,
                                         "progress": p, "subtask_index": s, "failure": 0})
        writer.end_episode(Outcome(success=True, credit=1.0), interventions=[...], failure_cause=None)

    and :meth:`finalize` once at the end (it is idempotent, and safe to call
    from several workers).
    """

    def __init__(self, root: str | Path, spec: DatasetSpec | None = None, writer_id: str | None = None) -> None:
        self.root = Path(root)
        self.writer_id = writer_id or _default_writer_id()
        _make_root(self.root)
        with _locked(self.root):
            spec_path = self.root / SPEC_PATH
            if spec_path.exists():
                stored = DatasetSpec.from_dict(fmt.read_json(spec_path, "recording spec"))
                if spec is not None and spec.features() != stored.features():
                    raise DatasetError(
                        f"{self.root} already holds a dataset whose spec differs: {feature_difference(stored.features(), spec.features())}; "
                        "episodes of one dataset share their features. Record into a new directory (--out), or "
                        "append with the stored spec (DatasetWriter(root) with spec=None)"
                    )
                self.spec = stored
            elif (self.root / fmt.INFO_PATH).exists():
                raise DatasetError(
                    f"{self.root} is a LeRobot dataset not recorded by Cortex; import it with "
                    f"`cortex data import {self.root} --map MAP.json --out NEW_DIR` and append to the copy"
                )
            else:
                if spec is None:
                    raise DatasetError(f"{self.root} holds no dataset yet; pass a DatasetSpec to create one")
                self.spec = spec
                fmt.atomic_write_json(spec_path, spec.to_dict())
                info = fmt.make_info(spec.fps, spec.features(), spec.robot_type, spec.chunks_size,
                                     spec.data_files_size_in_mb, spec.video_files_size_in_mb)
                fmt.atomic_write_json(self.root / fmt.INFO_PATH, info)
        self.features = {**self.spec.features(), **fmt.DEFAULT_FEATURES}
        self._frame_keys = [k for k in self.spec.features()]
        self._staging = self.root / fmt.STAGING_DIR / self.writer_id
        self._seq = 0
        self._episode: _Episode | None = None

    # ----------------------------------------------------------------- recording

    @property
    def recording(self) -> bool:
        return self._episode is not None

    def start_episode(self, task: str, embodiment: str | None = None) -> None:
        """Begin an episode; ``task`` is its instruction, ``embodiment`` the robot's plugin name."""
        if self._episode is not None:
            raise DatasetError("start_episode called while an episode is recording; call end_episode first")
        if not isinstance(task, str) or not task.strip():
            raise DatasetError(f"task must be a non-empty instruction string, got {task!r}")
        self._staging.mkdir(parents=True, exist_ok=True)
        while (self._staging / f"ep-{self._seq:06d}").exists() or (self._staging / f"ep-{self._seq:06d}.partial").exists():
            self._seq += 1
        folder = self._staging / f"ep-{self._seq:06d}.partial"
        folder.mkdir()
        ep = _Episode(seq=self._seq, folder=folder, task=task, embodiment=embodiment or self.spec.robot_type)
        for key in self._frame_keys:
            ft = self.features[key]
            if ft["dtype"] == "video":
                h, w, _ = ft["shape"]
                ep.encoders[key] = vid.VideoEncoder(folder / f"{key}.mp4", self.spec.fps, h, w,
                                                    codec=self.spec.video_codec, crf=self.spec.crf, gop=self.spec.gop)
            if ft["dtype"] in fmt.VISUAL_DTYPES:
                ep.hist[key] = np.zeros((3, 256), dtype=np.int64)
            if ft["dtype"] != "video":
                ep.columns[key] = []
        self._episode = ep

    def add_frame(self, frame: Mapping[str, Any], task: str | None = None) -> None:
        """Append one tick; ``frame`` holds every feature of the spec (see the class docstring).

        ``failure`` may be given as a cause name instead of its index.
        ``task`` overrides the episode's instruction for this frame.
        """
        ep = self._episode
        if ep is None:
            raise DatasetError("add_frame called with no episode recording; call start_episode first")
        missing = [k for k in self._frame_keys if k not in frame]
        extra = [k for k in frame if k not in self.features or k in fmt.DEFAULT_FEATURES]
        if missing or extra:
            raise DatasetError(
                f"frame {ep.frames} of the episode: missing features {missing}, unexpected keys {extra}; "
                f"a frame holds exactly {self._frame_keys}"
            )
        converted: dict[str, Any] = {}
        for key in self._frame_keys:
            ft = self.features[key]
            value = frame[key]
            if key == fmt.FAILURE_KEY and isinstance(value, str):
                labels = ft["info"]["labels"]
                if value not in labels:
                    raise DatasetError(f"failure cause {value!r} is not one of {labels}; add it to DatasetSpec.failure_causes")
                value = labels.index(value)
            if ft["dtype"] in fmt.VISUAL_DTYPES:
                arr = np.asarray(value)
                if arr.shape != tuple(ft["shape"]) or arr.dtype != np.uint8:
                    raise DatasetError(
                        f"{key}: camera frame has shape {arr.shape} dtype {arr.dtype}; expected "
                        f"{tuple(ft['shape'])} uint8 RGB"
                    )
            else:
                arr = np.asarray(value, dtype=np.dtype(ft["dtype"]))
                if arr.size != int(np.prod(ft["shape"])):
                    raise DatasetError(f"{key}: got {arr.size} values (shape {arr.shape}); expected shape {ft['shape']}")
                arr = arr.reshape(ft["shape"])
                if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                    raise DatasetError(f"{key} holds NaN or infinity at frame {ep.frames}; record finite values")
            converted[key] = arr
        for key, arr in converted.items():
            ft = self.features[key]
            if ft["dtype"] in fmt.VISUAL_DTYPES:
                for c in range(3):
                    ep.hist[key][c] += np.bincount(arr[..., c].reshape(-1), minlength=256)
            if ft["dtype"] == "video":
                ep.encoders[key].add(arr)
            elif ft["dtype"] == "image":
                ep.columns[key].append({"bytes": _png(arr), "path": None})
            else:
                ep.columns[key].append(arr)
        ep.tasks.append(task if task is not None else ep.task)
        ep.frames += 1

    def cancel_episode(self) -> None:
        """Throw the episode in progress away."""
        ep = self._episode
        if ep is None:
            return
        for enc in ep.encoders.values():
            enc.close()
        shutil.rmtree(ep.folder, ignore_errors=True)
        self._episode = None

    def end_episode(
        self,
        outcome: Outcome | None = None,
        interventions: Sequence[Intervention] = (),
        failure_cause: str | None = None,
        seed: int | None = None,
    ) -> int:
        """Commit the episode (crash-safe from here on); returns its number of frames.

        ``outcome`` is the task's success and credit (``None`` when unknown,
        e.g. imported demonstrations); ``failure_cause`` names what went wrong
        (the injected failure mode, or the cause of the end); ``seed`` the
        simulation seed the episode was reset with (``cortex/seed``: which seeds a
        policy was trained on, so evaluation can keep clear of them).
        """
        ep = self._episode
        if ep is None:
            raise DatasetError("end_episode called with no episode recording; call start_episode first")
        if ep.frames == 0:
            self.cancel_episode()
            raise DatasetError("the episode has no frames; call add_frame at least once before end_episode")
        for enc in ep.encoders.values():
            enc.close()
        columns: dict[str, pa.Array] = {}
        stats: dict[str, dict[str, np.ndarray]] = {}
        t = np.arange(ep.frames)
        columns["timestamp"] = pa.array((t / self.spec.fps).astype(np.float32))
        columns["frame_index"] = pa.array(t.astype(np.int64))
        for key in self._frame_keys:
            ft = self.features[key]
            if ft["dtype"] == "image":
                columns[key] = pa.array(ep.columns[key], type=_arrow_type(ft))
            elif ft["dtype"] != "video":
                values = np.stack(ep.columns[key])
                columns[key] = _column(values, ft)
                stats[key] = feature_stats(values.reshape(ep.frames, -1).astype(np.float64))
            if ft["dtype"] in fmt.VISUAL_DTYPES:
                stats[key] = {**_hist_stats(ep.hist[key]), "count": np.array([ep.frames])}
        columns["task"] = pa.array(ep.tasks, pa.string())
        fmt.atomic_write_parquet(ep.folder / "data.parquet", pa.table(columns))
        record = {
            "uid": f"{self.writer_id}/{ep.seq:06d}/{uuid.uuid4().hex[:8]}",
            "committed_ns": time.time_ns(),
            "length": ep.frames,
            "tasks": list(dict.fromkeys(ep.tasks)),
            "embodiment": ep.embodiment,
            "success": None if outcome is None else bool(outcome.success),
            "credit": None if outcome is None else float(outcome.credit),
            "outcome_detail": "" if outcome is None else outcome.detail,
            "interventions": len(interventions),
            "intervention_causes": [i.cause.value for i in interventions],
            "failure_cause": failure_cause,
            "seed": None if seed is None else int(seed),
            "stats": stats_to_json(stats),
        }
        fmt.atomic_write_json(ep.folder / "episode.json", record)
        for key in ep.encoders:
            with open(ep.folder / f"{key}.mp4", "rb") as f:
                os.fsync(f.fileno())
        _fsync_dir(ep.folder)
        os.rename(ep.folder, self._staging / f"ep-{ep.seq:06d}")
        _fsync_dir(self._staging)
        self._episode = None
        self._seq += 1
        return ep.frames

    def finalize(self) -> dict[str, Any]:
        """Publish every committed episode into the v3.0 layout; returns ``meta/info.json``.

        An episode still recording in this writer is left alone (finish it
        first); episodes other writers are recording are not touched.
        """
        if self._episode is not None:
            raise DatasetError("finalize called while an episode is recording; call end_episode or cancel_episode first")
        return finalize(self.root)

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._episode is not None:
            self.cancel_episode()
        if exc_type is None:
            self.finalize()


# --------------------------------------------------------------------------- finalize


def _read_episode_rows(root: Path) -> list[dict[str, Any]]:
    paths = sorted((root / fmt.EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    rows: list[dict[str, Any]] = []
    for p in paths:
        table = fmt.read_parquet(p)
        missing = [c for c in ("episode_index", "cortex/uid", "dataset_to_index") if c not in table.column_names]
        if missing:
            raise CorruptDatasetError(f"{p} lacks episode column(s) {missing}; restore the file (nothing was changed)")
        rows.extend(table.to_pylist())
    if not all(isinstance(r["episode_index"], int) for r in rows):
        raise CorruptDatasetError(f"{root / fmt.EPISODES_DIR}: an episode_index is not an integer; restore meta/episodes")
    rows.sort(key=lambda r: r["episode_index"])
    return rows


def _committed(root: Path) -> list[tuple[Path, dict[str, Any]]]:
    staging = root / fmt.STAGING_DIR
    found = []
    if not staging.is_dir():
        return found
    for writer_dir in sorted(p for p in staging.iterdir() if p.is_dir()):
        for folder in sorted(writer_dir.glob("ep-*")):
            if folder.name.endswith(".partial"):
                continue
            found.append((folder, fmt.read_json(folder / "episode.json", "staged episode record")))
    found.sort(key=lambda fr: (fr[1]["committed_ns"], fr[1]["uid"]))
    return found


def _referenced_files(info: dict, rows: list[dict[str, Any]]) -> set[str]:
    ref = set()
    for r in rows:
        ref.add(info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]))
        for key in fmt.video_keys(info["features"]):
            ref.add(info["video_path"].format(video_key=key, chunk_index=r[f"videos/{key}/chunk_index"],
                                              file_index=r[f"videos/{key}/file_index"]))
    return ref


def _next_ordinal(rows: list[dict[str, Any]], prefix: str, chunks_size: int) -> int:
    if not rows:
        return 0
    return 1 + max(fmt.file_ordinal(r[f"{prefix}/chunk_index"], r[f"{prefix}/file_index"], chunks_size) for r in rows)


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _pack(sizes: Sequence[int], cap_bytes: int) -> list[list[int]]:
    """Group consecutive items so each group's total stays under ``cap_bytes`` (at least one each)."""
    groups: list[list[int]] = []
    total = 0
    for i, s in enumerate(sizes):
        if groups and total + s < cap_bytes:
            groups[-1].append(i)
            total += s
        else:
            groups.append([i])
            total = s
    return groups


def finalize(root: str | Path) -> dict[str, Any]:
    """Publish committed staged episodes of ``root`` and rebuild its metadata (idempotent)."""
    return _finalize(Path(root), [])


def _finalize(root: Path, notes: list[str]) -> dict[str, Any]:
    """:func:`finalize`, appending to ``notes`` what it had to rebuild (an unreadable info.json or tasks.parquet)."""
    spec_path = root / SPEC_PATH
    if not spec_path.exists():
        raise DatasetError(f"{root} was not recorded by Cortex (no {SPEC_PATH}); nothing to finalize")
    with _locked(root):
        spec = DatasetSpec.from_dict(fmt.read_json(spec_path, "recording spec"))
        info = fmt.make_info(spec.fps, spec.features(), spec.robot_type, spec.chunks_size,
                             spec.data_files_size_in_mb, spec.video_files_size_in_mb)
        old_info = _old_info(root, notes)
        for key, ft in old_info.get("features", {}).items():  # keep the probed video info of earlier runs
            if key in info["features"] and isinstance(ft, dict) and "info" in ft and ft.get("dtype") == "video":
                info["features"][key]["info"] = ft["info"]
        features = info["features"]
        rows = _read_episode_rows(root)
        _check_rows(root, rows, old_info)
        tasks, rebuilt_tasks = _tasks(root, rows)
        if rebuilt_tasks:
            notes.append(f"{fmt.TASKS_PATH} ({len(tasks)} tasks) from meta/episodes")
        known = {r["cortex/uid"] for r in rows}
        staged = _committed(root)
        fresh = [(folder, rec) for folder, rec in staged if rec["uid"] not in known]
        if fresh:
            rows.extend(_publish(root, info, spec, rows, fresh, tasks))
        elif rebuilt_tasks:
            fmt.atomic_write_parquet(root / fmt.TASKS_PATH, fmt.tasks_table(tasks))
        for key in fmt.video_keys(features):
            if "info" not in features[key] and rows:
                features[key]["info"] = vid.probe_video(root / info["video_path"].format(
                    video_key=key, chunk_index=rows[0][f"videos/{key}/chunk_index"],
                    file_index=rows[0][f"videos/{key}/file_index"]))
        _write_meta(root, info, rows, tasks)
        corrected = [k for k in _INFO_FROM_SPEC if old_info and old_info.get(k) != info.get(k)]
        if corrected:
            notes.append(f"{fmt.INFO_PATH}: {', '.join(corrected)} rewritten from {SPEC_PATH} (they disagreed)")
        # Everything is published: staged copies and unreferenced files of crashed runs can go.
        for folder, _ in staged:
            shutil.rmtree(folder, ignore_errors=True)
        for writer_dir in (root / fmt.STAGING_DIR).glob("*"):
            if writer_dir.is_dir() and not any(writer_dir.iterdir()):
                writer_dir.rmdir()
        _remove_cut_publications(root, info, rows, spec.chunks_size)
        return info


_INFO_FROM_SPEC = ("codebase_version", "fps", "features", "chunks_size", "data_path", "video_path")
"""info.json fields finalize derives from the recording spec alone (a damaged value is corrected, and said)."""


def _old_info(root: Path, notes: list[str]) -> dict[str, Any]:
    """The info.json being replaced, or {} when it is missing or unreadable (finalize rebuilds it from the spec)."""
    path = root / fmt.INFO_PATH
    if not path.exists():
        return {}
    try:
        old = fmt.read_json(path, "dataset info")
    except DatasetError:
        old = None
    if not isinstance(old, dict) or not isinstance(old.get("features", {}), dict):
        notes.append(f"{fmt.INFO_PATH} (it was unreadable) from {SPEC_PATH} and meta/episodes")
        return {}
    return old


def _check_rows(root: Path, rows: list[dict[str, Any]], old_info: dict[str, Any]) -> None:
    """Refuse to rebuild metadata over a meta/episodes that lost episodes: that would drop their files."""
    indices = [r.get("episode_index") for r in rows]
    if indices != list(range(len(rows))):
        raise CorruptDatasetError(
            f"{root / fmt.EPISODES_DIR} lists episode_index values {indices[:10]}{'...' if len(indices) > 10 else ''}, "
            "not 0..N-1: a meta/episodes file is missing or damaged; restore it (nothing was changed)")
    before = old_info.get("total_episodes")
    if isinstance(before, int) and not isinstance(before, bool) and before > len(rows):
        raise CorruptDatasetError(
            f"{root / fmt.INFO_PATH} counts {before} episodes but meta/episodes lists {len(rows)}: a meta/episodes "
            "file is missing or damaged; restore it (nothing was changed)")


def _tasks(root: Path, rows: list[dict[str, Any]]) -> tuple[list[str], bool]:
    """The task list of ``meta/tasks.parquet`` and False; or, when it is missing, unreadable or lacks a task
    the episodes name, the list rebuilt from meta/episodes and True.

    Finalize numbers tasks in the order episodes first name them, so the
    episodes' own ``tasks`` lists, in episode order, give the same indices.
    """
    named = list(dict.fromkeys(t for r in rows for t in (r.get("tasks") or [])))
    try:
        tasks = _read_tasks(root)
    except DatasetError:
        tasks = None
    if tasks is not None and all(t in tasks for t in named) and (tasks or not rows):
        return tasks, False
    return named, True


def _remove_cut_publications(root: Path, info: dict[str, Any], rows: list[dict[str, Any]], chunks: int) -> None:
    """Delete data/video files a crashed finalize wrote beyond the last published one, and temp files.

    An unreferenced file *before* the last referenced one is not a leftover but
    a sign of lost metadata: it is kept (``cortex data verify`` reports it).
    """
    referenced = _referenced_files(info, rows)
    kinds = [("data", "data/chunk-*/file-*.parquet")]
    kinds += [(f"videos/{k}", f"videos/{k}/chunk-*/file-*.mp4") for k in fmt.video_keys(info["features"])]
    for prefix, pattern in kinds:
        first_free = _next_ordinal(rows, prefix, chunks)
        for path in root.glob(pattern):
            if str(path.relative_to(root)) not in referenced and _ordinal_of(path, chunks) >= first_free:
                path.unlink()
    for path in [*root.glob("data/chunk-*/.*.tmp"), *root.glob("videos/*/chunk-*/.*.tmp")]:
        path.unlink()


def _ordinal_of(path: Path, chunks: int) -> int:
    """The file ordinal of ``.../chunk-CCC/file-FFF.ext`` (-1 for a name that is not of that form)."""
    try:
        return fmt.file_ordinal(int(path.parent.name.split("-")[1]), int(path.stem.split("-")[1]), chunks)
    except (IndexError, ValueError):
        return -1


def repair(root: str | Path) -> dict[str, Any]:
    """Recover a dataset after a crash, then verify it; returns ``meta/info.json``.

    Raises :class:`~cortex_sdk.errors.CorruptDatasetError` naming what could
    not be repaired (a truncated data file, a missing video...): repair never
    reports success over a dataset that does not read back. See
    :func:`repair_dataset` for the full report.
    """
    report = repair_dataset(root)
    report.verification.raise_if_problems("repair could not fix")
    return report.info


@dataclasses.dataclass
class RepairReport:
    """What :func:`repair_dataset` did: the new info.json, what it rebuilt, and the verification after it."""

    info: dict[str, Any]
    dropped_partial: int
    """Episodes in progress of dead writers that were removed."""
    rebuilt: list[str]
    verification: Any
    """:class:`~cortex_sdk.data.verify.Verification` of the repaired dataset."""

    def to_dict(self) -> dict[str, Any]:
        return {"info": self.info, "dropped_partial_episodes": self.dropped_partial, "rebuilt": list(self.rebuilt),
                "verification": self.verification.to_dict()}


def repair_dataset(root: str | Path) -> RepairReport:
    """Drop episodes whose writer died mid-episode, finalize (rebuilding unreadable info.json or
    tasks.parquet from the spec and meta/episodes), then verify every file.

    Only ``.partial`` folders of writers that no longer run are removed, so
    calling this while other workers record is safe. (A writer id not made by
    the default ``host-pid-random`` scheme cannot be checked and counts as
    stopped.) Files that cannot be rebuilt (data, videos, meta/episodes) are
    never deleted or rewritten: they are reported in the verification.
    """
    from cortex_sdk.data.verify import verify_dataset

    root = Path(root)
    staging = root / fmt.STAGING_DIR
    dropped = 0
    if staging.is_dir():
        for writer_dir in staging.iterdir():
            if writer_dir.is_dir() and not _pid_alive(writer_dir.name):
                for partial in writer_dir.glob("ep-*.partial"):
                    shutil.rmtree(partial, ignore_errors=True)
                    dropped += 1
    notes: list[str] = []
    info = _finalize(root, notes)
    return RepairReport(info, dropped, notes, verify_dataset(root))


def _publish(root: Path, info: dict, spec: DatasetSpec, rows: list[dict[str, Any]],
             fresh: list[tuple[Path, dict[str, Any]]], tasks: list[str]) -> list[dict[str, Any]]:
    """Write data and video files for ``fresh`` episodes (``tasks`` grows with their new tasks); return their
    meta/episodes rows. The files' digests are recorded before meta/episodes, the point of no return."""
    features = info["features"]
    chunks = spec.chunks_size
    written: list[str] = []
    task_index = {t: i for i, t in enumerate(tasks)}
    for _, rec in fresh:
        for t in rec["tasks"]:
            if t not in task_index:
                task_index[t] = len(tasks)
                tasks.append(t)
    first_episode = len(rows)
    first_frame = rows[-1]["dataset_to_index"] if rows else 0
    new_rows: list[dict[str, Any]] = []
    from_index = first_frame
    for j, (folder, rec) in enumerate(fresh):
        new_rows.append({
            "episode_index": first_episode + j,
            "tasks": rec["tasks"],
            "length": rec["length"],
            "dataset_from_index": from_index,
            "dataset_to_index": from_index + rec["length"],
        })
        from_index += rec["length"]

    # Data: rewrite index columns and pack into files under the size cap.
    tables = []
    for j, (folder, rec) in enumerate(fresh):
        table = fmt.read_parquet(folder / "data.parquet")
        n = table.num_rows
        if n != rec["length"]:
            raise CorruptDatasetError(f"{folder}/data.parquet has {n} rows, episode.json says {rec['length']}; delete {folder}")
        start = new_rows[j]["dataset_from_index"]
        task_col = table.column("task").to_pylist()
        cols = {}
        for key in features:
            if key == "index":
                cols[key] = pa.array(np.arange(start, start + n, dtype=np.int64))
            elif key == "episode_index":
                cols[key] = pa.array(np.full(n, new_rows[j]["episode_index"], dtype=np.int64))
            elif key == "task_index":
                cols[key] = pa.array(np.array([task_index[t] for t in task_col], dtype=np.int64))
            elif features[key]["dtype"] != "video":
                cols[key] = table.column(key)
        tables.append(pa.table(cols))
    sizes = [(folder / "data.parquet").stat().st_size for folder, _ in fresh]
    ordinal = _next_ordinal(rows, "data", chunks)
    for group in _pack(sizes, spec.data_files_size_in_mb * 1024 * 1024):
        c, f = fmt.chunk_file(ordinal, chunks)
        path = root / info["data_path"].format(chunk_index=c, file_index=f)
        fmt.atomic_write_parquet(path, pa.concat_tables([tables[j] for j in group]),
                                 row_group_sizes=[tables[j].num_rows for j in group])
        written.append(str(path.relative_to(root)))
        for j in group:
            new_rows[j]["data/chunk_index"], new_rows[j]["data/file_index"] = c, f
        ordinal += 1

    # Videos: remux episodes back to back per key (one file per episode for codecs we cannot join).
    for key in fmt.video_keys(features):
        parts = [folder / f"{key}.mp4" for folder, _ in fresh]
        sizes = [p.stat().st_size for p in parts]
        ordinal = _next_ordinal(rows, f"videos/{key}", chunks)
        cap = spec.video_files_size_in_mb * 1024 * 1024 if spec.video_codec in vid.REMUXABLE_CODECS else 0
        for group in _pack(sizes, cap):
            c, f = fmt.chunk_file(ordinal, chunks)
            path = root / info["video_path"].format(video_key=key, chunk_index=c, file_index=f)
            path.parent.mkdir(parents=True, exist_ok=True)
            if len(group) == 1:
                _link_or_copy(parts[group[0]], path)
            else:
                tmp = path.with_name(f".{path.name}.tmp")
                vid.concat_videos([parts[j] for j in group], [fresh[j][1]["length"] for j in group], tmp, spec.fps)
                os.replace(tmp, path)
            written.append(str(path.relative_to(root)))
            offset = 0.0
            for j in group:
                length = fresh[j][1]["length"] / spec.fps
                new_rows[j][f"videos/{key}/chunk_index"] = c
                new_rows[j][f"videos/{key}/file_index"] = f
                new_rows[j][f"videos/{key}/from_timestamp"] = offset
                new_rows[j][f"videos/{key}/to_timestamp"] = offset + length
                offset = offset + length
            ordinal += 1

    # Per-episode stats (index columns computed now that they are known) and Cortex fields.
    for j, (folder, rec) in enumerate(fresh):
        st = stats_from_json(rec["stats"])
        for key in ("timestamp", "frame_index", "index", "episode_index", "task_index"):
            col = tables[j].column(key).to_numpy().astype(np.float64)
            st[key] = feature_stats(col)
        row = new_rows[j]
        for key in sorted(st):
            for s in fmt.STAT_KEYS:
                if s in st[key]:
                    row[f"stats/{key}/{s}"] = np.asarray(st[key][s]).tolist()
        row.update({
            "embodiment": rec["embodiment"],
            "success": rec["success"],
            "credit": rec["credit"],
            "interventions": rec["interventions"],
            "intervention_causes": rec["intervention_causes"],
            "failure_cause": rec["failure_cause"],
            "cortex/uid": rec["uid"],
            "cortex/seed": rec.get("seed"),
        })

    fmt.record_digests(root, written, keep=_referenced_files(info, rows))
    fmt.atomic_write_parquet(root / fmt.TASKS_PATH, fmt.tasks_table(tasks))
    ep_ordinal = _next_ordinal(rows, "meta/episodes", chunks)
    c, f = fmt.chunk_file(ep_ordinal, chunks)
    for row in new_rows:
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = c, f
    fmt.atomic_write_parquet(root / fmt.EPISODES_PATH.format(chunk_index=c, file_index=f), _episodes_table(new_rows))
    return new_rows


_EPISODE_TYPES = {
    "episode_index": pa.int64(), "tasks": pa.list_(pa.string()), "length": pa.int64(),
    "dataset_from_index": pa.int64(), "dataset_to_index": pa.int64(),
    "data/chunk_index": pa.int64(), "data/file_index": pa.int64(),
    "meta/episodes/chunk_index": pa.int64(), "meta/episodes/file_index": pa.int64(),
    "embodiment": pa.string(), "success": pa.bool_(), "credit": pa.float64(), "interventions": pa.int64(),
    "intervention_causes": pa.list_(pa.string()), "failure_cause": pa.string(), "cortex/uid": pa.string(),
    "cortex/seed": pa.int64(),
}


def _episodes_table(rows: list[dict[str, Any]]) -> pa.Table:
    keys = list(rows[0])
    cols = {}
    for k in keys:
        values = [r[k] for r in rows]
        if k in _EPISODE_TYPES:
            cols[k] = pa.array(values, type=_EPISODE_TYPES[k])
        elif k.endswith("chunk_index") or k.endswith("file_index"):
            cols[k] = pa.array(values, type=pa.int64())
        elif k.endswith("_timestamp"):
            cols[k] = pa.array(values, type=pa.float64())
        else:
            cols[k] = pa.array(values)
    return pa.table(cols)


def _read_tasks(root: Path) -> list[str]:
    path = root / fmt.TASKS_PATH
    if not path.exists():
        return []
    table = fmt.read_parquet(path)
    if "task_index" not in table.column_names or "task" not in table.column_names:
        raise CorruptDatasetError(f"{path} has columns {table.column_names}; expected 'task_index' and 'task'")
    return fmt.task_list(table, "task", path)


def _write_meta(root: Path, info: dict, rows: list[dict[str, Any]], tasks: list[str]) -> None:
    """Recompute ``stats.json`` and ``info.json`` from the episode rows (the source of truth)."""
    info["total_episodes"] = len(rows)
    info["total_frames"] = rows[-1]["dataset_to_index"] if rows else 0
    info["total_tasks"] = len(tasks)
    info["splits"] = {"train": f"0:{len(rows)}"} if rows else {}
    embodiments = sorted({r["embodiment"] for r in rows if r.get("embodiment")})
    if info.get("robot_type") is None and len(embodiments) == 1:
        info["robot_type"] = embodiments[0]
    if rows:
        per_episode = []
        for r in rows:
            st: dict[str, dict[str, np.ndarray]] = {}
            for k, v in r.items():
                if k.startswith("stats/"):
                    _, feature, stat = k.split("/", 2)
                    st.setdefault(feature, {})[stat] = np.asarray(v, dtype=np.float64)
            per_episode.append(st)
        stats = aggregate_stats(per_episode)
        fmt.atomic_write_json(root / fmt.STATS_PATH, stats_to_json(stats))
    fmt.atomic_write_json(root / fmt.INFO_PATH, info)
