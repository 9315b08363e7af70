"""Run the `cortex` command in-process and check that a bad input got a clean answer.

A clean answer is exit code 2 and exactly one ``error: ...`` line on stderr,
no traceback (the shape every CortexError and every bad flag takes).
"""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
from dataclasses import dataclass


@dataclass
class Answer:
    code: int
    out: str
    err: str

    def assert_clean(self, *words: str) -> str:
        """Exit 2, one ``error:`` line naming every one of ``words``; returns the line."""
        lines = self.err.strip().splitlines()
        assert "Traceback" not in self.err, self.err
        assert self.code == 2, (self.code, self.err)
        assert len(lines) == 1 and lines[0].startswith("error: "), self.err
        for word in words:
            assert word in lines[0], (word, lines[0])
        return lines[0]


def run_cli(*argv: str) -> Answer:
    """``cortex ARGV`` through its main function, with stdout/stderr captured and SystemExit turned into a code."""
    from cortex_cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(argv))
        except SystemExit as exc:  # argparse exits (bad flags, --help)
            code = exc.code if isinstance(exc.code, int) else 2
    return Answer(int(code), out.getvalue(), err.getvalue())


def run_subprocess(*argv: str, timeout: float = 120) -> Answer:
    """``cortex ARGV`` in a fresh interpreter (for what only a real process shows: pipes, exit at shutdown)."""
    proc = subprocess.run([sys.executable, "-m", "cortex_cli.main", *argv], capture_output=True, text=True,
                          timeout=timeout)
    return Answer(proc.returncode, proc.stdout, proc.stderr)
