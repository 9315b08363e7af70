"""`cortex deploy --video V --imagined`: the decoded candidate futures beside the real video.

A real chain, small: two scripted pick-and-place episodes (32 px cameras), then for the vision and
the state observation modes a tiny encoder, PRO and finetune (a few steps each), and a reactive head.
What is checked: the imagined MP4 has one frame per frame of V, at the size the layout says, with the
chosen candidate (from the decision log) framed in green; a state checkpoint's view draws the decoded
state on the scene, which is the scene itself when the "decoded" state is the real one; and every
refusal is typed and names its fix.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from cli_helpers import run_cli  # noqa: E402

from cortex_sdk.errors import CheckpointError, CheckpointMismatchError, ConfigError  # noqa: E402
from cortex_sdk.runtime.imagined import PANEL, TEXT_H, ViewDecoder, imagined_path, require_imagining  # noqa: E402
from cortex_sdk.runtime.loop import VIDEO_SIZE  # noqa: E402

torch.set_num_threads(1)


def _fast(steps: int) -> "TrainConfig":  # noqa: F821
    from cortex_sdk.training import TrainConfig

    return TrainConfig(steps=steps, batch_size=16, lr=1e-3, warmup_steps=2, save_every=steps, val_every=steps,
                       val_batches=0, log_every=5, progress=False, val_fraction=0.0, seed=2)


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> dict[str, Path]:
    from cortex_sdk.data.collect import CollectConfig, collect
    from cortex_sdk.training import FinetuneConfig, finetune, pretrain_encoder, pretrain_pro
    from cortex_sdk.training.stages import fitting_overrides

    root = tmp_path_factory.mktemp("imagined")
    data = root / "data"
    result = collect(CollectConfig(task="pick_place", embodiment="single_ur", episodes=2, out=str(data),
                                   failure_rate=0.5, camera_size=32, time_limit_s=2.5, seed=64, workers=1),
                     progress=False)
    assert not result.errors, result.errors
    out = {"data": data}
    for mode in ("vision", "state"):
        overrides = fitting_overrides(data, "tiny", "state") if mode == "state" else []
        enc, pro, ft = root / f"enc_{mode}", root / f"pro_{mode}", root / f"ft_{mode}"
        pretrain_encoder(data, enc, model_overrides=overrides, train=_fast(10))
        pretrain_pro(data, enc, pro, train=_fast(5))
        finetune(data, "pick_place", ft, encoder=enc, pro=pro, train=_fast(5), objective=FinetuneConfig(stage="1"))
        out[f"enc_{mode}"], out[f"ft_{mode}"] = enc, ft
    out["reactive"] = root / "reactive"
    finetune(data, "pick_place", out["reactive"], encoder=out["enc_vision"], train=_fast(3),
             objective=FinetuneConfig(stage="1", reactive=True))
    return out


def _frames(path: Path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def _deploy(checkpoint: Path, video: Path, *extra: str):
    return run_cli("deploy", "--embodiment", "single_ur", "--checkpoint", str(checkpoint), "--seconds", "1",
                   "--video", str(video), "--log", str(video.with_suffix(".jsonl")), "--json", *extra)


@pytest.mark.parametrize("mode", ["vision", "state"])
def test_the_imagined_video_matches_the_real_one_frame_for_frame(chain, tmp_path, mode):
    video = tmp_path / "run.mp4"
    answer = _deploy(chain[f"ft_{mode}"], video, "--imagined")
    assert answer.code == 0, answer.err
    report = json.loads(answer.out)
    assert imagined_path(video) == tmp_path / "run.imagined.mp4" == Path(report["imagined_video"])
    real, imagined = _frames(video), _frames(imagined_path(video))
    assert len(real) == len(imagined) == report["imagined_frames"] == 30
    k = report["k"]
    assert imagined[0].shape == (max(VIDEO_SIZE[1] + 36, PANEL[1] + TEXT_H), VIDEO_SIZE[0] + k * PANEL[0], 3)
    # The left of each imagined frame is that tick's real frame (up to the codec's loss).
    assert np.abs(imagined[-1][:VIDEO_SIZE[1], :VIDEO_SIZE[0]].astype(int) - real[-1].astype(int)).mean() < 6
    assert ("decoded scene camera" if mode == "vision" else "decoded state, drawn in the scene") in answer.err
    # The chosen candidate of the decision in force has the green frame, the others not.
    records = [json.loads(line) for line in video.with_suffix(".jsonl").read_text().splitlines()]
    loaded = [r for r in records if r["type"] == "decision" and r["outcome"] == "loaded"]
    assert loaded and all(len(r["candidates"]) == k for r in loaded)
    last = loaded[-1]
    frame = imagined[-1]
    for j in range(k):
        r, g, b = frame[1, VIDEO_SIZE[0] + j * PANEL[0] + 60].astype(int)
        assert (g > r + 60 and g > b + 60) == (j == last["chosen"]), (j, last["chosen"], (r, g, b))


def test_a_state_checkpoint_draws_its_decoded_state_in_the_scene(chain):
    from cortex_sdk import registry
    from cortex_sdk.data.format import ENV_STATE_KEY, STATE_KEY
    from cortex_sdk.runtime import SimBackend
    from cortex_sdk.sim.scene import SCENE_CAMERA

    backend = SimBackend(registry.load_embodiment("single_ur"), registry.load_task("pick_place"), camera_size=32)
    try:
        backend.reset(3)
        for _ in range(5):
            backend.step()
        view = ViewDecoder(chain["ft_state"], sim=backend.sim)
        assert view.mode == "scene" and view.source == chain["enc_state"]
        obs = backend.observe(render=False)
        # Fed the real state, the drawing is the scene as the simulation renders it.
        drawn = view._render_state(obs.state_vector().astype(float), obs.environment_vector().astype(float))
        truth = backend.render(SCENE_CAMERA, *PANEL)
        assert drawn.shape == truth.shape == (PANEL[1], PANEL[0], 3)
        assert np.abs(drawn.astype(int) - truth.astype(int)).mean() < 2.0
        # Decoded latents: k pictures, and the scratch copy never touches the live simulation.
        qpos = backend.sim.data.qpos.copy()
        pictures = view.pictures(torch.randn(3, view.config.latent_dim))
        assert len(pictures) == 3 and all(p.shape == (PANEL[1], PANEL[0], 3) for p in pictures)
        assert np.array_equal(backend.sim.data.qpos, qpos)
        assert set(view.norm) == {STATE_KEY, ENV_STATE_KEY}
        view.close()
        # A state decoder without the scene to draw in, or without an object head, shows nothing: refused.
        with pytest.raises(CheckpointError, match="needs the simulation's scene"):
            ViewDecoder(chain["ft_state"], sim=None)
        view = ViewDecoder(chain["ft_state"], sim=backend.sim)
        view.decoder.object_out = None
        with pytest.raises(CheckpointError, match="no object head.*--obs vision"):
            view._scene_check(backend.sim)
    finally:
        backend.close()


def test_refusals_are_typed_and_name_the_fix(chain, tmp_path):
    video = str(tmp_path / "x.mp4")
    base = ("deploy", "--embodiment", "single_ur", "--seconds", "0.2")
    run_cli(*base, "--checkpoint", str(chain["ft_vision"]), "--imagined").assert_clean("--video")
    run_cli(*base, "--remote", "ws://127.0.0.1:1", "--video", video, "--imagined").assert_clean("--remote", "--checkpoint")
    run_cli(*base, "--video", video, "--imagined").assert_clean("--checkpoint")
    run_cli(*base, "--checkpoint", str(chain["ft_vision"]), "--decoder", str(chain["enc_vision"])).assert_clean(
        "--imagined")
    run_cli(*base, "--checkpoint", str(chain["reactive"]), "--video", video, "--imagined").assert_clean(
        "reactive", "drop --imagined")
    from cortex_sdk.runtime import LocalPolicy

    with pytest.raises(ConfigError, match="reactive"):
        require_imagining(LocalPolicy.from_checkpoint(chain["reactive"]).model.config)
    # Another encoder's decoder draws another latent space.
    with pytest.raises(CheckpointMismatchError, match="pass --decoder with the encoder checkpoint"):
        ViewDecoder(chain["ft_vision"], chain["enc_state"])
    run_cli(*base, "--checkpoint", str(chain["ft_vision"]), "--video", video, "--imagined",
            "--decoder", str(chain["enc_state"])).assert_clean("finetuned on encoder", "--decoder")
    # Not an encoder checkpoint.
    with pytest.raises(CheckpointError, match="'encoder'"):
        ViewDecoder(chain["ft_vision"], chain["ft_state"])
    # The recorded parent encoder moved: refused, naming --decoder; passing it by hand works.
    moved = chain["enc_vision"].with_name("enc_vision_moved")
    shutil.move(chain["enc_vision"], moved)
    try:
        with pytest.raises(CheckpointError, match="not there.*--decoder ENCODER_CHECKPOINT"):
            ViewDecoder(chain["ft_vision"])
        run_cli(*base, "--checkpoint", str(chain["ft_vision"]), "--video", video, "--imagined").assert_clean(
            "--decoder")
        assert ViewDecoder(chain["ft_vision"], moved).mode == "images"
    finally:
        shutil.move(moved, chain["enc_vision"])
