"""Shared test fixtures: fake-free helpers that put real plugin distributions on the path."""

from __future__ import annotations

import os
import sys
import textwrap
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from hypothesis import settings  # noqa: E402

# Property tests draw the same examples on every run, so a red run is reproducible and CI does not
# depend on luck; explore new examples with `pytest --hypothesis-profile explore`.
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("ci")

from cortex_sdk import registry  # noqa: E402


@pytest.fixture
def plugin_path(tmp_path, monkeypatch):
    """A directory on sys.path where tests write real distributions (dist-info + module)."""
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.refresh()
    yield tmp_path
    registry.refresh()


def write_distribution(root: Path, dist: str, group: str, entries: dict[str, str], module: str, source: str) -> None:
    """Write ``module.py`` and a ``<dist>-0.1.dist-info`` registering ``entries`` in ``group``."""
    (root / f"{module}.py").write_text(textwrap.dedent(source))
    info = root / f"{dist.replace('-', '_')}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    lines = "\n".join(f"{name} = {target}" for name, target in entries.items())
    (info / "entry_points.txt").write_text(f"[{group}]\n{lines}\n")
    sys.modules.pop(module, None)
