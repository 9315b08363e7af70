"""Rotation maths: 6D <-> matrix, quaternions, rpy, angles (property-based)."""

import numpy as np
import pinocchio as pin
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cortex_sdk.control import rotations as rot

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
vec6 = arrays(np.float64, (6,), elements=finite)
quats = arrays(np.float64, (4,), elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1)


@settings(max_examples=200, deadline=None)
@given(vec6)
def test_rot6d_maps_to_a_rotation(r6):
    if rot.rot6d_degeneracy(r6) < 1e-3:
        return
    R = rot.rot6d_to_matrix(r6)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0.999999
    # Gram-Schmidt keeps the first column's direction.
    np.testing.assert_allclose(R[:, 0], r6[:3] / np.linalg.norm(r6[:3]), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(quats)
def test_matrix_rot6d_round_trip(q):
    R = rot.quat_to_matrix(q)
    np.testing.assert_allclose(rot.rot6d_to_matrix(rot.matrix_to_rot6d(R)), R, atol=1e-12)
    np.testing.assert_allclose(rot.quat_to_matrix(rot.matrix_to_quat(R)), R, atol=1e-12)


def test_torch_and_numpy_agree_batched():
    rng = np.random.default_rng(0)
    r6 = rng.normal(size=(5, 7, 6))
    R_np = rot.rot6d_to_matrix(r6)
    R_t = rot.rot6d_to_matrix(torch.tensor(r6))
    np.testing.assert_allclose(R_t.numpy(), R_np, atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_rot6d(R_t).numpy(), rot.matrix_to_rot6d(R_np), atol=1e-12)


def test_degenerate_inputs_are_detected():
    assert rot.rot6d_degeneracy(np.zeros(6)) == 0.0
    assert rot.rot6d_degeneracy(np.array([1, 0, 0, 2, 0, 0.0])) < rot.DEGENERATE_EPS  # parallel columns
    assert rot.rot6d_degeneracy(rot.identity_rot6d()) == 1.0


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, (3,), elements=st.floats(-3, 3)))
def test_rpy_matches_pinocchio(rpy):
    np.testing.assert_allclose(rot.rpy_to_matrix(rpy), pin.rpy.rpyToMatrix(*rpy), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, (3,), elements=st.floats(-1, 1)), st.floats(0.0, 3.1))
def test_rotation_angle_recovers_axis_angle(axis, angle):
    if np.linalg.norm(axis) < 1e-3:
        return
    R = rot.axis_angle_to_matrix(axis, angle)
    assert abs(rot.rotation_angle(R) - angle) < 1e-9
    assert abs(rot.rotation_error(np.eye(3), R) - angle) < 1e-9


def test_quat_multiply_composes_rotations():
    a = rot.matrix_to_quat(rot.axis_angle_to_matrix([0, 0, 1], 0.4))
    b = rot.matrix_to_quat(rot.axis_angle_to_matrix([1, 0, 0], -1.1))
    np.testing.assert_allclose(rot.quat_to_matrix(rot.quat_multiply(a, b)), rot.quat_to_matrix(a) @ rot.quat_to_matrix(b), atol=1e-12)


def test_wrap_angle_folds_into_half_open_interval():
    import pytest

    from cortex_sdk.control.rotations import wrap_angle

    assert wrap_angle(np.pi / 2, np.pi) == pytest.approx(-np.pi / 2)  # [-pi/2, pi/2): +pi/2 is its half-turned twin
    assert wrap_angle(np.radians(175.0), np.pi) == pytest.approx(np.radians(-5.0))
    np.testing.assert_allclose(wrap_angle(np.array([3 * np.pi, -0.1])), [-np.pi, -0.1])
