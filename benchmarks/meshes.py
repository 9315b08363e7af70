"""Render cost of the robots' meshes as loaded and as decimated (robots/mjcf.py, MAX_MESH_FACES).

    python benchmarks/meshes.py [--out benchmarks/results/meshes.json]

Per embodiment: triangles before and after decimation and milliseconds per 96x96 frame of the
robot alone (free camera framing the model), both models rendered interleaved in one process
(best of several rounds) so the ratio holds on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from cortex_sdk import registry  # noqa: E402
from cortex_sdk.robots.mjcf import MAX_MESH_FACES, spec_from_urdf  # noqa: E402


def frame_ms(model: mujoco.MjModel, renderer: mujoco.Renderer, frames: int = 10) -> float:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, camera)
    renderer.update_scene(data, camera)
    renderer.render()
    start = time.perf_counter()
    for _ in range(frames):
        renderer.update_scene(data, camera)
        renderer.render()
    return (time.perf_counter() - start) / frames * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--embodiments", nargs="+", default=["single_ur", "dual_ur", "humanoid"])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "meshes.json")
    args = parser.parse_args()
    out = {"max_mesh_faces": MAX_MESH_FACES, "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                                                         "load_avg": list(os.getloadavg())}, "embodiments": {}}
    for name in args.embodiments:
        text = registry.load_embodiment(name).urdf_text
        models = {"as_loaded": spec_from_urdf(text, None).compile(), "decimated": spec_from_urdf(text).compile()}
        renderers = {k: mujoco.Renderer(m, 96, 96) for k, m in models.items()}
        best = {k: float("inf") for k in models}
        for _ in range(args.rounds):  # interleaved: both models see the same machine load
            for k in models:
                best[k] = min(best[k], frame_ms(models[k], renderers[k]))
        row = {f"{k}_triangles": int(m.mesh_facenum.sum()) for k, m in models.items()}
        row.update({f"{k}_ms_per_frame": round(best[k], 2) for k in models})
        row["speedup"] = round(best["as_loaded"] / best["decimated"], 2)
        out["embodiments"][name] = row
        print(name, row, flush=True)
        for r in renderers.values():
            r.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
