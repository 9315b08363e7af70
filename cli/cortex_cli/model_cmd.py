"""``cortex model info --preset P [--json]``: sizes of the model's components."""

from __future__ import annotations

import argparse

from cortex_sdk.models.config import PRESETS, preset

from cortex_cli.output import print_json, print_table


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("model", help="inspect model presets")
    verbs = parser.add_subparsers(dest="model_verb", metavar="ACTION", required=True)
    info = verbs.add_parser("info", help="parameter counts per component of a preset")
    info.add_argument("--preset", default="small", choices=sorted(PRESETS), help="model preset (default: small)")
    info.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                      help="override a model config field, e.g. --set latent_dim=128 (repeatable)")
    info.add_argument("--reactive", action="store_true", help="the reactive ablation (no world model, no PRO)")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.set_defaults(handler=_info)


def _info(args: argparse.Namespace) -> int:
    from cortex_sdk.models.model import CortexModel  # torch import only when the verb runs

    config = preset(args.preset, reactive=args.reactive).override(args.set)
    counts = CortexModel(config).parameter_counts()
    settings = {
        "cameras": list(config.cameras), "image_size": config.image_size, "latent_dim": config.latent_dim,
        "context_dim": config.context_dim, "wm_horizon": config.wm_horizon, "wm_stride": config.wm_stride,
        "action_horizon": config.action_horizon, "embodiments": config.embodiments, "reactive": config.reactive,
    }
    if args.json:
        print_json({"preset": args.preset, "parameters": counts, "settings": settings})
        return 0
    print(f"preset {args.preset}" + (" (reactive)" if config.reactive else ""))
    print_table(("component", "parameters"), [(name, f"{n:,}") for name, n in counts.items()])
    print()
    print_table(("setting", "value"), [(k, v) for k, v in settings.items()])
    return 0
