"""Pose factors against the independent oracle (tests/oracle.py): its noise-free measurements,
and its central differences on the manifold for the analytic Jacobians (issue 3)."""

from __future__ import annotations

import gtsam
import numpy as np
import oracle
import pytest
from conftest import analytic_jacobian, numerical_jacobian, random_errors

import spherical_calib as sc
from factors import keys
from factors.mechanism import FreeSubset, MechanismModel
from factors.noise import gaussian, robust, robust_weight
from factors.pose_factor import PoseBatch, parameter_prior, pose_factor, pose_residuals
from spherical_calib.kinematics.mechanism import FiveBar
from spherical_calib.kinematics.observation import predict
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target

#: Oracle columns [errors (14), T_cam_base [dt; dr], T_M_target [dt; dr]] -> GTSAM's order
#: [errors, T_cam_base [dr; dt], T_M_target [dr; dt]] (Pose3 tangent: rotation first).
ORACLE_TO_GTSAM = np.r_[np.arange(14), 14 + np.r_[3:6, 0:3], 20 + np.r_[3:6, 0:3]]


def _oracle_poses(q, e, X, Y):
    return np.array([oracle.observe(qk, e, X, Y) for qk in q])


#: Near the five-bar's singularity (joint axes z1 and z3 nearly parallel at q1 = q5 = 90 deg):
#: at 85 deg the sensitivity is about 8 times its size inside the workspace.
NEAR_SINGULAR_Q = np.radians([[85.0, 85.0], [84.0, 86.0], [86.0, 84.5]])


@pytest.mark.parametrize(
    ("perturbation", "near_singular"),
    [(0.2, False), (1e-7, False), (0.01, True)],
    ids=["random point", "near-zero residual (Log's 0/0 branch)", "near-singular configuration"],
)
def test_pose_factor_jacobians_match_oracle_differences(rng, perturbation, near_singular):
    """The factor's analytic Jacobian against central differences of the oracle's residual
    [t_pred - t_meas; Log(R_pred R_meas^T)] (its own kinematics, SciPy's log), poses perturbed
    in the body chart that GTSAM's Pose3 retract uses along each tangent axis."""
    q = NEAR_SINGULAR_Q if near_singular else rng.uniform(-0.7, 0.7, (3, 2))
    e = random_errors(rng)
    X, Y = default_T_cam_base(), default_T_M_target()
    meas = _oracle_poses(q, e, X, Y)
    batch = PoseBatch(FiveBar(), q, meas)
    e_lin = e + perturbation * random_errors(rng)
    X_lin = gtsam.Pose3(X).retract(rng.normal(0, perturbation, 6)).matrix()
    Y_lin = gtsam.Pose3(Y).retract(rng.normal(0, perturbation, 6)).matrix()
    values = gtsam.Values()
    values.insert(keys.ERRORS, e_lin)
    values.insert(keys.CAM_BASE, gtsam.Pose3(X_lin))
    values.insert(keys.M_TARGET, gtsam.Pose3(Y_lin))
    unit = gtsam.noiseModel.Unit.Create(6)  # so the linearised Jacobian is the unwhitened one
    for k in range(len(q)):
        Ja = analytic_jacobian(pose_factor(batch, k, unit), values)
        Jn = oracle.observation_jacobian(q[k], e_lin, X_lin, Y_lin, T_meas=meas[k])
        assert Ja.shape == (6, 26)
        np.testing.assert_allclose(Ja, Jn[:, ORACLE_TO_GTSAM], atol=1e-7 * np.abs(Jn).max())


def test_pure_residual_is_zero_at_truth(rng):
    """Noise-free measurements from the oracle: the residual at the truth is rounding only."""
    q = rng.uniform(-0.7, 0.7, (6, 2))
    e = random_errors(rng)
    X, Y = default_T_cam_base(), default_T_M_target()
    r = pose_residuals(FiveBar(), e, X, Y, q, _oracle_poses(q, e, X, Y), jacobians=False)
    assert r.shape == (6, 6)
    np.testing.assert_allclose(r, 0.0, atol=1e-9)
    # ... and it sees a 1 µm / 1 µrad change of the truth.
    r = pose_residuals(FiveBar(), e, X, Y, q, _oracle_poses(q, e + 1e-6, X, Y), jacobians=False)
    assert np.max(np.abs(r)) > 1e-7


def test_batch_cache_evaluates_once_per_point(rng):
    q = rng.uniform(-0.7, 0.7, (5, 2))
    X, Y = default_T_cam_base(), default_T_M_target()
    batch = PoseBatch(FiveBar(), q, predict(X, sc.platform_pose(q), Y))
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
    model = FreeSubset(FiveBar(), free, e)
    assert isinstance(model, MechanismModel) and model.n_params == 12
    q = rng.uniform(-0.7, 0.7, (3, 2))
    T, J = model.pose_and_jacobian(e[free], q)
    assert T.shape == (3, 4, 4) and J.shape == (3, 6, 12)
    for k in range(3):
        np.testing.assert_allclose(T[k], oracle.platform_pose(q[k], e), atol=1e-12)
        np.testing.assert_allclose(J[k], oracle.sensitivity_fd(q[k], e)[:, free], atol=1e-7)


def test_prior_factor_jacobian(rng):
    """The prior e[[2, 5]] ~ N(0, (1e-3, 2e-3)): whitened error and Jacobian in closed form."""
    f = parameter_prior([2, 5], [0.0, 0.0], [1e-3, 2e-3], 14)
    e = rng.normal(0, 1e-3, 14)
    values = gtsam.Values()
    values.insert(keys.ERRORS, e)
    expected = np.zeros((2, 14))
    expected[0, 2], expected[1, 5] = 1 / 1e-3, 1 / 2e-3
    A, b = f.linearize(values).jacobian()
    np.testing.assert_allclose(A, expected, rtol=1e-12)
    np.testing.assert_allclose(-b, [e[2] / 1e-3, e[5] / 2e-3], rtol=1e-12)
    np.testing.assert_allclose(
        analytic_jacobian(f, values), numerical_jacobian(f, values) * [[1e3], [5e2]], rtol=1e-6
    )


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


def test_a_tiny_correlated_covariance_keeps_its_correlations():
    """A PnP-like pose covariance (entries ~1e-14 m^2, correlated): the noise model's whitened
    norm is r^T C^-1 r (GTSAM's default "smart" construction would judge it diagonal and
    drop the correlations: a factor 2 off here)."""
    from factors.noise import full_covariance, gaussian

    rng = np.random.default_rng(0)
    s = np.array([2e-7, 2e-7, 2e-6, 1.3e-5, 1.3e-5, 8e-6])
    A = rng.normal(size=(6, 6))
    corr = A @ A.T + 0.5 * np.eye(6)
    corr /= np.sqrt(np.outer(np.diag(corr), np.diag(corr)))
    C = corr * np.outer(s, s)
    for _ in range(5):
        r = rng.multivariate_normal(np.zeros(6), C)
        exact = r @ np.linalg.solve(C, r)
        for model in (full_covariance(C), gaussian(covariance=C)):
            assert np.sum(model.whiten(r) ** 2) == pytest.approx(exact, rel=1e-9)
