"""Calibration core against known truth from the independent oracle simulator (issue 3)."""

from __future__ import annotations

import dataclasses

import numpy as np
import oracle
import pytest

from spherical_calib.api import calibrate
from spherical_calib.calibration import prepare, solve_factor_graph, solve_first_order
from spherical_calib.calibration.handeye import robot_world_hand_eye
from spherical_calib.exceptions import InputError
from spherical_calib.io.observations import Observations, read_observations
from spherical_calib.kinematics.geometry import IS_LENGTH, PARAMETER_NAMES, ErrorParameters
from spherical_calib.kinematics.identifiability import stacked_jacobian, whitening
from spherical_calib.kinematics.lie import pose_inverse, so3_log
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target, workspace_grid
from spherical_calib.montecarlo import monte_carlo
from spherical_calib.simulation import Device

SIGMA_T, SIGMA_R = 20e-6, 1e-4


@pytest.fixture(scope="module")
def truth_errors() -> np.ndarray:
    rng = np.random.default_rng(7)
    return rng.normal(0, 1, 14) * np.where(IS_LENGTH, 3e-4, np.radians(0.3))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory, truth_errors):
    """64 poses on a grid over +-40 deg, written by the oracle (an independent simulator)."""
    path = tmp_path_factory.mktemp("sim") / "observations.csv"
    truth = oracle.simulate_observations_csv(
        path, workspace_grid(8), truth_errors, default_T_cam_base(), default_T_M_target(),
        SIGMA_T, SIGMA_R, np.random.default_rng(11),
    )  # fmt: skip
    return path, truth


def _pose_z(T_est, T_true, cov6):
    """z-scores of a pose error in the package's body tangent [dt; dr]."""
    D = pose_inverse(T_true) @ T_est
    xi = np.concatenate([T_true[:3, :3].T @ (T_est[:3, 3] - T_true[:3, 3]), so3_log(D[:3, :3])])
    return xi / np.sqrt(np.diag(cov6))


@pytest.mark.parametrize("method", ["factor-graph", "first-order"])
def test_recovers_truth_within_reported_sigmas(simulated, truth_errors, method):
    path, truth = simulated
    res = calibrate(path, method)
    assert res.converged
    z = (res.errors.vector - truth_errors) / res.sigma
    assert np.max(np.abs(z)) < 4.0, dict(zip(PARAMETER_NAMES, z.round(2), strict=True))
    assert (
        np.max(np.abs(_pose_z(res.T_cam_base, truth.T_cam_base, res.covariance[14:20, 14:20]))) < 4
    )
    assert np.max(np.abs(_pose_z(res.T_M_target, truth.T_M_target, res.covariance[20:, 20:]))) < 4
    # The calibration explains the data to the noise level.
    assert 0.8 < res.info["chi2_per_dof"] < 1.2
    assert res.residuals_after.rms_position_um() < res.residuals_before.rms_position_um()
    assert res.outliers == ()


def test_methods_agree_on_noise_free_data(truth_errors):
    q = workspace_grid(8)
    T = np.array([oracle.observe(qk, truth_errors, default_T_cam_base(), default_T_M_target())
                  for qk in q])  # fmt: skip
    problem = prepare(Observations.from_arrays(q, T), sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    fg, fo = solve_factor_graph(problem), solve_first_order(problem)
    assert fg.converged and fo.converged
    np.testing.assert_allclose(fg.errors.vector, truth_errors, atol=1e-9)
    np.testing.assert_allclose(fo.errors.vector, fg.errors.vector, atol=1e-9)
    np.testing.assert_allclose(fo.T_cam_base, fg.T_cam_base, atol=1e-9)


def test_marginal_covariance_is_the_gauss_newton_inverse(simulated):
    path, _ = simulated
    res = calibrate(path)
    obs = read_observations(path)
    A = stacked_jacobian(obs.q, res.T_cam_base, res.T_M_target, res.errors)
    A = (whitening(SIGMA_T, SIGMA_R, n=len(obs)) @ A).reshape(-1, 26)
    cov = np.linalg.inv(A.T @ A)
    np.testing.assert_allclose(res.covariance, cov, rtol=1e-4, atol=1e-6 * np.abs(cov).max())


def test_fixed_and_prior_parameters(simulated, truth_errors):
    path, _ = simulated
    fixed = calibrate(path, fix=["dd1", "dd5"])
    assert fixed.errors.vector[1] == 0.0 and fixed.errors.vector[11] == 0.0
    assert fixed.sigma[1] == 0.0 and fixed.sigma[11] == 0.0
    assert fixed.fixed == ("dd1", "dd5")
    free = calibrate(path)
    prior = calibrate(path, prior_sigma={"dd1": 1e-6})
    # A tight prior pins dd1 near 0 and shrinks its sigma below the prior's.
    assert abs(prior.errors.vector[1]) < 3e-6 and prior.sigma[1] < 1e-6 < free.sigma[1]
    with pytest.raises(InputError, match="unknown parameter"):
        calibrate(path, fix=["dd9"])


def test_every_pose_the_same_is_refused(tmp_path, truth_errors):
    q = np.tile(np.radians([[10.0, -5.0]]), (20, 1))
    path = tmp_path / "same.csv"
    oracle.simulate_observations_csv(path, q, truth_errors, default_T_cam_base(),
                                     default_T_M_target(), SIGMA_T, SIGMA_R,
                                     np.random.default_rng(0))  # fmt: skip
    with pytest.raises(InputError, match="cannot determine") as info:
        calibrate(path)
    assert "same.csv" in str(info.value) and "--fix" in str(info.value)


def test_closed_form_hand_eye_matches_opencv(rng):
    """Our numpy AX = XB initialiser against OpenCV's robot-world/hand-eye (Shah)."""
    cv2 = pytest.importorskip("cv2")
    q = workspace_grid(6)
    device = Device(ErrorParameters.zero())
    A = device.T_cam_target(q)
    from spherical_calib import platform_pose

    B = platform_pose(q)
    X, Y = robot_world_hand_eye(A, B)
    np.testing.assert_allclose(X, device.T_cam_base, atol=1e-9)
    np.testing.assert_allclose(Y, device.T_M_target, atol=1e-9)
    # Eye-to-hand in OpenCV's eye-in-hand terms: its fixed "world" is our camera and its moving
    # "camera" our target, so A = world2cam = T_T_C, B = base2gripper = T_M_0, and it returns
    # base2world = T_C_0 and gripper2cam = T_T_M.
    Ai, Bi = pose_inverse(A), pose_inverse(B)
    R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
        list(Ai[:, :3, :3]), list(Ai[:, :3, 3:4]), list(Bi[:, :3, :3]), list(Bi[:, :3, 3:4]),
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    )  # fmt: skip
    np.testing.assert_allclose(R_b2w, X[:3, :3], atol=1e-6)
    np.testing.assert_allclose(t_b2w[:, 0], X[:3, 3], atol=1e-6)
    np.testing.assert_allclose(R_g2c, pose_inverse(Y)[:3, :3], atol=1e-6)


@pytest.fixture(scope="module")
def oracle_truth(truth_errors):
    """Noise-free poses of the 64-pose grid from the independent oracle."""
    X, Y = default_T_cam_base(), default_T_M_target()
    return np.array([oracle.observe(qk, truth_errors, X, Y) for qk in workspace_grid(8)])


def _mc(truth_errors, oracle_truth, n_draws, **kw):
    device = Device(ErrorParameters(truth_errors))
    return monte_carlo(device, workspace_grid(8), SIGMA_T, SIGMA_R, n_draws=n_draws, seed=3,
                       n_jobs=1, T_cam_target_true=oracle_truth, **kw).summary()  # fmt: skip


def test_efficiency_and_honest_uncertainty_small(truth_errors, oracle_truth):
    """Issue 3's accuracy targets at a small size (the benchmark runs them at full size)."""
    s = _mc(truth_errors, oracle_truth, 24)
    for m in ("factor-graph", "first-order"):
        assert s[m]["mean_nse"] <= 1.2 + 0.25  # mean of 24 draws: std about 0.08 around 1
        assert abs(s[m]["mean_nees"] - 1.0) < 0.3
        assert s[m]["sigma_over_crb_max_dev"] < 0.10


def test_robust_solve_names_the_outliers(truth_errors, oracle_truth):
    s = _mc(truth_errors, oracle_truth, 8, robust="huber", n_outliers=4)
    for m in ("factor-graph", "first-order"):
        assert s[m]["outliers_found"] == 1.0
        assert s[m]["mean_nse"] <= 2.0


@pytest.mark.slow
def test_efficiency_full_size(truth_errors, oracle_truth):
    s = _mc(truth_errors, oracle_truth, 400)
    for m in ("factor-graph", "first-order"):
        assert s[m]["mean_nse"] <= 1.2
        assert abs(s[m]["mean_nees"] - 1.0) < 0.1
        assert s[m]["sigma_over_crb_max_dev"] < 0.10


def test_result_json_has_the_spec_keys(simulated):
    path, _ = simulated
    d = calibrate(path).to_json_dict()
    for key in ("method", "converged", "iterations", "error_parameters", "covariance",
                "T_cam_base", "T_M_target", "residuals", "outliers"):  # fmt: skip
        assert key in d
    assert list(d["error_parameters"]) == list(PARAMETER_NAMES)
    assert d["covariance"]["order"][:14] == list(PARAMETER_NAMES)
    assert np.array(d["covariance"]["matrix"]).shape == (26, 26)
    assert np.array(d["T_cam_base"]["matrix"]).shape == (4, 4)


def test_first_order_plain_update_is_slow_but_reported(simulated):
    path, _ = simulated
    problem = prepare(read_observations(path))
    plain = solve_first_order(problem, update="plain", max_iterations=20)
    assert not plain.converged and plain.iterations == 20
    assert dataclasses.asdict(plain)["method"] == "first-order"
