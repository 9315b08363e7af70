"""``cortex serve``: remote inference over a websocket (loopback by default)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cortex_sdk import registry

from cortex_cli import args as types


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("serve", help="serve a checkpoint's planner over a websocket (observation in, chunk out)")
    parser.add_argument("--checkpoint", type=Path, required=True, help="finetune checkpoint directory")
    parser.add_argument("--task", help="task plugin for the planner's lambda, beta, eps, k (default: the checkpoint's)")
    parser.add_argument("--host", type=types.host, default="127.0.0.1", help="interface to listen on (default loopback only)")
    parser.add_argument("--port", type=types.port, default=8765)
    parser.add_argument("--k", type=types.positive_int, default=None)
    parser.add_argument("--wm-steps", type=types.positive_int, default=None)
    parser.add_argument("--weights", choices=("ema", "model"), default="ema",
                        help="the checkpoint's EMA weights (default) or its raw weights of the last step")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    parser.add_argument("--threads", type=types.positive_int, default=1, help="torch threads on CPU")
    parser.add_argument("--seed", type=types.seed, default=0)
    parser.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    import torch

    from cortex_sdk.runtime.policy import LocalPolicy
    from cortex_sdk.runtime.serve import PolicyServer
    from cortex_sdk.training import Checkpoint

    torch.set_num_threads(max(1, args.threads))
    task_name = args.task or Checkpoint.open(args.checkpoint).record.get("task")
    task = registry.load_task(task_name) if task_name else None
    policy = LocalPolicy.from_checkpoint(args.checkpoint, task, seed=args.seed, k=args.k, wm_steps=args.wm_steps,
                                         device=args.device, weights=args.weights)
    server = PolicyServer(policy, args.host, args.port).start()
    print(f"serving {args.checkpoint} ({args.weights} weights, k = {policy.planner.config.k}, "
          f"{policy.planner.device}) on {server.url}; "
          "Ctrl-C stops", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    finally:
        server.stop()
    return 0
