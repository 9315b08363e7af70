"""Training benchmark: samples/s per preset and stage, and the speed-up of 2 data-parallel processes over 1.

    MUJOCO_GL=egl .venv/bin/python benchmarks/training.py [--presets tiny small base] [--steps 20]

Data: ``cortex collect`` of pick_place on single_ur (real MuJoCo, 96x96 wrist
and scene cameras, half the episodes with an injected failure). Each
measurement is a real training run (AdamW, EMA, validation off, one
checkpoint at the end) of the preset; samples/s is the median over the
logging windows after the first (warm-up and latent-cache building
excluded). Stages: ``encoder`` (reconstruction pretraining), ``pro`` (PRO
heads on cached latents), ``finetune_stage1`` (insulated: cached latents, no
image pass), ``finetune_stage2`` (end to end through the image encoder) and
``reactive_stage2``. The speed-up compares ``cortex finetune --nproc 2``
against ``--nproc 1`` (both as subprocesses, same global batch) on this
machine. Writes ``benchmarks/results/training.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from cortex_sdk.training import FinetuneConfig, TrainConfig, finetune, pretrain_encoder, pretrain_pro  # noqa: E402
from cortex_sdk.training.metrics import MetricsLog  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "training.json"


def rate(out: Path) -> float:
    rows = [r["samples_per_s"] for r in MetricsLog(out).read() if r["split"] == "train"]
    rows = rows[1:] if len(rows) > 1 else rows
    return round(statistics.median(rows), 2)


def loop_config(steps: int, batch: int, seed: int = 0) -> TrainConfig:
    return TrainConfig(steps=steps, batch_size=batch, warmup_steps=2, save_every=steps, val_batches=0,
                       log_every=max(1, steps // 4), progress=False, val_fraction=0.2, seed=seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["tiny", "small", "base"])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--ddp-preset", default="small")
    parser.add_argument("--ddp-steps", type=int, default=20)
    parser.add_argument("--work", default=None, help="scratch directory (default: a temporary one)")
    args = parser.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="cortex-train-bench-"))
    data = work / "data"
    from cortex_sdk.data.collect import CollectConfig, collect

    if not (data / "meta" / "info.json").is_file():
        collect(CollectConfig(task="pick_place", embodiment="single_ur", episodes=args.episodes, out=str(data),
                              failure_rate=0.5, camera_size=96, time_limit_s=10.0, seed=64), progress=False)
    report: dict = {
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "torch": torch.__version__,
                    "device": "cuda" if torch.cuda.is_available() else "cpu"},
        "data": {"task": "pick_place", "embodiment": "single_ur", "episodes": args.episodes, "camera_size": 96},
        "steps": args.steps, "batch_size": args.batch_size, "presets": {},
    }
    for name in args.presets:
        runs = work / name
        steps, batch = args.steps, args.batch_size
        if name == "base":
            steps, batch = max(4, args.steps // 4), max(4, args.batch_size // 2)
        entry: dict = {"steps": steps, "batch_size": batch}
        start = time.perf_counter()
        pretrain_encoder(data, runs / "encoder", preset_name=name, train=loop_config(steps, batch))
        entry["encoder"] = rate(runs / "encoder")
        pretrain_pro(data, runs / "encoder", runs / "pro", train=loop_config(steps, batch))
        entry["pro"] = rate(runs / "pro")
        for label, stage, reactive in (("finetune_stage1", "1", False), ("finetune_stage2", "2", False),
                                       ("reactive_stage2", "2", True)):
            out = runs / label
            finetune(data, "pick_place", out, encoder=runs / "encoder", pro=None if reactive else runs / "pro",
                     train=loop_config(steps, batch), objective=FinetuneConfig(stage=stage, reactive=reactive))
            entry[label] = rate(out)
        entry["wall_s"] = round(time.perf_counter() - start, 1)
        report["presets"][name] = {"samples_per_s": {k: v for k, v in entry.items() if k not in ("steps", "batch_size", "wall_s")},
                                   "steps": steps, "batch_size": batch, "wall_s": entry["wall_s"]}
        print(name, report["presets"][name], flush=True)

    # Data-parallel speed-up: the same finetune (stage 2, end to end) with 1 and 2 processes.
    preset_dir = work / args.ddp_preset
    ddp: dict = {"preset": args.ddp_preset, "stage": "2", "steps": args.ddp_steps, "batch_size": args.batch_size}
    for nproc in (1, 2):
        out = work / f"ddp{nproc}"
        cmd = [sys.executable, "-m", "cortex_cli.main", "finetune", "--task", "pick_place", "--data", str(data),
               "--encoder", str(preset_dir / "encoder"), "--pro", str(preset_dir / "pro"), "--out", str(out),
               "--stage", "2", "--steps", str(args.ddp_steps), "--batch-size", str(args.batch_size),
               "--train", "val_batches=0", "--train", f"log_every={max(1, args.ddp_steps // 4)}",
               "--train", "warmup_steps=2", "--no-progress", "--nproc", str(nproc)]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        ddp[f"samples_per_s_{nproc}proc"] = rate(out)
        ddp[f"wall_s_{nproc}proc"] = round(time.perf_counter() - t0, 1)
    ddp["speedup_2_over_1"] = round(ddp["samples_per_s_2proc"] / ddp["samples_per_s_1proc"], 3)
    report["ddp"] = ddp
    print("ddp", ddp, flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
