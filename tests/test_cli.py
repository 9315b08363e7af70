"""The `cortex` command: exit codes, one-line errors, JSON output."""

from __future__ import annotations

import json
import subprocess
import sys

import cortex_sdk


def cortex(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cortex_cli.main", *args], capture_output=True, text=True, timeout=120
    )


def test_version():
    out = cortex("--version")
    assert out.returncode == 0
    assert out.stdout.strip() == f"cortex-sdk {cortex_sdk.__version__}"


def test_plugins_list_json_is_machine_readable():
    out = cortex("plugins", "list", "--json")
    assert out.returncode == 0, out.stderr
    records = json.loads(out.stdout)
    assert isinstance(records, list)
    for rec in records:
        assert set(rec) >= {"name", "kind", "distribution", "version", "ok", "error"}


def test_unknown_plugin_is_one_line_error_without_traceback():
    out = cortex("plugins", "check", "no_such_robot")
    assert out.returncode == 2
    assert out.stderr.startswith("error: no plugin named 'no_such_robot'")
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_debug_flag_shows_traceback():
    out = cortex("--debug", "plugins", "check", "no_such_robot")
    assert out.returncode == 2
    assert "Traceback" in out.stderr and "UnknownPluginError" in out.stderr


def test_every_verb_has_help():
    from cortex_cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "verb")
    for name in sub.choices:
        out = cortex(name, "--help")
        assert out.returncode == 0, (name, out.stderr)
        assert "usage: cortex" in out.stdout
