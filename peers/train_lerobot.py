"""Train LeRobot's ACT or Diffusion Policy on a ``cortex collect`` dataset with LeRobot's own ``lerobot-train``.

Run in ``.venv-peers`` (``make peers``)::

    .venv-peers/bin/python peers/train_lerobot.py --dataset runs/pp/data --policy act --mode state \\
        --out runs/peers/act_state -- --steps=20000 --batch_size=8

This writes a LeRobot train config (``OUT.train_config.json``) and runs
``lerobot-train --config_path=...`` with it, followed by any arguments after
``--`` (LeRobot's own flags: ``--steps``, ``--batch_size``, ``--save_freq``,
``--policy.chunk_size``, ...). The dataset is read as ``cortex collect``
wrote it (LeRobot v3.0), never converted. What the config fixes, and why:

``mode``
    The observations, as in Cortex's recipe. ``state``: ``observation.state``
    and ``observation.environment_state`` (the objects' poses), no camera.
    ``vision``: ``observation.state`` and every camera, no privileged object
    state. LeRobot would otherwise give the policy every ``observation.*``
    feature of the dataset.
``policy.pretrained_backbone_weights = null``
    Vision mode's ResNet starts from random weights: LeRobot's default
    (ImageNet weights) is downloaded at run time, which this machine cannot.
``device = cpu``, ``push_to_hub = false``, ``wandb.enable = false``
    A local run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

MODES = ("state", "vision")
POLICIES = ("act", "diffusion")


def train_config(dataset: Path, policy: str, mode: str, out: Path, device: str) -> dict:
    """The LeRobot ``TrainPipelineConfig`` (as JSON) of one run (module docstring)."""
    features = json.loads((dataset / "meta" / "info.json").read_text())["features"]
    inputs = {"observation.state": {"type": "STATE", "shape": features["observation.state"]["shape"]}}
    if mode == "state":
        if "observation.environment_state" not in features:
            raise SystemExit(f"{dataset} has no observation.environment_state; collect it in state mode "
                             "(cortex collect --observation-mode state) or train --mode vision")
        inputs["observation.environment_state"] = {"type": "ENV",
                                                   "shape": features["observation.environment_state"]["shape"]}
    else:
        for key, ft in features.items():
            if ft.get("dtype") in ("video", "image"):
                h, w, c = ft["shape"]
                inputs[key] = {"type": "VISUAL", "shape": [c, h, w]}
        if len(inputs) == 1:
            raise SystemExit(f"{dataset} records no camera; train --mode state")
    policy_config: dict = {"type": policy, "device": device, "push_to_hub": False, "input_features": inputs,
                           "output_features": {"action": {"type": "ACTION", "shape": features["action"]["shape"]}}}
    if mode == "vision":
        policy_config["pretrained_backbone_weights"] = None
    return {"dataset": {"repo_id": f"local/{dataset.name}", "root": str(dataset.resolve())},
            "policy": policy_config, "output_dir": str(out), "job_name": f"{policy}_{mode}",
            "wandb": {"enable": False}}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="a cortex collect dataset (LeRobot v3.0)")
    parser.add_argument("--policy", choices=POLICIES, required=True)
    parser.add_argument("--mode", choices=MODES, required=True)
    parser.add_argument("--out", type=Path, required=True, help="LeRobot's output_dir (must not exist)")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(own)
    config = train_config(args.dataset, args.policy, args.mode, args.out, args.device)
    path = args.out.with_name(args.out.name + ".train_config.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config, indent=2) + "\n")
    command = [sys.executable, "-m", "lerobot.scripts.lerobot_train", f"--config_path={path}", *extra]
    print("running: " + " ".join(command), file=sys.stderr, flush=True)
    return subprocess.call(command)


if __name__ == "__main__":
    sys.exit(main())
