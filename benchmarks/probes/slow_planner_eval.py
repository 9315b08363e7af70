"""`cortex eval` with EXTRA_MS milliseconds of wall time added to every planner decision.

A probe, not a benchmark: does the planner's latency (charged in robot ticks, docs/deploy.md) explain a
policy's failures? Run with ``--workers 1`` (the patch lives in this process)::

    EXTRA_MS=50 python benchmarks/probes/slow_planner_eval.py eval --task pick_place --embodiment single_ur \\
        --checkpoint runs/d8/reactive --baseline reactive --trials 20 --seed-start 50000 --workers 1 \\
        --temperature 0 --no-videos --out runs/val/d8_reactive_slow50
"""

import os
import sys
import time

import cortex_sdk.planning as planning

EXTRA_S = float(os.environ.get("EXTRA_MS", "50")) / 1e3
_decide = planning.Planner.decide


def _slow_decide(self, *args, **kwargs):
    decision = _decide(self, *args, **kwargs)
    time.sleep(EXTRA_S)
    return decision


planning.Planner.decide = _slow_decide

if __name__ == "__main__":
    from cortex_cli.main import main

    sys.exit(main(sys.argv[1:]))
