"""Planning benchmark: milliseconds per decision against the planning budget k.

For each preset (tiny, small): one observation (dual_ur, three 96 px cameras
for small), k in 1, 2, 4, 8, 16, 30, the median wall time of repeated
decisions after warm-up, per-stage medians, the k = 30 / k = 1 ratio, a sweep
of world-model Euler steps (1, 2, 4, 8) at k = 2 and k = 30, and the process's
peak resident memory. Writes benchmarks/results/planning.json.

    .venv/bin/python benchmarks/planning.py [--repeats 30] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

from cortex_sdk.models import CortexModel, ObservationBatch, preset
from cortex_sdk.planning import STAGES, Planner, PlannerConfig

KS = (1, 2, 4, 8, 16, 30)
WM_STEPS = (1, 2, 4, 8)
CAMERAS = ("scene", "wrist_left", "wrist_right")


def observation(model: CortexModel) -> ObservationBatch:
    g = torch.Generator().manual_seed(0)
    s = model.config.image_size
    images = {c: torch.randint(0, 256, (1, 3, s, s), generator=g, dtype=torch.uint8) for c in CAMERAS}
    return ObservationBatch(images, torch.randn(1, 14, generator=g), "dual_ur", ["sort the items into the bins"],
                            force=torch.randn(1, 12, generator=g))


def measure(model: CortexModel, obs: ObservationBatch, repeats: int, device: str, **planner) -> dict:
    p = Planner(model, PlannerConfig(device=device, **planner))
    g = torch.Generator().manual_seed(0)
    for _ in range(10):  # warm-up: allocator and kernel selection
        p.decide(obs, generator=g)
    runs = [p.decide(obs, generator=g).timings_ms for _ in range(repeats)]
    return {"ms_per_decision": statistics.median(r["total"] for r in runs),
            "stages_ms": {s: statistics.median(r[s] for r in runs) for s in STAGES}}


def peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 if sys.platform != "darwin" else kb / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: small ops, shared CPU)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "planning.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    result = {"benchmark": "planning", "threads": torch.get_num_threads(), "device": args.device,
              "torch": torch.__version__, "machine": platform.machine(), "processor": platform.processor(),
              "repeats": args.repeats, "batch": 1, "cameras": list(CAMERAS),
              "load_average_at_start": list(os.getloadavg()), "presets": {}}
    for name in args.presets:
        torch.manual_seed(0)
        model = CortexModel(preset(name)).eval()
        obs = observation(model)
        entry: dict = {"parameters": model.parameter_counts(), "image_size": model.config.image_size,
                       "wm_horizon": model.config.wm_horizon, "wm_steps": model.config.wm_steps,
                       "action_steps": model.config.action_steps, "by_k": {}}
        start = time.perf_counter()
        for k in KS:
            entry["by_k"][str(k)] = measure(model, obs, args.repeats, args.device, k=k)
            print(f"{name:5s} k={k:2d}  {entry['by_k'][str(k)]['ms_per_decision']:7.2f} ms  "
                  + " ".join(f"{s}={v:.2f}" for s, v in entry["by_k"][str(k)]["stages_ms"].items()), flush=True)
        entry["ms_per_decision"] = {k: v["ms_per_decision"] for k, v in entry["by_k"].items()}
        entry["ratio_k30_k1"] = entry["by_k"]["30"]["ms_per_decision"] / entry["by_k"]["1"]["ms_per_decision"]
        entry["wm_steps_sweep"] = {}
        for k in (2, 30):
            for steps in WM_STEPS:
                m = measure(model, obs, args.repeats, args.device, k=k, wm_steps=steps)
                entry["wm_steps_sweep"][f"k{k}_steps{steps}"] = {
                    "ms_per_decision": m["ms_per_decision"], "world_model_ms": m["stages_ms"]["world_model"]}
        reactive = CortexModel(preset(name, reactive=True)).eval()
        entry["reactive_ms_per_decision"] = measure(reactive, obs, args.repeats, args.device)["ms_per_decision"]
        entry["peak_rss_mb_after"] = peak_rss_mb()
        entry["bench_seconds"] = time.perf_counter() - start
        print(f"{name}: ratio_k30_k1 = {entry['ratio_k30_k1']:.2f}, reactive {entry['reactive_ms_per_decision']:.2f} ms, "
              f"peak RSS {entry['peak_rss_mb_after']:.0f} MB", flush=True)
        result["presets"][name] = entry
    if args.device.startswith("cuda"):
        result["cuda_peak_memory_mb"] = torch.cuda.max_memory_allocated() / 2**20
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
