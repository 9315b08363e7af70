"""`cortex eval` with every world-model candidate replaced by "nothing changes" (``z* = z_t``).

A probe, not a benchmark: how much does a Cortex head's closed-loop behaviour depend on the imagined
future it is conditioned on? Run with ``--workers 1`` (the patch lives in this process)::

    python benchmarks/probes/no_change_candidates_eval.py eval --task pick_place --embodiment single_ur \\
        --checkpoint runs/d8/cortex_img --trials 20 --seed-start 50000 --workers 1 --temperature 0 \\
        --no-videos --out runs/val/d8_cortex_img_no_change
"""

import sys

from cortex_sdk.models.world_model import WorldModel


def _no_change(self, z_t, s_t, k, steps=None, *, horizon=None, noise=None, generator=None):
    horizon = self._horizon(horizon)
    return z_t[:, None, None].expand(z_t.shape[0], k, horizon, z_t.shape[-1]).clone()


WorldModel.sample = _no_change

if __name__ == "__main__":
    from cortex_cli.main import main

    sys.exit(main(sys.argv[1:]))
