"""Plugin generation benchmark: `cortex add-embodiment` on non-UR and UR arms, and `cortex add-task`.

    python benchmarks/scaffold.py [--trials 10] [--out benchmarks/results/scaffold.json]

Per URDF from example-robot-data: wall time of generating the package (URDF
analysis, home and workspace derivation with the robot's own IK), the
derived workspace box and home TCP, whether ``cortex plugins check`` passes
after ``pip install --target``, and the pick_place scripted expert's success
over ``--trials`` seeded trials on the generated robot. Then the generated
example task (box on pad) on single_ur and the generated Panda.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from cortex_sdk import registry  # noqa: E402
from cortex_sdk.scaffold import generate_embodiment, generate_task  # noqa: E402
from cortex_sdk.sim.env import Simulation, run_trial  # noqa: E402
from cortex_sdk.sim.scene import SimConfig  # noqa: E402

ROBOTS = {
    "gen_panda": "panda_description/urdf/panda.urdf",
    "gen_xarm7": "xarm_description/urdf/xarm7.urdf",
    "gen_ur5": "ur_description/urdf/ur5_robot.urdf",
}


def expert_trials(embodiment: str, task: str, trials: int) -> dict:
    sim = Simulation(registry.load_embodiment(embodiment), registry.load_task(task), SimConfig(render=False))
    results = []
    try:
        for seed in range(trials):
            results.append(run_trial(sim, lambda s: s.task.expert(s, s.rng), seed=seed))
    finally:
        sim.close()
    ok = [r for r in results if r.success]
    return {
        "task": task,
        "embodiment": embodiment,
        "trials": trials,
        "success_rate": len(ok) / trials,
        "mean_completion_s": round(float(np.mean([r.completion_time_s for r in ok])), 2) if ok else None,
        "interventions": sum(len(r.interventions) for r in results),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "scaffold.json")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="cortex_scaffold_bench_"))
    target = work / "site"
    generated = []
    for name, urdf in ROBOTS.items():
        t = time.perf_counter()
        g = generate_embodiment(name, urdf, out=work)
        seconds = time.perf_counter() - t
        generated.append((name, urdf, g, seconds))
    generate_task("gen_box_on_pad", out=work, embodiments=("single_ur", "gen_panda"))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target",
                    str(target), *[str(work / n) for n in [*ROBOTS, "gen_box_on_pad"]]], check=True)
    sys.path.insert(0, str(target))
    registry.refresh()
    robots = []
    for name, urdf, g, seconds in generated:
        _, checks = registry.check_plugin(name)
        emb = registry.load_embodiment(name)
        box = emb.limits.workspace
        entry = {
            "embodiment": name,
            "urdf": urdf,
            "joints": len(emb.joint_names),
            "generate_s": round(seconds, 2),
            "checks_pass": all(c.ok for c in checks),
            "workspace_lower": box.lower.round(3).tolist(),
            "workspace_upper": box.upper.round(3).tolist(),
            "home_tcp": emb.ee_poses(emb.home_configuration)[0, :3, 3].round(3).tolist(),
            "opts_in": list(emb.tasks),
        }
        if "pick_place" in emb.tasks:
            entry["pick_place"] = expert_trials(name, "pick_place", args.trials)
        robots.append(entry)
        print(json.dumps(entry))
    tasks = [expert_trials(e, "gen_box_on_pad", args.trials) for e in ("single_ur", "gen_panda")]
    for t in tasks:
        print(json.dumps(t))
    result = {
        "benchmark": "scaffold",
        "command": f"python benchmarks/scaffold.py --trials {args.trials}",
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average": os.getloadavg()},
        "robots": robots,
        "generated_task": tasks,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
