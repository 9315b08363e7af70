"""Observations and the observation encoder ``z_t = f_enc(o_t)``.

``o_t = (I_t^rgb, r_t, f_t, l_t)`` (+ privileged object state in the
``state`` observation mode). Each camera image goes through one shared conv
trunk (spatial-softmax keypoints by default, :class:`KeypointTrunk`; cameras
are stacked into the batch, so any subset of the configured
cameras costs one conv pass), gets its camera's learned embedding and a
normed layer, and the cameras are averaged, so one model serves a one-camera
arm and a three-camera bimanual cell. Robot state, zero-padded to
``state_dim``, is read by a per-embodiment linear adapter; force/torque is
zero-padded to ``force_dim`` with a presence flag (force is optional, as in
the paper). Everything is concatenated with the instruction embedding and
mapped by a normed MLP to ``z_t``, which is layer-normalised without affine
parameters::

    z_t = LN( MLP([mean_c(cam_c); A_e r_t; W_f [f_t; 1_f]; W_l l_t; W_o o^obj]) )

Why the final LayerNorm: it pins every latent to zero mean and unit
variance over its dimensions, the scale of the flow-matching noise
``N(0, I)``, and removes the trivial way to shrink the latent space. No
batch statistics are used anywhere (a candidate in a batch equals itself
alone).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from cortex_sdk.errors import ModelError
from cortex_sdk.models.config import RELATIVE_SCALE_M, ModelConfig
from cortex_sdk.models.layers import NormedLinear, PerEmbodimentLinear, mlp
from cortex_sdk.models.text import Instruction


@dataclasses.dataclass
class ObservationBatch:
    """A batch of observations ``o_t`` (B samples).

    ``images``: camera name -> ``(B, 3, H, W)`` uint8 in [0, 255] or float in [0, 1];
    any non-empty subset of ``ModelConfig.cameras`` (empty only in the ``state``
    observation mode). ``state``: ``(B, Ds)`` robot state, ``Ds <= state_dim``
    (zero-padded). ``embodiment``: one name for the batch or one per sample.
    ``instruction``: strings (one per sample) or token ids ``(B, L)``.
    ``force``: ``(B, Df)``, ``Df <= force_dim``, or None when the robot has none.
    ``object_state``: ``(B, Do)`` privileged object state for the ``state``
    observation mode (``Do <= object_state_dim``).
    """

    images: dict[str, Tensor]
    state: Tensor
    embodiment: str | Sequence[str]
    instruction: Instruction
    force: Tensor | None = None
    object_state: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])

    def embodiment_names(self) -> list[str]:
        """One embodiment name per sample."""
        if isinstance(self.embodiment, str):
            return [self.embodiment] * self.batch_size
        names = list(self.embodiment)
        if len(names) != self.batch_size:
            raise ModelError(f"observation batch has {self.batch_size} samples but {len(names)} embodiment names")
        return names

    def to(self, device: torch.device | str) -> "ObservationBatch":
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        instr = self.instruction.to(device) if isinstance(self.instruction, Tensor) else self.instruction
        return ObservationBatch({k: v.to(device) for k, v in self.images.items()}, self.state.to(device),
                                self.embodiment, instr, move(self.force), move(self.object_state))

    def select(self, index: int | slice) -> "ObservationBatch":
        """The sub-batch ``index`` (an int keeps a batch of one)."""
        idx = slice(index, index + 1) if isinstance(index, int) else index
        take = lambda t: None if t is None else t[idx]  # noqa: E731
        emb = self.embodiment if isinstance(self.embodiment, str) else list(self.embodiment)[idx]
        instr = self.instruction[idx] if isinstance(self.instruction, Tensor) else list(self.instruction)[idx]
        return ObservationBatch({k: v[idx] for k, v in self.images.items()}, self.state[idx], emb, instr,
                                take(self.force), take(self.object_state))


class ImageTrunk(nn.Module):
    """Shared conv trunk: ``(N, 3, S, S)`` float in [0, 1] -> ``(N, dim)``.

    Four stride-2 4x4 convolutions (channels c, 2c, 2c, 2c, Mish), flatten,
    a linear map and LayerNorm. 96 px -> 6 x 6 x 2c before the linear map.
    """

    def __init__(self, image_size: int, channels: int, dim: int) -> None:
        super().__init__()
        self.image_size, self.channels, self.dim = image_size, channels, dim
        c = channels
        self.convs = nn.Sequential(
            nn.Conv2d(3, c, 4, 2, 1), nn.Mish(),
            nn.Conv2d(c, 2 * c, 4, 2, 1), nn.Mish(),
            nn.Conv2d(2 * c, 2 * c, 4, 2, 1), nn.Mish(),
            nn.Conv2d(2 * c, 2 * c, 4, 2, 1), nn.Mish(),
        )
        side = image_size
        for _ in range(4):
            side = side // 2
        self.out = nn.Sequential(nn.Flatten(), nn.Linear(2 * c * side * side, dim), nn.LayerNorm(dim))

    def forward(self, images: Tensor) -> Tensor:
        return self.out(self.convs(images - 0.5))


class KeypointTrunk(nn.Module):
    """Conv trunk ending in spatial-softmax keypoints: ``(N, 3, S, S)`` in [0, 1] -> ``(N, dim)``.

    Stride-2 4x4 convolutions (c, 2c, ...) until the map is at most 16 px wide (96 px -> 12), a
    3x3 convolution, a 1x1 convolution to ``K`` maps, and per map the expected image coordinates
    under its softmax (Levine et al. 2016; robomimic's default)::

        (x_k, y_k) = sum_ij softmax_ij(F_k / T) (u_j, v_i),   u, v in [-1, 1]

    then a linear map of the ``2K`` coordinates and LayerNorm. Why: where the item is is a
    coordinate, and a keypoint carries it at the scale of the image; a flattened conv map carries it
    as a pattern the next layer has to learn to decode (measured with object-pose supervision, 60
    demonstrations: the flattened trunk's held-out pose loss stayed over 20x its training loss).
    Neither trunk located the item to a centimetre on held-out episodes at the budgets tried
    (docs/results/pick_place.md).
    """

    def __init__(self, image_size: int, channels: int, dim: int, keypoints: int = 32) -> None:
        super().__init__()
        self.image_size, self.channels, self.dim, self.keypoints = image_size, channels, dim, keypoints
        layers: list[nn.Module] = [nn.Conv2d(3, channels, 4, 2, 1), nn.Mish()]
        side, c = image_size // 2, channels
        while side > 16:
            layers += [nn.Conv2d(c, 2 * channels, 4, 2, 1), nn.Mish()]
            side, c = side // 2, 2 * channels
        layers += [nn.Conv2d(c, 2 * channels, 3, 1, 1), nn.Mish(), nn.Conv2d(2 * channels, keypoints, 1)]
        self.convs = nn.Sequential(*layers)
        self.side = side
        grid = torch.linspace(-1.0, 1.0, side)
        self.register_buffer("grid_u", grid.repeat(side), persistent=False)  # column coordinate per cell
        self.register_buffer("grid_v", grid.repeat_interleave(side), persistent=False)  # row coordinate
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.out = nn.Sequential(nn.Linear(2 * keypoints, dim), nn.LayerNorm(dim))

    def keypoint_coordinates(self, images: Tensor) -> Tensor:
        """``(N, K, 2)`` expected (u, v) of each keypoint map, in [-1, 1]."""
        maps = self.convs(images - 0.5).flatten(2)  # (N, K, side * side)
        attention = torch.softmax(maps / self.log_temperature.exp(), -1)
        return torch.stack([attention @ self.grid_u, attention @ self.grid_v], -1)

    def forward(self, images: Tensor) -> Tensor:
        return self.out(self.keypoint_coordinates(images).flatten(1))


def vision_trunk(config: ModelConfig) -> nn.Module:
    """The image trunk ``config.vision_features`` names."""
    if config.vision_features == "keypoints":
        return KeypointTrunk(config.image_size, config.conv_channels, config.hidden_dim, config.keypoints)
    return ImageTrunk(config.image_size, config.conv_channels, config.hidden_dim)


def _pad(x: Tensor, width: int, what: str, fix: str) -> Tensor:
    if x.dim() != 2:
        raise ModelError(f"{what} must be a 2-D tensor (B, D), got shape {tuple(x.shape)}")
    if x.shape[1] > width:
        raise ModelError(f"{what} has width {x.shape[1]} but the model takes at most {width}; {fix}")
    if not torch.is_floating_point(x):
        x = x.float()
    return nn.functional.pad(x, (0, width - x.shape[1]))


class ObservationEncoder(nn.Module):
    """``f_enc``: :class:`ObservationBatch` (+ instruction embedding ``l_t``) -> latent ``z_t`` ``(B, latent_dim)``."""

    def __init__(self, config: ModelConfig, vision: nn.Module | None = None) -> None:
        super().__init__()
        self.config = config
        h = config.hidden_dim
        self.camera_index = {name: i for i, name in enumerate(config.cameras)}
        self.embodiment_index = {name: i for i, name in enumerate(config.embodiment_names)}
        self.vision = vision if vision is not None else vision_trunk(config)
        vdim = int(getattr(self.vision, "dim", h))
        self.vision_proj = nn.Identity() if vdim == h else nn.Linear(vdim, h)
        self.camera_embedding = nn.Embedding(len(config.cameras), h)
        self.camera_layer = NormedLinear(h, h)
        self.state_adapter = PerEmbodimentLinear(len(self.embodiment_index), config.state_dim, h)
        self.force_proj = nn.Linear(config.force_dim + 1, h)
        self.text_proj = nn.Linear(config.text_dim, h)
        self.object_proj = nn.Linear(config.object_state_dim, h) if config.object_state_dim else None
        # 1 on the robot-state entries the model reads, per embodiment (ModelConfig.joint_velocity)
        state_mask = torch.ones(len(self.embodiment_index), config.state_dim)
        if not config.joint_velocity:
            for name, entries in config.velocity_entries.items():
                if name in self.embodiment_index:
                    state_mask[self.embodiment_index[name], list(entries)] = 0.0
        self.register_buffer("state_mask", state_mask, persistent=False)
        self._relative_buffers(config)
        parts = 4 + (1 if self.object_proj is not None else 0)
        self.fuse = mlp(parts * h, h, config.latent_dim, layers=1)
        self.out_norm = nn.LayerNorm(config.latent_dim, elementwise_affine=False)

    def _relative_buffers(self, config: ModelConfig) -> None:
        """Gather indices and normalisation of the hands' and objects' positions (ModelConfig.relative_object)."""
        self.relative_embodiments: set[str] = set()
        if not config.relative_object:
            return
        entries = config.relative_entries
        if not entries.get("objects", {}).get("index"):
            raise ModelError("model.relative_object is set but model.relative_entries records no object positions; "
                             "pretrain the encoder on a dataset with observation.environment_state (it fills them)")
        arms = max(config.embodiments.values())
        n = len(self.embodiment_index)
        index, shift, scale = torch.zeros(n, arms, 3, dtype=torch.long), torch.zeros(n, arms, 3), torch.ones(n, arms, 3)
        present = torch.zeros(n, arms)
        for name, i in self.embodiment_index.items():
            if name not in entries:
                continue
            hands = entries[name]
            k = len(hands["index"])
            index[i, :k] = torch.tensor(hands["index"], dtype=torch.long)
            shift[i, :k], scale[i, :k] = torch.tensor(hands["shift"]), torch.tensor(hands["scale"])
            present[i, :k] = 1.0
            self.relative_embodiments.add(name)
        objects = entries["objects"]
        for key, value in (("hand_index", index), ("hand_shift", shift), ("hand_scale", scale), ("hand_present", present),
                           ("object_index", torch.tensor(objects["index"], dtype=torch.long)),
                           ("object_shift", torch.tensor(objects["shift"])),
                           ("object_scale", torch.tensor(objects["scale"]))):
            self.register_buffer(key, value, persistent=False)

    def relative_positions(self, obs: ObservationBatch, state: Tensor, objects: Tensor, ids: Tensor) -> Tensor:
        r"""``(B, 3 * arms * objects)`` hand-to-object features :math:`\Delta / \sqrt{\Delta^2 + s^2}`
        (:attr:`~cortex_sdk.models.ModelConfig.relative_object`) from the normalised, zero-padded robot
        ``state`` (:meth:`robot_state`'s) and object state ``objects``; zeros for arms an embodiment lacks."""
        unknown = sorted(set(obs.embodiment_names()) - self.relative_embodiments)
        if unknown:
            raise ModelError(f"this model reads hand-to-object positions (model.relative_object) but knows where the "
                             f"hands are only for {sorted(self.relative_embodiments)}, not {unknown}; pretrain the "
                             "encoder on data of that embodiment")
        batch = state.shape[0]
        idx = self.hand_index[ids]  # (B, arms, 3)
        hands = torch.gather(state, 1, idx.reshape(batch, -1)).reshape(idx.shape) * self.hand_scale[ids] \
            + self.hand_shift[ids]
        things = objects[:, self.object_index] * self.object_scale + self.object_shift  # (B, objects, 3)
        delta = things[:, None, :, :] - hands[:, :, None, :]  # (B, arms, objects, 3), metres
        u = delta / torch.sqrt(delta ** 2 + RELATIVE_SCALE_M ** 2)
        return (u * self.hand_present[ids][:, :, None, None]).reshape(batch, -1)

    def embodiment_ids(self, names: Sequence[str], device: torch.device) -> Tensor:
        """Adapter index per sample; unknown names fail with the known ones listed."""
        try:
            ids = [self.embodiment_index[n] for n in names]
        except KeyError as exc:
            raise ModelError(
                f"embodiment {exc.args[0]!r} is not in this model (it has {sorted(self.embodiment_index)}); "
                "add it to ModelConfig.embodiments and train its adapters"
            ) from None
        return torch.tensor(ids, dtype=torch.long, device=device)

    def robot_state(self, obs: ObservationBatch, ids: Tensor | None = None) -> Tensor:
        """``r_t`` zero-padded to ``state_dim``; without :attr:`~ModelConfig.joint_velocity` its joint
        velocities are zeroed (the normalised state's mean) for every sample's embodiment (``ids``: the
        samples' :meth:`embodiment_ids`, computed here when not given)."""
        cfg = self.config
        device = self.camera_embedding.weight.device
        state = _pad(obs.state.to(device), cfg.state_dim, "robot state", "raise model.state_dim")
        if cfg.joint_velocity:
            return state
        names = obs.embodiment_names()
        unknown = sorted(set(names) - set(cfg.velocity_entries))
        if unknown:
            raise ModelError(f"this model does not read joint velocities (model.joint_velocity = False) but knows "
                             f"where they are only for {sorted(cfg.velocity_entries)}, not {unknown}; pretrain the "
                             "encoder on data of that embodiment (or pass --set velocity_entries=...)")
        return state * self.state_mask[self.embodiment_ids(names, device) if ids is None else ids]

    def _images(self, obs: ObservationBatch, batch: int, device: torch.device) -> Tensor:
        cfg = self.config
        if not obs.images or cfg.observation_mode == "state":
            if self.object_proj is None:
                raise ModelError("observation has no images; pass at least one camera of "
                                 f"{list(cfg.cameras)} (or configure object_state_dim for the state mode)")
            return torch.zeros(batch, cfg.hidden_dim, device=device)
        frames, cams = [], []
        for name, img in obs.images.items():
            if name not in self.camera_index:
                raise ModelError(f"camera {name!r} is not in this model's cameras {list(cfg.cameras)}; "
                                 "rename it or add it to ModelConfig.cameras")
            if img.shape != (batch, 3, cfg.image_size, cfg.image_size):
                raise ModelError(f"camera {name!r} image has shape {tuple(img.shape)}; expected "
                                 f"({batch}, 3, {cfg.image_size}, {cfg.image_size}) (resize or set model.image_size)")
            img = img.to(device)
            frames.append(img.float() / 255.0 if img.dtype == torch.uint8 else img.float())
            cams.append(self.camera_index[name])
        n_cam = len(frames)
        feats = self.vision_proj(self.vision(torch.cat(frames, 0))).reshape(n_cam, batch, -1)
        cam_ids = torch.tensor(cams, dtype=torch.long, device=device)
        feats = self.camera_layer(feats + self.camera_embedding(cam_ids)[:, None, :])
        return feats.mean(0)

    def direct_observation(self, obs: ObservationBatch) -> Tensor:
        """``[r_t; o^obj]`` zero-padded to ``state_dim (+ object_state_dim)``: what the action head reads beside z_t."""
        cfg = self.config
        device = self.camera_embedding.weight.device
        ids = self.embodiment_ids(obs.embodiment_names(), device) if cfg.relative_object else None
        state = self.robot_state(obs, ids)
        parts = [state]
        if cfg.object_state_dim:
            if obs.object_state is None:
                raise ModelError("this model reads privileged object state (object_state_dim > 0); "
                                 "pass ObservationBatch.object_state (observation.environment_state)")
            objects = _pad(obs.object_state.to(device), cfg.object_state_dim, "object state",
                           "raise model.object_state_dim")
            parts.append(objects)
            if cfg.relative_object:
                parts.append(self.relative_positions(obs, state, objects, ids))
        return torch.cat(parts, -1)

    def forward(self, obs: ObservationBatch, instruction_embedding: Tensor) -> Tensor:
        cfg = self.config
        device = self.camera_embedding.weight.device
        batch = obs.batch_size
        if instruction_embedding.shape != (batch, cfg.text_dim):
            raise ModelError(f"instruction embedding has shape {tuple(instruction_embedding.shape)}; "
                             f"expected ({batch}, {cfg.text_dim}) from CortexModel.embed_instruction")
        ids = self.embodiment_ids(obs.embodiment_names(), device)
        state = self.robot_state(obs, ids)
        if obs.force is None:
            force = torch.zeros(batch, cfg.force_dim + 1, device=device)
        else:
            if obs.force.shape[0] != batch:
                raise ModelError(f"force has batch {obs.force.shape[0]} but state has batch {batch}")
            force = _pad(obs.force.to(device), cfg.force_dim, "force/torque", "raise model.force_dim")
            force = torch.cat([force, torch.ones(batch, 1, device=device)], 1)
        parts = [self._images(obs, batch, device), self.state_adapter(state, ids), self.force_proj(force),
                 self.text_proj(instruction_embedding)]
        if self.object_proj is not None:
            if obs.object_state is None:
                raise ModelError("this model reads privileged object state (object_state_dim > 0); "
                                 "pass ObservationBatch.object_state or set object_state_dim = 0")
            parts.append(self.object_proj(_pad(obs.object_state.to(device), cfg.object_state_dim,
                                               "object state", "raise model.object_state_dim")))
        elif obs.object_state is not None:
            raise ModelError("observation carries object_state but this model has object_state_dim = 0; "
                             "drop it or configure object_state_dim for the state observation mode")
        return self.out_norm(self.fuse(torch.cat(parts, -1)))
