"""``cortex deploy``: the 30 Hz plan-and-act loop (sim by default), and ``cortex deploy summary LOG``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from cortex_sdk import registry
from cortex_sdk.errors import ConfigError

from cortex_cli import args as types
from cortex_cli.output import print_json, print_table, weights_words


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "deploy", help="run plan-and-act control at 30 Hz (simulation by default); `deploy summary LOG` reads a log",
        description="Run the plan-and-act loop: `cortex deploy --embodiment E [--task T] [--checkpoint C]`. "
                    "`cortex deploy summary LOG` summarises a deploy log.")
    parser.add_argument("action", nargs="?", choices=("summary",), help="summary: summarise the log LOG")
    parser.add_argument("log_file", nargs="?", metavar="LOG", help="deploy log (JSON lines) for `summary`")
    parser.add_argument("--embodiment", help="embodiment plugin, e.g. single_ur")
    parser.add_argument("--task", help="task plugin (default: the checkpoint's task)")
    parser.add_argument("--checkpoint", type=Path, help="finetune checkpoint directory (cortex finetune / cortex train)")
    parser.add_argument("--preset", default="tiny",
                        help="without --checkpoint or --remote: a freshly initialised model of this preset (random motions)")
    parser.add_argument("--weights", choices=("ema", "model"), default="ema",
                        help="with --checkpoint: the EMA weights (default) or the raw weights of the last step")
    types.add_estimator_flag(parser)
    parser.add_argument("--remote", metavar="URL", help="plan on a `cortex serve` server, e.g. ws://127.0.0.1:8765")
    parser.add_argument("--token", default=None,
                        help="the --remote server's shared token (default: $CORTEX_SERVE_TOKEN)")
    parser.add_argument("--k", type=types.positive_int, default=None, help="candidate futures per decision (default: the task's k)")
    parser.add_argument("--wm-steps", type=types.positive_int, default=None, help="Euler steps of world-model sampling")
    parser.add_argument("--backend", choices=("sim", "ur"), default="sim")
    parser.add_argument("--ur-config", type=Path, help="JSON file of URConfig fields (backend ur)")
    parser.add_argument("--dry-run-log", type=types.out_file, default=None,
                        help="backend ur: write every call the dry run would send (method, arguments, time) as JSON")
    parser.add_argument("--seconds", type=types.positive_float, default=None, help="robot seconds (default: the task's time limit)")
    parser.add_argument("--seed", type=types.seed, default=0)
    parser.add_argument("--real-time", action="store_true", help="pace ticks to the wall clock (30 Hz)")
    parser.add_argument("--lead-ticks", type=types.positive_int, default=6, help="request the next chunk this many ticks before "
                                                                  "the current one runs out")
    parser.add_argument("--blend", choices=("crossfade", "none"), default="crossfade",
                        help="how a new chunk takes over from the running one (default crossfade)")
    parser.add_argument("--temperature", type=types.nonneg_float, default=1.0,
                        help="scale of the action head's starting noise (0: deterministic chunks; default 1)")
    parser.add_argument("--recovery-temperature", type=types.nonneg_float, default=None,
                        help="the temperature after the run's first intervention (default: --temperature throughout)")
    parser.add_argument("--goal-guidance", type=types.nonneg_float, default=None,
                        help="w in v_null + w (v_goal - v_null): how far the Cortex head trusts the chosen future "
                             "(needs a head finetuned with --objective goal_dropout=...; default 1)")
    parser.add_argument("--camera-size", type=types.positive_int, default=96, help="rendered camera side in pixels")
    parser.add_argument("--video", type=types.out_file, help="write the scene camera to this MP4")
    parser.add_argument("--imagined", action="store_true",
                        help="with --video V: also write V.imagined.mp4, the real frame beside each decision's k "
                             "candidate futures decoded (chosen one marked) with their progress, risk, termination "
                             "and score (needs a Cortex --checkpoint and its encoder's decoder)")
    parser.add_argument("--decoder", type=Path, default=None, metavar="ENCODER_CHECKPOINT",
                        help="with --imagined: the encoder checkpoint whose reconstruction decoder draws the "
                             "futures (default: the one the checkpoint was finetuned from, parents.encoder.path)")
    parser.add_argument("--viewer", action="store_true", help="open the MuJoCo viewer (needs a display)")
    parser.add_argument("--log", type=types.out_file, default=None,
                        help="decision log path (default runs/deploy/<embodiment>-<task>-seed<seed>.jsonl)")
    parser.add_argument("--threads", type=types.positive_int, default=1, help="torch threads of the local planner")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.set_defaults(handler=_handle)


def _handle(args: argparse.Namespace) -> int:
    if args.action == "summary":
        if not args.log_file:
            raise ConfigError("`cortex deploy summary` needs the log file: cortex deploy summary runs/deploy/x.jsonl")
        from cortex_sdk.runtime.log import summarize

        report = summarize(args.log_file)
        print_json(report) if args.json else print_report(report)
        return 0
    if args.log_file:
        raise ConfigError(f"unexpected argument {args.log_file!r}; did you mean `cortex deploy summary {args.log_file}`?")
    if not args.embodiment:
        raise ConfigError("cortex deploy needs --embodiment (e.g. --embodiment single_ur)")
    _check_imagined(args)
    if args.backend == "ur":
        return _ur_dry_run(args)
    if args.dry_run_log is not None:
        raise ConfigError("--dry-run-log records the UR dry run's calls; use it with --backend ur")
    return _run_sim(args)


def _check_imagined(args: argparse.Namespace) -> None:
    """Refuse ``--imagined`` / ``--decoder`` where they cannot work, before anything runs."""
    if args.decoder is not None and not args.imagined:
        raise ConfigError("--decoder picks the decoder of the imagined view; add --imagined (and --video V)")
    if not args.imagined:
        return
    if args.video is None:
        raise ConfigError("--imagined writes the candidate futures beside the real video; add --video out.mp4 "
                          "(the view goes to out.imagined.mp4)")
    if args.backend != "sim":
        raise ConfigError("--imagined writes beside the simulation's video; the UR backend runs a dry run "
                          "without one (use --backend sim)")
    if args.remote:
        raise ConfigError("--imagined needs the candidate latents, which a --remote planner does not send back; "
                          "deploy the checkpoint locally with --checkpoint C --imagined")
    if args.checkpoint is None:
        raise ConfigError("--imagined decodes a trained model's futures with its encoder's decoder; pass "
                          "--checkpoint (a Cortex finetune checkpoint)")
    from cortex_sdk.runtime.imagined import require_imagining
    from cortex_sdk.training import Checkpoint
    from cortex_sdk.training.loading import record_model_config

    require_imagining(record_model_config(Checkpoint.open(args.checkpoint)))


def _policy(args: argparse.Namespace, embodiment: Any, task: Any) -> Any:
    from cortex_sdk.data.features import camera_names, state_names
    from cortex_sdk.runtime.policy import LocalPolicy

    if args.goal_guidance is not None and (args.remote or args.checkpoint is None):
        raise ConfigError("--goal-guidance weighs a local Cortex checkpoint's chosen future; pass --checkpoint C "
                          "(a head finetuned with --objective goal_dropout=...), not --remote or a fresh model")
    if (args.estimator is not None or args.privileged_state) and (args.remote or args.checkpoint is None):
        flag = "--estimator" if args.estimator is not None else "--privileged-state"
        raise ConfigError(f"{flag} feeds a local --obs state checkpoint's object poses; pass --checkpoint C "
                          f"(a served policy takes {flag} on its `cortex serve`)")
    if args.remote:
        from cortex_sdk.runtime.serve import RemotePolicy

        return RemotePolicy(args.remote, token=args.token)
    import torch

    torch.set_num_threads(max(1, args.threads))
    if args.checkpoint is not None:
        policy = LocalPolicy.from_checkpoint(args.checkpoint, task, seed=args.seed, k=args.k, wm_steps=args.wm_steps,
                                             action_temperature=args.temperature,
                                             recovery_temperature=args.recovery_temperature, weights=args.weights,
                                             goal_guidance=args.goal_guidance, estimator=args.estimator,
                                             privileged_state=args.privileged_state)
        estimator = policy.description["estimator"]
        print(f"note: planning with the {weights_words(args.weights)} of {args.checkpoint} "
              f"(step {policy.description['step']})"
              + (f", object poses estimated from the camera by {estimator}" if estimator else ""), file=sys.stderr)
        note = types.privileged_note(policy)
        if note:
            print(note, file=sys.stderr)
        return policy
    print(f"note: no --checkpoint: planning with a freshly initialised {args.preset!r} model, so the motions are "
          "random small steps (train one with `cortex train`)", file=sys.stderr)
    return LocalPolicy.untrained(args.preset, camera_names(embodiment), embodiment.name, len(embodiment.arms),
                                 len(state_names(embodiment)), task, seed=args.seed, k=args.k, wm_steps=args.wm_steps)


def _task_name(args: argparse.Namespace) -> str:
    if args.task:
        return args.task
    if args.checkpoint is not None:
        from cortex_sdk.training import Checkpoint

        task = Checkpoint.open(args.checkpoint).record.get("task")
        if task:
            return task
    raise ConfigError("cortex deploy needs --task (e.g. --task pick_place), or a --checkpoint that records one")


def _run_sim(args: argparse.Namespace) -> int:
    from cortex_sdk.data.features import camera_names
    from cortex_sdk.runtime import DeployConfig, SimBackend, deploy

    embodiment = registry.load_embodiment(args.embodiment)
    task, _ = registry.check_pairing(_task_name(args), embodiment)
    config = DeployConfig(seed=args.seed, seconds=args.seconds, lead_ticks=args.lead_ticks, real_time=args.real_time,
                          blend=args.blend,
                          video=None if args.video is None else str(args.video), viewer=args.viewer)
    log = args.log or Path("runs/deploy") / f"{embodiment.name}-{task.name}-seed{args.seed}.jsonl"
    backend = SimBackend(embodiment, task, camera_size=args.camera_size)
    policy = view = None
    try:
        decoder = None
        if args.imagined:  # the decoder is checked before the model is loaded (a refusal comes first)
            from cortex_sdk.runtime.imagined import ImaginedView, ViewDecoder, imagined_path

            decoder = ViewDecoder(args.checkpoint, args.decoder, backend.sim)
        policy = _policy(args, embodiment, task)
        extra: dict[str, Any] = {}
        if decoder is not None:
            view = ImaginedView(imagined_path(args.video), decoder, policy, fps=round(1.0 / backend.control_dt))
            extra = {"on_tick": view.on_tick}
            print(f"note: imagined view: each candidate at the head's rollout step ({view.ahead_s:.2f} s ahead), "
                  f"{decoder.what} (decoder of {decoder.source})", file=sys.stderr)
        report = deploy(backend, view.policy if view is not None else policy, config, log_path=log,
                        cameras=camera_names(embodiment), **extra)
    finally:
        if view is not None:
            view.close()
        backend.close()
        if policy is not None:
            policy.close()
    if view is not None:
        report["imagined_video"] = str(view.path)
        report["imagined_frames"] = view.frames
    print_json(report) if args.json else print_report(report)
    return 0


def _ur_dry_run(args: argparse.Namespace) -> int:
    from cortex_sdk.runtime.backends import URBackend, URConfig

    embodiment = registry.load_embodiment(args.embodiment)
    config = URConfig.from_json(args.ur_config) if args.ur_config else URConfig(
        hosts=tuple(f"192.168.1.{10 + i}" for i in range(len(embodiment.arms))))
    if not config.dry_run:
        raise ConfigError("the UR backend drives real arms only with cameras wired into observations, which no "
                          "embodiment plugin provides yet; set \"dry_run\": true to validate the set-up")
    result = URBackend(embodiment, config).dry_run(seconds=args.seconds or 1.0)
    report = result.to_dict()
    if args.dry_run_log is not None:
        Path(args.dry_run_log).parent.mkdir(parents=True, exist_ok=True)
        Path(args.dry_run_log).write_text(json.dumps({"config": config.to_dict(), "calls": result.calls}) + "\n")
        report["call_log"] = str(args.dry_run_log)
    if args.json:
        print_json(report)
    else:
        print(f"UR dry run for {report['embodiment']} ({', '.join(report['hosts'])}): configuration valid, "
              f"{report['commands_sent']} commands sent")
        for check in report["checks"]:
            print(f"  ok  {check}")
        if args.dry_run_log is not None:
            print(f"  call log: {args.dry_run_log} ({len(result.calls)} calls)")
        if not report["ur_rtde_installed"]:
            print("  ur_rtde is not installed (pip install 'cortex-sdk[ur]'); nothing could have moved")
    return 0


def _ms(stats: dict[str, Any]) -> str:
    if stats.get("p50") is None:
        return "-"
    return f"p50 {stats['p50']:.1f} / p95 {stats['p95']:.1f} / max {stats['max']:.1f} ms"


def print_report(report: dict[str, Any]) -> None:
    """The short human report of a deployment (also what `deploy summary` prints)."""
    outcome = "SUCCESS" if report.get("success") else "no success"
    print(f"{report.get('task')} on {report.get('embodiment')} (k = {report.get('k')}, "
          f"{report.get('pacing')}): {outcome}"
          + (f" ({report['detail']})" if report.get("detail") else ""))
    rows = [
        ("completion time", f"{report.get('completion_time_s', report.get('robot_seconds'))} s robot time"
                            + (f", {report['wall_s']} s wall" if "wall_s" in report else "")),
        ("interventions", str(len(report.get("interventions", [])))),
        ("decisions", f"{report['decisions']} ({report.get('decisions_per_s')} per s)"),
        ("deadline misses", f"{report['deadline_misses']} ({report.get('deadline_misses_per_min')} per min)"),
        ("holds", json.dumps(report.get("holds", {}))),
        ("decision latency", _ms(report.get("latency_ms", {}))),
        ("obs -> first action", _ms(report.get("e2e_ms", {}))),
    ]
    print_table(("metric", "value"), rows)
    for item in report.get("interventions", []):
        print(f"  intervention at tick {item.get('tick')}: {item.get('cause')}: {item.get('detail')}")
    for key in ("video", "imagined_video", "log"):
        if report.get(key):
            print(f"{key}: {report[key]}")
