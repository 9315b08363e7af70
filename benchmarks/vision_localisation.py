"""How fast can a conv trunk learn where the item is, per minute of this machine?

    python benchmarks/vision_localisation.py --data DATASET [--cameras arm_wrist_camera] [--size 48]
        [--minutes 6] [--out benchmarks/results/vision_localisation.json]

The encoder-based vision policies failed because their features did not locate the item
(docs/results/pick_place.md). This probe isolates that question from the rest of the pipeline: the SDK's :class:`KeypointTrunk`
(one per camera, features concatenated, robot state appended) trained only to regress the item's
position (``observation.environment_state``, the simulation's privileged pose) with random-shift
augmentation, for a fixed wall-clock budget; the held-out error is measured on the dataset's last
15 % of episodes (disjoint from the training episodes). Reported: item-xy RMS error (cm) against
training time and samples, samples per second, the error of predicting the mean position, and the
final error split into frames where the gripper holds the item and the rest by how far the gripper is
from the item (what a grasp needs is the nearest free bin).

``--frame gripper`` regresses the item in the gripper's frame, ``R_ee^T (p_item - p_ee)``, and maps
the prediction back with the recorded gripper pose before scoring it in the world frame: a wrist
camera sees that offset directly, where the world position also asks the net to compose it with the
arm's pose.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from cortex_sdk.control.rotations import rot6d_to_matrix
from cortex_sdk.data.reader import open_dataset
from cortex_sdk.models.encoder import KeypointTrunk
from cortex_sdk.models.estimator import resize_frames, to_gripper_position, to_world_position
from cortex_sdk.training.estimator import end_effector_columns, gripper_distance_bins


def load(data: Path, cameras: list[str], size: int) -> dict[str, torch.Tensor]:
    reader = open_dataset(data)
    out = {}
    for cam in cameras:
        frames = np.concatenate([reader.episode_frames(f"observation.images.{cam}", e) for e in range(reader.num_episodes)])
        out[cam] = resize_frames(torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous(), size)
    out["item"] = torch.from_numpy(reader.column("observation.environment_state")[:, :3]).float()
    out["state"] = torch.from_numpy(reader.column("observation.state")).float()
    position, rotation = end_effector_columns(list(reader.info["features"]["observation.state"]["names"]))
    out["ee_position"] = out["state"][:, list(position)]
    out["ee_rotation"] = rot6d_to_matrix(out["state"][:, list(rotation)])
    out["episode"] = torch.from_numpy(reader.column("episode_index").reshape(-1))
    out["held"] = torch.from_numpy(reader.column("telemetry.grasp").reshape(-1) > 0.5)
    return out


class Localiser(nn.Module):
    def __init__(self, cameras: list[str], size: int, channels: int, state_dim: int) -> None:
        super().__init__()
        self.trunks = nn.ModuleList([KeypointTrunk(size, channels, 128) for _ in cameras])
        self.head = nn.Sequential(nn.Linear(128 * len(cameras) + state_dim, 256), nn.Mish(), nn.Linear(256, 3))

    def forward(self, images: list[torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        features = [trunk(x.float() / 255.0) for trunk, x in zip(self.trunks, images)]
        return self.head(torch.cat([*features, state], -1))


def shift(images: torch.Tensor, pixels: int, rng: np.random.Generator) -> torch.Tensor:
    """Random translation by up to ``pixels`` (replicate padding), one offset per batch."""
    if pixels == 0:
        return images
    h, w = images.shape[-2:]
    padded = nn.functional.pad(images.float(), (pixels,) * 4, mode="replicate")
    i, j = rng.integers(0, 2 * pixels + 1, 2)
    return padded[..., i:i + h, j:j + w].to(torch.uint8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--cameras", default="arm_wrist_camera", help="comma-separated camera names")
    parser.add_argument("--size", type=int, default=48)
    parser.add_argument("--channels", type=int, default=16)
    parser.add_argument("--minutes", type=float, default=6.0)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--shift", type=int, default=2)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--frame", choices=("world", "gripper"), default="world",
                        help="regress the item's world position, or its offset in the gripper's frame")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "vision_localisation.json")
    args = parser.parse_args()
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cameras = args.cameras.split(",")
    d = load(args.data, cameras, args.size)
    item, state, episode = d["item"], d["state"], d["episode"].numpy()
    ee_position, ee_rotation = d["ee_position"], d["ee_rotation"]
    if args.frame == "gripper":
        regressed = to_gripper_position(item[:, None], ee_position, ee_rotation)[:, 0]
    else:
        regressed = item
    mean, std = regressed.mean(0), regressed.std(0)
    target = (regressed - mean) / std

    def to_world(pred: torch.Tensor, rows: np.ndarray) -> torch.Tensor:
        pred = pred * std + mean
        if args.frame == "gripper":
            return to_world_position(pred[:, None], ee_position[rows], ee_rotation[rows])[:, 0]
        return pred
    state = (state - state.mean(0)) / (state.std(0) + 1e-3)
    cut = int(np.ceil(0.85 * (episode.max() + 1)))
    train, val = np.where(episode < cut)[0], np.where(episode >= cut)[0]
    val = val[:: max(1, len(val) // 3000)]
    net = Localiser(cameras, args.size, args.channels, state.shape[1])
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)

    def held_out_errors() -> torch.Tensor:
        """Item-xy error (cm) on every held-out frame, in the world frame."""
        net.eval()
        with torch.no_grad():
            pred = torch.cat([net([d[c][val[k:k + 512]] for c in cameras], state[val[k:k + 512]])
                              for k in range(0, len(val), 512)])
        net.train()
        return (to_world(pred, val) - item[val])[:, :2].norm(dim=1) * 100

    def held_out() -> float:
        return float(held_out_errors().pow(2).mean().sqrt())

    gripper_distance_cm = (item[val] - ee_position[val])[:, :2].norm(dim=1) * 100
    held = d["held"][val]

    curve, step, start = [], 0, time.perf_counter()
    while time.perf_counter() - start < 60 * args.minutes:
        batch = rng.choice(train, args.batch)
        images = [shift(d[c][batch], args.shift, rng) for c in cameras]
        loss = nn.functional.smooth_l1_loss(net(images, state[batch]), target[batch], beta=0.05)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 250 == 0:
            seconds = time.perf_counter() - start
            curve.append({"step": step, "seconds": round(seconds, 1), "samples": step * args.batch,
                          "item_xy_rms_cm": round(held_out(), 3)})
            print(json.dumps(curve[-1]), flush=True)
    seconds = time.perf_counter() - start
    errors = held_out_errors()
    by_distance = {name if name == "held" else f"free {name}":  # the bins of the estimator's validation report
                   {"frames": int(rows.sum()), "item_xy_rms_cm": round(float(errors[rows].pow(2).mean().sqrt()), 3)}
                   for name, rows in gripper_distance_bins(gripper_distance_cm, held).items()}
    baseline = float(((item[val, :2] - item[train, :2].mean(0)) * 100).pow(2).sum(1).mean().sqrt())
    out = {"data": str(args.data), "config": {k: str(v) for k, v in vars(args).items()},
           "train_episodes": int(cut), "val_episodes": int(episode.max() + 1 - cut),
           "final_item_xy_rms_cm": round(float(errors.pow(2).mean().sqrt()), 3),
           "final_by_gripper_item_distance_cm": by_distance, "mean_predictor_rms_cm": round(baseline, 3),
           "samples_per_s": round(step * args.batch / seconds, 1), "epochs": round(step * args.batch / len(train), 2),
           "curve": curve, "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                                       "torch": torch.__version__, "load_avg": list(os.getloadavg())}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k != "curve"}))


if __name__ == "__main__":
    main()
