"""The deploy log: one JSON object per line, and its summary (``cortex deploy summary LOG``).

Record types (field ``type``)::

    start     the run's settings (embodiment, task, checkpoint, k, tick period, pacing)
    decision  one planner decision: obs_tick, due_tick, ready_tick, start_tick (robot ticks),
              latency_ms (wall, packet -> chunk), e2e_ms (observation -> first commanded tick, robot time),
              late, outcome (loaded | invalid | stale | discarded), chosen, scores, candidates,
              advantage, indicator, subtask, timings_ms, safety (mapper event kinds)
    event     hold (why: late | invalid | stale), intervention (cause, detail, remedy)
    end       the run's report (success, completion time, interventions, misses, latencies)

Lines are flushed as they are written, so a crashed run leaves a readable log.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import IO, Any

import numpy as np

from cortex_sdk.errors import ConfigError


class DecisionLog:
    """Append JSON-lines records to ``path`` (or keep them in memory when ``path`` is None)."""

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.records: list[dict[str, Any]] = []
        self._file: IO[str] | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w")

    def write(self, record: dict[str, Any]) -> None:
        self.records.append(record)
        if self._file is not None:
            self._file.write(json.dumps(record, default=_plain) + "\n")
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """Every record of a deploy log; a torn last line (a crash mid-write) is skipped.

    Anything that is not a deploy log (binary bytes, a JSON list, a start
    record without its tick period) is a :class:`ConfigError` naming the file
    and line, never a traceback from deep inside :func:`summarize`.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"deploy log {path} does not exist; pass the file `cortex deploy --log` wrote")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise ConfigError(f"deploy log {path} is not a UTF-8 text file; pass the JSON-lines file "
                          "`cortex deploy --log` wrote") from None
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            if number == len(lines):
                break
            raise ConfigError(f"deploy log {path} line {number} is not JSON; the file is not a deploy log") from None
        if not isinstance(record, dict):
            raise ConfigError(f"deploy log {path} line {number} is a JSON {type(record).__name__}, not an object; "
                              "the file is not a deploy log")
        records.append(record)
    check_records(records, str(path))
    return records


_NUMBERS = {"start": ("tick_s",), "decision": ("latency_ms", "e2e_ms", "tick"), "event": ("tick",),
            "end": ("ticks", "tick")}
"""Fields per record type that :func:`summarize` computes with (each a number where present)."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_record(record: dict[str, Any], where: str, index: int) -> None:
    kind = record.get("type")
    for key in _NUMBERS.get(kind, ()) if isinstance(kind, str) else ():
        if record.get(key) is not None and not _is_number(record[key]):
            raise ConfigError(f"{where}: record {index} ({kind}) has {key} = {record[key]!r}, not a finite number; "
                              "the log is corrupt, pass the file `cortex deploy --log` wrote")
    timings = record.get("timings_ms")
    if timings is not None and (not isinstance(timings, dict) or not _is_number(timings.get("inference", 0))):
        raise ConfigError(f"{where}: record {index} has timings_ms = {timings!r}; expected an object of numbers")
    for key in ("outcome", "why", "kind"):
        if record.get(key) is not None and not isinstance(record[key], str):
            raise ConfigError(f"{where}: record {index} has {key} = {record[key]!r}, not a string; the log is corrupt")


def check_records(records: list[Any], where: str = "deploy log") -> None:
    """Raise :class:`ConfigError` unless ``records`` is a deploy log: a start record with a tick period first."""
    if not records or not isinstance(records[0], dict) or records[0].get("type") != "start":
        raise ConfigError(f"{where} does not start with a deploy 'start' record; it is not a deploy log")
    tick_s = records[0].get("tick_s")
    if not _is_number(tick_s) or tick_s <= 0:
        raise ConfigError(f"{where}: the start record has tick_s = {tick_s!r}; a deploy log records its tick "
                          "period in seconds (e.g. 0.0333); pass the file `cortex deploy --log` wrote")
    for index, record in enumerate(records):
        if not isinstance(record, dict):
            raise ConfigError(f"{where}: record {index} is a {type(record).__name__}, not an object")
        _check_record(record, where, index)


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "p50": None, "p95": None, "max": None}
    arr = np.asarray(values, dtype=float)
    return {"mean": round(float(arr.mean()), 3), "p50": round(float(np.percentile(arr, 50)), 3),
            "p95": round(float(np.percentile(arr, 95)), 3), "max": round(float(arr.max()), 3)}


NEAR_GRIPPER_CM = 5.0
"""An object this close (horizontally) to the gripper is where a grasp or a placement is decided."""


def _estimate_error(decisions: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Percentiles of the logged estimate errors (simulation runs with an estimator; None otherwise): over every
    object of every decision, and over those within :data:`NEAR_GRIPPER_CM` of the gripper."""
    errors = [e for d in decisions for e in d.get("estimate_error") or ()]
    if not errors:
        return None
    near = [e for e in errors if e["gripper_cm"] < NEAR_GRIPPER_CM]
    return {"samples": len(errors), "xy_cm": _percentiles([e["xy_cm"] for e in errors]),
            "yaw_deg": _percentiles([e["yaw_deg"] for e in errors]),
            "near_samples": len(near), "near_xy_cm": _percentiles([e["xy_cm"] for e in near]),
            "near_yaw_deg": _percentiles([e["yaw_deg"] for e in near])}


def summarize(records: list[dict[str, Any]] | str | Path) -> dict[str, Any]:
    """Counts and latency statistics of a deploy log (records or a path)."""
    if not isinstance(records, list):
        records = read_log(records)
    check_records(records)
    start = records[0]
    decisions = [r for r in records if r.get("type") == "decision"]
    events = [r for r in records if r.get("type") == "event"]
    end = next((r for r in records if r.get("type") == "end"), None)
    tick_s = float(start["tick_s"])
    last_tick = max([r.get("tick", 0) for r in records if "tick" in r] + [end.get("ticks", 0) if end else 0])
    robot_s = last_tick * tick_s
    holds: dict[str, int] = {}
    for e in events:
        if e.get("kind") == "hold":
            holds[e["why"]] = holds.get(e["why"], 0) + 1
    misses = sum(1 for d in decisions if d.get("late"))
    chosen: dict[str, int] = {}
    for d in decisions:
        if d.get("chosen") is not None:
            chosen[str(d["chosen"])] = chosen.get(str(d["chosen"]), 0) + 1
    out = {
        "embodiment": start.get("embodiment"), "task": start.get("task"), "checkpoint": start.get("checkpoint"),
        "k": start.get("k"), "pacing": start.get("pacing"), "robot_seconds": round(robot_s, 3),
        "decisions": len(decisions),
        "decisions_per_s": round(len(decisions) / robot_s, 3) if robot_s > 0 else None,
        "deadline_misses": misses,
        "deadline_misses_per_min": round(60.0 * misses / robot_s, 3) if robot_s > 0 else None,
        "holds": holds,
        "outcomes": {o: sum(1 for d in decisions if d.get("outcome") == o)
                     for o in sorted({d.get("outcome") for d in decisions if d.get("outcome")})},
        "latency_ms": _percentiles([d["latency_ms"] for d in decisions if d.get("latency_ms") is not None]),
        "inference_ms": _percentiles([d["timings_ms"]["inference"] for d in decisions
                                      if d.get("timings_ms") and "inference" in d["timings_ms"]]),
        "e2e_ms": _percentiles([d["e2e_ms"] for d in decisions if d.get("e2e_ms") is not None]),
        "chosen_candidate": chosen,
        "estimate_error": _estimate_error(decisions),
        "interventions": [{k: e[k] for k in ("tick", "cause", "detail") if k in e}
                          for e in events if e.get("kind") == "intervention"],
    }
    if end is not None:
        for key in ("success", "credit", "completion_time_s", "detail", "wall_s"):
            if key in end:
                out[key] = end[key]
    return out
