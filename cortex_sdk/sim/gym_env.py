"""A gymnasium API over the simulation: :func:`make_env` returns a :class:`gymnasium.Env`.

    from cortex_sdk.sim import make_env

    env = make_env("pick_place", "single_ur", obs="state", randomize="none")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

One step is one decision of the SDK's plan-and-act loop, not one 30 Hz tick:
the action is a canonical action chunk ``(horizon, 10 * n_arms)`` (rows relative
to the end-effector poses at the step's start, :mod:`cortex_sdk.contract`), of
which the first ``SimConfig.replan_ticks`` rows (6, 0.2 s) are executed, the
rest being the lookahead the jerk-limited stream plans through. Why a chunk and
not one action per tick: the action mapper turns a chunk into one smooth
trajectory that ends at rest, so a one-row chunk per tick would stop the arm at
every tick; the scripted experts, the learned policies and
:func:`~cortex_sdk.sim.trial.run_trial` all act in chunks at this rhythm, so an
agent trained here acts the way they do (and a Cortex policy's chunk goes in
unchanged: the space holds the embodiment's own arm slots, ``ACTION_DIM``'s
padded slots dropped, and :meth:`step` takes either width). Bounds: translation
within the mapper's clamp (``max_translation`` per axis), 6D rotation entries in
[-1, 1], gripper in [0, 1]; values outside are clamped by the mapper and NaN or
a degenerate rotation rejected (the robot holds), as for any policy.

Observation (a :class:`gymnasium.spaces.Dict`, float32 unless said), the
canonical observation a dataset records:

* ``state``: the robot state r_t (joint positions and velocities, per arm the
  end-effector position and 6D rotation, gripper widths),
  :meth:`~cortex_sdk.sim.env.Observation.state_vector`;
* ``force_torque``: ``(n_arms, 6)`` wrist force (N) and torque (N m);
* ``instruction``: the prompt drawn at reset (text);
* ``obs="state"``: ``environment_state``, per task object its position and 6D
  rotation (:meth:`~cortex_sdk.sim.env.Observation.environment_vector`);
* ``obs="vision"``: ``images``, per camera ``(S, S, 3)`` uint8 RGB.

Reward: the task's progress gained during the step (``progress_t -
progress_{t-1}``), so an episode's return is its final progress; success ends
the episode (``terminated``), the task's time limit truncates it
(``truncated``). Interventions (collision, deadlock, unrecoverable state) are
applied inside the simulation as in every trial and counted in ``info``; they
do not end the episode. ``info`` carries ``progress``, ``success``,
``credit``, ``interventions`` (the count so far), ``intervention_causes`` and
``time_s``; at reset also ``seed`` (the simulation seed) and ``randomization``
(what :mod:`cortex_sdk.sim.randomize` drew).

Reproducible: ``reset(seed=s)`` resets the simulation with seed ``s`` (the task
layout, prompt and variation follow from it); ``reset()`` draws the next
simulation seed from the environment's ``np_random``.
"""

from __future__ import annotations

import math
import string
from typing import Any, Literal

import gymnasium
import numpy as np
from gymnasium import spaces

from cortex_sdk.contract import Embodiment, Task
from cortex_sdk.errors import ConfigError
from cortex_sdk.evaluation.records import count_causes
from cortex_sdk.sim.randomize import check_level

OBS_MODES = ("state", "vision")
MAX_SEED = 2**31 - 1
"""Largest simulation seed ``reset()`` draws by itself."""
INSTRUCTION_LENGTH = 512


class CortexEnv(gymnasium.Env):
    """One task on one embodiment in the MuJoCo simulation, as a gymnasium environment (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: Task | str, embodiment: Embodiment | str, obs: Literal["state", "vision"] = "state",
                 randomize: str = "none", camera_size: int = 64, horizon: int = 12,
                 time_limit_s: float | None = None, render_mode: str | None = None) -> None:
        from cortex_sdk import registry
        from cortex_sdk.sim.env import Simulation
        from cortex_sdk.sim.scene import SimConfig

        if obs not in OBS_MODES:
            raise ConfigError(f"make_env obs = {obs!r}; use one of {', '.join(OBS_MODES)}")
        check_level(randomize, "make_env randomize")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ConfigError(f"make_env horizon = {horizon!r} must be an integer >= 1 (rows per action chunk)")
        if time_limit_s is not None and not (math.isfinite(time_limit_s) and time_limit_s > 0):
            raise ConfigError(f"make_env time_limit_s = {time_limit_s!r} must be a finite number > 0 "
                              "(or None for the task's)")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"make_env render_mode = {render_mode!r}; use 'rgb_array' or None")
        # The spec rebuilds this environment (gymnasium's checker does, per render mode): keep the arguments.
        self.spec = gymnasium.envs.registration.EnvSpec(
            id="cortex/Sim-v0", entry_point=f"{__name__}:CortexEnv", nondeterministic=False,
            kwargs={"task": task, "embodiment": embodiment, "obs": obs, "randomize": randomize,
                    "camera_size": camera_size, "horizon": horizon, "time_limit_s": time_limit_s},
        )
        task, embodiment = registry.check_pairing(task, embodiment)
        config = SimConfig(render=obs == "vision", camera_width=camera_size, camera_height=camera_size,
                           observation_mode="state" if obs == "state" else "rgb", randomize=randomize)
        self.sim = Simulation(embodiment, task, config)
        self.obs_mode = obs
        self.render_mode = render_mode
        self.horizon = horizon
        self.time_limit_s = float(time_limit_s or task.thresholds.time_limit_s)
        n_arms = len(embodiment.arms)
        max_translation = float(getattr(self.sim.mapper.config, "max_translation", 1.0))
        self.action_space = _action_space(n_arms, horizon, max_translation)
        state_dim = self.sim.observe(render=False).state_vector().shape  # from the function that builds it
        keys: dict[str, spaces.Space] = {
            "state": spaces.Box(-np.inf, np.inf, state_dim, np.float32),
            "force_torque": spaces.Box(-np.inf, np.inf, (n_arms, 6), np.float32),
            "instruction": spaces.Text(INSTRUCTION_LENGTH, min_length=0, charset=string.printable),
        }
        if obs == "state":
            # Observation.environment_vector: per object position (3) and 6D rotation (6).
            keys["environment_state"] = spaces.Box(-np.inf, np.inf, (9 * len(self.sim.object_names),), np.float32)
        else:
            keys["images"] = spaces.Dict({cam: spaces.Box(0, 255, (camera_size, camera_size, 3), np.uint8)
                                          for cam in self.sim.cameras})
        self.observation_space = spaces.Dict(keys)
        self._progress = 0.0

    # ------------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        sim_seed = int(seed) if seed is not None else int(self.np_random.integers(0, MAX_SEED))
        if sim_seed < 0:
            raise ConfigError(f"reset seed {seed!r} must be an integer >= 0")
        self.sim.reset(sim_seed)
        self._progress = float(self.sim.task.progress(self.sim))
        info = self._info()
        info["seed"] = sim_seed
        info["randomization"] = None if self.sim.variation is None else self.sim.variation.to_dict()
        return self._observation(), info

    def step(self, action: np.ndarray):
        self.sim.execute(np.asarray(action, dtype=float), ticks=self.sim.config.replan_ticks)
        progress = float(self.sim.task.progress(self.sim))
        reward = progress - self._progress
        self._progress = progress
        info = self._info()
        terminated = bool(info["success"])
        truncated = not terminated and self.sim.time >= self.time_limit_s - 1e-9
        return self._observation(), float(reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The scene camera at 320 x 240 (``render_mode="rgb_array"``); None without a render mode."""
        if self.render_mode != "rgb_array":
            return None
        from cortex_sdk.sim.scene import SCENE_CAMERA

        return self.sim.render(SCENE_CAMERA, 320, 240)

    def close(self) -> None:
        self.sim.close()  # idempotent: it only releases renderers

    # ------------------------------------------------------------------ helpers

    def _observation(self) -> dict[str, Any]:
        o = self.sim.observe()
        out: dict[str, Any] = {
            "state": o.state_vector(),
            "force_torque": o.force_torque.astype(np.float32),
            "instruction": o.instruction[:INSTRUCTION_LENGTH],
        }
        if self.obs_mode == "state":
            out["environment_state"] = o.environment_vector()
        else:
            out["images"] = {cam: o.images[cam] for cam in self.sim.cameras}
        return out

    def _info(self) -> dict[str, Any]:
        outcome = self.sim.outcome()  # success once it has held (sim/success.py), as a trial ends
        return {
            "progress": self._progress, "success": bool(outcome.success), "credit": float(outcome.credit),
            "interventions": len(self.sim.interventions),
            "intervention_causes": count_causes(self.sim.interventions), "time_s": self.sim.time,
        }


def _action_space(n_arms: int, horizon: int, max_translation: float) -> spaces.Box:
    """``(horizon, 10 * n_arms)``: per arm translation within the mapper's clamp, 6D rotation entries in
    [-1, 1], gripper in [0, 1]."""
    low = np.tile(np.array([-max_translation] * 3 + [-1.0] * 6 + [0.0], np.float32), (horizon, n_arms))
    high = np.tile(np.array([max_translation] * 3 + [1.0] * 6 + [1.0], np.float32), (horizon, n_arms))
    return spaces.Box(low, high, dtype=np.float32)


def make_env(task: Task | str, embodiment: Embodiment | str, obs: Literal["state", "vision"] = "state",
             randomize: str = "none", **kwargs: Any) -> CortexEnv:
    """``task`` on ``embodiment`` as a :class:`gymnasium.Env` (module docstring); ``kwargs``: ``camera_size``
    (64), ``horizon`` (12 rows per chunk), ``time_limit_s`` (the task's), ``render_mode`` (None or ``rgb_array``).

    Raises :class:`~cortex_sdk.errors.ConfigError` for an unknown ``obs`` or ``randomize`` level, a bad
    horizon or time limit, and a task that does not support the embodiment.
    """
    return CortexEnv(task, embodiment, obs=obs, randomize=randomize, **kwargs)


__all__ = ["CortexEnv", "OBS_MODES", "make_env"]
