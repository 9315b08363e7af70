"""`make demo`: plan-and-act deployment in simulation with a trained checkpoint, a video and a short report.

1. The checkpoint: ``scripts/demo_checkpoint/pick_place_single_ur_state`` (shipped): the output of the
   one-command default recipe, ``cortex train --task pick_place --embodiment single_ur`` (``runs/r32`` at
   ``d9f8a08``, no flag; a 256-wide, 3-layer Cortex head on the ``tiny`` preset, 10 000 steps on 200
   demonstrations, deploying its weights' average over the last ~1100 steps; it reads the robot state and the
   item's pose). It acts from the wrist camera: the estimator the recipe attached to it
   (``pick_place_single_ur_state/estimator``, 540 KB, trained on the 200 demonstrations and 120 of this head's
   own rollouts) estimates the item's pose from the camera and the robot state, and the head plans from that
   estimate, never from the simulation's poses. Evaluated on 200 fresh seeds (140000-140099 and
   150000-150099) it succeeded in 0.95 [0.91, 0.97] at k = 4 (docs/results/pick_place.md, session 26).
   ``--privileged`` plans on the simulation's poses instead (``cortex deploy --privileged-state``).
   ``--retrain`` runs the same recipe again (about 26 minutes on 2 cores) and deploys what it trained.
2. ``cortex deploy`` on pick_place / single_ur for three held-out seeds (100000-100002, seeds no
   demonstration was recorded with): the first paced in real time (30 Hz on the wall clock) with a
   video, the others as fast as the simulation runs (deadlines still counted in robot time, see
   docs/deploy.md).
3. The same checkpoint behind ``cortex serve``'s server on loopback, driven for 5 s with ``--remote``.
4. ``outputs/demo/report.md`` and ``report.json``: success, completion time, interventions, decision
   latency, deadline misses per run, whatever the policy achieves.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINT = ROOT / "scripts" / "demo_checkpoint" / "pick_place_single_ur_state"
OUT = ROOT / "outputs" / "demo"
TASK, EMBODIMENT = "pick_place", "single_ur"
RECIPE = dict(task=TASK, embodiment=EMBODIMENT)
"""The default recipe (RecipeConfig's defaults: the Cortex head, no reactive baseline)."""
SEEDS = (100000, 100001, 100002)
"""Held-out seeds: no demonstration of the recipe (seeds 0-199) was recorded with them."""


def _retrain() -> Path:
    from cortex_sdk.training.recipe import RecipeConfig, run_recipe

    out = ROOT / "runs" / "demo"
    print(f"$ cortex train --task {TASK} --embodiment {EMBODIMENT} --out {out}  (the default recipe; "
          "about 26 minutes on 2 cores)", flush=True)
    run_recipe(RecipeConfig(out=str(out), progress=False, **RECIPE))
    return out


def _deploy(checkpoint: Path, privileged: bool, seed: int, *extra: str) -> dict:
    from cortex_cli.main import main
    from cortex_sdk.runtime.log import summarize

    log = OUT / f"deploy_seed{seed}{'_remote' if '--remote' in extra else ''}.jsonl"
    # The default action temperature (1): each decision draws fresh noise, so a trial re-homed after a protective
    # stop does not replay the chunks that caused it (docs/results/pick_place.md, session 23, rule 10).
    argv = ["deploy", "--embodiment", EMBODIMENT, "--task", TASK, "--seed", str(seed), "--log", str(log), *extra]
    if "--remote" not in extra:
        argv += ["--checkpoint", str(checkpoint)] + (["--privileged-state"] if privileged else [])
    print(f"\n$ cortex {' '.join(argv)}", flush=True)
    code = main(argv)
    if code != 0:
        raise SystemExit(f"cortex deploy exited with {code}")
    return {"seed": seed, "args": " ".join(extra), **summarize(log)}


def _row(r: dict) -> str:
    lat, e2e = r["latency_ms"], r["e2e_ms"]
    return (f"| {r['seed']} | {r['pacing']}{' remote' if 'remote' in r['args'] else ''} | "
            f"{'yes' if r.get('success') else 'no'} | {r.get('credit', 0):.2f} | {r.get('completion_time_s')} | "
            f"{len(r['interventions'])} | {r['decisions']} | {lat['p50']} / {lat['max']} | {e2e['p50']} | "
            f"{r['deadline_misses']} ({r['deadline_misses_per_min']}/min) |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--retrain", action="store_true", help="retrain the checkpoint with the demo recipe first")
    parser.add_argument("--seeds", type=int, default=3, choices=(1, 2, 3))
    parser.add_argument("--privileged", action="store_true",
                        help="plan on the simulation's object poses instead of the estimate from the wrist camera")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    start = time.perf_counter()
    OUT.mkdir(parents=True, exist_ok=True)
    run = _retrain() if args.retrain else None
    checkpoint = CHECKPOINT if run is None else run / "cortex"
    estimator = None if args.privileged else checkpoint / "estimator"  # attached by the recipe
    for path in (checkpoint, estimator):
        if path is not None and not (path / "record.json").is_file():
            raise SystemExit(f"no checkpoint at {path}; run `python scripts/demo.py --retrain`")
    record = json.loads((checkpoint / "record.json").read_text())
    print(f"checkpoint: {checkpoint.relative_to(ROOT) if checkpoint.is_relative_to(ROOT) else checkpoint} "
          f"({record['kind']}, preset {record['model']['preset']}, step {record['state']['step']}, "
          f"task {record.get('task')})")
    seeds = SEEDS[: args.seeds]
    print("observations: " + ("the simulation's object poses (--privileged)" if estimator is None else
                              "the wrist camera through the object-state estimator attached to the checkpoint"))
    # Every run plans with pick_place's own budget (k = 4), the one the shipped checkpoint was evaluated with.
    runs = [_deploy(checkpoint, args.privileged, seeds[0], "--real-time", "--video",
                    str(OUT / f"deploy_seed{seeds[0]}.mp4"))]
    runs += [_deploy(checkpoint, args.privileged, seed) for seed in seeds[1:]]

    import torch

    from cortex_sdk import registry
    from cortex_sdk.runtime.policy import LocalPolicy
    from cortex_sdk.runtime.serve import PolicyServer

    torch.set_num_threads(1)
    policy = LocalPolicy.from_checkpoint(checkpoint, registry.load_task(TASK), seed=0,
                                         privileged_state=args.privileged)
    with PolicyServer(policy, "127.0.0.1", 0) as server:
        served = f"--checkpoint {checkpoint.name}" + (" --privileged-state" if args.privileged else "")
        print(f"\n(policy server on {server.url}, as `cortex serve {served}` runs it)")
        runs.append(_deploy(checkpoint, False, seeds[0], "--remote", server.url, "--seconds", "5"))

    successes = sum(bool(r.get("success")) for r in runs[: len(seeds)])
    lines = [
        "# Cortex demo: plan-and-act deployment in simulation", "",
        f"Checkpoint `{checkpoint.name}` ({record['model']['preset']} preset, {record['state']['step']} finetune "
        f"steps, {record['model'].get('observation_mode', 'vision')} observations"
        + ("" if estimator is None else ", the object poses estimated from the wrist camera by its attached estimator")
        + f") on {TASK} / {EMBODIMENT}, k = {runs[0]['k']}. Video of seed {seeds[0]}: `deploy_seed{seeds[0]}.mp4`.", "",
        "| seed | pacing | success | credit | completion time (s) | interventions | decisions | "
        "decision latency p50 / max (ms) | obs -> first action p50 (ms) | deadline misses |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *[_row(r) for r in runs], "",
        f"Success in {successes} of {len(seeds)} trials. Completion time is the time to success, or the time "
        "limit. Latencies are planner wall time (packet to chunk); obs -> first action is counted in robot "
        "ticks (docs/deploy.md).",
    ]
    (OUT / "report.md").write_text("\n".join(lines) + "\n")
    (OUT / "report.json").write_text(json.dumps({"checkpoint": str(checkpoint),
                                                  "estimator": None if estimator is None else str(estimator), "runs": runs,
                                                  "wall_s": round(time.perf_counter() - start, 1)}, indent=2) + "\n")
    print("\n" + "\n".join(lines))
    print(f"\nreport: {OUT / 'report.md'}\nvideo:  {OUT / f'deploy_seed{seeds[0]}.mp4'}\n"
          f"demo wall time {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
