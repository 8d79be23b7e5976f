"""Factors: analytic Jacobians against central differences on the manifold (issue 3)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from conftest import analytic_jacobian, numerical_jacobian, random_errors

import spherical_calib as sc
from factors import keys
from factors.mechanism import FreeSubset, MechanismModel
from factors.noise import gaussian, robust, robust_weight
from factors.pose_factor import PoseBatch, parameter_prior, pose_factor, pose_residuals
from spherical_calib.kinematics.mechanism import FiveBar as FiveBarModel
from spherical_calib.kinematics.observation import predict
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target


@pytest.mark.parametrize("perturbation", [0.2, 1e-7], ids=["random point", "near identity"])
def test_pose_factor_jacobians_match_numerical(rng, perturbation):
    q = rng.uniform(-0.7, 0.7, (4, 2))
    e = random_errors(rng)
    X, Y = default_T_cam_base(), default_T_M_target()
    meas = predict(X, sc.platform_pose(q, e), Y)
    batch = PoseBatch(FiveBarModel(), q, meas)
    values = gtsam.Values()
    values.insert(keys.ERRORS, e + perturbation * random_errors(rng))
    values.insert(keys.CAM_BASE, gtsam.Pose3(X).retract(rng.normal(0, perturbation, 6)))
    values.insert(keys.M_TARGET, gtsam.Pose3(Y).retract(rng.normal(0, perturbation, 6)))
    # Unit noise so that the linearised Jacobian is the unwhitened one.
    unit = gtsam.noiseModel.Unit.Create(6)
    for k in range(len(q)):
        f = pose_factor(batch, k, unit)
        Ja, Jn = analytic_jacobian(f, values), numerical_jacobian(f, values)
        assert Ja.shape == (6, 26)
        np.testing.assert_allclose(Ja, Jn, atol=1e-7 * np.abs(Jn).max())


def test_pure_residual_is_zero_at_truth(rng):
    q = rng.uniform(-0.7, 0.7, (6, 2))
    e = random_errors(rng)
    X, Y = default_T_cam_base(), default_T_M_target()
    meas = predict(X, sc.platform_pose(q, e), Y)
    r = pose_residuals(FiveBarModel(), e, X, Y, q, meas, jacobians=False)
    np.testing.assert_allclose(r, 0.0, atol=1e-14)


def test_batch_cache_evaluates_once_per_point(rng):
    q = rng.uniform(-0.7, 0.7, (5, 2))
    X, Y = default_T_cam_base(), default_T_M_target()
    batch = PoseBatch(FiveBarModel(), q, predict(X, sc.platform_pose(q), Y))
    graph = gtsam.NonlinearFactorGraph()
    for k in range(5):
        graph.add(pose_factor(batch, k, gaussian(1e-5, 1e-4)))
    values = gtsam.Values()
    values.insert(keys.ERRORS, np.zeros(14))
    values.insert(keys.CAM_BASE, gtsam.Pose3(X))
    values.insert(keys.M_TARGET, gtsam.Pose3(Y))
    graph.linearize(values)
    graph.error(values)
    assert batch.evaluations == 1


def test_free_subset_model(rng):
    e = random_errors(rng)
    free = np.ones(14, bool)
    free[[1, 11]] = False
    model = FreeSubset(FiveBarModel(), free, e)
    assert isinstance(model, MechanismModel) and model.n_params == 12
    q = rng.uniform(-0.7, 0.7, (3, 2))
    T, J = model.pose_and_jacobian(e[free], q)
    np.testing.assert_allclose(T, sc.platform_pose(q, e), atol=1e-15)
    np.testing.assert_allclose(J, sc.sensitivity(q, e)[..., free], atol=1e-15)


def test_prior_factor_jacobian(rng):
    f = parameter_prior([2, 5], [0.0, 0.0], [1e-3, 2e-3], 14)
    values = gtsam.Values()
    values.insert(keys.ERRORS, rng.normal(0, 1e-3, 14))
    np.testing.assert_allclose(analytic_jacobian(f, values) * [[1e-3], [2e-3]],
                               numerical_jacobian(f, values), atol=1e-9)  # fmt: skip


def test_noise_models_whiten_as_documented():
    cov = np.diag([1e-10, 4e-10, 9e-10, 1e-8, 1e-8, 4e-8])
    n = gaussian(covariance=cov)
    r = np.array([1e-5, 2e-5, 3e-5, 1e-4, 1e-4, 2e-4])
    np.testing.assert_allclose(n.whiten(r), np.ones(6), rtol=1e-12)
    iso = gaussian(1e-5, 1e-4)
    np.testing.assert_allclose(iso.whiten(r), [1, 2, 3, 1, 1, 2], rtol=1e-12)
    with pytest.raises(ValueError):
        robust(iso, "tukey")
    # Huber leaves small residuals alone and down-weights large ones as k / |r|.
    np.testing.assert_allclose(robust_weight(np.array([1.0, 100.0]), "huber", 4.1), [1.0, 0.41])
