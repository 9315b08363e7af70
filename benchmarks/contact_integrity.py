"""Contact integrity of whole expert trials: the deepest contact, the protective stops and the simulation faults.

    python benchmarks/contact_integrity.py [--pairs screws/dual_ur,sorting/dual_ur,pick_place/single_ur]
        [--seeds 300000,300001,300002] [--out benchmarks/results/contact_integrity.json]

Per task and embodiment, each held-out seed (never used to develop the
experts; those were 0-999 and the benchmark's 1000-1019) runs one scripted
expert trial under the integrity monitor (:mod:`cortex_sdk.sim.integrity`,
default limits: a contact deeper than 3 mm ends the trial as a simulation
fault) and the protective stop (:class:`cortex_sdk.contract.ProtectiveStop`).
Recorded per trial: success, the fault (if any), the deepest object contact
and robot-environment contact (mm, with the geom pair), the largest pair
forces (N) and the interventions by cause with their details. Rows of pairs
not rerun are kept from the previous file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from cortex_sdk import registry  # noqa: E402
from cortex_sdk.sim.env import Simulation  # noqa: E402
from cortex_sdk.sim.integrity import OBJECT, ROBOT_ENVIRONMENT  # noqa: E402
from cortex_sdk.sim.scene import SimConfig  # noqa: E402
from cortex_sdk.sim.trial import run_trial  # noqa: E402

PAIR_CHANNELS = ("robot_env_pair_force", "robot_object_pair_force", "object_env_pair_force")


def measure(sim: Simulation, seed: int) -> dict:
    peaks = {c: 0.0 for c in PAIR_CHANNELS}

    def on_step(_obs, record) -> None:
        for c in PAIR_CHANNELS:
            peaks[c] = max(peaks[c], getattr(record.telemetry, c))

    record = run_trial(sim, lambda s: s.task.expert(s, s.rng, None), seed=seed, on_step=on_step)
    deepest = sim.integrity.deepest
    return {
        "seed": seed, "success": record.success, "fault": record.fault, "credit": record.credit,
        "completion_time_s": round(record.completion_time_s, 2),
        "deepest_object_contact_mm": round(1e3 * deepest[OBJECT][0], 3), "deepest_object_pair": deepest[OBJECT][1],
        "deepest_robot_environment_contact_mm": round(1e3 * deepest[ROBOT_ENVIRONMENT][0], 3),
        "deepest_robot_environment_pair": deepest[ROBOT_ENVIRONMENT][1],
        "peak_pair_force_n": {c.removesuffix("_pair_force"): round(v, 1) for c, v in peaks.items()},
        "interventions": record.interventions_by_cause,
        "intervention_details": [i.detail for i in record.interventions],
        "wall_s": round(record.wall_time_s, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", default="screws/dual_ur,sorting/dual_ur,pick_place/single_ur")
    parser.add_argument("--seeds", default="300000,300001,300002")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "contact_integrity.json")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    out = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "mujoco": mujoco.__version__},
           "code": commit, "limit_mm": 3.0, "results": {}}
    if args.out.exists():
        out["results"].update(json.loads(args.out.read_text()).get("results", {}))
    for pair in args.pairs.split(","):
        task_name, embodiment_name = pair.split("/")
        sim = Simulation(registry.load_embodiment(embodiment_name), registry.load_task(task_name),
                         SimConfig(render=False))
        trials = []
        for seed in seeds:
            trials.append(measure(sim, seed))
            print(pair, json.dumps(trials[-1]), flush=True)
        sim.close()
        out["results"][pair] = {
            "seeds": seeds, "trials": trials,
            "success": sum(t["success"] for t in trials) / len(trials),
            "faults": sum(t["fault"] is not None for t in trials),
            "deepest_object_contact_mm": max(t["deepest_object_contact_mm"] for t in trials),
            "deepest_robot_environment_contact_mm": max(t["deepest_robot_environment_contact_mm"] for t in trials),
            "code": commit,
        }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
