"""Plugin discovery through entry points, and failures that never hide healthy plugins."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cortex_sdk import registry
from cortex_sdk.errors import DuplicatePluginError, PluginImportError, PluginValidationError, UnknownPluginError

from conftest import write_distribution

FIXTURES = Path(__file__).parent / "fixtures" / "plugin_pkgs"

GOOD_TASK = """
from cortex_keep_box import KeepBox as _KeepBox

class Other(_KeepBox):
    name = "{name}"
"""


@pytest.fixture(scope="module")
def installed_keep_box(tmp_path_factory):
    """Install the fixture task package with pip into a private target directory."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(FIXTURES / "keep_box")],
        check=True,
        capture_output=True,
    )
    return target


@pytest.fixture
def with_keep_box(installed_keep_box, monkeypatch):
    monkeypatch.syspath_prepend(str(installed_keep_box))
    registry.refresh()
    yield
    sys.modules.pop("cortex_keep_box", None)
    registry.refresh()


def test_pip_installed_task_is_discovered_and_valid(with_keep_box):
    record = registry.find("keep_box", "task")
    assert record.distribution == "cortex-fixture-keep-box"
    assert record.version == "0.0.1"
    assert record.ok, record.error
    task = registry.load_task("keep_box")
    assert task.prompts[0] == "keep the box on the table"
    assert {c.name for c in record.checks} >= {"name", "prompts", "subtasks", "thresholds"}


def test_unknown_plugin_names_what_is_installed(with_keep_box):
    with pytest.raises(UnknownPluginError, match="no task plugin named 'nope'.*keep_box"):
        registry.load_task("nope")


def test_import_error_is_reported_and_healthy_plugins_survive(with_keep_box, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    write_distribution(
        tmp_path, "broken-import", "cortex.tasks", {"broken": "cortex_broken_import:Task"},
        "cortex_broken_import", "import module_that_does_not_exist\n",
    )
    registry.refresh()
    records = {r.name: r for r in registry.discover("task")}
    assert not records["broken"].ok
    assert records["broken"].distribution == "broken-import"
    assert "import failed" in records["broken"].error and "module_that_does_not_exist" in records["broken"].error
    assert records["keep_box"].ok
    with pytest.raises(PluginImportError, match="broken-import"):
        registry.load_task("broken")


def test_wrong_type_is_reported(plugin_path):
    write_distribution(
        plugin_path, "wrong-type", "cortex.tasks", {"wrong": "cortex_wrong_type:make"},
        "cortex_wrong_type", "def make():\n    return 42\n",
    )
    registry.refresh()
    record = registry.find("wrong", "task")
    assert not record.ok
    assert "not a cortex_sdk.contract.Task" in record.error


def test_duplicate_names_flag_both_distributions(with_keep_box, plugin_path):
    write_distribution(
        plugin_path, "keep-box-clone", "cortex.tasks", {"keep_box": "cortex_keep_box_clone:Other"},
        "cortex_keep_box_clone", GOOD_TASK.format(name="keep_box"),
    )
    registry.refresh()
    dupes = [r for r in registry.discover("task") if r.name == "keep_box"]
    assert len(dupes) == 2
    assert all("several distributions" in r.error for r in dupes)
    assert "keep-box-clone" in dupes[0].error and "cortex-fixture-keep-box" in dupes[0].error
    with pytest.raises(DuplicatePluginError):
        registry.load_task("keep_box")


def test_entry_point_name_must_match_plugin_name(with_keep_box, plugin_path):
    write_distribution(
        plugin_path, "mismatch", "cortex.tasks", {"alias": "cortex_mismatch:Other"},
        "cortex_mismatch", GOOD_TASK.format(name="something_else"),
    )
    registry.refresh()
    record = registry.find("alias", "task")
    assert not record.ok and "use one name for both" in record.error


def test_invalid_thresholds_fail_validation(with_keep_box, plugin_path):
    source = GOOD_TASK.format(name="bad_eps") + (
        "    from cortex_sdk.contract import Thresholds\n"
        "    thresholds = Thresholds(eps={'some_other_subtask': 0.1})\n"
    )
    write_distribution(
        plugin_path, "bad-eps", "cortex.tasks", {"bad_eps": "cortex_bad_eps:Other"}, "cortex_bad_eps", source
    )
    registry.refresh()
    record = registry.find("bad_eps", "task")
    assert not record.ok and "give one eps per subtask" in record.error
    with pytest.raises(PluginValidationError, match="bad-eps"):
        registry.load_task("bad_eps")
    assert registry.find("keep_box", "task").ok
