"""Crash safety: a recorder killed with SIGKILL mid-episode keeps every finished episode."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from cortex_cli.main import main as cli
from cortex_sdk.data import DatasetWriter, open_dataset, repair
from cortex_sdk.errors import DatasetError

from test_data_helpers import record_episodes

RECORDER = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, {tests!r})
    from test_data_helpers import record_episodes, small_spec, camera_frame
    from cortex_sdk.data import DatasetWriter
    root = sys.argv[1]
    writer = DatasetWriter(root, small_spec())
    record_episodes(root, [15, 11, 13], writer=writer, finalize=False)   # committed, never finalized
    writer.start_episode("doomed episode")
    frame = {{"observation.state": np.zeros(6), "action": np.zeros(10), "observation.force": np.zeros(6),
             "telemetry.contact_force_max": 0.0, "telemetry.collision": 0.0, "telemetry.grasp": 0.0,
             "telemetry.drop": 0.0, "progress": 0.0, "subtask_index": 0, "failure": 0}}
    for i in range(10):
        writer.add_frame({{**frame, "observation.images.wrist": camera_frame(9, i)}})
    print("MID-EPISODE", flush=True)
    while True:
        writer.add_frame({{**frame, "observation.images.wrist": camera_frame(9, 0)}})
""")


def test_sigkill_mid_episode_keeps_finished_episodes(tmp_path):
    root = tmp_path / "ds"
    script = tmp_path / "recorder.py"
    script.write_text(RECORDER.format(tests=str(Path(__file__).parent)))
    proc = subprocess.Popen([sys.executable, str(script), str(root)], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "MID-EPISODE", line
        time.sleep(0.2)  # keep adding frames for a while
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()

    partial = list(root.glob(".cortex/staging/*/ep-*.partial"))
    assert len(partial) == 1  # the episode in progress, half written
    with pytest.raises(DatasetError, match="cortex data repair"):
        open_dataset(root)  # never finalized: the reader says how to recover
    assert cli(["data", "repair", str(root)]) == 0
    r = open_dataset(root)
    assert r.num_episodes == 3 and r.bounds.tolist() == [[0, 15], [15, 26], [26, 39]]
    assert "doomed episode" not in r.tasks
    assert not list(root.glob(".cortex/staging/*/ep-*"))
    assert r.episode_frames("observation.images.wrist", 2).shape == (13, 32, 32, 3)

    # A later run appends to the recovered dataset.
    record_episodes(root, [8], seed=2, first_episode=3, writer=DatasetWriter(root))
    r = open_dataset(root)
    assert r.num_episodes == 4 and r.num_frames == 47
    assert repair(root)["total_episodes"] == 4  # repairing a healthy dataset changes nothing


def test_crash_inside_finalize_neither_loses_nor_duplicates(tmp_path):
    """Finalize killed after meta/episodes was written but before staging was cleaned up."""
    root = tmp_path / "ds"
    record_episodes(root, [10, 12], finalize=False)
    staged = sorted(root.glob(".cortex/staging/*/ep-*"))
    assert len(staged) == 2
    keep = tmp_path / "staged_copy"
    keep.mkdir()
    for s in staged:  # simulate: the staged folders survive a crash after publication
        shutil.copytree(s, keep / s.parent.name / s.name)
    repair(root)
    for s in keep.iterdir():
        shutil.copytree(s, root / ".cortex/staging" / s.name, dirs_exist_ok=True)
    # an orphan data file of a crashed publication (never referenced by meta/episodes)
    (root / "data/chunk-000/file-007.parquet").write_bytes(b"half-written")
    repair(root)
    r = open_dataset(root)
    assert r.num_episodes == 2 and r.num_frames == 22
    assert not (root / "data/chunk-000/file-007.parquet").exists()
    assert not list(root.glob(".cortex/staging/*/ep-*"))
    np.testing.assert_array_equal(r.column("episode_index"), np.repeat([0, 1], [10, 12]))
