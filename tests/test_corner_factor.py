"""Corner-level factors: camera model and analytic Jacobians against numerical ones (issue 4)."""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np
import pytest
from conftest import analytic_jacobian, numerical_jacobian, random_errors

import spherical_calib as sc
from factors import keys
from factors.camera import intrinsics_vector, pixel_from_camera_point
from factors.corner_factor import CornerBatch, corner_factor, corner_residuals
from spherical_calib.kinematics.mechanism import FiveBar as FiveBarModel
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target

K = np.array([[2600.0, 0.0, 640.0], [0.0, 2600.0, 512.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.15, 0.1, 0.001, -0.0015, 0.02])


def test_projection_matches_opencv(rng):
    cv2 = pytest.importorskip("cv2")
    P = np.c_[rng.uniform(-0.04, 0.04, (30, 2)), rng.uniform(0.2, 0.3, 30)]
    uv = pixel_from_camera_point(P, intrinsics_vector(K, DIST))
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, DIST)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)


def test_projection_jacobians(rng):
    k = intrinsics_vector(K, DIST)
    P = np.c_[rng.uniform(-0.04, 0.04, (10, 2)), rng.uniform(0.2, 0.3, 10)]
    _, D_p, D_k = pixel_from_camera_point(P, k, jacobians=True)
    h = 1e-7
    proj = partial(pixel_from_camera_point, intrinsics=k)
    num_p = np.stack([(proj(P + h * e) - proj(P - h * e)) / (2 * h) for e in np.eye(3)], -1)
    np.testing.assert_allclose(D_p, num_p, rtol=1e-6, atol=1e-6 * np.abs(D_p).max())
    steps = h * np.maximum(np.abs(k), 1.0)
    num_k = np.stack(
        [
            (pixel_from_camera_point(P, k + s * e) - pixel_from_camera_point(P, k - s * e))
            / (2 * s)
            for s, e in zip(steps, np.eye(9), strict=True)
        ],
        -1,
    )
    np.testing.assert_allclose(D_k, num_k, rtol=1e-5, atol=1e-6 * np.abs(D_k).max())


def _batch(rng, refine=False, n=3):
    q = rng.uniform(-0.6, 0.6, (n, 2))
    grid = np.stack(np.meshgrid(np.arange(7), np.arange(5)), -1).reshape(-1, 2) * 0.004
    pts = np.c_[grid, np.zeros(len(grid))]
    picture = np.repeat(np.arange(n), len(pts))
    points = np.tile(pts, (n, 1))
    e = random_errors(rng)
    X, Y = default_T_cam_base(), default_T_M_target()
    k = intrinsics_vector(K, DIST)
    zero = np.zeros((len(points), 2))
    r0 = corner_residuals(FiveBarModel(), e, X, Y, k, q, picture, points, zero, jacobians=False)
    pixels = r0 + rng.normal(0, 0.05, r0.shape)
    return CornerBatch(FiveBarModel(), q, picture, points, pixels, k, refine), e, X, Y, k


@pytest.mark.parametrize("perturbation", [0.05, 1e-7], ids=["random point", "near identity"])
@pytest.mark.parametrize("refine", [False, True], ids=["fixed intrinsics", "refined intrinsics"])
def test_corner_factor_jacobians(rng, perturbation, refine):
    batch, e, X, Y, k = _batch(rng, refine)
    values = gtsam.Values()
    values.insert(keys.ERRORS, e + perturbation * random_errors(rng))
    values.insert(keys.CAM_BASE, gtsam.Pose3(X).retract(rng.normal(0, perturbation, 6)))
    values.insert(keys.M_TARGET, gtsam.Pose3(Y).retract(rng.normal(0, perturbation, 6)))
    if refine:
        values.insert(keys.INTRINSICS, k * (1 + perturbation * rng.normal(0, 0.01, 9)))
    for i in range(len(batch.joints)):
        m = batch.slices[i].stop - batch.slices[i].start
        f = corner_factor(batch, i, gtsam.noiseModel.Unit.Create(2 * m))
        Ja, Jn = analytic_jacobian(f, values), numerical_jacobian(f, values)
        np.testing.assert_allclose(Ja, Jn, rtol=1e-5, atol=1e-6 * np.abs(Jn).max())


def test_corner_residual_zero_at_truth(rng):
    batch, e, X, Y, k = _batch(rng)
    r = corner_residuals(FiveBarModel(), e, X, Y, k, batch.joints, batch.picture,
                         batch.points_target, batch.pixels, jacobians=False)  # fmt: skip
    # The batch's pixels carry 0.05 px noise; the residual is exactly that noise.
    assert 0.02 < np.std(r) < 0.08
    assert sc.platform_pose(batch.joints, e).shape == (3, 4, 4)
