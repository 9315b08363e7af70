"""Robustness variation: seeded jitter of friction, masses, colours, lighting and camera poses.

``SimConfig(randomize=...)`` (``--randomize`` on ``cortex sim run``, ``cortex
collect`` and ``cortex eval``) picks a level of :data:`RANGES`:

* ``none`` (the default): the compiled model is never touched, so every result
  measured without the option stays comparable bit for bit;
* ``light``: the spread a careful lab sees between sessions (a few per cent);
* ``full``: a deliberately hard spread (tens of per cent, centimetres, degrees),
  the axis a policy's robustness is measured on.

A draw is a function of the trial's seed alone: :meth:`SceneRandomizer.apply`
restores the model's nominal values, then draws from its own stream
``default_rng([seed, VARIATION_STREAM])``. The task's stream
(``Simulation.rng``) is left alone, so a seed lays out the same scene at every
level and only its physics and appearance vary. The draws come in a fixed order
with the same uniform numbers at every level, so a seed's ``full`` variation is
its ``light`` one scaled up (the levels are points on one axis). What was drawn is a
:class:`Variation`, recorded in the trial's record and in the collected
episode's metadata (``cortex/randomization``).

Each quantity is multiplied or shifted by a uniform draw around its nominal
value, with the half-widths of :class:`VariationRanges`:

* friction: the sliding coefficient of every geom of an object (one factor per
  object) and of the static environment (one factor for table, bins, floor);
  MuJoCo takes the larger coefficient of a contact pair, so this varies what an
  object slides on and what slides on it;
* mass: each object's bodies, mass and inertia by the same factor (the density
  changes, the shape does not); :func:`mujoco.mj_setConst` then recomputes the
  constants derived from them (the contact solver's inverse weights);
* colour: an RGB offset per object and one for the environment (clipped to
  [0, 1]; alpha kept);
* lighting: per light, its diffuse intensity by a factor and its position by an
  offset;
* cameras: per camera (the scene camera and the wrist cameras), its position by
  an offset in its parent's frame and its orientation by a small rotation
  ``exp([a_x, a_y, a_z])`` applied in the camera's own frame.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np

from cortex_sdk.config import require
from cortex_sdk.errors import ConfigError

if TYPE_CHECKING:
    from cortex_sdk.sim.scene import SceneIndex

RandomizeLevel = Literal["none", "light", "full"]
LEVELS: tuple[str, ...] = ("none", "light", "full")
VARIATION_STREAM = 0x5EED_7A51
"""Second word of the variation's seed sequence: its own stream, apart from the task's and the collector's."""


@dataclasses.dataclass(frozen=True)
class VariationRanges:
    """Half-widths of the uniform draws of one level (relative for factors, absolute for offsets)."""

    friction: float
    """Sliding friction factor in ``[1 - friction, 1 + friction]``."""
    mass: float
    """Mass (and inertia) factor in ``[1 - mass, 1 + mass]``."""
    colour: float
    """RGB offset per channel in ``[-colour, colour]``."""
    light_intensity: float
    """Diffuse intensity factor in ``[1 - light_intensity, 1 + light_intensity]``."""
    light_shift_m: float
    """Light position offset per axis (m)."""
    camera_shift_m: float
    """Camera position offset per axis (m)."""
    camera_tilt_deg: float
    """Camera rotation per axis (degrees)."""

    def __post_init__(self) -> None:
        for name in ("friction", "mass", "light_intensity"):
            value = getattr(self, name)
            require(0.0 <= value < 1.0, f"variation range {name} = {value} must lie in [0, 1): a factor stays positive")
        for name in ("colour", "light_shift_m", "camera_shift_m", "camera_tilt_deg"):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0.0,
                    f"variation range {name} = {value} must be a finite number >= 0")


RANGES: dict[str, VariationRanges | None] = {
    "none": None,
    "light": VariationRanges(friction=0.1, mass=0.1, colour=0.04, light_intensity=0.15, light_shift_m=0.1,
                             camera_shift_m=0.01, camera_tilt_deg=1.0),
    "full": VariationRanges(friction=0.3, mass=0.3, colour=0.12, light_intensity=0.4, light_shift_m=0.3,
                            camera_shift_m=0.03, camera_tilt_deg=3.0),
}
"""Per level its ranges; ``none`` draws nothing."""


def check_level(level: Any, where: str = "randomize") -> str:
    """``level`` if it is one of :data:`LEVELS`, else a :class:`ConfigError` naming the allowed values."""
    if not isinstance(level, str) or level not in LEVELS:
        raise ConfigError(f"{where} = {level!r} is not a randomization level; use one of {', '.join(LEVELS)} "
                          "(none: the nominal scene)")
    return level


@dataclasses.dataclass(frozen=True)
class Variation:
    """What one seed drew (see the module docstring): JSON-ready through :meth:`to_dict`."""

    level: str
    seed: int
    friction: dict[str, float]
    """Object name (or ``environment``) -> sliding friction factor."""
    mass: dict[str, float]
    """Object name -> mass factor."""
    colour: dict[str, tuple[float, float, float]]
    """Object name (or ``environment``) -> RGB offset."""
    lights: dict[str, dict[str, Any]]
    """Light name -> ``{"intensity": factor, "shift_m": [x, y, z]}``."""
    cameras: dict[str, dict[str, Any]]
    """Camera name -> ``{"shift_m": [x, y, z], "tilt_deg": [a_x, a_y, a_z]}``."""

    def to_dict(self) -> dict[str, Any]:
        return _rounded(dataclasses.asdict(self))


def _rounded(value: Any) -> Any:
    """Plain JSON types, floats to 6 digits (the draw is reproducible from the seed; the record is for reading)."""
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_rounded(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return round(float(value), 6)
    return value


class SceneRandomizer:
    """Applies a level's variation to one compiled model, restoring its nominal values before each draw."""

    def __init__(self, model: mujoco.MjModel, index: SceneIndex, level: str) -> None:
        self.level = check_level(level)
        self.ranges = RANGES[level]
        self.model = model
        self.object_names = tuple(model.body(b).name for b in index.object_bodies)
        # An object is its free body and every body it carries (the plates of a paper sheet).
        root = model.body_rootid
        self._object_bodies = [np.flatnonzero(root == b) for b in index.object_bodies]
        self._object_geoms = [np.flatnonzero(index.object_of_geom == i) for i in range(len(index.object_bodies))]
        self._environment_geoms = np.flatnonzero(index.static_geom)
        self.light_names = tuple(model.light(i).name or f"light{i}" for i in range(model.nlight))
        self.camera_names = tuple(model.camera(i).name or f"camera{i}" for i in range(model.ncam))
        self._nominal = {name: getattr(model, name).copy() for name in self._FIELDS}
        self._compiled = {name: getattr(model, name).copy() for name in self._CONFIGURATION_CONSTANTS}

    _FIELDS = ("geom_friction", "body_mass", "body_inertia", "geom_rgba", "light_diffuse", "light_pos",
               "cam_pos", "cam_quat")
    """What a draw writes (restored to the nominal values before each draw)."""
    _CONFIGURATION_CONSTANTS = ("eq_data", "cam_pos0", "cam_poscom0", "cam_mat0", "light_pos0", "light_poscom0",
                                "light_dir0")
    """What ``mj_setConst`` recomputes from body poses at ``qpos0`` rather than from masses. A task moves its
    static fixtures between trials (``set_static_pose``), so recomputed they would depend on the previous
    seed's layout: a lid's hinge (``connect`` anchors in ``eq_data``) re-anchored where the last trial's box
    stood tears the lid, and the paper lying on it, away at the next reset. They keep their compiled values."""

    def restore(self) -> None:
        for name, value in self._nominal.items():
            getattr(self.model, name)[:] = value

    def apply(self, data: mujoco.MjData, seed: int) -> Variation | None:
        """Restore the nominal model, draw this seed's variation and write it into the model.

        Call before ``mj_resetData`` (``mj_setConst`` uses ``data`` as scratch). Returns None
        at level ``none``, where nothing is touched.
        """
        r = self.ranges
        if r is None:
            return None
        self.restore()
        m = self.model
        rng = np.random.default_rng([int(seed), VARIATION_STREAM])
        # Fixed draw order (objects, environment, lights, cameras): a draw depends on the seed alone.
        friction, mass, colour = {}, {}, {}
        for name, bodies, geoms in zip(self.object_names, self._object_bodies, self._object_geoms):
            friction[name] = float(rng.uniform(1 - r.friction, 1 + r.friction))
            mass[name] = float(rng.uniform(1 - r.mass, 1 + r.mass))
            colour[name] = tuple(float(c) for c in rng.uniform(-r.colour, r.colour, 3))
            m.geom_friction[geoms, 0] *= friction[name]
            m.body_mass[bodies] *= mass[name]
            m.body_inertia[bodies] *= mass[name]
            m.geom_rgba[geoms, :3] = np.clip(m.geom_rgba[geoms, :3] + colour[name], 0.0, 1.0)
        friction["environment"] = float(rng.uniform(1 - r.friction, 1 + r.friction))
        colour["environment"] = tuple(float(c) for c in rng.uniform(-r.colour, r.colour, 3))
        env = self._environment_geoms
        m.geom_friction[env, 0] *= friction["environment"]
        m.geom_rgba[env, :3] = np.clip(m.geom_rgba[env, :3] + colour["environment"], 0.0, 1.0)
        lights = {}
        for i, name in enumerate(self.light_names):
            intensity = float(rng.uniform(1 - r.light_intensity, 1 + r.light_intensity))
            shift = rng.uniform(-r.light_shift_m, r.light_shift_m, 3)
            m.light_diffuse[i] *= intensity
            m.light_pos[i] += shift
            lights[name] = {"intensity": intensity, "shift_m": shift.tolist()}
        cameras = {}
        for i, name in enumerate(self.camera_names):
            shift = rng.uniform(-r.camera_shift_m, r.camera_shift_m, 3)
            tilt = rng.uniform(-r.camera_tilt_deg, r.camera_tilt_deg, 3)
            m.cam_pos[i] += shift
            m.cam_quat[i] = _rotated(m.cam_quat[i], np.radians(tilt))
            cameras[name] = {"shift_m": shift.tolist(), "tilt_deg": tilt.tolist()}
        mujoco.mj_setConst(m, data)  # inverse weights and other constants follow the new masses
        for name, value in self._compiled.items():
            getattr(m, name)[:] = value
        return Variation(level=self.level, seed=int(seed), friction=friction, mass=mass, colour=colour,
                         lights=lights, cameras=cameras)


def _rotated(quat: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """``quat * exp(rotvec)``: ``quat`` turned by the rotation vector ``rotvec`` (rad) in its own frame."""
    delta = np.zeros(4)
    mujoco.mju_axisAngle2Quat(delta, rotvec / (np.linalg.norm(rotvec) or 1.0), float(np.linalg.norm(rotvec)))
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, quat, delta)
    mujoco.mju_normalize4(out)
    return out


__all__ = ["LEVELS", "RANGES", "RandomizeLevel", "SceneRandomizer", "Variation", "VariationRanges", "check_level"]
