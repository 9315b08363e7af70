"""Data benchmark: recording throughput, bytes per frame on disk, loader samples/s with and without latents.

    MUJOCO_GL=egl .venv/bin/python benchmarks/data.py [--episodes 12] [--length 60]

Camera frames are real MuJoCo renders (96x96, a wrist-like camera moving
over a table with randomised boxes), so the MP4 sizes reflect real image
content. Writes ``benchmarks/results/data.json``.

The ``collect`` section times ``cortex collect`` itself (pick_place on
single_ur: real MuJoCo physics, IK, two 96x96 cameras rendered and H.264
encoded per tick) with 1 and 2 spawn workers: ``frames_per_s_per_worker``
divides the recorded frames by the workers' own time inside episodes;
``frames_per_s_total`` divides them by the whole run's wall time, worker
start-up and finalizing included. ``--collect-episodes 0`` skips it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from cortex_sdk.contract import Outcome  # noqa: E402
from cortex_sdk.data import (  # noqa: E402
    DatasetSpec, DatasetWriter, LatentCache, LoaderConfig, WindowDataset, make_loader, open_dataset,
)
from cortex_sdk.models.encoder import ImageTrunk  # noqa: E402

SCENE = """
<mujoco>
  <visual><global offwidth="96" offheight="96"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom type="plane" size="1 1 .1" rgba=".55 .5 .45 1"/>
    <geom type="box" pos="0 0 .02" size=".4 .3 .02" rgba=".8 .8 .75 1"/>
    <body name="a" pos=".1 .05 .07"><freejoint/><geom type="box" size=".03 .03 .03" rgba=".9 .2 .2 1"/></body>
    <body name="b" pos="-.1 -.05 .07"><freejoint/><geom type="cylinder" size=".025 .03" rgba=".2 .3 .9 1"/></body>
    <body name="c" pos=".0 .12 .07"><freejoint/><geom type="sphere" size=".03" rgba=".2 .8 .3 1"/></body>
    <body name="wrist" mocap="true" pos="0 -.3 .4"><camera name="wrist" xyaxes="1 0 0 0 .7 .7" fovy="60"/></body>
  </worldbody>
</mujoco>
"""


def render_episode(model, data, renderer, rng, length):
    mujoco.mj_resetData(model, data)
    for j, name in enumerate("abc"):
        adr = model.jnt_qposadr[model.body(name).jntadr[0]]
        data.qpos[adr:adr + 2] = rng.uniform(-0.15, 0.15, size=2)
    start, goal = rng.uniform([-0.1, -0.35, 0.35], [0.1, -0.25, 0.45]), rng.uniform([-0.1, -0.1, 0.2], [0.1, 0.1, 0.3])
    frames = []
    for i in range(length):
        data.mocap_pos[0] = start + (goal - start) * i / max(1, length - 1)
        for _ in range(16):  # 30 Hz of 2 ms physics steps
            mujoco.mj_step(model, data)
        renderer.update_scene(data, "wrist")
        frames.append(renderer.render().copy())
    return frames


def collect_throughput(workers: int, episodes: int, time_limit_s: float, work: Path) -> dict:
    """Frames per second of ``cortex collect`` for pick_place on single_ur with ``workers`` processes."""
    from cortex_sdk.data.collect import CollectConfig, collect

    config = CollectConfig(task="pick_place", embodiment="single_ur", episodes=episodes, workers=workers,
                           failure_rate=0.5, seed=0, time_limit_s=time_limit_s, out=str(work / f"collect-{workers}"))
    load = os.getloadavg()[0]  # the machine is shared: say how busy it was
    result = collect(config, progress=False)
    if result.errors or result.missing:
        raise RuntimeError(f"collection benchmark with {workers} workers failed: {result.errors or result.missing}")
    return {
        "workers": workers,
        "episodes": len(result.episodes),
        "frames": result.frames,
        "wall_s": round(result.wall_s, 2),
        "frames_per_s_per_worker": round(result.frames_per_s_per_worker(), 1),
        "frames_per_s_total": round(result.frames / result.wall_s, 1),
        "success_rate": result.success_rate,
        "load_average_1m_before": round(load, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--length", type=int, default=60)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--collect-episodes", type=int, default=6, help="episodes per collection run (0 skips it)")
    parser.add_argument("--collect-time-limit", type=float, default=10.0, help="seconds per collected episode")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "data.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, 96, 96)
    episodes = [render_episode(model, data, renderer, rng, args.length) for _ in range(args.episodes)]

    work = Path(tempfile.mkdtemp(prefix="cortex-bench-data-"))
    try:
        root = work / "ds"
        spec = DatasetSpec(state_names=[f"q{i}" for i in range(6)], action_names=[f"a{i}" for i in range(20)],
                           subtasks=["reach", "grasp", "place"], failure_causes=["drop", "collision"],
                           robot_type="single_ur")
        writer = DatasetWriter(root, spec)
        t0 = time.perf_counter()
        for e, frames in enumerate(episodes):
            writer.start_episode("put the red cube in the bin", "single_ur")
            for i, img in enumerate(frames):
                writer.add_frame({
                    "observation.images.wrist": img, "observation.state": rng.normal(size=6),
                    "action": rng.normal(size=20), "observation.force": rng.normal(size=6),
                    "telemetry.contact_force_max": 0.0, "telemetry.collision": 0.0, "telemetry.grasp": 0.0,
                    "telemetry.drop": 0.0, "progress": i / len(frames), "subtask_index": i * 3 // len(frames),
                    "failure": 0})
            writer.end_episode(Outcome(success=e % 3 != 0, credit=1.0 if e % 3 else 0.5))
        record_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        writer.finalize()
        finalize_s = time.perf_counter() - t0
        frames_total = args.episodes * args.length
        size = lambda pattern: sum(p.stat().st_size for p in root.glob(pattern) if p.is_file())  # noqa: E731
        video_b, data_b, meta_b = size("videos/**/*.mp4"), size("data/**/*.parquet"), size("meta/**/*")

        reader = open_dataset(root)
        cfg = LoaderConfig()

        def samples_per_s(ds, epochs=2, encoder=None):
            n, t = 0, time.perf_counter()
            for epoch in range(epochs):
                for batch in make_loader(ds, batch_size=args.batch, seed=0, epoch=epoch):
                    if encoder is not None:
                        with torch.no_grad():
                            encoder(batch["observation.images.wrist"].float() / 255.0)
                    n += len(batch["index"])
            return n / (time.perf_counter() - t)

        pixels = samples_per_s(WindowDataset(reader, cfg))
        trunk = ImageTrunk(96, 32, 256).eval()
        pixels_encoded = samples_per_s(WindowDataset(reader, cfg), encoder=trunk)
        encoder = lambda obs: trunk(obs["images"]["wrist"].float() / 255.0)  # noqa: E731
        t0 = time.perf_counter()
        cache = LatentCache.build(reader, encoder, encoder_id="bench-trunk", config=cfg)
        cache_build_s = time.perf_counter() - t0
        latents = samples_per_s(WindowDataset(reader, cfg, latents=cache))

        result = {
            "benchmark": "data",
            "command": "MUJOCO_GL=egl .venv/bin/python benchmarks/data.py",
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": 1},
            "dataset": {"episodes": args.episodes, "frames": frames_total, "fps": spec.fps,
                        "camera": "wrist 96x96 RGB, MuJoCo render", "video_codec": "libx264 crf 23 gop 2 (H.264)",
                        "state_dim": 6, "action_dim": 20},
            "record_frames_per_s": round(frames_total / record_s, 1),
            "finalize_s": round(finalize_s, 3),
            "bytes_per_frame": round((video_b + data_b + meta_b) / frames_total, 1),
            "bytes_per_frame_video": round(video_b / frames_total, 1),
            "bytes_per_frame_parquet": round(data_b / frames_total, 1),
            "loader": {"batch_size": args.batch, "action_horizon": cfg.action_horizon, "wm_horizon": cfg.wm_horizon,
                       "wm_stride": cfg.wm_stride},
            "loader_samples_per_s_pixels": round(pixels, 1),
            "loader_samples_per_s_pixels_plus_encoder": round(pixels_encoded, 1),
            "loader_samples_per_s_latent_cache": round(latents, 1),
            "latent_cache_build_s": round(cache_build_s, 3),
        }
        if args.collect_episodes > 0:
            runs = [collect_throughput(w, args.collect_episodes, args.collect_time_limit, work) for w in (1, 2)]
            result["collect"] = {
                "task": "pick_place", "embodiment": "single_ur", "failure_rate": 0.5,
                "time_limit_s": args.collect_time_limit,
                "cameras": "arm_wrist_camera + scene, 96x96, H.264", "runs": runs,
            }
            result["collected_frames_per_s_per_worker"] = runs[0]["frames_per_s_per_worker"]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
