"""Ruckig streaming: limits hold at every sample under random retargeting; a static target is reached."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cortex_sdk.contract import JointLimits
from cortex_sdk.control.streaming import ChunkStream, JointStream, reachable_velocities, waypoint_velocities

LIMITS = JointLimits(
    names=("a", "b", "c"),
    lower=np.array([-1.0, -0.5, -3.0]),
    upper=np.array([1.0, 0.5, 3.0]),
    velocity=np.array([2.0, 1.0, 3.0]),
    acceleration=np.array([10.0, 5.0, 15.0]),
    jerk=np.array([200.0, 100.0, 300.0]),
)


def test_reaches_a_static_target_at_rest():
    s = JointStream(LIMITS, 0.002)
    s.reset(np.zeros(3))
    s.set_target(np.array([0.8, -0.4, 2.0]))
    for _ in range(2000):
        st_ = s.step()
    np.testing.assert_allclose(st_.q, [0.8, -0.4, 2.0], atol=1e-9)
    np.testing.assert_allclose(st_.dq, 0, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5), st.integers(1, 40)), min_size=1, max_size=12))
def test_limits_hold_under_adversarial_retargeting(targets):
    """Targets beyond the limits and abrupt reversals: q, dq, ddq and jerk stay inside, every sample."""
    s = JointStream(LIMITS, 0.002)
    s.reset(np.array([0.9, -0.45, 0.0]))
    qs, dqs, ddqs = [], [], []
    for a, b, c, n in targets:
        s.set_target(np.array([a, b, c]))
        for _ in range(n):
            x = s.step()
            qs.append(x.q), dqs.append(x.dq), ddqs.append(x.ddq)
    q, dq, ddq = map(np.array, (qs, dqs, ddqs))
    tol = 1e-9
    assert np.all(q >= LIMITS.lower - tol) and np.all(q <= LIMITS.upper + tol)
    assert np.all(np.abs(dq) <= LIMITS.velocity + tol)
    assert np.all(np.abs(ddq) <= LIMITS.acceleration + tol)
    jerk = np.abs(np.diff(np.vstack([np.zeros(3), ddq]), axis=0)) / s.dt
    assert np.all(jerk <= LIMITS.jerk * (1 + 1e-6))
    assert s.fault_count == 0


def test_a_chunk_started_at_rest_never_runs_against_its_path():
    """A lift from rest at 0.8 rad/s per joint (a Z1's shoulder lifting the TCP at 0.25 m/s): the first
    waypoint is too close to pass at that speed, and unless the pass velocities are capped to what the
    stream can reach (:func:`reachable_velocities`) Ruckig first backs away from it, driving a gripper into
    what it grasped. Every command moves along the path, and the stream still ends on its last waypoint."""
    limits = JointLimits(names=("a",), lower=np.array([-3.0]), upper=np.array([3.0]), velocity=np.array([3.14]),
                         acceleration=np.array([15.0]), jerk=np.array([300.0]))
    control_dt, step = 1 / 30, 0.8 / 30
    waypoints = (np.arange(1, 13) * step)[:, None]
    velocities = waypoint_velocities(np.zeros(1), waypoints, control_dt)

    def commands(cap: bool) -> np.ndarray:
        stream = ChunkStream(limits, control_dt, 0.002, n_arms=1)
        stream.joints.reset(np.zeros(1))
        stream.load(waypoints, velocities, np.zeros((12, 1)))
        if not cap:
            stream.target_velocities = stream.joints.sanitize_targets(waypoints, velocities)[1]
        return np.array([stream.step().q[0] for _ in range(int(round(1.0 / 0.002)))])

    assert commands(cap=False).min() < -1e-3  # the uncapped stream backs away first (the fault this guards)
    q = commands(cap=True)
    assert q.min() >= -1e-9 and np.all(np.diff(q) >= -1e-9)
    assert abs(q[-1] - waypoints[-1, 0]) < 1e-6
    np.testing.assert_array_less(np.abs(reachable_velocities(np.zeros(1), np.zeros(1), waypoints, velocities, limits)),
                                 np.abs(velocities) + 1e-12)
