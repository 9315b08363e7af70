"""argparse value types shared by the verbs: a bad flag is refused where it enters, in one line.

Each type raises :class:`argparse.ArgumentTypeError` with a message that
names the value and says what to give instead; :class:`Parser` turns that
(and every other argparse complaint) into one ``error: ...`` line and exit
code 2, the same shape as a :class:`~cortex_sdk.errors.CortexError`. Values
that would otherwise be clamped (``--threads 0`` meaning 1) or accepted and
then hang (``--time-limit inf``) are refused here, before any work starts.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import socket
from pathlib import Path
from typing import Any

MAX_SEED = 2**32 - 1
"""NumPy's legacy seeding and MuJoCo scenes take 32-bit seeds; collection adds the episode number to it."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one ``error:`` line (no usage block), exit code 2.

    Sub-parsers inherit the class (argparse's default ``parser_class``), so
    every verb answers a bad flag the same way.
    """

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"error: {self.prog}: {message} (see `{self.prog} --help`)\n")


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def positive_int(text: str) -> int:
    """An integer >= 1 (counts, sizes, threads, processes): 0 is refused, never read as 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be an integer >= 1")
    return value


def nonneg_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} must be an integer >= 0")
    return value


def seed(text: str) -> int:
    """A random seed: an integer in 0..2**32-1 (NumPy refuses negative seeds deep inside a run)."""
    value = _int(text)
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"seed {value} must be an integer in 0..{MAX_SEED}")
    return value


def port(text: str) -> int:
    """A TCP port, 0..65535 (0 picks a free one)."""
    value = _int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port {value} must be in 0..65535 (0 picks a free port)")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (seconds, rates): ``inf`` and ``nan`` are refused, an infinite run would hang."""
    value = _float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def nonneg_float(text: str) -> float:
    value = _float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value


def fraction(text: str) -> float:
    """A probability in [0, 1]."""
    value = _float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a number in [0, 1]")
    return value


def _blocking_ancestor(path: Path) -> Path | None:
    """The first existing ancestor of ``path`` that is not a directory (None when there is none)."""
    for parent in path.parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def out_dir(text: str) -> Path:
    """A directory to create or write into: refused when it, or a folder above it, is an existing file."""
    if not text.strip():
        raise argparse.ArgumentTypeError("the directory is empty; give a path such as runs/out")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is an existing file, not a directory; give a directory path")
    blocking = _blocking_ancestor(path)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{blocking} is a file, so {text} cannot be a directory; give another path")
    return path


def out_file(text: str) -> Path:
    """A file to write (a video, a log): refused when it is an existing directory or sits below a file."""
    if not text.strip():
        raise argparse.ArgumentTypeError("the file name is empty; give a path such as runs/out.mp4")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory; give a file path")
    blocking = _blocking_ancestor(path)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{blocking} is a file, so {text} cannot be written; give another path")
    return path


def host(text: str) -> str:
    """An interface to listen on: an IP address, or a name this machine resolves (e.g. localhost).

    Checked here so that ``999.1.1.1`` is reported as an invalid host, not as
    a port that cannot be bound.
    """
    try:
        ipaddress.ip_address(text)
        return text
    except ValueError:
        pass
    if not text or all(part.isdigit() for part in text.split(".")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a valid IP address; give e.g. 127.0.0.1 or 0.0.0.0")
    try:
        socket.getaddrinfo(text, None)
    except (socket.gaierror, UnicodeError):
        raise argparse.ArgumentTypeError(f"host {text!r} does not resolve on this machine; give an IP address "
                                         "such as 127.0.0.1") from None
    return text


def randomize_level(text: str) -> str:
    """A robustness variation level (:data:`cortex_sdk.sim.randomize.LEVELS`), refused with its config message."""
    from cortex_sdk.errors import ConfigError
    from cortex_sdk.sim.randomize import check_level

    try:
        return check_level(text, "--randomize")
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_estimator_flag(parser: argparse.ArgumentParser) -> None:
    """``--estimator CKPT`` and ``--privileged-state`` for the verbs that plan with a local checkpoint
    (eval, deploy, serve, collect --policy)."""
    parser.add_argument("--estimator", type=Path, default=None,
                        help="object-state estimator checkpoint (cortex pretrain-estimator): a --obs state "
                             "checkpoint then reads the object poses estimated from the camera, not privileged "
                             "ones (default: the one attached to the checkpoint, CHECKPOINT/estimator, if any)")
    parser.add_argument("--privileged-state", action="store_true",
                        help="plan from the simulation's object poses even where the checkpoint carries an "
                             "estimator (simulation only: the pipeline's upper bound)")


def privileged_note(policy: Any) -> str | None:
    """The stderr note for a policy that plans from packets' privileged object poses (None: it does not)."""
    if not policy.plans_from_privileged_state:
        return None
    return (f"note: {policy.description.get('checkpoint')} reads object state and has no estimator (none given or "
            "attached, or --privileged-state), so it plans from the packets' environment_state: the simulation's "
            "poses, which no robot sends; pass --estimator EST to act from the camera")


def add_randomize_flag(parser: argparse.ArgumentParser) -> None:
    """``--randomize none|light|full`` for the verbs that build simulations (sim run, collect, eval)."""
    parser.add_argument("--randomize", type=randomize_level, default="none", metavar="none|light|full",
                        help="robustness variation drawn from each seed: friction, masses, colours, lighting, "
                             "camera poses (default none: the nominal scene)")
