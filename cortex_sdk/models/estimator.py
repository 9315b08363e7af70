r"""Object-state estimation from a camera: the vision mode's bridge to a state-mode policy.

A state-mode checkpoint reads the task objects' poses (``observation.environment_state``: per object
its position and 6D rotation, 9 values). The simulation knows them; a robot does not. An
:class:`ObjectStateEstimator` predicts them from one camera (the wrist camera by default) and the
robot state, so a state-mode policy deploys from images: the packet's privileged poses are replaced
by the estimate before the policy sees them (:class:`~cortex_sdk.runtime.policy.LocalPolicy`).

Why the gripper frame. A wrist camera sees where an object is *relative to the gripper*; its world
position also needs the arm's pose composed in, which a conv net learns slowly (held-out item xy on
200 pick_place demonstrations, wrist camera at 48 px, 10 minutes each: 1.48 cm regressing world
positions, 1.34 cm regressing gripper-frame offsets, and 2.4 against 1.6 cm with the gripper 5 to 15
cm from the item; ``benchmarks/vision_localisation.py --frame``).
So the net regresses, for each object, the pose in the frame of the first arm's end effector and the
known end-effector pose maps it back exactly:

.. math::

    p^g = R_{ee}^\top (p - p_{ee}),\quad R^g = R_{ee}^\top R
    \qquad\Longrightarrow\qquad
    \hat p = p_{ee} + R_{ee}\,\hat p^g,\quad \hat R = R_{ee}\,\mathrm{GS}(\hat r^g)

with :math:`\mathrm{GS}` the 6D-to-matrix map (:func:`~cortex_sdk.control.rotations.rot6d_to_matrix`).
Targets and state are normalised with statistics of the training data, stored in the module's buffers
so a checkpoint carries them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from cortex_sdk.config import Config, require
from cortex_sdk.control.rotations import matrix_to_rot6d, rot6d_to_matrix, wrap_angle
from cortex_sdk.errors import ModelError
from cortex_sdk.models.encoder import KeypointTrunk

POSE_WIDTH = 9
"""Values per object in ``observation.environment_state``: position (3) and 6D rotation (6)."""


@dataclasses.dataclass
class EstimatorConfig(Config):
    """Shape of an :class:`ObjectStateEstimator` (saved in its checkpoint)."""

    camera: str = ""
    """The camera it reads; empty: the dataset's first camera named ``*wrist*`` (a wrist camera sees the
    gripper-frame offsets it regresses), else its first camera (set when training starts)."""
    image_size: int = 48
    """Pixels it reads; frames of another size are area-resampled (48 px trains at about 1600 samples/s
    on these 2 CPU cores, 96 px at about a quarter of that)."""
    channels: int = 16
    keypoints: int = 32
    feature_dim: int = 128
    hidden_dim: int = 256
    state_dim: int = 0
    """Width of ``observation.state`` (set from the dataset)."""
    objects: int = 1
    """Task objects in ``observation.environment_state`` (``9 * objects`` values; set from the dataset)."""
    ee_position: tuple[int, int, int] = (0, 1, 2)
    """Columns of ``observation.state`` holding the first arm's end-effector position (set from the dataset)."""
    ee_rotation: tuple[int, int, int, int, int, int] = (3, 4, 5, 6, 7, 8)
    """Columns of its 6D rotation (set from the dataset)."""
    half_turn_symmetric: bool = True
    """The objects look the same after a half turn about their own z axis (the SDK's boxes and cylinders;
    :func:`~cortex_sdk.sim.expert.object_yaw` folds yaw the same way). The camera cannot tell the two
    apart, so the rotation loss takes the nearer of them (:func:`symmetric_pose_loss`), and the estimate is
    folded to a world yaw in [-pi/2, pi/2), where the scenes draw their objects' yaw. Without it, an item
    at a yaw near +-90 degrees gets the average of the two, a rotation near neither."""

    def __post_init__(self) -> None:
        require(self.image_size >= 16, f"estimator.image_size = {self.image_size} must be >= 16")
        for name in ("channels", "keypoints", "feature_dim", "hidden_dim", "objects"):
            require(getattr(self, name) >= 1, f"estimator.{name} = {getattr(self, name)} must be >= 1")
        require(len(self.ee_position) == 3 and len(self.ee_rotation) == 6,
                "estimator.ee_position needs 3 columns and estimator.ee_rotation 6")


def half_turned(poses: Tensor, where: Tensor | None = None) -> Tensor:
    """Poses ``(N, 9 n)`` with each rotation half turned about its own z axis (positions unchanged), for the
    objects where ``where`` ``(N, n)`` is true (default all). ``R R_z(pi)`` negates R's first two columns,
    so the 6D vector is negated, in whichever frame it is expressed."""
    out = poses.reshape(poses.shape[0], -1, POSE_WIDTH)
    turn = torch.ones(out.shape[:2], dtype=torch.bool, device=poses.device) if where is None else where
    rotation = torch.where(turn[..., None], -out[..., 3:], out[..., 3:])
    return torch.cat([out[..., :3], rotation], -1).flatten(1)


def symmetric_pose_loss(pred: Tensor, target: Tensor, alternative: Tensor, loss: Any) -> Tensor:
    """Per object, ``loss`` on the position plus the smaller of ``loss`` on the rotation against ``target``
    and against ``alternative`` (its half-turned twin); inputs ``(N, 9 n)``, ``loss`` elementwise."""
    n = pred.shape[0]
    pred, target, alternative = (x.reshape(n, -1, POSE_WIDTH) for x in (pred, target, alternative))
    position = loss(pred[..., :3], target[..., :3]).mean(-1)
    rotation = torch.minimum(loss(pred[..., 3:], target[..., 3:]).mean(-1),
                             loss(pred[..., 3:], alternative[..., 3:]).mean(-1))
    return (position * 3 + rotation * 6).mean() / POSE_WIDTH


def fold_yaw(environment_state: Tensor) -> Tensor:
    """World-frame poses ``(N, 9 n)`` with each rotation replaced by its half-turned twin where that brings
    its yaw (``atan2(R_21, R_11)``) into [-pi/2, pi/2)."""
    poses = environment_state.reshape(environment_state.shape[0], -1, POSE_WIDTH)
    yaw = torch.atan2(poses[..., 4], poses[..., 3])  # R_21, R_11 of the 6D columns [R11 R21 R31 R12 R22 R32]
    return half_turned(environment_state, (yaw < -torch.pi / 2) | (yaw >= torch.pi / 2))


def estimate_error(estimate: Any, truth: Any, gripper: Any, half_turn_symmetric: bool = True) -> list[dict[str, float]]:
    """Per object, how far an estimated ``environment_state`` (9 n values, world frame) is from the true one:
    ``xy_cm`` (horizontal position), ``z_cm``, ``yaw_deg`` (about world z, the nearer of the two half-turn twins
    when ``half_turn_symmetric``, as the estimator's loss counts it) and ``gripper_cm``, the horizontal distance
    of the true object from ``gripper`` (the first arm's end-effector position), since the wrist camera's error
    depends on it (``record.json: validation.by_gripper_distance_cm``). NumPy in, plain floats out (a log line)."""
    est = np.asarray(estimate, dtype=float).reshape(-1, POSE_WIDTH)
    true = np.asarray(truth, dtype=float).reshape(-1, POSE_WIDTH)
    if est.shape != true.shape:
        raise ModelError(f"estimate has {est.size} values but the true state {true.size}; compare like with like")
    period = np.pi if half_turn_symmetric else 2 * np.pi
    yaw = np.arctan2(est[:, 4], est[:, 3]) - np.arctan2(true[:, 4], true[:, 3])  # R_21, R_11 (fold_yaw's columns)
    yaw = wrap_angle(yaw, period)
    xy = np.linalg.norm(est[:, :2] - true[:, :2], axis=1)
    reach = np.linalg.norm(true[:, :2] - np.asarray(gripper, dtype=float)[:2], axis=1)
    return [{"xy_cm": round(100 * float(a), 3), "z_cm": round(100 * float(abs(b)), 3),
             "yaw_deg": round(float(np.degrees(abs(c))), 2), "gripper_cm": round(100 * float(d), 2)}
            for a, b, c, d in zip(xy, est[:, 2] - true[:, 2], yaw, reach)]


def to_gripper_position(points: Tensor, p_ee: Tensor, r_ee: Tensor) -> Tensor:
    """World points ``(N, n, 3)`` -> the gripper frame of ``p_ee (N, 3)``, ``R_ee (N, 3, 3)``: ``R_ee^T (p - p_ee)``."""
    return torch.einsum("nji,noj->noi", r_ee, points - p_ee[:, None])


def to_world_position(points: Tensor, p_ee: Tensor, r_ee: Tensor) -> Tensor:
    """Gripper-frame points ``(N, n, 3)`` -> world points: ``p_ee + R_ee p^g``."""
    return p_ee[:, None] + torch.einsum("nij,noj->noi", r_ee, points)


def resize_frames(images: Tensor, size: int) -> Tensor:
    """``(N, 3, S, S)`` uint8 -> ``(N, 3, size, size)`` uint8, area-resampled (what training saw)."""
    if images.shape[-1] == size:
        return images
    return nn.functional.interpolate(images.float(), size=size, mode="area").round().clamp(0, 255).to(torch.uint8)


class ObjectStateEstimator(nn.Module):
    """``(images (N, 3, S, S) uint8, state (N, state_dim))`` -> environment state ``(N, 9 * objects)``."""

    def __init__(self, config: EstimatorConfig) -> None:
        super().__init__()
        if config.state_dim < max(*config.ee_position, *config.ee_rotation) + 1:
            raise ModelError(f"estimator.state_dim = {config.state_dim} does not hold the end-effector columns "
                             f"{config.ee_position + config.ee_rotation}; build the config from the dataset")
        self.config = config
        self.trunk = KeypointTrunk(config.image_size, config.channels, config.feature_dim, config.keypoints)
        width = POSE_WIDTH * config.objects
        self.head = nn.Sequential(nn.Linear(config.feature_dim + config.state_dim, config.hidden_dim), nn.Mish(),
                                  nn.Linear(config.hidden_dim, config.hidden_dim), nn.Mish(),
                                  nn.Linear(config.hidden_dim, width))
        for name, shape, value in (("state_shift", config.state_dim, 0.0), ("state_scale", config.state_dim, 1.0),
                                   ("target_shift", width, 0.0), ("target_scale", width, 1.0)):
            self.register_buffer(name, torch.full((shape,), value))

    # ------------------------------------------------------------------ frames
    def end_effector(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """Raw ``(N, state_dim)`` state -> ``p_ee (N, 3)``, ``R_ee (N, 3, 3)``."""
        cfg = self.config
        return state[:, list(cfg.ee_position)], rot6d_to_matrix(state[:, list(cfg.ee_rotation)])

    def to_gripper(self, environment_state: Tensor, state: Tensor) -> Tensor:
        """World-frame poses ``(N, 9 n)`` -> gripper-frame poses (the regression target)."""
        p_ee, r_ee = self.end_effector(state)
        poses = environment_state.reshape(len(state), -1, POSE_WIDTH)
        position = to_gripper_position(poses[..., :3], p_ee, r_ee)
        rotation = r_ee.transpose(1, 2)[:, None] @ rot6d_to_matrix(poses[..., 3:])
        return torch.cat([position, matrix_to_rot6d(rotation)], -1).flatten(1)

    def to_world(self, gripper_state: Tensor, state: Tensor) -> Tensor:
        """Gripper-frame poses -> world-frame poses, rotations re-orthonormalised."""
        p_ee, r_ee = self.end_effector(state)
        poses = gripper_state.reshape(len(state), -1, POSE_WIDTH)
        position = to_world_position(poses[..., :3], p_ee, r_ee)
        rotation = r_ee[:, None] @ rot6d_to_matrix(poses[..., 3:])
        return torch.cat([position, matrix_to_rot6d(rotation)], -1).flatten(1)

    # ------------------------------------------------------------------ forward
    def normalised(self, images: Tensor, state: Tensor) -> Tensor:
        """The net's output: normalised gripper-frame poses (what training regresses)."""
        images = resize_frames(images, self.config.image_size)
        features = self.trunk(images.float() / 255.0)
        return self.head(torch.cat([features, (state - self.state_shift) / self.state_scale], -1))

    def forward(self, images: Tensor, state: Tensor) -> Tensor:
        """World-frame environment state, in the layout of ``observation.environment_state``."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ModelError(f"estimator images must be (N, 3, S, S) uint8, got shape {tuple(images.shape)}")
        if state.shape != (images.shape[0], self.config.state_dim):
            raise ModelError(f"estimator state has shape {tuple(state.shape)}; expected "
                             f"({images.shape[0]}, {self.config.state_dim}): deploy on the embodiment it was trained for")
        state = state.float()
        world = self.to_world(self.normalised(images, state) * self.target_scale + self.target_shift, state)
        return fold_yaw(world) if self.config.half_turn_symmetric else world
