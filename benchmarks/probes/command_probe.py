"""What the arm was commanded before each protective stop: the running chunk's TCP target height
against the measured TCP, the gripper command, and the hand against the item (pick_place).

Deploys a checkpoint in the simulation (as `cortex eval` does, temperature 0) and, for each stop,
prints the ``--window`` ticks before it. The scripted expert holds its height still between closing
the gripper and lifting (relative z 0.00 cm in the recorded chunks), so a target below the measured
TCP there is the policy pushing down on what it grasps.

    python benchmarks/probes/command_probe.py --checkpoint RUN/reactive --seeds 60000,60001
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from cortex_sdk import registry
from cortex_sdk.data.features import camera_names
from cortex_sdk.runtime import DeployConfig, LocalPolicy, SimBackend
from cortex_sdk.runtime.log import DecisionLog
from cortex_sdk.runtime.loop import Deployment


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--seeds", required=True, help="comma-separated seeds (not evaluation seeds)")
    parser.add_argument("--embodiment", default="single_ur")
    parser.add_argument("--window", type=int, default=12, help="ticks before a stop to print")
    args = parser.parse_args()
    from cortex_pick_place.checks import item_position

    embodiment = registry.load_embodiment(args.embodiment)
    task, _ = registry.check_pairing("pick_place", embodiment)
    for seed in (int(s) for s in args.seeds.split(",")):
        backend = SimBackend(embodiment, task, camera_size=96)
        policy = LocalPolicy.from_checkpoint(args.checkpoint, task, seed=seed, action_temperature=0.0)
        policy.generator.manual_seed(seed)
        scene = backend.sim.scene if hasattr(backend.sim, "scene") else backend.sim
        track: list[dict] = []

        def on_tick(dep: Deployment) -> None:
            tcp, item = scene.ee_poses()[0, :3, 3], item_position(scene)
            row = {"tick": dep.tick, "tcp_z": float(tcp[2]), "target_minus_tcp_cm": None, "grip": None,
                   "tcp_minus_item_z_cm": 100 * float(tcp[2] - item[2]),
                   "xy_offset_cm": 100 * float(np.linalg.norm(tcp[:2] - item[:2]))}
            if dep.running is not None:
                row0, targets = dep.running
                i = min(max(dep.tick - row0, 0), len(targets) - 1)
                row["target_minus_tcp_cm"] = 100 * float(targets[i, 2] - tcp[2])
                row["grip"] = float(targets[i, 9])
            track.append(row)

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "decisions.jsonl"
            log = DecisionLog(str(path))
            try:
                report = Deployment(backend, policy, DeployConfig(seed=seed), log, cameras=camera_names(embodiment),
                                    on_tick=on_tick).run()
            finally:
                log.close()
            stops = [json.loads(line) for line in path.read_text().splitlines() if '"intervention"' in line]
        print(json.dumps({"seed": seed, "success": report.get("success"), "interventions": len(stops)}))
        for stop in stops:
            print(f"  stop at tick {stop['tick']}: {stop['detail'][:80]}")
            for row in track:
                if stop["tick"] - args.window <= row["tick"] < stop["tick"]:
                    print("    " + json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()}))
        backend.close()
        policy.close()


if __name__ == "__main__":
    main()
