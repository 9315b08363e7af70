"""``cortex data verify``: every file of a dataset opens, decodes and holds what its metadata claims.

Opening a dataset (:func:`~cortex_sdk.data.reader.open_dataset`) checks the
layout and the numeric columns, but camera frames are decoded only when a
loader asks for them, so a missing or damaged video used to surface hours
into a finetune. :func:`verify_dataset` checks everything up front and lists
every problem it finds, not just the first:

* ``meta/info.json`` (types and templates), ``meta/tasks.parquet`` and
  every ``meta/episodes`` file read; episodes are numbered 0..N-1 with
  contiguous frame ranges, and the totals in info.json match them;
* every data parquet reads completely, holds exactly the rows of its
  episodes (``index``, ``episode_index``) and only task indices its episodes
  name; embedded images decode to the shape info.json declares;
* every video file decodes to the end and has a frame at each timestamp of
  each episode it holds, of the declared size;
* files Cortex published match the sha256 recorded at finalize
  (``.cortex/digests.json``): a flipped byte that still decodes is caught
  (a file that fails its digest is reported once, without decoding it);
* no data or video file lies beside the published ones unreferenced.

It reads but never writes. Decoding costs about what one epoch of loading
does, which is why ``cortex data info --fast`` skips it.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Any

from cortex_sdk.data import format as fmt
from cortex_sdk.data import video as vid
from cortex_sdk.errors import CorruptDatasetError, DatasetError

EPISODE_COLUMNS = ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
                   "data/file_index")
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")


@dataclasses.dataclass
class Problem:
    """One thing wrong: the file (relative to the root; "" for the dataset as a whole) and what, with the fix."""

    path: str
    detail: str

    def __str__(self) -> str:
        return f"{self.path}: {self.detail}" if self.path else self.detail


@dataclasses.dataclass
class Verification:
    """What :func:`verify_dataset` checked and found."""

    root: Path
    checked: list[str] = dataclasses.field(default_factory=list)
    """Files read (relative paths)."""
    problems: list[Problem] = dataclasses.field(default_factory=list)
    frames_decoded: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, path: str | Path, detail: str) -> None:
        self.problems.append(Problem(self._rel(path), detail))

    def _rel(self, path: str | Path) -> str:
        path = Path(path)
        try:
            return str(path.relative_to(self.root))
        except ValueError:
            return str(path) if str(path) not in ("", ".") else ""

    def to_dict(self) -> dict[str, Any]:
        return {"root": str(self.root), "ok": self.ok, "files_checked": len(self.checked),
                "frames_decoded": self.frames_decoded,
                "problems": [{"path": p.path, "detail": p.detail} for p in self.problems]}

    def raise_if_problems(self, what: str = "verification found") -> None:
        """One :class:`CorruptDatasetError` line: how many problems, the first ones, and the fix."""
        if self.ok:
            return
        shown = "; ".join(str(p) for p in self.problems[:3])
        more = f" (and {len(self.problems) - 3} more: `cortex data verify {self.root}` lists them)" \
            if len(self.problems) > 3 else ""
        raise CorruptDatasetError(
            f"{self.root}: {what} {len(self.problems)} problem(s): {shown}{more}; restore the damaged files from a "
            "backup or re-record those episodes")


def verify_dataset(root: str | Path) -> Verification:
    """Check every file of the dataset at ``root`` (module docstring); never raises for a damaged dataset."""
    v = Verification(Path(root))
    try:
        info = fmt.load_info(v.root)
    except DatasetError as exc:
        v.add(fmt.INFO_PATH if v.root.is_dir() else "", _strip_root(str(exc), v.root))
        return v
    v.checked.append(fmt.INFO_PATH)
    tasks = _check_tasks(v, info)
    rows = _check_episodes(v, info)
    if rows is None:
        return v
    _check_totals(v, info, rows)
    digests = fmt.load_digests(v.root)
    _check_data_files(v, info, rows, tasks, digests)
    for key in fmt.video_keys(info["features"]):
        _check_videos(v, info, rows, key, digests)
    _check_unreferenced(v, info, rows)
    _check_stats(v)
    if v.ok:
        _check_reader(v)
    return v


def _check_stats(v: Verification) -> None:
    from cortex_sdk.data.stats import stats_from_json

    path = v.root / fmt.STATS_PATH
    if not path.exists():
        return
    try:
        stats_from_json(fmt.read_json(path, "dataset stats"), fmt.STATS_PATH)
    except DatasetError as exc:
        v.add(path, _strip_root(str(exc), v.root).replace(f"{fmt.STATS_PATH} ", "", 1))
        return
    v.checked.append(fmt.STATS_PATH)


def _check_reader(v: Verification) -> None:
    """Last, the reader's own consistency checks: a dataset that verifies is one that opens."""
    from cortex_sdk.data.reader import DatasetReader

    try:
        DatasetReader(v.root, roles=False)
    except DatasetError as exc:
        v.add("", _strip_root(str(exc), v.root))


def _strip_root(message: str, root: Path) -> str:
    return message.replace(f"{root}/", "")


# ---------------------------------------------------------------------- metadata


def _check_tasks(v: Verification, info: dict[str, Any]) -> list[str] | None:
    path = v.root / fmt.TASKS_PATH
    if not path.exists():
        if info["total_episodes"]:
            v.add(path, "missing; every v3.0 dataset has it (`cortex data repair` rebuilds it for a Cortex recording)")
        return None
    try:
        table = fmt.read_parquet(path)
        task_col = "task" if "task" in table.column_names else "__index_level_0__"
        if "task_index" not in table.column_names or task_col not in table.column_names:
            raise CorruptDatasetError(f"has columns {table.column_names}; expected 'task_index' and 'task'")
        tasks = fmt.task_list(table, task_col, path)
    except DatasetError as exc:
        v.add(path, _strip_root(str(exc), v.root))
        return None
    v.checked.append(fmt.TASKS_PATH)
    return tasks


def _check_episodes(v: Verification, info: dict[str, Any]) -> list[dict[str, Any]] | None:
    """The meta/episodes rows in episode order, or None when they cannot be trusted (each problem added)."""
    paths = sorted((v.root / fmt.EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    if not paths:
        if info["total_episodes"]:
            v.add(fmt.EPISODES_DIR, f"holds no parquet files but info.json lists {info['total_episodes']} episodes")
            return None
        return []
    required = list(EPISODE_COLUMNS)
    for key in fmt.video_keys(info["features"]):
        required += [f"videos/{key}/{c}" for c in VIDEO_COLUMNS]
    rows: list[dict[str, Any]] = []
    broken = False
    for path in paths:
        try:
            table = fmt.read_parquet(path)
        except DatasetError as exc:
            v.add(path, _strip_root(str(exc), v.root))
            broken = True
            continue
        missing = [c for c in required if c not in table.column_names]
        if missing:
            v.add(path, f"lacks episode column(s) {missing}")
            broken = True
            continue
        v.checked.append(str(path.relative_to(v.root)))
        rows.extend(table.to_pylist())
    if broken:
        return None
    return _ordered_rows(v, rows, info)


def _ordered_rows(v: Verification, rows: list[dict[str, Any]], info: dict[str, Any]) -> list[dict[str, Any]] | None:
    numeric = [c for c in rows[0] if c in EPISODE_COLUMNS or c.endswith(("chunk_index", "file_index"))] if rows else []
    for r in rows:
        bad = [c for c in numeric if not isinstance(r.get(c), int)]
        if bad:
            v.add(fmt.EPISODES_DIR, f"episode row {r.get('episode_index')!r} has non-integer {bad}")
            return None
    rows.sort(key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in rows] != list(range(len(rows))):
        v.add(fmt.EPISODES_DIR, "episode_index values are not 0..N-1 (a meta/episodes file is missing or damaged)")
        return None
    start = 0
    for r in rows:
        if r["dataset_from_index"] != start or r["dataset_to_index"] - start != r["length"] or r["length"] < 1:
            v.add(fmt.EPISODES_DIR, f"episode {r['episode_index']} spans [{r['dataset_from_index']}, "
                                    f"{r['dataset_to_index']}) with length {r['length']}; expected to start at {start}")
            return None
        start = r["dataset_to_index"]
    return rows


def _check_totals(v: Verification, info: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    frames = rows[-1]["dataset_to_index"] if rows else 0
    if info["total_episodes"] != len(rows) or info["total_frames"] != frames:
        v.add(fmt.INFO_PATH, f"claims {info['total_episodes']} episodes and {info['total_frames']} frames; "
                             f"meta/episodes holds {len(rows)} and {frames}")


def _digest_problem(v: Verification, path: Path, digests: dict[str, dict[str, Any]]) -> bool:
    """Add a problem when ``path`` differs from its recorded size or sha256; True when it does."""
    entry = digests.get(str(path.relative_to(v.root)))
    if entry is None:
        return False
    size = path.stat().st_size
    if size != entry["bytes"]:
        v.add(path, f"is {size} bytes, {entry['bytes']} were written (truncated or appended to)")
        return True
    if fmt.file_sha256(path) != entry["sha256"]:
        v.add(path, "does not match the sha256 recorded when it was written (its bytes changed)")
        return True
    return False


def _groups(rows: list[dict[str, Any]], prefix: str) -> dict[tuple[int, int], list[dict[str, Any]]]:
    out: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault((r[f"{prefix}/chunk_index"], r[f"{prefix}/file_index"]), []).append(r)
    return out


# ---------------------------------------------------------------------- data files


def _check_data_files(v: Verification, info: dict[str, Any], rows: list[dict[str, Any]], tasks: list[str] | None,
                      digests: dict[str, dict[str, Any]]) -> None:
    for (chunk, file), episodes in _groups(rows, "data").items():
        path = v.root / info["data_path"].format(chunk_index=chunk, file_index=file)
        if not path.exists():
            v.add(path, f"is missing; it holds episodes {_span(episodes)}")
            continue
        if _digest_problem(v, path, digests):
            continue
        try:
            table = fmt.read_parquet(path)
        except DatasetError as exc:
            v.add(path, f"cannot be read ({_inner(exc)}); it holds episodes {_span(episodes)}")
            continue
        v.checked.append(str(path.relative_to(v.root)))
        _check_data_table(v, path, table, episodes, info["features"], tasks)


def _span(episodes: list[dict[str, Any]]) -> str:
    first, last = episodes[0]["episode_index"], episodes[-1]["episode_index"]
    return str(first) if first == last else f"{first}-{last}"


def _inner(exc: Exception) -> str:
    text = str(exc)
    start = text.find(" (")
    return text[start + 2:text.rfind(")")] if start >= 0 and text.rfind(")") > start else text


def _check_data_table(v: Verification, path: Path, table: Any, episodes: list[dict[str, Any]],
                      features: dict[str, dict], tasks: list[str] | None) -> None:
    expected = sum(e["length"] for e in episodes)
    if table.num_rows != expected:
        v.add(path, f"holds {table.num_rows} rows; meta/episodes says {expected} for episodes {_span(episodes)}")
        return
    declared = [k for k, f in features.items() if f["dtype"] in (*fmt.NUMERIC_DTYPES, "image")]
    missing = [k for k in declared if k not in table.column_names]
    if missing:
        v.add(path, f"lacks column(s) {missing} that info.json declares")
        return
    index = table.column("index").to_pylist()
    owner = table.column("episode_index").to_pylist()
    lo = episodes[0]["dataset_from_index"]
    if index != list(range(lo, lo + expected)):
        v.add(path, f"its index column is not {lo}..{lo + expected - 1} (the rows of episodes {_span(episodes)})")
        return
    want = [e["episode_index"] for e in episodes for _ in range(e["length"])]
    if owner != want:
        v.add(path, f"its episode_index column disagrees with meta/episodes for episodes {_span(episodes)}")
        return
    if "task_index" in table.column_names and tasks is not None:
        _check_task_indices(v, path, table.column("task_index").to_pylist(), episodes, tasks)
    for key in [k for k in declared if features[k]["dtype"] == "image"]:
        _check_images(v, path, table.column(key).to_pylist(), key, tuple(features[key]["shape"]))


def _check_task_indices(v: Verification, path: Path, values: list[Any], episodes: list[dict[str, Any]],
                        tasks: list[str]) -> None:
    start = 0
    for e in episodes:
        named = set(e.get("tasks") or [])
        seen = set(values[start:start + e["length"]])
        start += e["length"]
        bad = [i for i in seen if not isinstance(i, int) or not 0 <= i < len(tasks)]
        if bad:
            v.add(path, f"episode {e['episode_index']} has task_index {sorted(map(str, bad))[:3]}, outside "
                        f"meta/tasks.parquet's 0..{len(tasks) - 1}")
            return
        if named and not {tasks[i] for i in seen} <= named:
            v.add(path, f"episode {e['episode_index']}'s task_index values name tasks meta/episodes does not list "
                        "for it (meta/tasks.parquet and the data disagree)")
            return


def _check_images(v: Verification, path: Path, values: list[Any], key: str, shape: tuple[int, ...]) -> None:
    from PIL import Image

    for row, value in enumerate(values):
        data = value.get("bytes") if isinstance(value, dict) else value
        try:
            with Image.open(io.BytesIO(data)) as img:
                size = (img.height, img.width)
                img.load()
        except Exception as exc:  # noqa: BLE001 - PIL raises many kinds for bad bytes
            v.add(path, f"image {row} of {key!r} cannot be decoded ({type(exc).__name__})")
            return
        if size != shape[:2]:
            v.add(path, f"image {row} of {key!r} is {size[0]}x{size[1]}; info.json says {shape[0]}x{shape[1]}")
            return
    v.frames_decoded += len(values)


# ---------------------------------------------------------------------- videos


def _check_videos(v: Verification, info: dict[str, Any], rows: list[dict[str, Any]], key: str,
                  digests: dict[str, dict[str, Any]]) -> None:
    fps = info["fps"]
    shape = tuple(info["features"][key]["shape"][:2])
    for (chunk, file), episodes in _groups(rows, f"videos/{key}").items():
        path = v.root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
        if not path.exists():
            v.add(path, f"is missing; it holds the {key} frames of episodes {_span(episodes)}")
            continue
        if _digest_problem(v, path, digests):
            continue
        try:
            numbers, size = vid.frame_numbers(path, fps)
        except DatasetError as exc:
            v.add(path, f"cannot be decoded ({_inner(exc)}); it holds episodes {_span(episodes)}")
            continue
        v.checked.append(str(path.relative_to(v.root)))
        v.frames_decoded += len(numbers)
        if numbers and size != shape:
            v.add(path, f"frames are {size[0]}x{size[1]}; info.json says {shape[0]}x{shape[1]}")
            continue
        _check_frame_coverage(v, path, set(numbers), episodes, key, fps)


def _check_frame_coverage(v: Verification, path: Path, have: set[int], episodes: list[dict[str, Any]], key: str,
                          fps: int) -> None:
    for e in episodes:
        start = e.get(f"videos/{key}/from_timestamp")
        if not isinstance(start, (int, float)):
            v.add(fmt.EPISODES_DIR, f"episode {e['episode_index']} has from_timestamp {start!r} for {key}")
            return
        first = int(round(start * fps))
        lacking = [n for n in range(first, first + e["length"]) if n not in have]
        if lacking:
            v.add(path, f"has no frame at {len(lacking)} of the {e['length']} timestamps of episode "
                        f"{e['episode_index']} (first {lacking[0] / fps:.3f} s); the video is shorter than "
                        "meta/episodes says")
            return


def _check_unreferenced(v: Verification, info: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    referenced = {info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
                  for r in rows}
    for key in fmt.video_keys(info["features"]):
        referenced |= {info["video_path"].format(video_key=key, chunk_index=r[f"videos/{key}/chunk_index"],
                                                 file_index=r[f"videos/{key}/file_index"]) for r in rows}
    for path in sorted([*v.root.glob("data/chunk-*/file-*.parquet"), *v.root.glob("videos/*/chunk-*/file-*.mp4")]):
        if str(path.relative_to(v.root)) not in referenced:
            v.add(path, "is not referenced by meta/episodes (its episodes' metadata is lost, or it is a stray file)")
