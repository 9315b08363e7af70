"""Model configuration (one flat typed dataclass) and the presets ``tiny``, ``small``, ``base``.

``tiny`` is for tests (a few hundred thousand parameters, 32 px images);
``small`` trains on a 2-core CPU in simulation (96 px images, three cameras)
and plans a k = 2 decision in tens of milliseconds; ``base`` is sized for
one GPU. ``cortex model info --preset P`` prints the parameter counts.

Robot state of different embodiments is zero-padded to ``state_dim`` and read
by a per-embodiment input adapter (one linear map per embodiment name), the
input-side twin of the per-embodiment action adapters: a joint of one robot
never shares a weight with an unrelated joint of another, and a new robot
needs only its name in ``embodiments`` (no per-robot width to declare).
"""

from __future__ import annotations

import dataclasses

from cortex_sdk.config import Config, require
from cortex_sdk.contract import MAX_ARMS, check_name
from cortex_sdk.errors import ConfigError

DEFAULT_EMBODIMENTS = {"single_ur": 1, "dual_ur": 2, "humanoid": 2}
DEFAULT_CAMERAS = ("scene", "wrist", "wrist_left", "wrist_right")
RELATIVE_SCALE_M = 0.02
"""Distance (m) at which a hand-to-object feature (:attr:`ModelConfig.relative_object`) is 0.71 of its bound 1."""


@dataclasses.dataclass
class ModelConfig(Config):
    """Every size and setting of the Cortex model; saved with each checkpoint.

    Horizons here are the *trained maxima*: the planner may use a shorter
    world-model horizon or execute a prefix of the action chunk, which changes
    nothing about training (the paper: k, H_wm and H_act are inference-time).
    """

    preset: str = "tiny"
    # --- observations
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    """Camera vocabulary; a batch may carry any non-empty subset of these names."""
    image_size: int = 32
    """Square image side (pixels) the encoder expects."""
    state_dim: int = 32
    """Robot-state width every embodiment's state is zero-padded to."""
    force_dim: int = 12
    """Force/torque width (6 per arm, MAX_ARMS arms), zero-padded; absent force is flagged."""
    object_state_dim: int = 0
    """Privileged object-state width for the ``state`` observation mode (0 = not used)."""
    observation_mode: str = "vision"
    """``"vision"``: camera images (+ robot state, force, instruction). ``"state"``: no images; the
    privileged object state (LeRobot's ``observation.environment_state``, ``object_state_dim`` wide)
    instead: the pipeline's upper bound, where a failure is in actions or execution, not perception."""
    embodiments: dict[str, int] = dataclasses.field(default_factory=lambda: dict(DEFAULT_EMBODIMENTS))
    """Embodiment name -> number of arms (sets its action mask and picks its adapters)."""
    # --- instruction
    text_vocab: int = 1024
    """Hash buckets of the built-in word/bigram tokenizer."""
    text_max_tokens: int = 32
    text_dim: int = 32
    text_backbone_dir: str | None = None
    """Local directory holding a pretrained instruction encoder (see models.text.load_backbone)."""
    vision_backbone_dir: str | None = None
    """Local directory holding pretrained image-trunk weights (see models.encoder)."""
    # --- latent and context
    vision_features: str = "keypoints"
    """Image trunk: ``keypoints`` (spatial-softmax keypoints, :class:`~cortex_sdk.models.encoder.KeypointTrunk`)
    or ``flatten`` (a flattened conv map, :class:`~cortex_sdk.models.encoder.ImageTrunk`; records without
    the field predate the choice and use it)."""
    keypoints: int = 32
    """Spatial-softmax keypoint maps per camera (``vision_features = "keypoints"``)."""
    conv_channels: int = 16
    latent_dim: int = 32
    """d_z: width of the visual latent z_t shared by world model, PRO and policy."""
    context_dim: int = 32
    """d_s: width of the task context s_t."""
    num_subtasks: int = 8
    """Width of the subtask head (tasks index their subtasks 0..n-1, n <= num_subtasks)."""
    hidden_dim: int = 64
    """Width of encoder/context MLPs."""
    # --- world model
    wm_dim: int = 64
    wm_layers: int = 2
    wm_heads: int = 4
    wm_horizon: int = 5
    """Trained H_wm: future latents predicted per sample (the planner may use fewer)."""
    wm_stride: int = 12
    """Frames between consecutive world-model latents: z_{t+h} encodes frame t + h * wm_stride.
    The default 12 = one latent per action chunk, so H_wm = 5 looks 2 s ahead at 30 Hz."""
    wm_flow_alpha: float = 1.0
    wm_flow_beta: float = 3.0
    """Beta(alpha, beta) of world-model flow time; beta > alpha biases training toward noise."""
    wm_steps: int = 4
    """Default Euler steps for world-model sampling."""
    # --- PRO
    pro_dim: int = 64
    pro_layers: int = 1
    pro_heads: int = 4
    # --- policy (flow-matching action head)
    action_horizon: int = 12
    """Trained H_act: actions per chunk (the runtime may execute a prefix)."""
    policy_dim: int = 64
    policy_layers: int = 2
    adapter_layers: int = 1
    """Per-embodiment residual layers of the Action Mapping Module before its output layer."""
    action_flow_alpha: float = 1.0
    action_flow_beta: float = 1.5
    action_flow_t_min: float = 0.001
    action_steps: int = 10
    """Default Euler steps for action sampling."""
    action_parameterization: str = "data"
    """What the action head's network outputs. ``"data"``: an estimate ``x_hat`` of the clean chunk,
    trained with ``||x_hat - x||^2``; the flow velocity is ``(x_hat - x_t) / max(1 - t, action_min_gap)``.
    ``"velocity"``: the velocity itself (checkpoints written before this field). A velocity network must
    carry the noise ``x_t`` (H_act x ACTION_DIM values) through its ``policy_dim``-wide trunk to output
    ``x - eps``; at the tiny preset (64 wide, 240 values) it cannot, and its samples ignore the observation."""
    action_min_gap: float = 0.05
    """Floor on ``1 - t`` when a data estimate is turned into a velocity (``action_parameterization = "data"``)."""
    policy_observation: bool = True
    """Feed the normalised robot state (and object state) to the action head directly, beside ``z_t``:
    a head that sees proprioception only through a 32-wide latent cannot place the gripper to a centimetre.
    Records without the field predate it: False."""
    joint_velocity: bool = True
    """Whether the model reads the robot's joint velocities (``observation.state``'s ``<joint>.vel``
    entries). False zeroes them after normalisation, in training and at deployment alike, for the
    embodiments in :attr:`velocity_entries`, which ``pretrain-encoder`` fills from the dataset's state names.
    Why: a head that reads its own recent motion copies it. In the demonstrations a hand at rest near the
    item has arrived, so a head that slowed early read its own slowing as arrival and closed 10-25 mm above
    the item (pick_place/single_ur, session 20: first-close height p50 7.4 mm, 30 % over 10 mm; without
    velocities -2.8 mm, none over 10 mm)."""
    velocity_entries: dict[str, list[int]] = dataclasses.field(default_factory=dict)
    """Embodiment name -> indices of its joint velocities in its robot state; read only when
    ``joint_velocity`` is False (recorded by ``pretrain-encoder``; an embodiment missing here is refused)."""
    relative_object: bool = False
    r"""Feed the action head, beside ``[r_t; o^obj]``, each object's position relative to each end effector,
    :math:`u = \Delta / \sqrt{\Delta^2 + s^2}` per axis with :math:`\Delta` = object - hand (world m) and
    ``s`` = :data:`RELATIVE_SCALE_M`: a millimetre near the item is 0.05 units, where the normalised
    positions, each on a scale of up to 5 cm (``cortex_sdk.data.loaders``), give 0.02 and leave the
    subtraction to the head, which sees it only on the demonstrations' paths (a head arriving a few mm
    beside the point above the item kept that error down its descent). Measured on pick_place/single_ur
    (docs/results/pick_place.md, session 22): 50/50 on the simulation's poses (the default head 48/50); from
    the camera it is as good as the estimator it deploys through. Needs :attr:`relative_entries`, which
    ``pretrain-encoder`` fills from the dataset."""
    relative_entries: dict[str, dict[str, list[list[float]]]] = dataclasses.field(default_factory=dict)
    """Where :attr:`relative_object` reads positions, with their normalisation (recorded by
    ``pretrain-encoder``): ``{"objects": {"index", "shift", "scale"}, <embodiment>: {"index", "shift",
    "scale"}}``, each ``index`` a list of ``[x, y, z]`` positions (in ``observation.environment_state`` for
    the objects, in the embodiment's robot state for its hands, one per arm) and ``shift`` / ``scale`` their
    normalisation (``raw = normalised * scale + shift``)."""
    reactive: bool = False
    """Reactive ablation: no world model, no PRO; the policy sees s_t and z_t only."""
    goal_dropout: float = 0.0
    """Fraction of training samples whose rollout token ``z*`` the action head saw as the null token
    (zeros: ``W_z 0 = 0``), copied from :attr:`~cortex_sdk.training.FinetuneConfig.goal_dropout`. A head
    trained with it also models ``p(a | z_t, s_t)``, so the planner can guide between the two
    (:attr:`~cortex_sdk.planning.PlannerConfig.goal_guidance`)."""

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        require(len(self.cameras) >= 1, "model.cameras must name at least one camera")
        require(0.0 <= self.goal_dropout < 1.0, f"model.goal_dropout = {self.goal_dropout} must lie in [0, 1)")
        require(not self.relative_object or (self.object_state_dim > 0 and self.policy_observation),
                "model.relative_object needs the object state read directly (object_state_dim > 0, policy_observation)")
        require(len(set(self.cameras)) == len(self.cameras), f"model.cameras names a camera twice: {self.cameras}")
        for name in self.cameras:
            require(isinstance(name, str) and bool(name), f"model.cameras entry {name!r} must be a non-empty string")
        require(isinstance(self.embodiments, dict) and bool(self.embodiments),
                "model.embodiments must map at least one embodiment name to its number of arms")
        for name, arms in self.embodiments.items():
            check_name(name, "embodiment")
            require(isinstance(arms, int) and 1 <= arms <= MAX_ARMS,
                    f"model.embodiments[{name!r}] = {arms!r} arms must be an integer in 1..{MAX_ARMS}")
        positive = ("image_size", "state_dim", "text_vocab", "text_max_tokens", "text_dim", "conv_channels",
                    "latent_dim", "context_dim", "num_subtasks", "hidden_dim", "wm_dim", "wm_layers", "wm_heads",
                    "wm_horizon", "wm_stride", "wm_steps", "pro_dim", "pro_layers", "pro_heads", "action_horizon",
                    "policy_dim", "policy_layers", "action_steps")
        for field in positive:
            value = getattr(self, field)
            require(isinstance(value, int) and value >= 1, f"model.{field} = {value!r} must be an integer >= 1")
        for field in ("force_dim", "object_state_dim", "adapter_layers"):
            value = getattr(self, field)
            require(isinstance(value, int) and value >= 0, f"model.{field} = {value!r} must be an integer >= 0")
        require(self.image_size >= 16, f"model.image_size = {self.image_size} must be >= 16 (the conv trunk downsamples 8x)")
        require(self.text_vocab >= 2, "model.text_vocab must be >= 2 (id 0 is padding)")
        require(self.wm_dim % self.wm_heads == 0, f"model.wm_dim = {self.wm_dim} must be divisible by model.wm_heads = {self.wm_heads}")
        require(self.pro_dim % self.pro_heads == 0, f"model.pro_dim = {self.pro_dim} must be divisible by model.pro_heads = {self.pro_heads}")
        for field in ("wm_flow_alpha", "wm_flow_beta", "action_flow_alpha", "action_flow_beta"):
            require(getattr(self, field) > 0, f"model.{field} = {getattr(self, field)} must be > 0")
        require(self.vision_features in ("keypoints", "flatten"),
                f"model.vision_features = {self.vision_features!r} must be 'keypoints' or 'flatten'")
        require(isinstance(self.keypoints, int) and self.keypoints >= 1, f"model.keypoints = {self.keypoints!r} must be >= 1")
        require(self.observation_mode in ("vision", "state"),
                f"model.observation_mode = {self.observation_mode!r} must be 'vision' or 'state'")
        require(self.observation_mode != "state" or self.object_state_dim > 0,
                "model.observation_mode = 'state' needs model.object_state_dim > 0 (the width of the dataset's "
                "observation.environment_state); `cortex train --obs state` sets it from the data")
        require(self.action_parameterization in ("data", "velocity"),
                f"model.action_parameterization = {self.action_parameterization!r} must be 'data' or 'velocity'")
        require(0.0 < self.action_min_gap < 1.0, f"model.action_min_gap = {self.action_min_gap} must lie in (0, 1)")
        require(0.0 <= self.action_flow_t_min < 1.0, f"model.action_flow_t_min = {self.action_flow_t_min} must lie in [0, 1)")

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        """As :meth:`Config.from_dict`; a record without ``action_parameterization`` predates it (``"velocity"``),
        one without ``policy_observation`` too (False), one without ``vision_features`` too (``"flatten"``)."""
        if isinstance(data, dict) and "action_parameterization" not in data:
            data = {**data, "action_parameterization": "velocity"}
        if isinstance(data, dict) and "policy_observation" not in data:
            data = {**data, "policy_observation": False}
        if isinstance(data, dict) and "vision_features" not in data:
            data = {**data, "vision_features": "flatten"}
        return super().from_dict(data)

    @property
    def embodiment_names(self) -> tuple[str, ...]:
        """Embodiment names in adapter order (sorted, so the order never depends on dict history)."""
        return tuple(sorted(self.embodiments))

    @property
    def knows_null_goal(self) -> bool:
        """A planning head trained with the null rollout token (:attr:`goal_dropout`), so goal guidance applies."""
        return not self.reactive and self.goal_dropout > 0

    @property
    def relative_dim(self) -> int:
        """Width of the hand-to-object features (:attr:`relative_object`): 3 per arm (of the widest
        embodiment) and recorded object."""
        if not self.relative_object:
            return 0
        return 3 * max(self.embodiments.values()) * len(self.relative_entries.get("objects", {}).get("index", []))

    @property
    def direct_dim(self) -> int:
        """Width of the observation vector the action head reads directly (0 without ``policy_observation``)."""
        return self.state_dim + self.object_state_dim + self.relative_dim if self.policy_observation else 0

    @property
    def goal_step(self) -> int:
        """1-based world-model step whose latent is the policy's rollout token ``z*``.

        The latent at the end of the action chunk: ``ceil(action_horizon / wm_stride)``,
        i.e. step 1 at the default stride of one latent per chunk.
        """
        return min(self.wm_horizon, -(-self.action_horizon // self.wm_stride))


PRESETS: dict[str, dict] = {
    # tiny's 32 px images leave a keypoint map one convolution deep; the flattened trunk there.
    "tiny": dict(vision_features="flatten"),
    "small": dict(
        image_size=96, conv_channels=16, latent_dim=64, context_dim=64, text_dim=64, hidden_dim=256,
        text_vocab=4096, wm_dim=128, wm_layers=2, wm_heads=4, pro_dim=128, pro_layers=1, pro_heads=4,
        policy_dim=256, policy_layers=3, adapter_layers=1, state_dim=64,
    ),
    "base": dict(
        image_size=128, conv_channels=64, latent_dim=256, context_dim=256, text_dim=256, hidden_dim=1024,
        text_vocab=32768, text_max_tokens=48, wm_dim=512, wm_layers=6, wm_heads=8, pro_dim=256, pro_layers=2,
        pro_heads=8, policy_dim=1024, policy_layers=4, adapter_layers=2, state_dim=96, num_subtasks=16,
    ),
}


def preset(name: str, **overrides) -> ModelConfig:
    """The named preset's :class:`ModelConfig`, with keyword overrides applied."""
    if name not in PRESETS:
        raise ConfigError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}")
    return ModelConfig(**{"preset": name, **PRESETS[name], **overrides})
