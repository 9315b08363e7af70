"""The pick_place expert on the humanoid (Unitree G1): carrying the item across the body to the target bin.

Two faults made 8 of the dev seeds 1000-1019 a protective stop: the IK adducted the carrying shoulder into
the torso and pitched the wrist into its own links (fixed by the embodiment's joint limits, see
``plugins/embodiments/humanoid/tests``), and a place at the grasp yaw (up to 90 degrees off the wrist's home)
wound the arm up until it collided with itself (seed 1017, the item at 85 degrees). The expert now turns the
item to the arm's home yaw on the way (:data:`cortex_pick_place.expert.PLACE_AT_HOME_YAW`).
"""

from __future__ import annotations

import numpy as np
import pytest

import cortex_pick_place.expert as pick_place_expert
from cortex_sdk import registry
from cortex_sdk.control.rotations import rotation_error
from cortex_sdk.sim.env import Simulation
from cortex_sdk.sim.expert import top_down_rotation
from cortex_sdk.sim.scene import SimConfig
from cortex_sdk.sim.trial import run_trial

SEED_AT_85_DEGREES = 1017
"""Dev seed whose item lies at 85 degrees of yaw, far forward in the source bin."""


@pytest.fixture(scope="module")
def sim():
    task = registry.load_task("pick_place")
    s = Simulation(registry.load_embodiment("humanoid"), task, SimConfig(render=False))
    yield s
    s.close()


def _trial(sim, seed):
    """The expert's trial and the tool's rotation error (degrees) from the home yaw at each release tick."""
    errors, expert = [], {}

    def factory(s):
        expert["e"] = s.task.expert(s, s.rng)
        return expert["e"]

    def on_step(_obs, _record):
        goal = expert["e"].goal
        if goal is not None and goal.label == "release":
            home = top_down_rotation(pick_place_expert.home_yaw(sim, 0))
            errors.append(float(np.rad2deg(rotation_error(sim.ee_poses()[0][:3, :3], home))))

    record = run_trial(sim, factory, seed=seed, on_step=on_step, method="expert", time_limit_s=20.0)
    return record, errors


def test_humanoid_places_at_the_home_yaw_without_an_intervention(sim):
    for seed in (1002, SEED_AT_85_DEGREES):  # 1002: shoulder into the torso before the roll limit
        record, errors = _trial(sim, seed)
        assert record.success and record.interventions == [], (seed, [i.detail for i in record.interventions])
        assert errors and max(errors) < 6.0, (seed, max(errors, default=None))


def test_placing_at_the_grasp_yaw_winds_the_humanoid_arm_into_itself(sim, monkeypatch):
    """The fault the home yaw removes is real: kept at the item's 85 degrees, the arm collides with itself."""
    monkeypatch.setattr(pick_place_expert, "PLACE_AT_HOME_YAW", ())
    record, _ = _trial(sim, SEED_AT_85_DEGREES)
    causes = [i.cause.value for i in record.interventions]
    assert "collision" in causes, [i.detail for i in record.interventions]
