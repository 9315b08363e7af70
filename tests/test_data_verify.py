"""`cortex data verify`, and `data info` / `data repair` never calling a damaged dataset fine.

Each case damages one file of a small recorded dataset the way a crash, a
bad copy or a full disk would, and checks the answer: exit 2 with one
`error:` line naming the file, and no other file touched.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from cli_helpers import run_cli

from cortex_sdk.data import open_dataset
from cortex_sdk.data.verify import verify_dataset
from cortex_sdk.errors import CorruptDatasetError

from test_data_helpers import record_episodes

DATA = "data/chunk-000/file-000.parquet"
VIDEO = "videos/observation.images.wrist/chunk-000/file-000.mp4"
TASKS = "meta/tasks.parquet"
INFO = "meta/info.json"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("verify") / "ds"
    record_episodes(root, [12, 9, 10])
    return root


@pytest.fixture
def dataset(pristine, tmp_path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(pristine, root)
    return root


def digests(root: Path) -> dict[str, str]:
    """sha256 of every data, video and episodes file (what no command may delete or change)."""
    files = [*root.glob("data/**/*.parquet"), *root.glob("videos/**/*.mp4"), *root.glob("meta/episodes/**/*.parquet")]
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def flip_byte(path: Path, at: float) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0x5A
    path.write_bytes(bytes(data))


def test_a_healthy_dataset_verifies(dataset):
    result = verify_dataset(dataset)
    assert result.ok, result.problems
    assert result.frames_decoded == 31 and DATA in result.checked and VIDEO in result.checked
    answer = run_cli("data", "verify", str(dataset))
    assert answer.code == 0 and "0 problem(s)" in answer.out
    assert run_cli("data", "info", str(dataset)).code == 0


@pytest.mark.parametrize("damage, name", [
    (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 3]), DATA),
    (lambda p: p.unlink(), VIDEO),
    (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), VIDEO),
    (lambda p: flip_byte(p, 0.6), VIDEO),
    (lambda p: flip_byte(p, 0.5), DATA),
])
def test_repair_and_info_refuse_what_they_cannot_fix(dataset, damage, name):
    damage(dataset / name)
    before = digests(dataset)
    line = run_cli("data", "repair", str(dataset)).assert_clean(name, "repair could not fix")
    assert "restore" in line
    run_cli("data", "info", str(dataset)).assert_clean(name)
    answer = run_cli("data", "verify", str(dataset))
    answer.assert_clean(name)
    assert f"problem  {name}" in answer.out
    assert digests(dataset) == before  # nothing deleted or rewritten
    assert run_cli("data", "info", "--fast", str(dataset)).code in (0, 2)  # metadata only: no decode


def test_repair_rebuilds_a_deleted_tasks_file(dataset, pristine):
    (dataset / TASKS).unlink()
    run_cli("data", "info", str(dataset)).assert_clean("tasks.parquet", "cortex data repair")
    answer = run_cli("data", "repair", str(dataset))
    assert answer.code == 0, answer.err
    assert "rebuilt   meta/tasks.parquet" in answer.out
    assert open_dataset(dataset).tasks == open_dataset(pristine).tasks
    assert verify_dataset(dataset).ok


def test_repair_rebuilds_an_info_json_with_bad_values(dataset, pristine):
    info = json.loads((dataset / INFO).read_text())
    (dataset / INFO).write_text(json.dumps({**info, "fps": "thirty"}))
    run_cli("data", "info", str(dataset)).assert_clean("fps = 'thirty'", "positive integer")
    with pytest.raises(CorruptDatasetError, match="fps"):
        open_dataset(dataset)  # what finetune reads the data through
    (dataset / INFO).write_text(json.dumps({**info, "features": "none"}))
    answer = run_cli("data", "repair", str(dataset))
    assert answer.code == 0, answer.err
    assert "meta/info.json" in answer.out
    assert json.loads((dataset / INFO).read_text()) == json.loads((pristine / INFO).read_text())


def test_repair_deletes_nothing_when_meta_episodes_is_lost(dataset):
    before = digests(dataset)
    (dataset / EPISODES).unlink()
    del before[EPISODES]
    run_cli("data", "repair", str(dataset)).assert_clean("meta/episodes", "nothing was changed")
    assert digests(dataset) == before


def test_an_unreferenced_file_is_kept_and_reported(dataset):
    stray = dataset / "data/chunk-000/file-000.parquet"
    keep = stray.read_bytes()
    record_episodes(dataset, [5], seed=3, first_episode=3)  # a second data file, file-001
    rows = dataset / "meta/episodes/chunk-000/file-001.parquet"
    assert rows.exists()
    (dataset / EPISODES).rename(dataset / "meta/episodes-lost.parquet")  # the first episodes' metadata is gone
    run_cli("data", "repair", str(dataset)).assert_clean("meta/episodes")
    assert stray.read_bytes() == keep


def test_appending_after_a_repair_keeps_digests_current(dataset):
    record_episodes(dataset, [6], seed=4, first_episode=3)
    manifest = json.loads((dataset / ".cortex/digests.json").read_text())
    assert set(manifest) == {DATA, VIDEO, "data/chunk-000/file-001.parquet",
                             "videos/observation.images.wrist/chunk-000/file-001.mp4"}
    assert verify_dataset(dataset).ok
