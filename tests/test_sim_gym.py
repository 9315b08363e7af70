"""The gymnasium API (``cortex_sdk.sim.make_env``): gymnasium's own checker per task, and the step semantics."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from cortex_sdk.contract import ACTION_DIM  # noqa: E402
from cortex_sdk.control.actions import hold_chunk  # noqa: E402
from cortex_sdk.errors import ConfigError  # noqa: E402
from cortex_sdk.sim import make_env  # noqa: E402

REFERENCE = [("pick_place", "single_ur"), ("sorting", "dual_ur"), ("screws", "dual_ur"), ("shoebox", "dual_ur")]
UNBOUNDED = ("observation space minimum value is -infinity", "observation space maximum value is infinity")
"""The checker's only allowed remarks: joint velocities, wrist forces and object poses have no hard bound."""


def checked(env) -> None:
    """gymnasium's check_env, with every warning it gives beyond :data:`UNBOUNDED` a failure (a determinism
    remark such as 'not equal although similar' is one)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    remarks = {str(w.message) for w in caught}
    assert all(any(u in r for u in UNBOUNDED) for r in remarks), remarks


@pytest.mark.parametrize("task, embodiment", REFERENCE)
def test_check_env_passes_on_each_tasks_reference_embodiment(task, embodiment):
    env = make_env(task, embodiment, obs="state", camera_size=16)
    checked(env)
    n_arms = len(env.sim.embodiment.arms)
    assert env.action_space.shape == (12, 10 * n_arms)
    assert env.observation_space["environment_state"].shape == (9 * len(env.sim.object_names),)
    assert "images" not in env.observation_space.spaces
    env.close()


def test_check_env_passes_in_vision_mode_under_full_variation():
    env = make_env("pick_place", "single_ur", obs="vision", randomize="full", camera_size=16,
                   render_mode="rgb_array")
    checked(env)
    obs, info = env.reset(seed=5)
    assert set(obs["images"]) == set(env.sim.cameras) and obs["images"]["scene"].shape == (16, 16, 3)
    assert "environment_state" not in obs
    assert info["randomization"]["level"] == "full" and info["randomization"]["seed"] == 5
    assert env.render().shape == (240, 320, 3)
    env.close()


def test_reset_is_reproducible_and_seeds_differ():
    env = make_env("pick_place", "single_ur")
    a, info_a = env.reset(seed=3)
    b, info_b = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    np.testing.assert_array_equal(a["environment_state"], b["environment_state"])
    np.testing.assert_array_equal(a["state"], b["state"])
    assert info_a == info_b and info_a["seed"] == 3
    assert np.abs(a["environment_state"][:2] - c["environment_state"][:2]).max() > 1e-3  # another layout
    # Without a seed, the simulation seed comes from the environment's generator: reproducible from the first.
    env.reset(seed=9)
    _, first = env.reset()
    env.reset(seed=9)
    _, again = env.reset()
    assert first["seed"] == again["seed"]
    env.close()


def test_the_expert_through_step_earns_its_progress_and_terminates_on_success():
    env = make_env("pick_place", "single_ur")
    obs, info = env.reset(seed=0)
    sim = env.sim
    controller = sim.task.expert(sim, sim.rng)  # the expert reads the simulation's own observation
    start, total, steps = info["progress"], 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        chunk = controller(sim.observe())
        obs, reward, terminated, truncated, info = env.step(chunk)
        total += reward
        steps += 1
        assert obs in env.observation_space
    assert terminated and not truncated and info["success"] and info["interventions"] == 0
    assert total == pytest.approx(info["progress"] - start)  # the return is the progress gained
    assert info["time_s"] == pytest.approx(steps * sim.config.replan_ticks * sim.config.control_dt)
    env.close()


def test_the_time_limit_truncates_and_a_canonical_width_chunk_is_accepted():
    env = make_env("pick_place", "single_ur", time_limit_s=0.4)
    env.reset(seed=1)
    hold = np.repeat(hold_chunk(np.zeros(1), 1), 12, axis=0)  # (12, ACTION_DIM): a Cortex policy's width
    assert hold.shape == (12, ACTION_DIM)
    _, reward, terminated, truncated, _ = env.step(hold)
    assert not terminated and not truncated
    _, reward, terminated, truncated, info = env.step(hold)
    assert truncated and not terminated and not info["success"]
    assert info["time_s"] == pytest.approx(0.4)
    env.close()


def test_bad_arguments_are_config_errors_naming_the_choices():
    with pytest.raises(ConfigError, match="state, vision"):
        make_env("pick_place", "single_ur", obs="depth")
    with pytest.raises(ConfigError, match="none, light, full"):
        make_env("pick_place", "single_ur", randomize="heavy")
    with pytest.raises(ConfigError, match="supports dual_ur"):
        make_env("shoebox", "single_ur")
    with pytest.raises(ConfigError, match="horizon"):
        make_env("pick_place", "single_ur", horizon=0)
    with pytest.raises(ConfigError, match="time_limit_s"):
        make_env("pick_place", "single_ur", time_limit_s=float("inf"))
