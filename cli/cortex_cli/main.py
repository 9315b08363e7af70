"""Entry point of the ``cortex`` command.

Each verb lives in its own module exposing ``register(subparsers)``; the
handler it sets returns an exit code. :class:`~cortex_sdk.errors.CortexError`
becomes one ``error: ...`` line and exit code 2 (``--debug`` keeps the
traceback); a failed check is exit code 1.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Sequence

import cortex_sdk
from cortex_sdk.errors import CortexError

from cortex_cli import (
    collect_cmd, data_cmd, deploy_cmd, model_cmd, plugins_cmd, scaffold_cmd, serve_cmd, sim_cmd, train_cmd,
)

VERBS = (plugins_cmd, sim_cmd, data_cmd, collect_cmd, model_cmd, train_cmd, deploy_cmd, serve_cmd, scaffold_cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cortex",
        description="Cortex SDK: plan-and-act robot control with embodiment and task plugins.",
    )
    parser.add_argument("--version", action="version", version=f"cortex-sdk {cortex_sdk.__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb in VERBS:
        verb.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except CortexError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
