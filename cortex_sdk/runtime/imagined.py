r"""The imagined-futures view: the k candidate futures of each decision, decoded, beside the real video.

``cortex deploy --video V --imagined`` writes a second MP4, :func:`imagined_path` ``(V)``
(``run.mp4`` -> ``run.imagined.mp4``), with one frame per control tick, like ``V``. Each frame
shows, left, the scene-camera frame of that tick (the frame ``V`` holds) and, right, one panel
per candidate future of the *decision in force* (the last decision whose chunk was loaded):

* the candidate's latent at the rollout step the action head is conditioned on,
  ``z^(j)_{t + goal_step}`` (index ``goal_step - 1`` of the world model's rollout,
  ``goal_step * wm_stride`` frames after the decision's observation), decoded (below);
* its composite score ``S``, progress ``dp``, risk ``rho`` and termination ``d``, as the
  decision log records them (``candidates``); the chosen candidate ``j*`` has a green frame
  and the word *chosen*.

How a latent becomes a picture (:class:`ViewDecoder`), from the reconstruction decoder of the
encoder the checkpoint was finetuned from (``decoder.*`` in that encoder checkpoint's
``model.safetensors``; a finetune checkpoint holds none):

* ``images`` (vision checkpoints, image weight > 0): the decoder's image of the scene camera
  (or, if the model has none, its first camera), drawn at the model's image side and scaled up.
* ``scene`` (``state``-mode checkpoints, whose image decoder was never trained: image weight 0
  or no camera input): the decoder still predicts the robot state and the object poses. The
  decoded joint positions, gripper widths and object poses (position and 6D rotation,
  un-normalised with the encoder's dataset statistics) are set on a scratch ``MjData`` of the
  simulation's own scene, which is rendered from the scene camera. The picture is the
  decoder's reading of the latent, nothing else: the joints' velocities are not shown, nothing
  is simulated (objects may float or interpenetrate where the decoder says so), and the
  decoded end-effector poses are not used (the arm is drawn from the decoded joints). This
  needs the simulation backend.

A decoder that can show neither (no trained image decoder and no object head) is refused, as
is one whose encoder is not the checkpoint's (``encoder_digest``): its decoder would draw a
latent space the world model never predicted in.

Limits: decoding runs on the loop's thread once per loaded decision (k decoder passes, or k
scratch renders), outside the planner's measured latency; with ``--real-time`` pacing it can
cost tick overruns (the report counts them). A reactive checkpoint imagines nothing, and a
``--remote`` planner sends back scores but not the candidate latents, so neither has a view.
The decoded pictures show what the latent holds through a decoder trained on real frames, so
they are as blurry as the encoder's reconstructions (``reconstructions.png`` of
``cortex pretrain-encoder``), and a world-model sample off the data manifold decodes to
whatever the decoder makes of it.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cortex_sdk.data.format import ENV_STATE_KEY, STATE_KEY
from cortex_sdk.errors import CheckpointError, CheckpointMismatchError, ConfigError

PANEL = (240, 180)
"""Width, height of one candidate's picture in the imagined video."""
TEXT_H = 56
"""Pixels of text under each picture (four lines)."""
MAX_COLUMNS = 4
"""Candidates per row; more than this wrap onto further rows."""
CHOSEN = (40, 200, 60)
OTHER = (90, 90, 90)


def imagined_path(video: str | Path) -> Path:
    """Where the imagined view of the video ``video`` goes: ``run.mp4`` -> ``run.imagined.mp4``."""
    video = Path(video)
    return video.with_name(video.stem + ".imagined" + (video.suffix or ".mp4"))


# ---------------------------------------------------------------------- the decoder
def decoder_source(checkpoint: str | Path, decoder: str | Path | None = None) -> Path:
    """The encoder checkpoint to take the decoder from: ``decoder``, else the one ``checkpoint`` was
    finetuned from (``record.json`` ``parents.encoder.path``), refused where that is not there."""
    from cortex_sdk.training import Checkpoint

    if decoder is not None:
        return Path(decoder)
    record = Checkpoint.open(checkpoint).record
    parent = ((record.get("parents") or {}).get("encoder") or {}).get("path")
    if not parent:
        raise CheckpointError(f"checkpoint {checkpoint} records no parent encoder (parents.encoder.path), so there "
                              "is no decoder to draw its imagined futures; pass --decoder ENCODER_CHECKPOINT (the "
                              "`cortex pretrain-encoder` output it was finetuned from)")
    if not (Path(parent) / "record.json").is_file():
        raise CheckpointError(f"checkpoint {checkpoint} was finetuned from encoder {parent}, which is not there "
                              "(moved or deleted), and a finetune checkpoint holds no decoder; pass --decoder "
                              "ENCODER_CHECKPOINT (that encoder's `cortex pretrain-encoder` output, wherever it is now)")
    return Path(parent)


class ViewDecoder:
    """Candidate latents -> pictures, with the encoder checkpoint's reconstruction decoder (module docstring).

    Args:
        checkpoint: the finetune checkpoint being deployed (its ``encoder_digest`` must match).
        decoder: the encoder checkpoint holding ``decoder.*`` (None: the recorded parent encoder).
        sim: the backend's :class:`~cortex_sdk.sim.env.Simulation` (needed by the ``scene`` mode only).

    Raises :class:`~cortex_sdk.errors.CheckpointError` (missing decoder, nothing to show) or
    :class:`~cortex_sdk.errors.CheckpointMismatchError` (another encoder), each naming the fix.
    """

    def __init__(self, checkpoint: str | Path, decoder: str | Path | None = None, sim: Any = None) -> None:
        from cortex_sdk.training import Checkpoint
        from cortex_sdk.training.loading import load_decoder, load_input_normalization, model_state, record_model_config
        from cortex_sdk.training.stages import encoder_digest

        ft = Checkpoint.open(checkpoint)
        self.source = decoder_source(checkpoint, decoder)
        try:
            enc = Checkpoint.open(self.source, "encoder")
        except CheckpointError as exc:
            raise CheckpointError(f"the imagined view's decoder {self.source}: {exc}") from None
        if not any(k.startswith("decoder.") for k in enc.tensors("model")):
            raise CheckpointError(f"encoder checkpoint {self.source} holds no decoder.* weights; pass --decoder with "
                                  "an encoder checkpoint written by `cortex pretrain-encoder`")
        # EMA weights: the ones pretraining's ``finish`` digested.
        want, have = ft.record.get("encoder_digest"), encoder_digest(model_state(enc, "ema"))
        if not want:
            raise CheckpointMismatchError(f"checkpoint {checkpoint} records no encoder_digest, so no decoder can be "
                                          "shown to fit its latent space; finetune it again with this SDK")
        if want != have:
            raise CheckpointMismatchError(
                f"decoder checkpoint {self.source} is encoder {have}, but {checkpoint} was finetuned on encoder "
                f"{want} ({((ft.record.get('parents') or {}).get('encoder') or {}).get('path')}); its decoder would "
                "draw another latent space: pass --decoder with the encoder checkpoint it was finetuned from")
        self.decoder = load_decoder(self.source, "ema")
        self.config = record_model_config(enc)
        objective = enc.record.get("objective") or {}
        self.norm = load_input_normalization(enc, (STATE_KEY, ENV_STATE_KEY))
        from cortex_sdk.sim.scene import SCENE_CAMERA

        # The cameras the decoder learnt to draw: those of the encoder's dataset (the preset may name more).
        trained = [c for c in ((enc.record.get("dataset") or {}).get("cameras") or self.config.cameras)
                   if c in self.decoder.camera_index]
        if self.config.observation_mode == "vision" and float(objective.get("image_weight", 1.0)) > 0 and trained:
            self.mode = "images"
            self.camera = SCENE_CAMERA if SCENE_CAMERA in trained else trained[0]
            self.what = f"decoded {self.camera} camera"
        else:
            self.mode = "scene"
            self.camera = None
            self._scene_check(sim)
            self.what = "decoded state, drawn in the scene"
        self.sim = sim
        self._scratch = self._renderer = None

    def _scene_check(self, sim: Any) -> None:
        why = None
        if self.decoder.object_out is None:
            why = "it has no object head (pretrained without object poses)"
        elif STATE_KEY not in self.norm or ENV_STATE_KEY not in self.norm:
            why = "its record lacks the state or object-pose statistics to un-normalise what it predicts"
        elif sim is None:
            why = "drawing a decoded state needs the simulation's scene (--backend sim)"
        elif 9 * len(sim.object_names) != self.norm[ENV_STATE_KEY][0].shape[-1]:
            why = (f"it predicts {self.norm[ENV_STATE_KEY][0].shape[-1]} object-pose values, the scene has "
                   f"{len(sim.object_names)} objects")
        if why is not None:
            raise CheckpointError(f"decoder of {self.source} has no trained image decoder (observation mode "
                                  f"{self.config.observation_mode!r}, image weight 0) and cannot draw its decoded "
                                  f"state: {why}; deploy without --imagined, or pretrain the encoder with images "
                                  "(--obs vision)")

    @torch.no_grad()
    def pictures(self, latents: torch.Tensor) -> list[np.ndarray]:
        """``(k, d_z)`` latents -> k ``(PANEL[1], PANEL[0], 3)`` uint8 pictures."""
        z = latents.float().reshape(latents.shape[0], -1)
        if self.mode == "images":
            images = self.decoder.images(z, self.camera).clamp(0, 1)
            square = torch.nn.functional.interpolate(images, size=(PANEL[1], PANEL[1]), mode="nearest")
            out = []
            for img in square:
                panel = np.zeros((PANEL[1], PANEL[0], 3), np.uint8)
                left = (PANEL[0] - PANEL[1]) // 2
                panel[:, left:left + PANEL[1]] = (img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                out.append(panel)
            return out
        states = self._unnormalise(STATE_KEY, self.decoder.state(z))
        objects = self._unnormalise(ENV_STATE_KEY, self.decoder.objects(z))
        return [self._render_state(s, o) for s, o in zip(states, objects)]

    def _unnormalise(self, key: str, x: torch.Tensor) -> np.ndarray:
        shift, scale = self.norm[key]
        width = shift.shape[-1]
        return x[:, :width].double().numpy() * scale + shift

    def _render_state(self, state: np.ndarray, objects: np.ndarray) -> np.ndarray:
        """One decoded state drawn on a scratch copy of the scene (see the module docstring)."""
        import mujoco

        from cortex_sdk.control.rotations import matrix_to_quat, rot6d_to_matrix
        from cortex_sdk.sim.scene import SCENE_CAMERA

        sim = self.sim
        model = sim.model
        if self._scratch is None:
            self._scratch = mujoco.MjData(model)
            self._renderer = mujoco.Renderer(model, PANEL[1], PANEL[0])
        data = self._scratch
        data.qpos[:] = sim.data.qpos  # anything the decoder does not predict stays as it is now
        n_joints = len(sim.index.robot_qpos)
        data.qpos[sim.index.robot_qpos] = state[:n_joints]
        widths = state[-sim.n_arms:] if sim.n_arms else []
        for arm, joints in enumerate(sim.index.finger_joints):
            for j in joints:  # each finger opens by (hi - q); the decoded width splits evenly between them
                lo, hi = model.jnt_range[j]
                data.qpos[model.jnt_qposadr[j]] = np.clip(hi - widths[arm] / max(1, len(joints)), lo, hi)
        for i, body in enumerate(sim.index.object_bodies):
            pose = objects[9 * i:9 * i + 9]
            adr = model.jnt_qposadr[model.body_jntadr[body]]
            data.qpos[adr:adr + 3] = pose[:3]
            data.qpos[adr + 3:adr + 7] = matrix_to_quat(rot6d_to_matrix(np.asarray(pose[3:9], dtype=float)))
        mujoco.mj_forward(model, data)
        self._renderer.update_scene(data, camera=SCENE_CAMERA)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


# ---------------------------------------------------------------------- the video
def require_imagining(config: Any) -> None:
    """Raise :class:`~cortex_sdk.errors.ConfigError` unless the model of ``config`` (a
    :class:`~cortex_sdk.models.config.ModelConfig`) imagines candidate futures (is not reactive)."""
    if config.reactive:
        raise ConfigError("--imagined shows the candidate futures of each decision, and a reactive checkpoint "
                          "imagines none (no world model, no PRO); deploy a Cortex checkpoint, or drop --imagined")



def _font(size: int = 11) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


class ImaginedView:
    """Collects each decision's candidates and writes the imagined video, one frame per tick.

    Use: ``view = ImaginedView(path, decoder, policy)``, then deploy :attr:`policy` (the given
    :class:`~cortex_sdk.runtime.policy.LocalPolicy` behind a pass-through that numbers its plan
    calls, which are the decisions in order: one planner thread) with ``on_tick=view.on_tick`` and
    a video (so the loop renders :attr:`Deployment.frame`), and :meth:`close` after the run.
    """

    def __init__(self, path: str | Path, decoder: ViewDecoder, policy: Any, fps: int = 30) -> None:
        model = policy.model
        require_imagining(model.config)
        self.path = Path(path)
        self.decoder = decoder
        self.step = model.config.goal_step - 1
        self.ahead_s = model.config.goal_step * model.config.wm_stride / fps
        self.k = policy.planner.config.k
        self.columns = min(self.k, MAX_COLUMNS)
        self.rows = math.ceil(self.k / self.columns)
        self.fps = fps
        self._latents: list[torch.Tensor | None] = []
        self._lock = threading.Lock()
        self._seen = 0
        self._panel: np.ndarray | None = None
        self._caption = "no decision loaded yet"
        self._video = None
        self.frames = 0
        policy.on_decision = self._keep
        self.policy = _Numbered(policy, self)

    def _begin(self) -> None:
        """Planner thread, before each plan call: a slot for this decision (stays None if it fails early)."""
        with self._lock:
            self._latents.append(None)

    def _keep(self, decision: Any) -> None:
        """Planner thread: each candidate's latent at the head's rollout step, into this decision's slot."""
        cands = decision.candidates
        with self._lock:
            self._latents[-1] = None if cands is None else cands[0, :, self.step].detach().float().cpu().clone()

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the imagined video's frames (even, as H.264 wants)."""
        from cortex_sdk.runtime.loop import VIDEO_SIZE

        width = VIDEO_SIZE[0] + self.columns * PANEL[0]
        height = max(VIDEO_SIZE[1] + 2 * 14 + 8, self.rows * (PANEL[1] + TEXT_H))
        return width + width % 2, height + height % 2

    def on_tick(self, deployment: Any) -> None:
        """After each tick: follow the decision log to the decision in force, write one frame."""
        records = deployment.log.records
        for record in records[self._seen:]:
            if record.get("type") == "decision" and record.get("outcome") == "loaded":
                self._load(record)
        self._seen = len(records)
        if deployment.frame is None:
            raise ConfigError("the imagined view needs the loop's video frames; deploy with --video")
        if self._video is None:
            from cortex_sdk.data.video import VideoEncoder

            width, height = self.size
            self._video = VideoEncoder(self.path, fps=self.fps, height=height, width=width)
        holding = deployment.chunk_end is None
        self._video.add(self._compose(deployment.frame, deployment.tick, holding))
        self.frames += 1

    def _load(self, record: dict[str, Any]) -> None:
        index = int(record["index"])
        with self._lock:
            latents = self._latents[index] if index < len(self._latents) else None
        if latents is None or not record.get("candidates"):
            self._panel, self._caption = None, f"decision {index}: no candidates"
            return
        pictures = self.decoder.pictures(latents)
        self._panel = self._draw_panels(pictures, record["candidates"], record.get("chosen"))
        self._caption = f"decision {index} (obs tick {record['obs_tick']})"

    def _draw_panels(self, pictures: list[np.ndarray], candidates: list[dict[str, float]],
                     chosen: int | None) -> np.ndarray:
        from PIL import Image, ImageDraw

        width, height = self.columns * PANEL[0], self.rows * (PANEL[1] + TEXT_H)
        canvas = Image.new("RGB", (width, height), (0, 0, 0))
        draw, font = ImageDraw.Draw(canvas), _font()
        for j, (picture, c) in enumerate(zip(pictures, candidates)):
            x, y = (j % self.columns) * PANEL[0], (j // self.columns) * (PANEL[1] + TEXT_H)
            canvas.paste(Image.fromarray(picture), (x, y))
            colour = CHOSEN if j == chosen else OTHER
            draw.rectangle([x, y, x + PANEL[0] - 1, y + PANEL[1] - 1], outline=colour, width=3 if j == chosen else 1)
            lines = [f"#{j}{'  chosen' if j == chosen else ''}  S {c['score']:+.3f}",
                     f"progress {c['progress']:+.3f}", f"risk {c['risk']:.3f}", f"termination {c['termination']:.3f}"]
            for n, line in enumerate(lines):
                draw.text((x + 4, y + PANEL[1] + 2 + 13 * n), line, fill=CHOSEN if j == chosen and n == 0
                          else (230, 230, 230), font=font)
        return np.asarray(canvas)

    def _compose(self, frame: np.ndarray, tick: int, holding: bool) -> np.ndarray:
        from PIL import Image, ImageDraw

        from cortex_sdk.runtime.loop import VIDEO_SIZE

        width, height = self.size
        canvas = Image.new("RGB", (width, height), (0, 0, 0))
        canvas.paste(Image.fromarray(frame), (0, 0))
        if self._panel is not None:
            canvas.paste(Image.fromarray(self._panel), (VIDEO_SIZE[0], 0))
        draw, font = ImageDraw.Draw(canvas), _font()
        note = f"tick {tick}  {self._caption}" + ("  (holding)" if holding else "")
        draw.text((4, VIDEO_SIZE[1] + 4), note, fill=(230, 230, 230), font=font)
        draw.text((4, VIDEO_SIZE[1] + 18), f"left: real | right: {self.decoder.what}, {self.ahead_s:.2f} s ahead",
                  fill=(230, 230, 230), font=font)
        return np.asarray(canvas)

    def close(self) -> None:
        if self._video is not None:
            self._video.close()
        self.decoder.close()


class _Numbered:
    """The policy with each :meth:`plan` call given its slot in the view first (decision ``n`` = call ``n``)."""

    def __init__(self, inner: Any, view: ImaginedView) -> None:
        self._inner, self._view = inner, view

    def plan(self, packet: dict[str, Any]) -> Any:
        self._view._begin()
        return self._inner.plan(packet)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)
