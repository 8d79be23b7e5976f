"""Calibration core against independent references: the oracle's simulator and its bound.

Everything the calibration is judged against here comes from ``tests/oracle.py`` (written from
the SPEC alone, numerical Jacobians, no package code): the observations, the truth and the
Cramér–Rao bound. The package is reached only through its public calibration API
(``calibrate``, ``prepare``, ``solve`` and the result's ``errors.vector``, ``covariance``,
``sigma``, ``T_cam_base``, ``T_M_target``, ``outliers``, ``converged``).

Statistical tolerances follow from the number of draws: for an honest covariance the NEES of
one draw is chi-square with k degrees of freedom, so the mean of NEES / k over D independent
draws has mean 1 and standard deviation sqrt(2 / (k D)); the tests allow 3 of those.
"""

from __future__ import annotations

import math

import numpy as np
import oracle
import pytest

from spherical_calib.api import calibrate
from spherical_calib.calibration import prepare, solve
from spherical_calib.calibration.handeye import robot_world_hand_eye
from spherical_calib.exceptions import InputError
from spherical_calib.io.observations import Observations, read_observations
from spherical_calib.kinematics.geometry import IS_LENGTH, PARAMETER_NAMES, ErrorParameters
from spherical_calib.kinematics.lie import pose_inverse
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target, workspace_grid
from spherical_calib.simulation import Device
from spherical_calib.validation.montecarlo import monte_carlo

SIGMA_T, SIGMA_R = 20e-6, 1e-4
METHODS = ("factor-graph", "first-order")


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


@pytest.fixture(scope="module")
def results(simulated):
    """Both methods' calibrations of the simulated file, under the oracle's model: the rows'
    noise and no per-pose error (the bound the oracle computes is for that model)."""
    path, _ = simulated
    return {m: calibrate(path, m, per_pose_error="none") for m in METHODS}


@pytest.fixture(scope="module")
def crb_at_truth(simulated):
    """The oracle's Cramér–Rao bound (26 x 26) at the true errors and poses."""
    _, truth = simulated
    return oracle.crb_covariance(truth.q, truth.errors, truth.T_cam_base, truth.T_M_target,
                                 SIGMA_T, SIGMA_R)  # fmt: skip


def _estimation_error(res, truth) -> np.ndarray:
    """The 26-vector truth minus estimate in the covariance's chart (oracle's convention)."""
    return np.concatenate([
        truth.errors - res.errors.vector,
        oracle.pose_tangent_between(res.T_cam_base, truth.T_cam_base),
        oracle.pose_tangent_between(res.T_M_target, truth.T_M_target),
    ])  # fmt: skip


def _whitened_eigenvalues(reference: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Eigenvalues of reference^-1 other (all 1 when the two covariances are equal)."""
    L = np.linalg.cholesky(reference)
    M = np.linalg.solve(L, np.linalg.solve(L, other).T)
    return np.linalg.eigvalsh(0.5 * (M + M.T))


# --- one calibration against the truth and the bound ------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_recovers_truth_within_reported_sigmas(simulated, results, method):
    _, truth = simulated
    res = results[method]
    assert res.converged and res.outliers == ()
    x = _estimation_error(res, truth)
    z = x / np.sqrt(np.diag(res.covariance))
    # 26 z-scores: P(any |z| > 4) < 26 * 6.3e-5 = 0.2 % for an honest covariance.
    assert np.max(np.abs(z)) < 4.0, dict(zip(oracle.UNKNOWN_NAMES, z.round(2), strict=True))
    # The joint NEES is chi2(26); its 99.9 % quantile is 54.1.
    assert x @ np.linalg.solve(res.covariance, x) < 54.1
    # The estimate explains the data to the noise level: the oracle's residuals at the estimate
    # give chi2 / dof with 64 x 6 - 26 = 358 dof, standard deviation sqrt(2 / 358) = 0.075.
    whiten = np.r_[np.full(3, 1 / SIGMA_T), np.full(3, 1 / SIGMA_R)]
    chi2 = sum(
        np.sum((whiten * oracle.measurement_difference(
            oracle.observe(qk, res.errors.vector, res.T_cam_base, res.T_M_target), meas)) ** 2)
        for qk, meas in zip(truth.q, truth.T_cam_target_measured, strict=True)
    )  # fmt: skip
    assert abs(chi2 / 358 - 1.0) < 4 * math.sqrt(2 / 358), chi2 / 358


@pytest.mark.parametrize("method", METHODS)
def test_reported_sigmas_match_the_oracle_bound(results, crb_at_truth, method):
    """The reported sigmas are the independent Cramér–Rao bound at the truth, within 2 %.

    The reported covariance is linearised at the estimate, the bound at the truth; on this
    device the two differ by about 1 % in the sigmas (the information depends on the errors).
    """
    res = results[method]
    assert res.covariance.shape == (26, 26)
    ratio = np.sqrt(np.diag(res.covariance)) / np.sqrt(np.diag(crb_at_truth))
    assert np.max(np.abs(ratio - 1.0)) < 0.02, dict(
        zip(oracle.UNKNOWN_NAMES, ratio.round(4), strict=True)
    )
    np.testing.assert_allclose(res.sigma, np.sqrt(np.diag(crb_at_truth))[:14], rtol=0.02)
    # Whole matrix: every direction's variance within 15 % of the bound's.
    ev = _whitened_eigenvalues(crb_at_truth, res.covariance)
    assert 0.85 < ev.min() and ev.max() < 1.15, ev


def test_estimating_an_absent_per_pose_error_only_costs_a_little(simulated, crb_at_truth):
    """By default the joint readings' noise is estimated too (REML, 0 at the boundary). On these
    data, which have none, its small positive estimate widens the sigmas over the bound by 4.3%
    at most; never narrows them (gate 1.5x)."""
    path, _ = simulated
    res = calibrate(path)
    ratio = np.sqrt(np.diag(res.covariance)) / np.sqrt(np.diag(crb_at_truth))
    assert 0.99 < ratio.min() and ratio.max() < 1.065, ratio.round(4)


@pytest.mark.parametrize("method", METHODS)
def test_reported_covariance_is_the_oracle_bound_at_the_estimate(simulated, results, method):
    """Linearised at the same point, the reported covariance is the oracle's bound to 1e-6."""
    _, truth = simulated
    res = results[method]
    crb = oracle.crb_covariance(truth.q, res.errors.vector, res.T_cam_base, res.T_M_target,
                                SIGMA_T, SIGMA_R)  # fmt: skip
    ev = _whitened_eigenvalues(crb, res.covariance)
    np.testing.assert_allclose(ev, 1.0, atol=1e-6)


def test_fixed_parameters_bound(simulated, truth_errors):
    """With dd1, dd5 held at zero the free block's covariance is the oracle's bound with those
    two columns held known (at the estimate, so to 1e-6), and the held ones stay at zero."""
    path, truth = simulated
    res = calibrate(path, fix=["dd1", "dd5"], per_pose_error="none")
    free = np.ones(26, bool)
    free[[1, 11]] = False
    assert res.errors.vector[1] == 0.0 and res.errors.vector[11] == 0.0
    assert res.sigma[1] == 0.0 and res.sigma[11] == 0.0
    assert tuple(res.fixed) == ("dd1", "dd5")
    cov = res.covariance
    cov_free = cov[np.ix_(free, free)] if cov.shape == (26, 26) else cov
    crb = oracle.crb_covariance(truth.q, res.errors.vector, res.T_cam_base, res.T_M_target,
                                SIGMA_T, SIGMA_R, free=free)[np.ix_(free, free)]  # fmt: skip
    np.testing.assert_allclose(_whitened_eigenvalues(crb, cov_free), 1.0, atol=1e-6)


def test_prior_parameters(simulated):
    path, _ = simulated
    free = calibrate(path)
    prior = calibrate(path, prior_sigma={"dd1": 1e-6})
    # A tight prior pins dd1 near 0 and shrinks its sigma below the prior's.
    assert abs(prior.errors.vector[1]) < 3e-6 and prior.sigma[1] < 1e-6 < free.sigma[1]
    with pytest.raises(InputError, match="unknown parameter"):
        calibrate(path, fix=["dd9"])


@pytest.mark.parametrize("method", METHODS)
def test_noise_free_data_gives_the_truth(truth_errors, method):
    q = workspace_grid(8)
    X, Y = default_T_cam_base(), default_T_M_target()
    T = np.array([oracle.observe(qk, truth_errors, X, Y) for qk in q])
    res = solve(prepare(Observations.from_arrays(q, T, SIGMA_T, SIGMA_R)), method)
    assert res.converged
    np.testing.assert_allclose(res.errors.vector, truth_errors, atol=1e-9)
    np.testing.assert_allclose(res.T_cam_base, X, atol=1e-9)
    np.testing.assert_allclose(res.T_M_target, Y, atol=1e-9)


def test_every_pose_the_same_is_refused(tmp_path, truth_errors):
    q = np.tile(np.radians([[10.0, -5.0]]), (20, 1))
    path = tmp_path / "same.csv"
    oracle.simulate_observations_csv(path, q, truth_errors, default_T_cam_base(),
                                     default_T_M_target(), SIGMA_T, SIGMA_R,
                                     np.random.default_rng(0))  # fmt: skip
    with pytest.raises(InputError, match="cannot determine") as info:
        calibrate(path)
    assert "same.csv" in str(info.value) and "--fix" in str(info.value)


def test_closed_form_hand_eye_matches_opencv():
    """Our numpy AX = XB initialiser against OpenCV's robot-world/hand-eye (Shah), on poses
    from the oracle."""
    cv2 = pytest.importorskip("cv2")
    q = workspace_grid(6)
    X0, Y0 = default_T_cam_base(), default_T_M_target()
    A = np.array([oracle.observe(qk, None, X0, Y0) for qk in q])
    B = np.array([oracle.platform_pose(qk) for qk in q])
    X, Y = robot_world_hand_eye(A, B)
    np.testing.assert_allclose(X, X0, atol=1e-9)
    np.testing.assert_allclose(Y, Y0, atol=1e-9)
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


# --- honesty over independent draws -----------------------------------------------------------


def _draw(seed: int, d: int, q: np.ndarray, tmp_path) -> oracle.SimulatedTruth:
    """Draw d: a new device (errors up to 0.5 mm / 0.5 deg), a new placement of the camera
    (5 mm, 0.03 rad) and of the target (1 mm, 0.02 rad), and new noise, all by the oracle."""
    rng = np.random.default_rng([seed, d])
    errors = oracle.random_errors(rng, 5e-4, np.radians(0.5))
    jitter = np.array([5e-3, 5e-3, 5e-3, 0.03, 0.03, 0.03])
    X = oracle.perturb_pose_body(default_T_cam_base(), jitter * rng.standard_normal(6))
    Y = oracle.perturb_pose_body(default_T_M_target(), jitter / 5 * rng.standard_normal(6))
    path = tmp_path / f"draw{d}.csv"
    truth = oracle.simulate_observations_csv(path, q, errors, X, Y, SIGMA_T, SIGMA_R, rng)
    return path, truth


def _nees_study(n_draws: int, grid: int, tmp_path, seed: int = 5):
    """Mean NEES / k over independent draws, for the 14 errors (k = 14) and all 26 unknowns."""
    q = workspace_grid(grid)
    nees = {m: {14: [], 26: []} for m in METHODS}
    for d in range(n_draws):
        path, truth = _draw(seed, d, q, tmp_path)
        for m in METHODS:
            res = calibrate(path, m)
            assert res.converged
            x = _estimation_error(res, truth)
            nees[m][26].append(x @ np.linalg.solve(res.covariance, x))
            nees[m][14].append(x[:14] @ np.linalg.solve(res.covariance[:14, :14], x[:14]))
    return {m: {k: float(np.mean(v)) / k for k, v in per.items()} for m, per in nees.items()}


def _assert_honest(means: dict, n_draws: int) -> None:
    for m, per in means.items():
        for k, mean in per.items():
            tol = 3.0 * math.sqrt(2.0 / (k * n_draws))
            assert abs(mean - 1.0) < tol, (m, k, mean, tol)


def test_nees_over_independent_draws(tmp_path):
    """16 draws on a 5 x 5 grid: mean NEES/26 within 3 sd (0.21), NEES/14 within 0.28."""
    n_draws = 16
    _assert_honest(_nees_study(n_draws, 5, tmp_path), n_draws)


@pytest.mark.slow
def test_nees_over_independent_draws_large(tmp_path):
    """200 draws on a 6 x 6 grid: mean NEES/26 within 3 sd (0.059), NEES/14 within 0.080."""
    n_draws = 200
    _assert_honest(_nees_study(n_draws, 6, tmp_path, seed=6), n_draws)


# --- the Monte Carlo module's bound and its robust solve ---------------------------------------


@pytest.fixture(scope="module")
def oracle_truth(truth_errors):
    """Noise-free poses of the 64-pose grid from the independent oracle."""
    X, Y = default_T_cam_base(), default_T_M_target()
    return np.array([oracle.observe(qk, truth_errors, X, Y) for qk in workspace_grid(8)])


def _mc(truth_errors, oracle_truth, n_draws, **kw):
    device = Device(ErrorParameters(truth_errors))
    return monte_carlo(device, workspace_grid(8), SIGMA_T, SIGMA_R, n_draws=n_draws, seed=3,
                       n_jobs=1, T_cam_target_true=oracle_truth, **kw)  # fmt: skip


def test_monte_carlo_bound_is_the_oracle_bound(truth_errors, oracle_truth, crb_at_truth):
    """The bound monte_carlo scores NSE against is the oracle's (14 x 14 block), to 1e-6."""
    mc = _mc(truth_errors, oracle_truth, 1, methods=("factor-graph",))
    np.testing.assert_allclose(_whitened_eigenvalues(crb_at_truth[:14, :14], mc.crb), 1.0,
                               atol=1e-6)  # fmt: skip


def test_robust_solve_names_the_outliers(truth_errors, oracle_truth):
    s = _mc(truth_errors, oracle_truth, 8, robust="huber", n_outliers=4).summary()
    for m in METHODS:
        assert s[m]["outliers_found"] == 1.0
        assert s[m]["mean_nse"] <= 2.0


@pytest.mark.parametrize("method", METHODS)
def test_a_gross_outlier_is_named_though_it_inflates_the_per_pose_error(method, simulated,
                                                                         tmp_path):  # fmt: skip
    # One row's position off by 5 mm (250 sigma), no robust kernel: the Gaussian fit spreads it
    # into a platform translation error of about 0.4 mm for every row, and the row, judged
    # under the variances estimated without it, must still stand out. (Its fitted residual's
    # covariance under those smaller variances once came out indefinite: a negative statistic,
    # the outlier unseen.)
    path, _ = simulated
    for ks in ((3,), (15,), (48,), (3, 48)):  # one at a time, then two that both inflate it
        lines = path.read_text().splitlines()
        for k in ks:
            row = lines[k + 1].split(",")
            row[2] = repr(float(row[2]) + 5e-3)
            lines[k + 1] = ",".join(row)
        bad = tmp_path / "observations.csv"
        bad.write_text("\n".join(lines) + "\n")
        res = calibrate(bad, method)
        assert "platform translation" in res.info["noise"]
        assert sorted(res.outliers) == list(ks)
        tests = res.info["row_tests"]
        assert np.min(tests["statistic"]) >= 0.0
        for k in ks:
            assert tests["statistic"][k][0] > 5 * tests["threshold"][k][0]


# --- result.json and the plain first-order update ---------------------------------------------


def test_result_json_has_the_spec_keys(results):
    d = results["factor-graph"].to_json_dict()
    for key in ("method", "converged", "iterations", "error_parameters", "covariance",
                "T_cam_base", "T_M_target", "residuals", "outliers"):  # fmt: skip
        assert key in d
    assert list(d["error_parameters"]) == list(PARAMETER_NAMES)
    assert d["covariance"]["order"][:14] == list(PARAMETER_NAMES)
    assert np.array(d["covariance"]["matrix"]).shape == (26, 26)
    assert np.array(d["T_cam_base"]["matrix"]).shape == (4, 4)


def test_first_order_plain_update_is_slow_but_reported(simulated):
    path, _ = simulated
    plain = solve(prepare(read_observations(path)), "first-order-plain", max_iterations=20)
    # each solve is capped at 20; the first, stopped short, is continued once at the noise
    # its residuals give, and the second, stopped short too, is reported as it is
    assert not plain.converged and plain.iterations == 2 * 20
    assert plain.method == "first-order"
