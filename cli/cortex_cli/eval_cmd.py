"""``cortex eval``: the paper's evaluation protocol (seeded trials, interventions, 95 % intervals, k sweep).

``cortex eval --task T --embodiment E --checkpoint C --trials N [--k 1,2,4] [--baseline reactive|expert|cortex_random_select]
[--workers W] --out DIR`` evaluates one method (``--remote URL [--token T]`` in place of ``--checkpoint``: a
policy served over the remote-inference protocol, e.g. by ``cortex serve`` or a third-party adapter);
``cortex eval combine DIR... --out DIR`` merges several evaluations of one task (Cortex, reactive, expert) into
one table and one set of plots.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cortex_sdk.errors import ConfigError

from cortex_cli import args as types
from cortex_cli.output import print_json, weights_words


def _eval_defaults() -> dict:
    import dataclasses

    from cortex_sdk.evaluation.protocol import EvalConfig

    return {f.name: f.default for f in dataclasses.fields(EvalConfig)}


def _ks(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--k {text!r}: give planning budgets as integers, e.g. 1,2,4,8") from None
    if not values:
        raise argparse.ArgumentTypeError("--k needs at least one planning budget, e.g. --k 2")
    if any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"--k {text!r}: planning budgets are integers >= 1, e.g. 1,2,4,8")
    return values


def _check_out(args: argparse.Namespace) -> None:
    """``--out`` is a file for ``twin`` and a directory otherwise; refuse a path of the other kind up front."""
    if args.out is None:
        return
    check = types.out_file if args.action == "twin" else types.out_dir
    try:
        check(str(args.out))
    except argparse.ArgumentTypeError as exc:
        raise ConfigError(f"--out: {exc}") from None


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "eval", help="evaluate a checkpoint, the reactive baseline or the scripted expert with the paper's protocol",
        description="Seeded trials in simulation (seeds disjoint from training), success and credit as the task "
                    "defines them, completion time, human interventions by cause, 95%% confidence intervals; "
                    "writes OUT/results.json, OUT/table.md, success and ms-per-decision plots against k, and "
                    "videos of failed trials. `cortex eval combine DIR... --out DIR` merges evaluations.")
    parser.add_argument("action", nargs="?", choices=("combine", "twin", "select"),
                        help="combine: merge evaluation directories; twin: write the results JSON of a report "
                             "from METHOD=DIR pairs (docs/results/<task>.json); select: run a finetune "
                             "checkpoint's snapshots and final weights on validation seeds and write the best "
                             "to --out (default CHECKPOINT_best)")
    parser.add_argument("sources", nargs="*", metavar="DIR", help="evaluation directories (`twin`: METHOD=DIR)")
    parser.add_argument("--task", help="task plugin, e.g. pick_place")
    parser.add_argument("--embodiment", help="embodiment plugin, e.g. single_ur")
    parser.add_argument("--checkpoint", type=Path, help="finetune checkpoint (RUN/cortex or RUN/reactive)")
    parser.add_argument("--remote", metavar="URL", default=None,
                        help="evaluate the policy served at URL (cortex serve, or any server speaking its protocol: "
                             "docs/deploy.md), e.g. ws://127.0.0.1:8765; one worker")
    parser.add_argument("--token", default=None,
                        help="the --remote server's shared token (default: $CORTEX_SERVE_TOKEN)")
    parser.add_argument("--baseline", choices=("reactive", "expert", "cortex_random_select"), default=None,
                        help="reactive: the checkpoint is the reactive ablation; expert: the task's scripted expert; "
                             "cortex_random_select: the Cortex checkpoint acting on a random candidate future "
                             "instead of PRO's best (what PRO's choice is worth)")
    from cortex_sdk.training.selection import VALIDATION_SEED_START

    default = _eval_defaults()  # shown and used as EvalConfig has them, never copied here
    parser.add_argument("--trials", type=types.positive_int, default=default["trials"],
                        help=f"seeded trials per k (default {default['trials']})")
    parser.add_argument("--k", type=_ks, default=None, help="planning budgets to sweep, e.g. 1,2,4,8,16,30 "
                                                            "(default: the task's k)")
    parser.add_argument("--workers", type=types.positive_int, default=default["workers"], help="parallel trial processes")
    parser.add_argument("--seed-start", type=types.seed, default=None,
                        help=f"first trial seed (default {default['seed_start']}; select: the validation seeds "
                             f"from {VALIDATION_SEED_START})")
    parser.add_argument("--time-limit", type=types.positive_float, default=None, help="robot seconds per trial (default: the task's)")
    parser.add_argument("--failure", default=None, help="expert only: inject this failure mode of the task")
    parser.add_argument("--camera-size", type=types.positive_int, default=default["camera_size"],
                        help="rendered camera side in pixels")
    parser.add_argument("--no-videos", action="store_true", help="do not keep videos of failed trials")
    parser.add_argument("--threads", type=types.positive_int, default=default["threads"], help="torch threads per worker")
    parser.add_argument("--lead-ticks", type=types.positive_int, default=default["lead_ticks"],
                        help="request the next chunk this many ticks before the current one runs out "
                             f"(default {default['lead_ticks']}, as cortex deploy)")
    parser.add_argument("--blend", choices=("crossfade", "none"), default=default["blend"],
                        help=f"how a new chunk takes over from the running one (default {default['blend']})")
    parser.add_argument("--temperature", type=types.nonneg_float, default=default["action_temperature"],
                        help="scale of the action head's starting noise "
                             f"(0: deterministic chunks; default {default['action_temperature']})")
    parser.add_argument("--recovery-temperature", type=types.nonneg_float, default=None,
                        help="the temperature after a trial's first intervention (default: --temperature throughout); "
                             "with --temperature 0, a re-homed trial samples instead of replaying the chunks that "
                             "stopped it")
    parser.add_argument("--goal-guidance", type=types.nonneg_float, default=default["goal_guidance"],
                        help="w in v_null + w (v_goal - v_null): how far the Cortex head trusts the chosen future "
                             "(needs a head finetuned with --objective goal_dropout=...; "
                             f"default {default['goal_guidance']})")
    parser.add_argument("--weights", choices=("ema", "model"), default=default["weights"],
                        help=f"checkpoint weights that act: ema or model (the raw weights of the last step); "
                             f"default {default['weights']}")
    types.add_estimator_flag(parser)
    parser.add_argument("--out", type=Path, help="output directory")
    parser.add_argument("--quiet", action="store_true", help="no per-trial progress lines")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    types.add_randomize_flag(parser)
    parser.set_defaults(handler=_handle)


def _print_summary(results: dict) -> None:
    from cortex_sdk.evaluation.report import TABLE_HEADERS, table_row

    from cortex_cli.output import print_table

    print(f"{results['task']} on {results['embodiment']}")
    print_table(TABLE_HEADERS, [table_row(g) for g in results["groups"]])


def _handle(args: argparse.Namespace) -> int:
    from cortex_sdk.evaluation import EvalConfig, combine, run_evaluation

    _check_out(args)
    if args.action == "twin":
        import json

        from cortex_sdk.evaluation.report import results_twin

        pairs = [p.split("=", 1) for p in args.sources]
        if not pairs or any(len(p) != 2 for p in pairs) or args.out is None:
            raise ConfigError("`cortex eval twin` needs METHOD=DIR pairs and --out FILE: cortex eval twin "
                              "cortex=runs/eval/c reactive=runs/eval/r --out docs/results/pick_place.json")
        twin = results_twin(dict(pairs))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(twin, indent=2) + "\n")
        print_json(twin) if args.json else print(f"wrote {args.out}")
        return 0
    if args.action == "select":
        return _select(args)
    if args.action == "combine":
        if not args.sources:
            raise ConfigError("`cortex eval combine` needs evaluation directories: cortex eval combine A B --out C")
        results = combine(args.sources, out=args.out)
    else:
        if args.sources:
            raise ConfigError(f"unexpected arguments {args.sources}; did you mean `cortex eval combine ...`?")
        for flag in ("task", "embodiment", "out"):
            if getattr(args, flag) is None:
                raise ConfigError(f"cortex eval needs --{flag} (e.g. cortex eval --task pick_place "
                                  "--embodiment single_ur --baseline expert --trials 16 --out runs/eval/pp_expert)")
        if args.remote is not None:
            _check_remote_flags(args)
        elif args.token is not None:
            raise ConfigError("--token is the --remote server's shared token; pass --remote URL, or drop --token")
        config = EvalConfig(
            task=args.task, embodiment=args.embodiment, out=str(args.out), remote=args.remote,
            method="remote" if args.remote is not None else (args.baseline or "cortex"),
            checkpoint=None if args.checkpoint is None else str(args.checkpoint),
            trials=args.trials, ks=args.k, workers=args.workers,
            seed_start=_eval_defaults()["seed_start"] if args.seed_start is None else args.seed_start,
            time_limit_s=args.time_limit, camera_size=args.camera_size, videos=not args.no_videos,
            failure=args.failure, threads=args.threads, lead_ticks=args.lead_ticks, blend=args.blend, action_temperature=args.temperature,
            recovery_temperature=args.recovery_temperature,
            goal_guidance=args.goal_guidance, weights=args.weights, randomize=args.randomize,
            estimator=None if args.estimator is None else str(args.estimator), privileged_state=args.privileged_state)
        results = run_evaluation(config, progress=not args.quiet)
        if config.checkpoint is not None:
            print(f"note: evaluated the {weights_words(args.weights)} of {config.checkpoint}", file=sys.stderr)
    if args.json:
        print_json(results)
    else:
        _print_summary(results)
        if args.out is not None:
            print(f"results: {args.out / 'results.json'}, table: {args.out / 'table.md'}", file=sys.stderr)
    return 0


def _check_remote_flags(args: argparse.Namespace) -> None:
    """Refuse the flags a served policy decides on its server (silently ignoring them would misreport the run)."""
    import os

    from cortex_sdk.runtime.serve import TOKEN_ENV, check_token

    default = _eval_defaults()
    given = [flag for flag, value in (("--baseline", args.baseline), ("--checkpoint", args.checkpoint), ("--k", args.k),
                                      ("--estimator", args.estimator),
                                      ("--recovery-temperature", args.recovery_temperature)) if value is not None]
    given += ["--privileged-state"] if args.privileged_state else []
    given += [flag for flag, value, name in (("--temperature", args.temperature, "action_temperature"),
                                             ("--goal-guidance", args.goal_guidance, "goal_guidance"),
                                             ("--weights", args.weights, "weights"))
              if value != default[name]]
    if given:
        raise ConfigError(f"--remote evaluates the policy its server serves, with the server's own settings; drop "
                          f"{', '.join(given)} (set them where the policy is served, e.g. cortex serve --k)")
    if args.token is not None:
        # Through the environment, like `cortex serve`: every trial's client reads it, and it stays out of the
        # results' recorded configuration.
        os.environ[TOKEN_ENV] = check_token(args.token)


def _select(args: argparse.Namespace) -> int:
    from cortex_sdk.training.selection import SelectionConfig, select_checkpoint

    if args.sources or args.baseline or args.k or args.failure:
        raise ConfigError("`cortex eval select` takes --task, --embodiment and --checkpoint (a finetune checkpoint), "
                          "not sources, --baseline, --k or --failure")
    for flag in ("task", "embodiment", "checkpoint"):
        if getattr(args, flag) is None:
            raise ConfigError(f"cortex eval select needs --{flag} (e.g. cortex eval select --task pick_place "
                              "--embodiment single_ur --checkpoint runs/pp/cortex --trials 10 --temperature 0)")
    config = SelectionConfig(
        task=args.task, embodiment=args.embodiment, checkpoint=str(args.checkpoint),
        out=None if args.out is None else str(args.out), trials=args.trials, workers=args.workers,
        **({} if args.seed_start is None else {"seed_start": args.seed_start}),
        action_temperature=args.temperature, time_limit_s=args.time_limit, threads=args.threads)
    result = select_checkpoint(config, progress=not args.quiet)
    if args.json:
        print_json(result)
        return 0
    for row in result["candidates"]:
        print(f"step {row['step']:>7} {row['weights']:<5} {row['successes']}/{row['trials']} "
              f"credit {row['credit']:.2f}")
    best = result["chosen"]
    print(f"chose step {best['step']} ({best['weights']}) on seeds {result['seeds'][0]}..{result['seeds'][1] - 1}: "
          f"wrote {result['out']}")
    return 0
