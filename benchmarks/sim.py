"""Simulation benchmark: physics and control rates, render cost, and the expert success table.

    python benchmarks/sim.py [--trials 20] [--seed-start 310000] [--workers 1] [--tasks T,..] [--embodiments E,..]
                             [--out benchmarks/results/sim.json]

Per task scene (task x embodiment): physics steps per second (bare
``mj_step``), control steps per second (the full 30 Hz loop: mapper stream,
contacts, task functions, detectors, no rendering), milliseconds per
rendered 96x96 policy frame, and the scripted expert's record over
``--trials`` seeded trials, run by the evaluation protocol
(:func:`cortex_sdk.evaluation.run_evaluation`, ``method="expert"``): success
on the strict check (:mod:`cortex_sdk.sim.success`) and success without any
intervention, each with its Wilson 95 % interval, credit, completion time,
and the causes of failures and interventions with the seeds they hit.

The seeds are held out: the experts were developed on seeds 1000-1019 and
their demonstrations drawn from seeds 0-199 (:data:`EXPERT_DEVELOPMENT_SEEDS`),
so the benchmark starts at 310000 and refuses a range that overlaps those;
the JSON records both.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from cortex_sdk import registry  # noqa: E402
from cortex_sdk.errors import ConfigError  # noqa: E402
from cortex_sdk.evaluation import EvalConfig, run_evaluation  # noqa: E402
from cortex_sdk.evaluation.protocol import code_version  # noqa: E402
from cortex_sdk.sim import success  # noqa: E402
from cortex_sdk.sim.env import Simulation  # noqa: E402
from cortex_sdk.sim.scene import SimConfig  # noqa: E402

SEED_START = 310_000
"""First benchmark seed: far from every seed the experts were developed or trained on (and from 300000-300200,
where issue 18's tests and one diagnosis run looked)."""
EXPERT_DEVELOPMENT_SEEDS = ((0, 200), (1000, 1020))
"""[start, stop) seed ranges the experts were tuned on (1000-1019) and drew demonstrations from (0-199)."""


def check_held_out(seed_start: int, trials: int) -> None:
    """Raise :class:`ConfigError` when the benchmark's seeds overlap the experts' development seeds."""
    lo, hi = seed_start, seed_start + trials
    for start, stop in EXPERT_DEVELOPMENT_SEEDS:
        if lo < stop and start < hi:
            raise ConfigError(f"benchmark seeds [{lo}, {hi}) overlap the experts' development seeds [{start}, {stop}); "
                              f"pick --seed-start >= {max(s for _, s in EXPERT_DEVELOPMENT_SEEDS)}, e.g. {SEED_START}")


def rates(sim: Simulation, seconds: float = 2.0) -> dict[str, float]:
    sim.reset(0)
    n = int(seconds / sim.model.opt.timestep)
    t = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(sim.model, sim.data)
    physics = n / (time.perf_counter() - t)
    sim.reset(0)
    expert = sim.task.expert(sim, sim.rng, None)
    obs = sim.observe()
    ticks, t = 0, time.perf_counter()
    while ticks < int(seconds * sim.config.control_hz):
        ticks += len(sim.execute(expert(obs)).steps)
        obs = sim.observe()
    control = ticks / (time.perf_counter() - t)
    frames = 0
    t = time.perf_counter()
    for cam in sim.cameras:  # the first frame per camera allocates its renderer
        sim.render(cam)
    for _ in range(20):
        for cam in sim.cameras:
            sim.render(cam)
            frames += 1
    return {
        "physics_steps_per_s": round(physics),
        "control_steps_per_s": round(control, 1),
        "realtime_factor": round(control / sim.config.control_hz, 2),
        "ms_per_frame": round(1e3 * (time.perf_counter() - t) / frames, 3),
        "cameras": list(sim.cameras),
    }


def success_table(task: str, embodiment: str, trials: int, seed_start: int, workers: int) -> dict:
    """The expert's record over ``trials`` held-out seeds, through the evaluation protocol (module docstring)."""
    with tempfile.TemporaryDirectory(prefix="cortex_sim_bench_") as out:
        results = run_evaluation(EvalConfig(task=task, embodiment=embodiment, out=out, method="expert", trials=trials,
                                            seed_start=seed_start, workers=workers, videos=False), progress=True)
    (group,) = results["groups"]
    records = results["trials"]
    failures: dict[str, list[int]] = collections.defaultdict(list)
    for r in records:
        if not r["success"]:
            failures[r["detail"]].append(r["seed"])
    rescued = [r["seed"] for r in records if r["success"] and r["intervention_count"]]
    interventions = collections.Counter(i["cause"] for r in records for i in r["interventions"])
    return {
        "trials": group["trials"],
        "seeds": [seed_start, seed_start + trials],
        "successes": group["successes"],
        "success": group["success"],
        "successes_without_intervention": group["successes_without_intervention"],
        "success_without_intervention": group["success_without_intervention"],
        "credit": group["credit"],
        "completion_time_s": group["completion_time_s"],
        "failures": dict(failures),
        "rescued_seeds": rescued,
        "interventions": dict(interventions),
        "trials_with_intervention": group["trials_with_intervention"],
        "wall_s_per_trial": float(np.mean([r["wall_time_s"] for r in records])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed-start", type=int, default=SEED_START, help="first held-out seed (default %(default)s)")
    parser.add_argument("--workers", type=int, default=1, help="trial processes (default 1)")
    parser.add_argument("--no-rates", action="store_true", help="skip the rate and render measurements")
    parser.add_argument("--tasks", default=None, help="comma-separated task names (default: all installed)")
    parser.add_argument("--embodiments", default=None, help="comma-separated embodiment names (default: all a task lists)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "sim.json")
    args = parser.parse_args()
    try:
        check_held_out(args.seed_start, args.trials)
    except ConfigError as exc:
        parser.error(str(exc))
    tasks = [r.plugin for r in registry.discover("task") if r.ok]
    if args.tasks:
        wanted = set(args.tasks.split(","))
        tasks = [t for t in tasks if t.name in wanted]
    out = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "mujoco": mujoco.__version__},
           "expert_development_seeds": [list(r) for r in EXPERT_DEVELOPMENT_SEEDS],
           "success_check": {"rest_speed_m_s": success.REST_SPEED, "rest_spin_rad_s": success.REST_SPIN,
                             "contact_tolerance_m": success.CONTACT_TOLERANCE, "hold_s": success.HOLD_S},
           "scenes": {}, "expert_success": {}}
    if args.out.exists():  # keep rows of tasks not rerun now (each row records its own seeds and code)
        previous = json.loads(args.out.read_text())
        out["scenes"].update(previous.get("scenes", {}))
        for task_name, rows in previous.get("expert_success", {}).items():
            out["expert_success"][task_name] = {e: row for e, row in rows.items() if "seeds" in row}
    code = code_version()
    for task in tasks:
        out["expert_success"].setdefault(task.name, {})
        for name in task.embodiments:
            if args.embodiments and name not in args.embodiments.split(","):
                continue
            try:
                emb = registry.load_embodiment(name)
            except Exception as exc:  # an embodiment that is not installed
                print(f"skip {task.name}/{name}: {exc}")
                continue
            if not args.no_rates:
                sim = Simulation(emb, task, SimConfig(render=False))
                out["scenes"][f"{task.name}/{name}"] = rates(sim)
                sim.close()
            row = success_table(task.name, name, args.trials, args.seed_start, args.workers)
            row["code"] = code
            out["expert_success"][task.name][name] = row
            print(task.name, name, out["scenes"].get(f"{task.name}/{name}"), row)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(out, indent=2) + "\n")  # after every row: a long run keeps what it has
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
