"""Shared helpers for the data tests: record small real datasets and keep the raw values."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cortex_sdk.contract import Intervention, InterventionCause, Outcome
from cortex_sdk.data import DatasetSpec, DatasetWriter


def small_spec(**overrides) -> DatasetSpec:
    kwargs = dict(
        state_names=[f"q{i}" for i in range(6)],
        action_names=[f"a{i}" for i in range(10)],
        cameras={"wrist": [32, 32]},
        subtasks=["reach", "grasp", "place"],
        failure_causes=["drop", "collision"],
    )
    kwargs.update(overrides)
    return DatasetSpec(**kwargs)


def camera_frame(episode: int, i: int, h: int = 32, w: int = 32) -> np.ndarray:
    """A frame whose colour encodes (episode, frame): R = 40 * episode, G = 3 * frame, and a moving bar."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = (40 * episode) % 256
    img[..., 1] = (3 * i) % 256
    img[4:12, (i % (w - 8)):(i % (w - 8)) + 8, 2] = 255
    return img


def record_episodes(root: Path, lengths: list[int], spec: DatasetSpec | None = None, seed: int = 0,
                    first_episode: int = 0, finalize: bool = True, writer: DatasetWriter | None = None,
                    seeds: list[int] | None = None) -> dict:
    """Record episodes of the given lengths (reset seeds ``seeds``, or none); returns the raw per-frame values by episode."""
    spec = spec or small_spec()
    writer = writer or DatasetWriter(root, spec)
    rng = np.random.default_rng(seed)
    raw = {"state": [], "action": [], "force": [], "progress": [], "subtask": [], "failure": [], "frames": {}}
    for j, length in enumerate(lengths):
        e = first_episode + j
        writer.start_episode(task=f"task {e % 2}", embodiment="single_ur")
        st, ac, fo = rng.normal(size=(length, 6)), rng.normal(size=(length, 10)), rng.normal(size=(length, 6))
        prog = np.linspace(0, 1, length)
        sub = (np.arange(length) * 3 // length).astype(np.int64)
        fail = np.zeros(length, np.int64)
        if e % 2 == 1:
            fail[length - 3] = 1  # a drop near the end of odd episodes
        cams = {}
        for i in range(length):
            frame = {"observation.state": st[i], "action": ac[i], "observation.force": fo[i],
                     "telemetry.contact_force_max": float(abs(fo[i, 2])), "telemetry.collision": 0.0,
                     "telemetry.grasp": float(sub[i] >= 1), "telemetry.drop": float(fail[i] == 1),
                     "progress": prog[i], "subtask_index": int(sub[i]),
                     "failure": "drop" if fail[i] == 1 else 0}
            for name, (h, w) in spec.cameras.items():
                img = camera_frame(e, i, h, w)
                cams.setdefault(name, []).append(img)
                frame[f"observation.images.{name}"] = img
            writer.add_frame(frame)
        interventions = [Intervention(InterventionCause.COLLISION, 0.5, "arm hit the bin", "re-home")] if e % 3 == 2 else []
        writer.end_episode(Outcome(success=e % 2 == 0, credit=1.0 if e % 2 == 0 else 0.25),
                           interventions=interventions, failure_cause="drop" if e % 2 == 1 else None,
                           seed=None if seeds is None else seeds[j])
        for key, arr in (("state", st), ("action", ac), ("force", fo), ("progress", prog), ("subtask", sub), ("failure", fail)):
            raw[key].append(arr)
        for name, frames in cams.items():
            raw["frames"].setdefault(name, []).append(np.stack(frames))
    if finalize:
        writer.finalize()
    return raw
