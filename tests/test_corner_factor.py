"""Corner-level factors against independent references (issue 4): OpenCV's projectPoints (its
pixels and its analytic Jacobian) and the oracle's kinematics (tests/oracle.py)."""

from __future__ import annotations

import cv2
import gtsam
import numpy as np
import oracle
import pytest
from conftest import analytic_jacobian, random_errors

from factors import keys
from factors.camera import intrinsics_vector, pixel_from_camera_point
from factors.corner_factor import CornerBatch, corner_factor, corner_residuals
from spherical_calib.kinematics.mechanism import FiveBar
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target

K = np.array([[2600.0, 0.0, 640.0], [0.0, 2600.0, 512.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.15, 0.1, 0.001, -0.0015, 0.02])


def test_projection_matches_opencv(rng):
    P = np.c_[rng.uniform(-0.04, 0.04, (30, 2)), rng.uniform(0.2, 0.3, 30)]
    uv = pixel_from_camera_point(P, intrinsics_vector(K, DIST))
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, DIST)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)


def test_projection_jacobians_match_opencv(rng):
    """Our analytic d pixel / d point and d pixel / d intrinsics against OpenCV's own analytic
    Jacobian of projectPoints (columns rvec, tvec, fx fy, cx cy, k1 k2 p1 p2 k3); with a zero
    pose d / d tvec is d / d point."""
    k = intrinsics_vector(K, DIST)
    P = np.c_[rng.uniform(-0.04, 0.04, (10, 2)), rng.uniform(0.2, 0.3, 10)]
    _, D_p, D_k = pixel_from_camera_point(P, k, jacobians=True)
    for i in range(len(P)):
        _, jac = cv2.projectPoints(P[i : i + 1], np.zeros(3), np.zeros(3), K, DIST)
        np.testing.assert_allclose(D_p[i], jac[:, 3:6], rtol=1e-9, atol=1e-9 * np.abs(jac).max())
        np.testing.assert_allclose(D_k[i], jac[:, 6:15], rtol=1e-9, atol=1e-9 * np.abs(jac).max())


GRID = np.stack(np.meshgrid(np.arange(7), np.arange(5)), -1).reshape(-1, 2) * 0.004
POINTS_T = np.c_[GRID, np.zeros(len(GRID))]
"""Corners of a 7 x 5 grid of 4 mm in the target frame {T}, m. Shape (35, 3)."""


def _opencv_pixels(T_cam_target: np.ndarray, K_: np.ndarray = K, dist=DIST) -> np.ndarray:
    """cv2.projectPoints of the target corners seen at T_cam_target, pixels (35, 2)."""
    rvec, _ = cv2.Rodrigues(T_cam_target[:3, :3])
    uv, _ = cv2.projectPoints(POINTS_T, rvec, T_cam_target[:3, 3], K_, dist)
    return uv.reshape(-1, 2)


def _batch(rng, refine=False, n=3):
    """Noise-free pixels of n pictures: the oracle's T_cam_target and OpenCV's projection."""
    q = rng.uniform(-0.6, 0.6, (n, 2))
    picture = np.repeat(np.arange(n), len(POINTS_T))
    points = np.tile(POINTS_T, (n, 1))
    e = random_errors(rng)
    X, Y = default_T_cam_base(), default_T_M_target()
    pixels = np.concatenate([_opencv_pixels(oracle.observe(qk, e, X, Y)) for qk in q])
    k = intrinsics_vector(K, DIST)
    return CornerBatch(FiveBar(), q, picture, points, pixels, k, refine), e, X, Y, k


#: Oracle columns [errors, T_cam_base [dt; dr], T_M_target [dt; dr]] -> GTSAM's [dr; dt].
ORACLE_TO_GTSAM = np.r_[np.arange(14), 14 + np.r_[3:6, 0:3], 20 + np.r_[3:6, 0:3]]


def _oracle_numerical_jacobian(q, e, X, Y, k, pixels, refine):
    """Central differences of cv2.projectPoints(oracle pose) - pixels over the unknowns."""
    K_ = np.array([[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]])
    J = oracle.observation_derivative(
        q, e, X, Y, lambda T: (_opencv_pixels(T, K_, k[4:]) - pixels).ravel()
    )[:, ORACLE_TO_GTSAM]
    if not refine:
        return J
    T = oracle.observe(q, e, X, Y)
    cols = []
    for i in range(9):
        h = 1e-6 * max(abs(k[i]), 1.0)
        kp, km = k.copy(), k.copy()
        kp[i] += h
        km[i] -= h
        fp, fm = (
            _opencv_pixels(T, np.array([[c[0], 0, c[2]], [0, c[1], c[3]], [0, 0, 1.0]]), c[4:])
            for c in (kp, km)
        )
        cols.append((fp - fm).ravel() / (2 * h))
    return np.c_[J, np.stack(cols, -1)]


@pytest.mark.parametrize("perturbation", [0.05, 1e-7], ids=["random point", "near-zero residual"])
@pytest.mark.parametrize("refine", [False, True], ids=["fixed intrinsics", "refined intrinsics"])
def test_corner_factor_jacobians_match_oracle_and_opencv_differences(rng, perturbation, refine):
    batch, e, X, Y, k = _batch(rng, refine)
    e_lin = e + perturbation * random_errors(rng)
    X_lin = gtsam.Pose3(X).retract(rng.normal(0, perturbation, 6)).matrix()
    Y_lin = gtsam.Pose3(Y).retract(rng.normal(0, perturbation, 6)).matrix()
    k_lin = k * (1 + perturbation * rng.normal(0, 0.01, 9)) if refine else k
    values = gtsam.Values()
    values.insert(keys.ERRORS, e_lin)
    values.insert(keys.CAM_BASE, gtsam.Pose3(X_lin))
    values.insert(keys.M_TARGET, gtsam.Pose3(Y_lin))
    if refine:
        values.insert(keys.INTRINSICS, k_lin)
    for i in range(len(batch.joints)):
        s = batch.slices[i]
        f = corner_factor(batch, i, gtsam.noiseModel.Unit.Create(2 * (s.stop - s.start)))
        Ja = analytic_jacobian(f, values)
        Jn = _oracle_numerical_jacobian(
            batch.joints[i], e_lin, X_lin, Y_lin, k_lin, batch.pixels[s], refine
        )
        assert Ja.shape == Jn.shape == (2 * (s.stop - s.start), 26 + 9 * refine)
        np.testing.assert_allclose(Ja, Jn, rtol=1e-5, atol=1e-6 * np.abs(Jn).max())


def test_corner_residual_zero_at_truth(rng):
    """Pixels from the oracle's poses and OpenCV's projection: zero residual at the truth."""
    batch, e, X, Y, k = _batch(rng)
    r = corner_residuals(FiveBar(), e, X, Y, k, batch.joints, batch.picture,
                         batch.points_target, batch.pixels, jacobians=False)  # fmt: skip
    assert r.shape == (3 * len(POINTS_T), 2)
    np.testing.assert_allclose(r, 0.0, atol=1e-9)
    # ... and a 10 µrad change of dtheta1 moves the pixels by ~1e-3 px, far above that floor.
    e_moved = e + 1e-5 * np.eye(14)[0]
    r = corner_residuals(FiveBar(), e_moved, X, Y, k, batch.joints, batch.picture,
                         batch.points_target, batch.pixels, jacobians=False)  # fmt: skip
    assert np.max(np.abs(r)) > 1e-3
