"""``cortex data import``: copy a foreign LeRobot v3.0 dataset into a Cortex dataset.

The :class:`~cortex_sdk.data.reader.FeatureMap` (inferred or from JSON)
picks the cameras, state, action and optional force/telemetry/progress;
each source episode is re-recorded through :class:`DatasetWriter`, so the
copy has Cortex's layout, statistics and crash safety. Episode outcomes are
unknown for foreign data (``success`` is left empty) unless the source's
``meta/episodes`` has a boolean ``success`` column.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from cortex_sdk.contract import Outcome
from cortex_sdk.data import format as fmt
from cortex_sdk.data.reader import FeatureMap, open_dataset
from cortex_sdk.data.spec import DatasetSpec
from cortex_sdk.data.verify import verify_dataset
from cortex_sdk.data.writer import DatasetWriter
from cortex_sdk.errors import DatasetError


def _names(ft: dict, prefix: str) -> list[str]:
    n = int(np.prod(ft["shape"]))
    names = ft.get("names")
    if isinstance(names, dict):  # LeRobot v2-era {"motors": [...]} form
        names = next(iter(names.values()), None)
    if isinstance(names, list) and len(names) == n and all(isinstance(x, str) for x in names):
        return list(names)
    return [f"{prefix}_{i}" for i in range(n)]


def import_dataset(source: str | Path, out: str | Path, feature_map: FeatureMap | str | Path | None = None,
                   embodiment: str | None = None, progress: Callable[[int, int], None] | None = None) -> dict:
    """Copy ``source`` into a new Cortex dataset at ``out``; returns the new ``info.json``."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise DatasetError(f"output {out} exists and is not empty; choose a new --out directory")
    reader = open_dataset(source, feature_map)
    # Every source file decodes before anything is written: a damaged video would otherwise stop the
    # copy halfway and leave a half-made dataset at `out`.
    verify_dataset(source).raise_if_problems("the source has")
    fm = reader.feature_map
    feats = reader.features
    cameras = {}
    for name, key in fm.cameras.items():
        h, w, _ = feats[key]["shape"]
        cameras[name] = [int(h), int(w)]
    if fm.force is not None and int(np.prod(feats[fm.force]["shape"])) != 6:
        raise DatasetError(f"force feature {fm.force!r} has shape {feats[fm.force]['shape']}; observation.force is 6-D")
    spec = DatasetSpec(
        state_names=_names(feats[fm.state], "state"),
        action_names=_names(feats[fm.action], "action"),
        fps=reader.fps,
        cameras=cameras,
        force=fm.force is not None,
        telemetry=sorted(fm.telemetry),
        progress=fm.progress is not None,
        robot_type=embodiment or reader.info.get("robot_type"),
    )
    writer = DatasetWriter(out, spec)
    task_index = reader.column("task_index") if "task_index" in reader.features else None
    for e, ep in enumerate(reader.episodes):
        lo, hi = (int(v) for v in reader.bounds[e])
        frames = {name: reader.episode_frames(key, e) for name, key in fm.cameras.items()}
        tasks = ep.get("tasks") or []
        writer.start_episode(task=tasks[0] if tasks else "unspecified task",
                             embodiment=embodiment or reader.info.get("robot_type"))
        for i in range(lo, hi):
            frame = {fmt.CAMERA_PREFIX + name: frames[name][i - lo] for name in fm.cameras}
            frame[fmt.STATE_KEY] = reader.column(fm.state)[i]
            frame[fmt.ACTION_KEY] = reader.column(fm.action)[i]
            if fm.force is not None:
                frame[fmt.FORCE_KEY] = reader.column(fm.force)[i]
            for channel, key in fm.telemetry.items():
                frame[fmt.TELEMETRY_PREFIX + channel] = reader.column(key)[i]
            if fm.progress is not None:
                frame[fmt.PROGRESS_KEY] = reader.column(fm.progress)[i]
            task = reader.tasks[int(task_index[i])] if task_index is not None and reader.tasks else None
            writer.add_frame(frame, task=task)
        success = ep.get("success")
        outcome = Outcome(bool(success), 1.0 if success else 0.0) if isinstance(success, bool) else None
        writer.end_episode(outcome)
        if progress is not None:
            progress(e + 1, reader.num_episodes)
    return writer.finalize()
