"""Lie-group helpers: round trips and the left Jacobian inverse."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from spherical_calib.kinematics.lie import (
    matrix_to_quat,
    quat_to_matrix,
    so3_exp,
    so3_left_jacobian_inverse,
    so3_log,
)

vec3 = arrays(np.float64, 3, elements=st.floats(-3.0, 3.0))


@settings(max_examples=200, deadline=None)
@given(phi=vec3)
def test_exp_log_quat_round_trip(phi):
    if np.linalg.norm(phi) > np.pi - 1e-3:
        phi = phi / np.linalg.norm(phi) * (np.pi - 1e-3)
    R = so3_exp(phi)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(so3_log(R), phi, atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(phi=vec3)
def test_left_jacobian_inverse_matches_differences(phi):
    h = 1e-6
    R = so3_exp(phi)
    num = np.stack(
        [(so3_log(so3_exp(h * e) @ R) - so3_log(so3_exp(-h * e) @ R)) / (2 * h) for e in np.eye(3)],
        axis=-1,
    )
    if np.linalg.norm(phi) < np.pi - 0.1:
        np.testing.assert_allclose(so3_left_jacobian_inverse(phi), num, atol=1e-6)


def test_log_near_pi():
    phi = np.array([0.0, 0.0, np.pi - 1e-7])
    np.testing.assert_allclose(np.abs(so3_log(so3_exp(phi))), np.abs(phi), atol=1e-6)
