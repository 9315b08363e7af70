"""``cortex sim run``: seeded trials of a task on an embodiment in MuJoCo.

One trial (the default) prints its record; ``--trials N`` runs seeds
``S .. S + N - 1`` and prints the summary the evaluation report computes
(:func:`cortex_sdk.evaluation.aggregate`): success on the strict check and
success without intervention, each with its Wilson 95 % interval.
"""

from __future__ import annotations

import argparse

from cortex_sdk import registry
from cortex_sdk.errors import ConfigError
from cortex_sdk.sim.env import Simulation
from cortex_sdk.sim.trial import run_trial
from cortex_sdk.sim.scene import SCENE_CAMERA, SimConfig

from cortex_cli import args as types
from cortex_cli.output import print_json


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("sim", help="run trials in the embedded MuJoCo simulation")
    verbs = parser.add_subparsers(dest="sim_verb", metavar="ACTION", required=True)
    run = verbs.add_parser("run", help="run seeded trials and report success (with and without intervention), "
                                       "credit, time, interventions")
    run.add_argument("--task", required=True, help="task plugin name, e.g. pick_place")
    run.add_argument("--embodiment", required=True, help="embodiment plugin name, e.g. single_ur")
    run.add_argument("--expert", action="store_true", required=True, help="act with the task's scripted expert")
    run.add_argument("--failure", default=None, help="inject one of the task's failure modes into the expert")
    run.add_argument("--seed", type=types.seed, default=0, help="the (first) trial's seed")
    run.add_argument("--trials", type=types.positive_int, default=1,
                     help="run this many trials on consecutive seeds and print their summary with 95%% intervals")
    run.add_argument("--time-limit", type=types.positive_float, default=None, help="seconds (default: the task's limit)")
    run.add_argument("--video", type=types.out_file, default=None, help="write the scene camera to this MP4")
    run.add_argument("--json", action="store_true", help="print the result as JSON")
    types.add_randomize_flag(run)
    run.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    task = registry.load_task(args.task)
    embodiment = registry.load_embodiment(args.embodiment)
    task.check_failure(args.failure)
    if args.trials > 1:
        return _run_many(args, task, embodiment)
    sim = Simulation(embodiment, task, SimConfig(render=False, randomize=args.randomize))
    writer = None
    on_step = None
    if args.video is not None:
        from cortex_sdk.data.video import VideoEncoder

        args.video.parent.mkdir(parents=True, exist_ok=True)
        writer = VideoEncoder(args.video, fps=round(sim.config.control_hz), height=240, width=320)

        def on_step(_obs, _record):
            writer.add(sim.render(SCENE_CAMERA, 320, 240))

    try:
        result = run_trial(
            sim, lambda s: task.expert(s, s.rng, args.failure), seed=args.seed,
            time_limit_s=args.time_limit, on_step=on_step, method="expert",
        )
    finally:
        if writer is not None:
            writer.close()
        sim.close()
    if args.video is not None:
        result.video = str(args.video)
    data = result.to_dict()
    if args.json:
        print_json(data)
    else:
        verdict = ("SUCCESS" + ("" if result.success_without_intervention else " after intervention")
                   if result.success else "failure")
        print(f"{result.task} on {result.embodiment}, seed {result.seed}: {verdict} ({result.detail})")
        print(f"  credit {result.credit:.2f}, completion time {result.completion_time_s:.1f} s, "
              f"{result.decisions} decisions, wall {result.wall_time_s:.1f} s")
        print(f"  interventions: {len(result.interventions)}")
        for i in result.interventions:
            print(f"    {i.time_s:6.1f} s  {i.cause.value}: {i.detail} -> {i.remedy}")
        if args.video is not None:
            print(f"  video: {args.video}")
    return 0


def _run_many(args: argparse.Namespace, task, embodiment) -> int:
    """``--trials N``: N seeded trials, summarised as the evaluation report does."""
    from cortex_sdk.evaluation import aggregate
    from cortex_sdk.evaluation.report import TABLE_HEADERS, table_row

    if args.video is not None:
        raise ConfigError("--video records one trial; drop it or use --trials 1")
    sim = Simulation(embodiment, task, SimConfig(render=False, randomize=args.randomize))
    try:
        records = [run_trial(sim, lambda s: task.expert(s, s.rng, args.failure), seed=seed,
                             time_limit_s=args.time_limit, method="expert")
                   for seed in range(args.seed, args.seed + args.trials)]
    finally:
        sim.close()
    (group,) = aggregate(records)
    if args.json:
        print_json({"task": task.name, "embodiment": embodiment.name, "seeds": [args.seed, args.seed + args.trials],
                    "summary": group, "trials": [r.to_dict() for r in records]})
        return 0
    from cortex_cli.output import print_table

    print(f"{task.name} on {embodiment.name}, seeds {args.seed}..{args.seed + args.trials - 1}")
    print_table(TABLE_HEADERS, [table_row(group)])
    for r in records:
        if not r.success_without_intervention:
            print(f"  seed {r.seed}: {'success after intervention' if r.success else 'failure'} ({r.detail}); "
                  f"{len(r.interventions)} interventions")
    return 0
