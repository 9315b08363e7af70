"""Entry point of the ``cortex`` command.

Each verb lives in its own module exposing ``register(subparsers)``; the
handler it sets returns an exit code. Only the module of the verb being run
is imported (verbs pull in torch or MuJoCo, which take seconds to load);
``cortex --help`` imports them all. :class:`~cortex_sdk.errors.CortexError`
becomes one ``error: ...`` line and exit code 2 (``--debug`` keeps the
traceback); a failed check is exit code 1.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
from collections.abc import Sequence

import cortex_sdk
from cortex_sdk.errors import CortexError

from cortex_cli.args import Parser

VERB_MODULES = {
    "plugins": "plugins_cmd",
    "sim": "sim_cmd",
    "data": "data_cmd",
    "collect": "collect_cmd",
    "model": "model_cmd",
    "pretrain-encoder": "train_cmd",
    "pretrain-pro": "train_cmd",
    "finetune": "train_cmd",
    "train": "train_cmd",
    "deploy": "deploy_cmd",
    "serve": "serve_cmd",
    "eval": "eval_cmd",
    "add-embodiment": "scaffold_cmd",
    "add-task": "scaffold_cmd",
}
"""Verb -> module in cortex_cli that registers it."""


def build_parser(verb: str | None = None, all_verbs: bool = True) -> argparse.ArgumentParser:
    """The parser with every verb, only the module that registers ``verb``, or (``all_verbs=False``
    and no verb) none: enough for ``--version``."""
    parser = Parser(
        prog="cortex",
        description="Cortex SDK: plan-and-act robot control with embodiment and task plugins.",
    )
    parser.add_argument("--version", action="version", version=f"cortex-sdk {cortex_sdk.__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    if verb in VERB_MODULES:
        modules = [VERB_MODULES[verb]]
    else:
        modules = list(dict.fromkeys(VERB_MODULES.values())) if all_verbs or verb else []
    for name in modules:
        importlib.import_module(f"cortex_cli.{name}").register(sub)
    return parser


def _verb(argv: Sequence[str]) -> str | None:
    """The verb of a command line: its first word that is not a global option."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command line; returns its exit code (argparse's own exits raise SystemExit(2) or (0))."""
    try:
        try:
            return _main(argv)
        finally:
            sys.stdout.flush()  # inside the guard: a reader that left shows up here as EPIPE
    except BrokenPipeError:
        _silence_stdout()
        return 1


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verb = _verb(argv)
    wants_help = "-h" in argv or "--help" in argv
    parser = build_parser(verb, all_verbs=wants_help)
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        build_parser().print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except CortexError as exc:
        if args.debug:
            traceback.print_exc()
        print("error: " + " ".join(str(exc).split("\n")), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _silence_stdout() -> None:
    """After EPIPE: point stdout at devnull so the interpreter's final flush cannot raise again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout without a real descriptor (tests capture it)
        pass


if __name__ == "__main__":
    sys.exit(main())
