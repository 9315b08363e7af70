"""``cortex serve``: remote inference over a websocket (loopback by default).

Any other ``--host`` needs a shared token (``--token`` or the
``CORTEX_SERVE_TOKEN`` environment variable, which keeps it out of ``ps``),
or an explicit ``--insecure``; see docs/deploy.md.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from cortex_sdk import registry

from cortex_cli import args as types


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("serve", help="serve a checkpoint's planner over a websocket (observation in, chunk out)")
    parser.add_argument("--checkpoint", type=Path, required=True, help="finetune checkpoint directory")
    parser.add_argument("--task", help="task plugin for the planner's lambda, beta, eps, k (default: the checkpoint's)")
    parser.add_argument("--host", type=types.host, default="127.0.0.1",
                        help="interface to listen on (default loopback only; any other needs --token or --insecure)")
    parser.add_argument("--port", type=types.port, default=8765, help="TCP port, 1..65535 (0 picks a free one)")
    parser.add_argument("--token", default=None,
                        help="shared secret clients must send (default: $CORTEX_SERVE_TOKEN); at least 16 characters")
    parser.add_argument("--insecure", action="store_true",
                        help="allow a non-loopback --host without a token (anyone reaching the port can plan)")
    parser.add_argument("--k", type=types.positive_int, default=None)
    parser.add_argument("--wm-steps", type=types.positive_int, default=None)
    parser.add_argument("--weights", choices=("ema", "model"), default="ema",
                        help="the checkpoint's EMA weights (default) or its raw weights of the last step")
    types.add_estimator_flag(parser)
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    parser.add_argument("--threads", type=types.positive_int, default=1, help="torch threads on CPU")
    parser.add_argument("--seed", type=types.seed, default=0)
    parser.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    import torch

    from cortex_sdk.runtime.policy import LocalPolicy
    from cortex_sdk.runtime.serve import TOKEN_ENV, PolicyServer, check_token
    from cortex_sdk.training import Checkpoint

    token = check_token(args.token if args.token is not None else (os.environ.get(TOKEN_ENV) or None))
    # Refuse a bad --host, --port or a missing token before the model loads (seconds), not after.
    probe = PolicyServer(None, args.host, args.port, token=token, insecure=args.insecure)
    torch.set_num_threads(args.threads)
    task_name = args.task or Checkpoint.open(args.checkpoint).record.get("task")
    task = registry.load_task(task_name) if task_name else None
    policy = LocalPolicy.from_checkpoint(args.checkpoint, task, seed=args.seed, k=args.k, wm_steps=args.wm_steps,
                                         device=args.device, weights=args.weights, estimator=args.estimator,
                                         privileged_state=args.privileged_state)
    # The seeds of its training episodes, so that `cortex eval --remote` can keep its seeds disjoint from them.
    from cortex_sdk.evaluation.protocol import training_seeds

    policy.description["train_seeds"] = training_seeds(args.checkpoint)
    probe.policy = policy
    server = probe.start()
    access = ("loopback only" if server.loopback else
              "token required" if token else "NO TOKEN: anyone who reaches this port can plan (--insecure)")
    estimator = policy.description["estimator"]
    print(f"serving {args.checkpoint} ({args.weights} weights, k = {policy.planner.config.k}, {policy.planner.device}"
          + (f", object poses from the camera by {estimator}" if estimator else "")
          + f") on {server.url}; {access}; Ctrl-C stops", file=sys.stderr, flush=True)
    note = types.privileged_note(policy)
    if note:
        print(note, file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    finally:
        server.stop()
    return 0
