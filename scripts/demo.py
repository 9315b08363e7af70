"""`make demo`: the most complete real job the SDK can run today.

Lists every installed plugin and runs the full validation of each
(`cortex plugins list`, then `cortex plugins check NAME` per plugin). It
grows into the simulated plan-and-act deployment as those parts land.
"""

from __future__ import annotations

import sys

from cortex_cli.main import main
from cortex_sdk import registry


def run() -> int:
    print("$ cortex plugins list")
    main(["plugins", "list"])
    failed = []
    for record in registry.discover():
        print(f"\n$ cortex plugins check {record.name}")
        if main(["plugins", "check", record.name]) != 0:
            failed.append(record.name)
    if failed:
        print(f"\nplugins failing their checks: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run())
