"""Publishing staged episodes into the LeRobot v3.0 layout: :func:`finalize`.

:class:`~cortex_sdk.data.writer.DatasetWriter` commits each episode to its own
staging folder; :func:`finalize` moves the committed ones into the v3.0 layout.
Under the dataset's lock (:func:`locked`) it assigns episode and frame indices
after those already published, packs episodes into
``data/chunk-XXX/file-YYY.parquet`` (one row group per episode) and
``videos/<key>/chunk-XXX/file-YYY.mp4`` (remuxed back to back) up to the size
caps, then rewrites ``meta/tasks.parquet``, appends a ``meta/episodes`` file,
and recomputes ``meta/stats.json`` and ``meta/info.json`` from
``meta/episodes``.

Why it is safe to re-run: files are written new-then-renamed, in an order
where ``meta/episodes`` is the point of no return (data and video digests are
recorded before it, the staged copies removed after it); each staged episode
carries a uid that ``meta/episodes`` records. Re-running finalize after a
crash at any point therefore neither loses nor duplicates an episode, and
running it twice changes nothing. ``meta/episodes`` is the source of truth:
info.json and stats.json are derived from it and the recording spec.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cortex_sdk.data import format as fmt
from cortex_sdk.data import video as vid
from cortex_sdk.data.spec import DatasetSpec
from cortex_sdk.data.stats import aggregate_stats, feature_stats, stats_from_json, stats_from_row, stats_to_json, stats_to_row
from cortex_sdk.errors import CorruptDatasetError, DatasetError


@contextmanager
def locked(root: Path) -> Iterator[None]:
    """Hold the dataset's exclusive lock (``.cortex/lock``): finalize, and a writer creating the dataset, run alone."""
    lock = root / fmt.LOCK_PATH
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def finalize(root: str | Path, notes: list[str] | None = None) -> dict[str, Any]:
    """Publish committed staged episodes of ``root`` and rebuild its metadata (idempotent); returns ``meta/info.json``.

    ``notes``, if given, receives what finalize had to rebuild (an unreadable info.json or tasks.parquet).
    """
    return _finalize(Path(root), [] if notes is None else notes)


def _finalize(root: Path, notes: list[str]) -> dict[str, Any]:
    """:func:`finalize`, appending to ``notes`` what it had to rebuild (an unreadable info.json or tasks.parquet)."""
    spec_path = root / fmt.SPEC_PATH
    if not spec_path.exists():
        raise DatasetError(f"{root} was not recorded by Cortex (no {fmt.SPEC_PATH}); nothing to finalize")
    with locked(root):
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
            notes.append(f"{fmt.INFO_PATH}: {', '.join(corrected)} rewritten from {fmt.SPEC_PATH} (they disagreed)")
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
        notes.append(f"{fmt.INFO_PATH} (it was unreadable) from {fmt.SPEC_PATH} and meta/episodes")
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


def _read_tasks(root: Path) -> list[str]:
    path = root / fmt.TASKS_PATH
    if not path.exists():
        return []
    table = fmt.read_parquet(path)
    if "task_index" not in table.column_names or "task" not in table.column_names:
        raise CorruptDatasetError(f"{path} has columns {table.column_names}; expected 'task_index' and 'task'")
    return fmt.task_list(table, "task", path)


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
    # Seeded episodes in seed order, whatever worker finished first: two collections of the same seeds
    # publish the same dataset (the same split and batches downstream). Unseeded ones follow in commit order.
    found.sort(key=lambda fr: (fr[1].get("seed") is None, fr[1].get("seed") or 0, fr[1]["committed_ns"], fr[1]["uid"]))
    return found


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
        row.update(stats_to_row(st))
        row.update({
            "embodiment": rec["embodiment"],
            "success": rec["success"],
            "credit": rec["credit"],
            "interventions": rec["interventions"],
            "intervention_causes": rec["intervention_causes"],
            "failure_cause": rec["failure_cause"],
            "cortex/uid": rec["uid"],
            "cortex/seed": rec.get("seed"),
            "cortex/randomization": None if rec.get("randomization") is None else json.dumps(rec["randomization"]),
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
    "cortex/seed": pa.int64(), "cortex/randomization": pa.string(),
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
        stats = aggregate_stats([stats_from_row(r) for r in rows])
        fmt.atomic_write_json(root / fmt.STATS_PATH, stats_to_json(stats))
    fmt.atomic_write_json(root / fmt.INFO_PATH, info)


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


__all__ = ["finalize", "locked"]
