"""Lie-group helpers against SciPy's rotations, over the whole ball including the angles near pi.

Rotation vectors are drawn as an axis times an angle, the angle either uniform in [0, pi] or
``pi - delta`` with delta log-uniform down to 1e-15, so that the neighbourhood of pi (where the
antisymmetric part of R vanishes and the log must take the axis from elsewhere) is tested as
densely as the rest.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from spherical_calib.kinematics.lie import (
    matrix_to_quat,
    quat_to_matrix,
    so3_exp,
    so3_left_jacobian_inverse,
    so3_log,
)

axes = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array).filter(lambda a: a @ a > 1e-2)
angles = st.one_of(
    st.floats(0.0, np.pi),
    st.floats(-15.0, 0.0).map(lambda e: np.pi - 10.0**e),  # pi - delta, delta in [1e-15, 1]
    st.just(np.pi),
)


def _rotvec(axis: np.ndarray, angle: float) -> np.ndarray:
    return axis / np.linalg.norm(axis) * angle


@settings(max_examples=300, deadline=None)
@given(axis=axes, angle=angles)
def test_exp_log_round_trip_including_near_pi(axis, angle):
    phi = _rotvec(axis, angle)
    R = so3_exp(phi)
    np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
    log = so3_log(R)
    if angle < np.pi - 1e-12:
        np.testing.assert_allclose(log, phi, atol=1e-14)
    else:  # at pi, +axis and -axis are the same rotation
        assert min(np.abs(log - phi).max(), np.abs(log + phi).max()) < 1e-11
    np.testing.assert_allclose(so3_exp(log), R, atol=1e-15)
    assert np.linalg.norm(log) <= np.pi + 1e-15


@settings(max_examples=200, deadline=None)
@given(axis=axes, angle=angles)
def test_log_matches_scipy(axis, angle):
    R = Rotation.from_rotvec(_rotvec(axis, angle)).as_matrix()
    ours, ref = so3_log(R), Rotation.from_matrix(R).as_rotvec()
    if angle < np.pi - 1e-12:
        np.testing.assert_allclose(ours, ref, atol=1e-14)
    else:
        assert min(np.abs(ours - ref).max(), np.abs(ours + ref).max()) < 1e-11


@settings(max_examples=100, deadline=None)
@given(axis=axes, angle=st.floats(np.pi + 1e-9, 2 * np.pi - 1e-6))
def test_log_wraps_angles_beyond_pi(axis, angle):
    """Exp of an angle beyond pi is the rotation by 2 pi - angle about the opposite axis."""
    phi = _rotvec(axis, angle)
    wrapped = _rotvec(axis, angle - 2 * np.pi)
    np.testing.assert_allclose(so3_log(so3_exp(phi)), wrapped, atol=1e-13)


@settings(max_examples=300, deadline=None)
@given(axis=axes, angle=angles)
def test_quaternion_matches_scipy_including_near_pi(axis, angle):
    R = Rotation.from_rotvec(_rotvec(axis, angle)).as_matrix()
    q = matrix_to_quat(R)
    ref = Rotation.from_matrix(R).as_quat(scalar_first=True)
    assert q[0] >= 0.0 and abs(np.linalg.norm(q) - 1.0) < 1e-15
    # q and -q are the same rotation; w >= 0 fixes the sign except where w is ~0 (at pi).
    assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-15
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix(ref), R, atol=1e-15)


def test_batched_shapes_and_values():
    rng = np.random.default_rng(3)
    phi = rng.normal(size=(4, 5, 3))
    phi[0, 0] = [0.0, 0.0, np.pi - 1e-9]  # one near pi in the batch
    phi[0, 1] = 0.0  # and the identity
    R = so3_exp(phi)
    assert R.shape == (4, 5, 3, 3)
    ref = Rotation.from_rotvec(phi.reshape(-1, 3)).as_rotvec().reshape(phi.shape)
    np.testing.assert_allclose(so3_log(R), ref, atol=1e-14)
    assert matrix_to_quat(R).shape == (4, 5, 4)


@settings(max_examples=60, deadline=None)
@given(
    axis=axes, angle=st.one_of(st.floats(0.0, np.pi - 1e-3), st.floats(np.pi - 0.1, np.pi - 1e-3))
)
def test_left_jacobian_inverse_matches_differences(axis, angle):
    """J_l^-1(phi) = d Log(Exp(d) Exp(phi)) / d d at 0, also within 1e-3 of pi."""
    phi = _rotvec(axis, angle)
    h = 1e-7
    R = so3_exp(phi)
    num = np.stack(
        [(so3_log(so3_exp(h * e) @ R) - so3_log(so3_exp(-h * e) @ R)) / (2 * h) for e in np.eye(3)],
        axis=-1,
    )
    np.testing.assert_allclose(so3_left_jacobian_inverse(phi), num, atol=1e-6)
