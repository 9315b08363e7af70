"""Serve a LeRobot ACT or Diffusion Policy checkpoint over the SDK's remote-inference protocol.

Run in ``.venv-peers`` (``make peers``), then evaluate it exactly as Cortex is evaluated::

    .venv-peers/bin/python peers/serve_lerobot.py --policy OUT/checkpoints/last/pretrained_model --port 8765 &
    cortex eval --task pick_place --embodiment single_ur --remote ws://127.0.0.1:8765 --trials 50 --out runs/eval/act

The checkpoint is what LeRobot's own ``lerobot-train`` wrote when trained on a
``cortex collect`` dataset (LeRobot v3.0, read as it is). Each packet becomes
LeRobot's observation as its dataset loader would have produced it:
``observation.state`` and ``observation.environment_state`` as float32
vectors, each camera the policy was trained on as
``observation.images.<camera>`` ``(3, H, W)`` float in [0, 1], and ``task``
the instruction; LeRobot's own pre-processor (normalisation, batching) and
post-processor (un-normalisation) run around the policy, as in LeRobot's
async inference server. The policy predicts the dataset's ``action``:
ABSOLUTE canonical targets, which :class:`cortex_sdk.runtime.adapter.PeerPolicy`
turns into the relative chunk anchored at the packet's end-effector poses.

The chunk served is the policy's first ``n_action_steps`` actions (its own
execution horizon; ``--n-action-steps`` overrides it). ACT predicts from the
current observation. Diffusion Policy conditions on its last
``n_obs_steps`` observations: the server sees one observation per decision,
not one per tick, so each decision fills that history with the current
observation, as LeRobot does at an episode's first step.

The health reply states the policy, its checkpoint, and the reset seeds of
the episodes it was trained on (``train_seeds``, read from the training
dataset's per-episode ``cortex/seed`` for the episodes of LeRobot's
``train_config.json``), so ``cortex eval --remote`` keeps its seeds disjoint.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"


def training_dataset(policy_dir: Path, dataset: str | None) -> tuple[Path, list[int] | None]:
    """The dataset root the policy was trained on and its episode subset (None: all), from LeRobot's
    ``train_config.json`` beside the weights (``dataset`` overrides the root)."""
    config_path = policy_dir / "train_config.json"
    config = json.loads(config_path.read_text())["dataset"] if config_path.is_file() else {}
    root = dataset or config.get("root")
    if not root:
        raise SystemExit(f"{policy_dir} has no train_config.json naming its dataset root; pass --dataset DIR")
    return Path(root), config.get("episodes")


def train_seeds(root: Path, episodes: list[int] | None) -> dict[str, Any]:
    """``{"start", "stop", "source"}`` over the reset seeds of the training episodes (stop exclusive)."""
    from cortex_sdk.data.reader import DatasetReader

    chosen = [e for e in DatasetReader(root).episodes if episodes is None or e["episode_index"] in set(episodes)]
    seeds = [e.get("cortex/seed") for e in chosen]
    if not seeds or any(s is None for s in seeds):
        raise SystemExit(f"{root} does not record every training episode's cortex/seed; the evaluation seeds "
                         "could not be kept disjoint from them")
    return {"start": int(min(seeds)), "stop": int(max(seeds)) + 1, "source": f"{root} (cortex/seed)"}


class LeRobotPredictor:
    """Packet -> ABSOLUTE action chunk ``(n_action_steps, action_dim)`` of a LeRobot policy (module docstring)."""

    def __init__(self, policy_dir: Path, device: str = "cpu", n_action_steps: int | None = None) -> None:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        config = PreTrainedConfig.from_pretrained(policy_dir)
        self.policy = get_policy_class(config.type).from_pretrained(policy_dir)
        self.policy.to(device).eval()
        override = {"device": device}
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            self.policy.config, pretrained_path=str(policy_dir),
            preprocessor_overrides={"device_processor": override},
            postprocessor_overrides={"device_processor": override})
        self.config = self.policy.config
        self.type = config.type
        self.n_action_steps = int(n_action_steps or self.config.n_action_steps)
        self.inputs = dict(self.config.input_features)

    def observation(self, packet: dict[str, Any]) -> dict[str, Any]:
        """The packet as LeRobot's dataset loader yields a frame (unbatched, unnormalised)."""
        obs: dict[str, Any] = {"task": packet["instruction"]}
        for key in self.inputs:
            if key == STATE_KEY:
                obs[key] = torch.as_tensor(np.asarray(packet["state"], dtype=np.float32))
            elif key == ENV_STATE_KEY:
                if packet.get("environment_state") is None:
                    raise ValueError("this policy reads observation.environment_state (state mode), but the packet "
                                     "has none; evaluate it in the simulation")
                obs[key] = torch.as_tensor(np.asarray(packet["environment_state"], dtype=np.float32))
            elif key.startswith(IMAGE_PREFIX):
                camera = key[len(IMAGE_PREFIX):]
                if camera not in packet["images"]:
                    raise ValueError(f"this policy reads camera {camera!r}, the packet has {sorted(packet['images'])}")
                image = torch.from_numpy(np.ascontiguousarray(packet["images"][camera]))
                obs[key] = image.permute(2, 0, 1).float() / 255.0
        return obs

    @torch.inference_mode()
    def __call__(self, packet: dict[str, Any]) -> np.ndarray:
        # The pre-processor's batch carries an empty "action" slot (None): dropped, as LeRobot's select_action does.
        batch = {k: v for k, v in self.preprocessor(self.observation(packet)).items() if k != "action"}
        if self.type == "diffusion":
            from lerobot.policies.utils import populate_queues
            from lerobot.utils.constants import OBS_IMAGES

            self.policy.reset()  # the history is this observation alone (module docstring)
            if self.config.image_features:
                batch[OBS_IMAGES] = torch.stack([batch[k] for k in self.config.image_features], dim=-4)
            self.policy._queues = populate_queues(self.policy._queues, batch)
            actions = self.policy.predict_action_chunk(batch)
        else:
            actions = self.policy.predict_action_chunk(batch)
        actions = actions[:, : self.n_action_steps]
        # LeRobot's post-processor un-normalises one (B, action_dim) action at a time (as its async server does).
        rows = [self.postprocessor(actions[:, i]) for i in range(actions.shape[1])]
        return torch.stack(rows, dim=1)[0].double().cpu().numpy()


def build(policy_dir: Path, dataset: str | None = None, device: str = "cpu", n_action_steps: int | None = None):
    """The :class:`~cortex_sdk.runtime.adapter.PeerPolicy` serving ``policy_dir`` (a ``pretrained_model`` folder)."""
    from cortex_sdk.data.reader import DatasetReader
    from cortex_sdk.runtime.adapter import PeerPolicy

    predictor = LeRobotPredictor(policy_dir, device, n_action_steps)
    root, episodes = training_dataset(policy_dir, dataset)
    reader = DatasetReader(root)
    names = reader.info["features"][STATE_KEY]["names"]
    embodiments = sorted({e.get("embodiment") for e in reader.episodes if e.get("embodiment")})
    description = {"policy": f"lerobot_{predictor.type}", "checkpoint": str(policy_dir), "device": device,
                   "inputs": sorted(predictor.inputs), "n_action_steps": predictor.n_action_steps,
                   "chunk_size": int(getattr(predictor.config, "chunk_size", getattr(predictor.config, "horizon", 0))),
                   "train_seeds": train_seeds(root, episodes), "embodiments": embodiments, "k": None}
    return PeerPolicy(predictor, description, state_names=names)


def main(argv: list[str] | None = None) -> int:
    from cortex_sdk.runtime.serve import TOKEN_ENV, PolicyServer, check_token

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", type=Path, required=True,
                        help="LeRobot pretrained_model folder (OUT/checkpoints/last/pretrained_model)")
    parser.add_argument("--dataset", default=None, help="training dataset root (default: train_config.json's)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8765, help="0 picks a free port")
    parser.add_argument("--token", default=None, help=f"shared token (default: ${TOKEN_ENV})")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--n-action-steps", type=int, default=None,
                        help="actions served per decision (default: the policy's n_action_steps)")
    args = parser.parse_args(argv)
    import os

    torch.set_num_threads(args.threads)
    token = check_token(args.token if args.token is not None else (os.environ.get(TOKEN_ENV) or None))
    probe = PolicyServer(None, args.host, args.port, token=token)  # bad --host/--port/token: refused before loading
    start = time.perf_counter()
    probe.policy = build(args.policy, args.dataset, args.device, args.n_action_steps)
    server = probe.start()
    health = probe.policy.health()
    print(f"serving {health['policy']} {args.policy} ({health['n_action_steps']} actions per decision, loaded in "
          f"{time.perf_counter() - start:.1f} s) on {server.url}; Ctrl-C stops", file=sys.stderr, flush=True)
    server.serve_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
