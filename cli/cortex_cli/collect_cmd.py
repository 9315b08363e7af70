"""``cortex collect``: scripted-expert episodes with injected failures, recorded as a LeRobot v3.0 dataset."""

from __future__ import annotations

import argparse

from cortex_cli import args as types
from cortex_cli.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "collect", help="record scripted-expert episodes (with injected failures) as a LeRobot v3.0 dataset",
        description="Run the task's scripted expert (or, with --policy, a learned policy) in simulation and record "
                    "every 30 Hz tick. "
                    "Episode i resets with seed SEED + i; recording into an existing dataset appends.",
    )
    parser.add_argument("--task", required=True, help="task plugin name, e.g. pick_place")
    parser.add_argument("--embodiment", required=True, help="embodiment plugin name, e.g. single_ur")
    parser.add_argument("--episodes", type=types.positive_int, required=True, help="number of episodes to record")
    parser.add_argument("--failure-rate", type=types.fraction, default=0.0,
                        help="probability that an episode injects one of the task's failure modes (default 0)")
    parser.add_argument("--workers", type=types.positive_int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--seed", type=types.seed, default=0, help="seed of episode 0 (default 0)")
    parser.add_argument("--time-limit", type=types.positive_float, default=None,
                        help="seconds per episode (default: the task's time limit)")
    parser.add_argument("--camera-size", type=types.positive_int, default=96, help="square camera resolution (default 96)")
    parser.add_argument("--action-noise", type=types.nonneg_float, default=0.0, metavar="M",
                        help="DART noise: execute half the expert's chunks shifted by N(0, M^2) m, record the expert's")
    parser.add_argument("--policy", type=str, default=None, metavar="CHECKPOINT",
                        help="record this finetune checkpoint's rollouts instead of the expert's (RUN/cortex or "
                             "RUN/reactive); the object poses recorded stay the simulation's")
    types.add_estimator_flag(parser)
    parser.add_argument("--k", type=types.positive_int, default=None,
                        help="with --policy: candidate futures per decision (default: the task's)")
    parser.add_argument("--temperature", type=types.nonneg_float, default=0.0,
                        help="with --policy: action-noise temperature (default 0, as cortex eval)")
    parser.add_argument("--out", type=types.out_dir, required=True, help="dataset directory (created, or appended to)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--json", action="store_true", help="print the run summary as JSON")
    types.add_randomize_flag(parser)
    parser.set_defaults(handler=_collect)


def _collect(args: argparse.Namespace) -> int:
    from cortex_sdk.data.collect import CollectConfig, collect

    config = CollectConfig(
        task=args.task, embodiment=args.embodiment, episodes=args.episodes, out=str(args.out),
        failure_rate=args.failure_rate, workers=args.workers, seed=args.seed, time_limit_s=args.time_limit,
        camera_size=args.camera_size, action_noise=args.action_noise, randomize=args.randomize,
        policy=args.policy, estimator=None if args.estimator is None else str(args.estimator),
        privileged_state=args.privileged_state, k=args.k, temperature=args.temperature,
    )
    result = collect(config, progress=not args.no_progress)
    if args.json:
        print_json(result.to_dict())
    else:
        rate = result.success_rate
        print(f"collected {len(result.episodes)} of {config.episodes} episodes of {config.task} on "
              f"{config.embodiment} into {config.out}" + ("  (interrupted)" if result.interrupted else ""))
        used = result.config  # with the estimator collect() resolved (given, or attached to the checkpoint)
        if used.policy is not None:
            print(f"acted by  {used.policy}" + (f" through {used.estimator}" if used.estimator else ""))
        print(f"frames    {result.frames}   ({result.frames / max(result.wall_s, 1e-9):.1f} frames/s with "
              f"{min(config.workers, config.episodes)} workers, {result.frames_per_s_per_worker():.1f} per worker)")
        print(f"success   {'-' if rate is None else f'{rate:.1%}'} of {len(result.episodes)} episodes")
        causes = result.failure_causes()
        print("injected  " + (", ".join(f"{k}: {v}" for k, v in sorted(causes.items())) or "none"))
        counts = result.interventions()
        print("interventions  " + (", ".join(f"{k}: {v}" for k, v in sorted(counts.items())) or "none"))
        print(f"dataset   {result.info.get('total_episodes', 0)} episodes, {result.info.get('total_frames', 0)} frames "
              f"in total (see `cortex data info {config.out}`)")
        if result.missing:
            print(f"missing   episodes {', '.join(map(str, result.missing))} were not recorded")
        for line in result.errors:
            print(f"error     {line}")
    if result.interrupted:
        return 130
    return 1 if result.errors or result.missing else 0
