"""Where a cloned policy's protective stops at the grasp come from: the hand's height against the item.

For each seed, deploys a checkpoint in the simulation (as `cortex eval` does, temperature 0) and
records at every tick the TCP position, the item's centre and the gripper's opening. At each
protective stop it prints, over the preceding ticks, the lowest TCP height relative to the item
centre and the finger tips' height above the source-bin floor, beside the stop's body pair; the
scripted expert's grasp puts the TCP at the item centre, the tips 1 cm above the floor and the
palm 1 cm above the item top (pick_place, project gripper).

    python benchmarks/probes/grasp_margin_probe.py --checkpoint RUN/reactive --seeds 50000,50019

``--ticks N`` also prints the N ticks before each stop: the running chunk's commanded TCP height
against the measured one, the gripper command, and the hand against the item. The scripted expert
holds its height still between closing the gripper and lifting (relative z 0.00 cm in the recorded
chunks), so a target below the measured TCP there is the policy pushing down on what it grasps.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from cortex_sdk import registry
from cortex_sdk.runtime import DeployConfig, LocalPolicy, SimBackend
from cortex_sdk.data.features import camera_names
from cortex_sdk.runtime.log import DecisionLog
from cortex_sdk.runtime.loop import Deployment


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--seeds", required=True, help="comma-separated validation seeds")
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--embodiment", default="single_ur")
    parser.add_argument("--window", type=int, default=30, help="ticks before a stop to look at")
    parser.add_argument("--ticks", type=int, default=0, help="print this many ticks before each stop (0: none)")
    args = parser.parse_args()
    embodiment = registry.load_embodiment(args.embodiment)
    task, _ = registry.check_pairing(args.task, embodiment)
    out = []
    for seed in (int(s) for s in args.seeds.split(",")):
        backend = SimBackend(embodiment, task, camera_size=96)
        policy = LocalPolicy.from_checkpoint(args.checkpoint, task, seed=seed, action_temperature=0.0)
        policy.generator.manual_seed(seed)
        sim = backend.sim
        scene = sim.scene if hasattr(sim, "scene") else sim
        layout = scene.layout
        gripper = embodiment.arms[0].gripper
        track: list[tuple[int, float, float, float]] = []
        commands: list[tuple[float | None, float | None]] = []

        def on_tick(dep: Deployment) -> None:
            from cortex_pick_place.checks import item_position

            tcp = scene.ee_poses()[0, :3, 3]
            item = item_position(scene)
            track.append((dep.tick, float(tcp[2] - item[2]), float(tcp[2] - gripper.tip_depth - layout.source.center[2]),
                          float(np.linalg.norm(tcp[:2] - item[:2]))))
            command = (None, None)  # (target z - TCP z, gripper), aligned with track
            if dep.running is not None:
                row0, targets = dep.running
                i = min(max(dep.tick - row0, 0), len(targets) - 1)
                command = (round(100 * float(targets[i, 2] - tcp[2]), 2), round(float(targets[i, 9]), 2))
            commands.append(command)

        log = DecisionLog(f"/tmp/grasp_probe_{seed}.jsonl")
        try:
            report = Deployment(backend, policy, DeployConfig(seed=seed), log, cameras=camera_names(embodiment), on_tick=on_tick).run()
        finally:
            log.close()
        events = [json.loads(line) for line in open(f"/tmp/grasp_probe_{seed}.jsonl")
                  if '"intervention"' in line]
        for ev in events:
            window = [t for t in track if ev["tick"] - args.window <= t[0] <= ev["tick"]]
            if not window:
                continue
            low = min(window, key=lambda t: t[1])
            row = {"seed": seed, "tick": ev["tick"], "detail": ev["detail"][:60],
                   "min_tcp_minus_item_cm": round(100 * low[1], 2),
                   "tips_above_bin_floor_cm": round(100 * min(t[2] for t in window), 2),
                   "xy_offset_at_lowest_cm": round(100 * low[3], 2)}
            out.append(row)
            print(json.dumps(row))
            for (tick, tcp_item, _, xy), (target, grip) in zip(track, commands):
                if ev["tick"] - args.ticks <= tick < ev["tick"]:
                    print("    " + json.dumps({"tick": tick, "target_minus_tcp_cm": target, "grip": grip,
                                               "tcp_minus_item_cm": round(100 * tcp_item, 2),
                                               "xy_offset_cm": round(100 * xy, 2)}))
        print(json.dumps({"seed": seed, "success": report.get("success"), "interventions": len(events)}))
        backend.close()
        policy.close()


if __name__ == "__main__":
    main()
