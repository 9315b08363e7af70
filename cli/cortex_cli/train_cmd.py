"""``cortex pretrain-encoder``, ``cortex pretrain-pro``, ``cortex finetune``, ``cortex pretrain-estimator``,
``cortex attach-estimator`` and ``cortex train`` (the recipe).

Each trains into ``--out`` (a checkpoint directory) and can continue an
interrupted run with ``--resume``. ``--nproc N`` re-runs the command under
``torchrun`` with N data-parallel processes (gloo on CPU, NCCL on GPU).
Settings without a flag of their own: ``--train key=value`` (the loop, see
``cortex_sdk.training.TrainConfig``), ``--objective key=value`` (the verb's
objective) and, for ``pretrain-encoder``, ``--set key=value`` (the model).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Any

from cortex_cli import args as types
from cortex_cli.output import print_json

Flag = tuple[str, str, str]
"""(flag, dest, kind) of one option, kind ``value``, ``list`` or ``flag``: what :func:`_argv` needs to rebuild it."""

_TYPES = {"int": types.positive_int, "float": types.positive_float, "str": None}
"""Argument type of a flagged config field by its annotation (``seed`` alone may be 0: :func:`_field_type`)."""


def _field_type(field: dataclasses.Field) -> Any:
    return types.seed if field.name == "seed" else _TYPES[str(field.type)]


def _add(parser: argparse.ArgumentParser, flags: list[Flag], flag: str, kind: str = "value", **kwargs: Any) -> None:
    action = parser.add_argument(flag, **kwargs)
    flags.append((flag, action.dest, kind))


def config_flags(parser: argparse.ArgumentParser, flags: list[Flag], config: type) -> None:
    """``--name`` for every field of ``config`` whose metadata carries a help text; default None (unset).

    The help shows the dataclass's own default, so the text cannot drift from the value the run uses.
    """
    from cortex_sdk.training.config import FLAG

    for field in dataclasses.fields(config):
        if FLAG in field.metadata:
            _add(parser, flags, "--" + field.name.replace("_", "-"), type=_field_type(field), default=None,
                 help=f"{field.metadata[FLAG]} (default {field.default})")


def _common(parser: argparse.ArgumentParser, verb: str) -> list[Flag]:
    """The options every training verb shares; returns the flag table, kept on the parser (``train_flags``)."""
    from cortex_sdk.training.config import TrainConfig

    flags: list[Flag] = []
    _add(parser, flags, "--data", required=True, help="dataset directory (LeRobot v3.0, e.g. from `cortex collect`)")
    _add(parser, flags, "--out", type=types.out_dir, required=True, help="checkpoint directory to write")
    config_flags(parser, flags, TrainConfig)
    _add(parser, flags, "--train", kind="list", action="append", default=[], metavar="KEY=VALUE",
         help="any TrainConfig field, e.g. --train warmup_steps=20")
    _add(parser, flags, "--objective", kind="list", action="append", default=[], metavar="KEY=VALUE",
         help="any field of this verb's objective config")
    _add(parser, flags, "--resume", kind="flag", action="store_true", help="continue the checkpoint in --out")
    _add(parser, flags, "--nproc", type=types.positive_int, default=1, help="data-parallel processes on this machine (torchrun)")
    _add(parser, flags, "--no-progress", kind="flag", action="store_true", help="no progress bar")
    _add(parser, flags, "--json", kind="flag", action="store_true", help="print the results as JSON")
    parser.set_defaults(train_verb=verb, train_flags=flags)
    return flags


def register(sub: argparse._SubParsersAction) -> None:
    enc = sub.add_parser("pretrain-encoder", help="pretrain the visual encoder (reconstruction) on every frame")
    flags = _common(enc, "pretrain-encoder")
    _add(enc, flags, "--preset", default="tiny", help="model preset: tiny, small or base")
    _add(enc, flags, "--set", kind="list", action="append", default=[], metavar="KEY=VALUE",
         help="any ModelConfig field, e.g. --set state_dim=64")
    enc.set_defaults(handler=_pretrain_encoder)

    pro = sub.add_parser("pretrain-pro", help="pretrain PRO's value/risk/termination heads on labelled episodes")
    flags = _common(pro, "pretrain-pro")
    _add(pro, flags, "--encoder", required=True, help="checkpoint from `cortex pretrain-encoder`")
    pro.set_defaults(handler=_pretrain_pro)

    fin = sub.add_parser("finetune", help="train world model and action head (knowledge insulation, PRO frozen)")
    flags = _common(fin, "finetune")
    _add(fin, flags, "--task", required=True, help="task plugin name (its eps, lambda, beta give I_t)")
    _add(fin, flags, "--embodiment", default=None, help="train on this embodiment's episodes only")
    _add(fin, flags, "--stage", default=None, choices=["1", "2", "both"],
         help="1: backbone insulated; 2: end to end; both (default): 1 then 2")
    _add(fin, flags, "--preset", default=None, help="check the encoder checkpoint has this preset")
    _add(fin, flags, "--encoder", default=None, help="checkpoint from `cortex pretrain-encoder`")
    _add(fin, flags, "--pro", default=None, help="checkpoint from `cortex pretrain-pro`")
    _add(fin, flags, "--reactive", kind="flag", action="store_true",
         help="the reactive ablation: no world model, no PRO, no rollout conditioning")
    fin.set_defaults(handler=_finetune)
    register_estimator(sub)
    register_recipe(sub)


def register_estimator(sub: argparse._SubParsersAction) -> None:
    est = sub.add_parser("pretrain-estimator",
                         help="train an object-state estimator (camera + robot state -> object poses) on a "
                              "--obs state dataset, so a state-mode policy deploys from images")
    est.add_argument("--data", required=True, action="append",
                     help="dataset recording the camera and observation.environment_state; repeat it to train on "
                          "several (e.g. demonstrations and a policy's rollouts from `cortex collect --policy`)")
    est.add_argument("--out", type=types.out_dir, required=True, help="checkpoint directory to write")
    est.add_argument("--camera", default=None, help="camera to read (default: EstimatorConfig.camera, the wrist camera)")
    est.add_argument("--size", type=types.positive_int, default=None, help="pixels it reads (default 48)")
    est.add_argument("--steps", type=types.positive_int, default=None, help="optimiser steps (default 6000)")
    est.add_argument("--batch-size", type=types.positive_int, default=None)
    est.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any EstimatorConfig field")
    est.add_argument("--train", action="append", default=[], metavar="KEY=VALUE",
                     help="any EstimatorTrainConfig field, e.g. --train val_every=250")
    est.add_argument("--no-progress", action="store_true", help="no per-validation lines")
    est.add_argument("--json", action="store_true", help="print the checkpoint record as JSON")
    est.set_defaults(handler=_pretrain_estimator)
    att = sub.add_parser("attach-estimator",
                         help="copy an object-state estimator into a --obs state policy checkpoint "
                              "(CHECKPOINT/estimator), so eval, deploy, serve and collect plan from the camera "
                              "without --estimator")
    att.add_argument("--checkpoint", required=True, help="the policy (RUN/cortex or RUN/reactive)")
    att.add_argument("--estimator", required=True, help="the estimator (`cortex pretrain-estimator --out`)")
    att.set_defaults(handler=_attach_estimator)


def _attach_estimator(args: argparse.Namespace) -> int:
    from cortex_sdk.training.estimator import attach_estimator

    path = attach_estimator(args.checkpoint, args.estimator)
    print(f"attached {args.estimator} as {path}: {args.checkpoint} now plans from the camera by default "
          "(--privileged-state for the simulation's poses)")
    return 0


def _pretrain_estimator(args: argparse.Namespace) -> int:
    import json
    import sys

    from cortex_sdk.models.estimator import EstimatorConfig
    from cortex_sdk.training.estimator import EstimatorTrainConfig, camera_warning, train_estimator

    config = EstimatorConfig().override(args.set)
    config = dataclasses.replace(config, **{k: v for k, v in (("camera", args.camera), ("image_size", args.size))
                                            if v is not None})
    train = EstimatorTrainConfig().override(args.train)
    train = dataclasses.replace(train, **{k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size))
                                          if v is not None})
    log = None if args.no_progress else (lambda entry: print(json.dumps(entry), file=sys.stderr, flush=True))
    record = train_estimator(args.data, args.out, config, train, log=log)
    warning = camera_warning(record["results"], str(args.out))
    if warning:
        print(warning, file=sys.stderr)
    if args.json:
        print_json(record)
    else:
        v = record["results"]["validation"]
        parts = [f"{'held' if k == 'held' else k + ' cm from the gripper'}: {b['object_xy_rms_cm']} cm, "
                 f"{b['rotation_mean_deg']} deg" for k, b in v["by_gripper_distance_cm"].items()]
        print(f"estimator: {args.out} (validation object xy {v['object_xy_rms_cm']} cm, rotation "
              f"{v['rotation_mean_deg']} deg at step {v['step']}; {'; '.join(parts)})")
    return 0


def register_recipe(sub: argparse._SubParsersAction) -> None:
    rec = sub.add_parser("train", help="the whole recipe: collect, pretrain encoder and PRO, finetune (+ the reactive baseline)")
    rec.add_argument("--task", required=True)
    rec.add_argument("--embodiment", required=True)
    rec.add_argument("--out", type=types.out_dir, required=True, help="run directory (data, encoder, pro, cortex, reactive)")
    rec.add_argument("--preset", default=None, help="model preset: tiny, small or base (default: RecipeConfig.preset)")
    rec.add_argument("--obs", choices=("vision", "state"), default=None,
                     help="what the heads read: state (default; robot state and object poses, which the recipe's "
                          "estimator reads from the wrist camera at deployment) or vision (image latents end to end)")
    rec.add_argument("--episodes", type=types.positive_int, default=None)
    rec.add_argument("--workers", type=types.positive_int, default=None, help="collection processes")
    rec.add_argument("--encoder-steps", type=types.positive_int, default=None)
    rec.add_argument("--pro-steps", type=types.positive_int, default=None)
    rec.add_argument("--finetune-steps", type=types.positive_int, default=None)
    rec.add_argument("--batch-size", type=types.positive_int, default=None)
    rec.add_argument("--reactive", action=argparse.BooleanOptionalAction, default=None,
                     help="also train the reactive baseline, the ablation with no world model and no PRO "
                          "(default: RecipeConfig.reactive, off)")
    rec.add_argument("--select-trials", type=types.nonneg_int, default=None, metavar="N",
                     help="choose each head's checkpoint by closed-loop success: N validation trials per snapshot "
                          "(RecipeConfig.select_snapshots of them, plus the final weights; writes RUN/<head>_best; "
                          "default: no selection)")
    rec.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any RecipeConfig field")
    rec.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                     help="any ModelConfig field (state_dim and force_dim follow the dataset by themselves)")
    rec.add_argument("--no-progress", action="store_true")
    rec.add_argument("--json", action="store_true")
    rec.set_defaults(handler=_recipe)


def _recipe(args: argparse.Namespace) -> int:
    import sys

    from cortex_sdk.training.estimator import camera_warning
    from cortex_sdk.training.recipe import RecipeConfig, run_recipe

    values = {"task": args.task, "embodiment": args.embodiment, "out": str(args.out), "preset": args.preset,
              "episodes": args.episodes, "workers": args.workers, "encoder_steps": args.encoder_steps,
              "pro_steps": args.pro_steps, "finetune_steps": args.finetune_steps, "batch_size": args.batch_size,
              "observation": args.obs, "select_trials": args.select_trials}
    config = RecipeConfig(**{k: v for k, v in values.items() if v is not None})
    if args.reactive is not None:
        config.reactive = args.reactive
    if args.no_progress:
        config.progress = False
    if args.set:
        config = config.override(args.set)
    if args.model:  # appended to the recipe's own overrides, so that a flag wins over a default
        from cortex_sdk.training.recipe import recipe_model

        config.model = (*recipe_model(config), *args.model)
    summary = run_recipe(config)
    warning = camera_warning({"camera_check": summary["results"].get("estimator_camera_check")},
                             str(args.out / "estimator"))
    if warning:
        print(warning, file=sys.stderr)
    if args.json:
        print_json(summary)
    else:
        print(f"train: {args.task} on {args.embodiment} in {args.out} ({summary['total_seconds']:.0f} s)")
        for part, seconds in summary["seconds"].items():
            print(f"  {part:9s} {seconds:8.1f} s")
        for key, value in summary["results"].items():
            print(f"  {key}: {value}")
        for head, chosen in summary.get("selection", {}).items():
            best = chosen["chosen"]
            print(f"  {head}_best: step {best['step']} ({best['weights']}), {best['successes']}/{best['trials']} "
                  f"validation seeds")
        if summary.get("attached_estimator"):
            print(f"  RUN/estimator is attached to {', '.join(summary['attached_estimator'])}: they plan from the "
                  f"camera (cortex eval --task {args.task} --embodiment {args.embodiment} --checkpoint "
                  f"{args.out / 'cortex'}); --privileged-state plans from the simulation's poses")
    return 0


def _argv(args: argparse.Namespace) -> list[str]:
    """The verb's command line without --nproc (what each torchrun process runs)."""
    out = [args.train_verb]
    for flag, dest, kind in args.train_flags:
        value = getattr(args, dest)
        if flag == "--nproc" or value is None or value is False:
            continue
        if kind == "flag":
            out.append(flag)
        elif kind == "list":
            for item in value:
                out += [flag, item]
        else:
            out += [flag, str(value)]
    return out


def _train_config(args: argparse.Namespace):
    from cortex_sdk.training.config import FLAG, TrainConfig

    flagged = [f.name for f in dataclasses.fields(TrainConfig) if FLAG in f.metadata]
    config = TrainConfig(**{k: getattr(args, k) for k in flagged if getattr(args, k) is not None})
    if args.no_progress:
        config.progress = False
    return config.override(args.train) if args.train else config


def _launch_if_needed(args: argparse.Namespace) -> int | None:
    if args.nproc > 1 and int(os.environ.get("WORLD_SIZE", "1")) == 1:
        from cortex_sdk.training.distributed import launch

        return launch(args.nproc, _argv(args))
    return None


def _report(args: argparse.Namespace, results: dict[str, Any]) -> int:
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    if args.json:
        print_json(results)
        return 0
    print(f"{args.train_verb}: checkpoint {args.out}")
    for key, value in results.items():
        if isinstance(value, dict):
            inner = ", ".join(f"{k} {_fmt(v)}" for k, v in value.items() if not isinstance(v, dict))
            print(f"  {key}: {inner}")
        else:
            print(f"  {key}: {_fmt(value)}")
    return 0


def _fmt(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _pretrain_encoder(args: argparse.Namespace) -> int:
    code = _launch_if_needed(args)
    if code is not None:
        return code
    from cortex_sdk.training import EncoderObjectiveConfig, pretrain_encoder

    objective = EncoderObjectiveConfig().override(args.objective) if args.objective else EncoderObjectiveConfig()
    results = pretrain_encoder(args.data, args.out, preset_name=args.preset, model_overrides=args.set,
                               train=_train_config(args), objective=objective, resume=args.resume)
    return _report(args, results)


def _pretrain_pro(args: argparse.Namespace) -> int:
    code = _launch_if_needed(args)
    if code is not None:
        return code
    from cortex_sdk.training import PROObjectiveConfig, pretrain_pro

    objective = PROObjectiveConfig().override(args.objective) if args.objective else PROObjectiveConfig()
    results = pretrain_pro(args.data, args.encoder, args.out, train=_train_config(args), objective=objective,
                           resume=args.resume)
    return _report(args, results)


def _finetune(args: argparse.Namespace) -> int:
    code = _launch_if_needed(args)
    if code is not None:
        return code
    from cortex_sdk.training import FinetuneConfig, finetune

    objective = FinetuneConfig()
    if args.objective:
        objective = objective.override(args.objective)
    if args.stage is not None:
        objective.stage = args.stage
    if args.reactive:
        objective.reactive = True
    objective = FinetuneConfig.from_dict(objective.to_dict())  # re-validate
    results = finetune(args.data, args.task, args.out, encoder=args.encoder, pro=args.pro, preset_name=args.preset,
                       embodiment=args.embodiment, train=_train_config(args), objective=objective, resume=args.resume)
    return _report(args, results)
