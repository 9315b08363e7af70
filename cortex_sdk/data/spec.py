"""What a Cortex recording holds: :class:`DatasetSpec` turns into LeRobot v3.0 features."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from cortex_sdk.config import Config, require
from cortex_sdk.contract import NAME_PATTERN
from cortex_sdk.data.format import (
    ACTION_KEY,
    CAMERA_PREFIX,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    ENV_STATE_KEY,
    FAILURE_KEY,
    FORCE_KEY,
    FORCE_NAMES,
    PROGRESS_KEY,
    STATE_KEY,
    SUBTASK_KEY,
    TELEMETRY_PREFIX,
)


def _default_telemetry() -> list[str]:
    return ["contact_force_max", "collision", "grasp", "drop"]


@dataclasses.dataclass
class DatasetSpec(Config):
    """The features of a recording and how they are stored.

    ``cameras`` maps a camera name to ``[height, width]`` (uint8 RGB frames);
    it becomes ``observation.images.<name>``. ``subtasks`` and
    ``failure_causes`` name the classes of ``subtask_index`` and ``failure``
    (``failure`` = 0 means no event, ``k`` means ``failure_causes[k - 1]``);
    leave either empty to omit the feature.
    """

    state_names: list[str]
    action_names: list[str]
    fps: int = 30
    cameras: dict[str, list[int]] = dataclasses.field(default_factory=lambda: {"wrist": [96, 96]})
    force: bool = True
    force_names: list[str] = dataclasses.field(default_factory=lambda: list(FORCE_NAMES))
    """Entries of ``observation.force``: one wrist ``[fx fy fz tx ty tz]`` by default, 6 per arm for several."""
    environment_state_names: list[str] = dataclasses.field(default_factory=list)
    """Entries of ``observation.environment_state`` (privileged object poses); empty omits the feature."""
    telemetry: list[str] = dataclasses.field(default_factory=_default_telemetry)
    progress: bool = True
    subtasks: list[str] = dataclasses.field(default_factory=list)
    failure_causes: list[str] = dataclasses.field(default_factory=list)
    image_storage: Literal["video", "image"] = "video"
    video_codec: str = "libx264"
    crf: int = 23
    gop: int = 2
    robot_type: str | None = None
    chunks_size: int = DEFAULT_CHUNK_SIZE
    data_files_size_in_mb: int = DEFAULT_DATA_FILE_SIZE_IN_MB
    video_files_size_in_mb: int = DEFAULT_VIDEO_FILE_SIZE_IN_MB

    def __post_init__(self) -> None:
        require(1 <= self.fps <= 1000, f"DatasetSpec.fps = {self.fps} must be in 1..1000")
        require(len(self.state_names) > 0, "DatasetSpec.state_names is empty; name every state dimension")
        require(len(self.action_names) > 0, "DatasetSpec.action_names is empty; name every action dimension")
        for name, hw in self.cameras.items():
            require(bool(NAME_PATTERN.match(name)), f"camera name {name!r} must be a lower-case identifier")
            require(
                isinstance(hw, (list, tuple)) and len(hw) == 2 and all(isinstance(v, int) and v >= 16 for v in hw),
                f"DatasetSpec.cameras[{name!r}] = {hw!r} must be [height, width], each an int >= 16",
            )
            require(all(v % 2 == 0 for v in hw), f"DatasetSpec.cameras[{name!r}] = {hw!r}: yuv420p needs even sizes")
        require(not self.force or len(self.force_names) > 0, "DatasetSpec.force_names is empty; name every force entry")
        for channel in self.telemetry:
            require(bool(NAME_PATTERN.match(channel)), f"telemetry channel {channel!r} must be a lower-case identifier")
        require(len(set(self.telemetry)) == len(self.telemetry), f"DatasetSpec.telemetry has duplicates: {self.telemetry}")
        require("none" not in self.failure_causes, "DatasetSpec.failure_causes must not list 'none' (index 0 is no failure)")
        require(0 <= self.crf <= 63, f"DatasetSpec.crf = {self.crf} must be in 0..63")
        require(1 <= self.gop <= 600, f"DatasetSpec.gop = {self.gop} must be in 1..600")
        require(self.chunks_size >= 1, f"DatasetSpec.chunks_size = {self.chunks_size} must be >= 1")
        require(self.data_files_size_in_mb >= 1, "DatasetSpec.data_files_size_in_mb must be >= 1")
        require(self.video_files_size_in_mb >= 1, "DatasetSpec.video_files_size_in_mb must be >= 1")

    def features(self) -> dict[str, dict[str, Any]]:
        """The LeRobot ``features`` block (without the five default columns)."""
        feats: dict[str, dict[str, Any]] = {}
        for name, (h, w) in self.cameras.items():
            feats[CAMERA_PREFIX + name] = {"dtype": self.image_storage, "shape": [h, w, 3],
                                           "names": ["height", "width", "channels"]}
        feats[STATE_KEY] = {"dtype": "float32", "shape": [len(self.state_names)], "names": list(self.state_names)}
        feats[ACTION_KEY] = {"dtype": "float32", "shape": [len(self.action_names)], "names": list(self.action_names)}
        if self.force:
            feats[FORCE_KEY] = {"dtype": "float32", "shape": [len(self.force_names)], "names": list(self.force_names)}
        if self.environment_state_names:
            feats[ENV_STATE_KEY] = {"dtype": "float32", "shape": [len(self.environment_state_names)],
                                    "names": list(self.environment_state_names)}
        for channel in self.telemetry:
            feats[TELEMETRY_PREFIX + channel] = {"dtype": "float32", "shape": [1], "names": None}
        if self.progress:
            feats[PROGRESS_KEY] = {"dtype": "float32", "shape": [1], "names": None}
        if self.subtasks:
            feats[SUBTASK_KEY] = {"dtype": "int64", "shape": [1], "names": None,
                                  "info": {"labels": list(self.subtasks)}}
        if self.failure_causes:
            feats[FAILURE_KEY] = {"dtype": "int64", "shape": [1], "names": None,
                                  "info": {"labels": ["none", *self.failure_causes]}}
        return feats
