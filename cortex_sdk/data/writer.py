"""Crash-safe recording of LeRobot v3.0 datasets.

Recording and publishing are two steps:

1. :meth:`DatasetWriter.start_episode` / :meth:`~DatasetWriter.add_frame` /
   :meth:`~DatasetWriter.end_episode` stage each episode in its own folder
   ``.cortex/staging/<writer>/ep-NNNNNN.partial/`` (camera frames are encoded
   to MP4 as they arrive). ``end_episode`` writes the frame table and an
   ``episode.json`` (outcome, statistics, identity), fsyncs them and renames
   the folder to ``ep-NNNNNN``: that rename is the commit. A crash loses at
   most the episode in progress; a killed writer leaves a ``.partial`` folder
   that :func:`~cortex_sdk.data.repair.repair` removes.
2. :meth:`DatasetWriter.finalize` (:func:`cortex_sdk.data.publish.finalize`;
   also :func:`cortex_sdk.data.repair.repair`, or ``cortex data repair DIR``)
   moves committed episodes into the v3.0 layout; see
   :mod:`cortex_sdk.data.publish` for how, and why re-running it after a crash
   at any point neither loses nor duplicates an episode.

Several writers (parallel collection workers) may stage into one root at the
same time; each has its own writer id, and finalize holds an exclusive lock.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import socket
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cortex_sdk.contract import Intervention, Outcome
from cortex_sdk.data import format as fmt
from cortex_sdk.data import video as vid
from cortex_sdk.data.arrow import arrow_type, encode_png, to_arrow
from cortex_sdk.data.publish import finalize, locked
from cortex_sdk.data.spec import DatasetSpec
from cortex_sdk.data.stats import feature_stats, histogram_stats, stats_to_json
from cortex_sdk.errors import DatasetError


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def default_writer_id() -> str:
    """A fresh writer id, ``host-pid-random`` (:func:`writer_running` reads it back)."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def writer_running(writer_id: str) -> bool:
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
        self.writer_id = writer_id or default_writer_id()
        _make_root(self.root)
        with locked(self.root):
            spec_path = self.root / fmt.SPEC_PATH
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
                ep.columns[key].append({"bytes": encode_png(arr), "path": None})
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
        randomization: dict[str, Any] | None = None,
    ) -> int:
        """Commit the episode (crash-safe from here on); returns its number of frames.

        ``outcome`` is the task's success and credit (``None`` when unknown,
        e.g. imported demonstrations); ``failure_cause`` names what went wrong
        (the injected failure mode, or the cause of the end); ``seed`` the
        simulation seed the episode was reset with (``cortex/seed``: which seeds a
        policy was trained on, so evaluation can keep clear of them); ``randomization`` the robustness
        variation that seed drew (``cortex/randomization``, JSON text; None for the nominal scene).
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
                columns[key] = pa.array(ep.columns[key], type=arrow_type(ft))
            elif ft["dtype"] != "video":
                values = np.stack(ep.columns[key])
                columns[key] = to_arrow(values, ft)
                stats[key] = feature_stats(values.reshape(ep.frames, -1).astype(np.float64))
            if ft["dtype"] in fmt.VISUAL_DTYPES:
                stats[key] = {**histogram_stats(ep.hist[key]), "count": np.array([ep.frames])}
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
            "randomization": randomization,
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


__all__ = ["DatasetWriter", "default_writer_id", "feature_difference", "writer_running"]
