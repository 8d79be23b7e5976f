"""The factor-graph calibration: one pose factor per observation, Levenberg–Marquardt, marginals.

Variables: the free error parameters (a Vector), T_cam_base and T_M_target (Pose3). Each
observation is a :func:`factors.pose_factor.pose_factor` with its own (optionally robust)
noise model; priors (``prior_sigma``) are Gaussian factors on single parameters; parameters
held fixed are not variables at all. The start comes from the closed-form hand-eye solution on
the nominal model (see :mod:`.handeye`), so no guess from the user is needed.

The joint covariance of all unknowns is GTSAM's marginal covariance at the solution (for a
robust solve: of the final, re-weighted linearisation), converted to the package's pose tangent
order [dt; dr].
"""

from __future__ import annotations

import logging
import time

import gtsam
import numpy as np

from factors import keys
from factors.noise import OUTLIER_CHI2, gaussian, robust
from factors.pose_factor import PoseBatch, parameter_prior, pose_factor
from spherical_calib.calibration.problem import Problem
from spherical_calib.calibration.result import CalibrationResult
from spherical_calib.kinematics.geometry import ErrorParameters

log = logging.getLogger(__name__)
#: Pose tangent reorder: GTSAM [dr; dt] -> package [dt; dr] (an involution).
FROM_GTSAM = np.array([3, 4, 5, 0, 1, 2])


def run_lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int):
    """Levenberg–Marquardt with the package's tolerances.

    Returns:
        (estimate, iterations, initial cost, final cost, converged).
    """
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setErrorTol(0.0)
    params.iterationHook = lambda it, before, after: log.debug(
        "  LM iteration %d: cost %.6g -> %.6g", it, before, after
    )
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    cost_initial = graph.error(values)
    est = optimizer.optimize()
    iterations = int(optimizer.iterations())
    return (
        est,
        iterations,
        float(cost_initial),
        float(graph.error(est)),
        iterations < max_iterations,
    )


def joint_covariance(graph: gtsam.NonlinearFactorGraph, est: gtsam.Values, n_free: int):
    """Marginal covariance of (errors, T_cam_base, T_M_target), poses in [dt; dr] order."""
    cov = (
        gtsam.Marginals(graph, est)
        .jointMarginalCovariance(gtsam.KeyVector([keys.ERRORS, keys.CAM_BASE, keys.M_TARGET]))
        .fullMatrix()
    )
    order = np.concatenate([np.arange(n_free), n_free + FROM_GTSAM, n_free + 6 + FROM_GTSAM])
    return cov[np.ix_(order, order)]


def add_parameter_priors(graph: gtsam.NonlinearFactorGraph, problem: Problem) -> None:
    """Gaussian priors (mean 0) on the free parameters that have a prior sigma."""
    pidx = np.flatnonzero(np.isfinite(problem.prior_sigma[problem.free]))
    if pidx.size:
        sigmas = problem.prior_sigma[problem.free][pidx]
        graph.add(parameter_prior(pidx, np.zeros(pidx.size), sigmas, problem.n_free))


def initial_values(problem: Problem, initial_errors=None, initial_poses=None) -> gtsam.Values:
    """Values holding the free errors (default nominal) and the two poses."""
    e0 = np.zeros(14) if initial_errors is None else np.asarray(initial_errors, float)
    e0 = np.where(problem.free, e0, problem.fixed_values)
    X0, Y0 = initial_poses or (problem.T_cam_base0, problem.T_M_target0)
    values = gtsam.Values()
    values.insert(keys.ERRORS, e0[problem.free])
    values.insert(keys.CAM_BASE, gtsam.Pose3(X0))
    values.insert(keys.M_TARGET, gtsam.Pose3(Y0))
    return values


def embed_covariance(problem: Problem, cov_free: np.ndarray) -> np.ndarray:
    """26x26 covariance with zero rows/columns for the fixed parameters."""
    idx = np.concatenate([np.flatnonzero(problem.free), np.arange(14, 26)])
    out = np.zeros((26, 26))
    out[np.ix_(idx, idx)] = cov_free
    return out


def solve_factor_graph(
    problem: Problem,
    robust_kernel: str = "none",
    max_iterations: int = 100,
    initial_errors: np.ndarray | None = None,
    initial_poses: tuple[np.ndarray, np.ndarray] | None = None,
) -> CalibrationResult:
    """Levenberg–Marquardt on the factor graph of a prepared problem.

    Args:
        problem: From :func:`~spherical_calib.calibration.problem.prepare`.
        robust_kernel: ``"none"``, ``"huber"`` or ``"cauchy"`` (see :mod:`factors.noise`).
        max_iterations: LM iteration cap.
        initial_errors: Start for the 14 errors (default: nominal, zero).
        initial_poses: Start (T_cam_base, T_M_target) (default: the problem's closed form).

    Returns:
        The :class:`CalibrationResult` (``method="factor-graph"``).
    """
    t0 = time.perf_counter()
    obs = problem.observations
    batch = PoseBatch(problem.model, obs.q, obs.T_cam_target)
    graph = gtsam.NonlinearFactorGraph()
    for k in range(len(obs)):
        noise = robust(gaussian(covariance=problem.covariances[k]), robust_kernel)
        graph.add(pose_factor(batch, k, noise))
    add_parameter_priors(graph, problem)
    values = initial_values(problem, initial_errors, initial_poses)
    est, iterations, cost_initial, cost_final, converged = run_lm(graph, values, max_iterations)
    t_solve = time.perf_counter()
    P = problem.n_free
    cov = joint_covariance(graph, est, P)
    errors = problem.full_errors(est.atVector(keys.ERRORS))
    X, Y = est.atPose3(keys.CAM_BASE).matrix(), est.atPose3(keys.M_TARGET).matrix()
    before = problem.residuals(
        problem.fixed_values * ~problem.free, problem.T_cam_base0, problem.T_M_target0
    )
    after = problem.residuals(errors, X, Y)
    outliers = tuple(int(i) for i in np.flatnonzero(after.mahalanobis2 > OUTLIER_CHI2))
    return CalibrationResult(
        method="factor-graph",
        converged=converged,
        iterations=iterations,
        errors=ErrorParameters(errors),
        covariance=embed_covariance(problem, cov),
        T_cam_base=X,
        T_M_target=Y,
        residuals_before=before,
        residuals_after=after,
        outliers=outliers,
        cost_initial=cost_initial,
        cost_final=cost_final,
        fixed=problem.fixed_names,
        priors=problem.priors,
        robust=robust_kernel,
        geometry=problem.geometry,
        info={
            "n_observations": len(obs),
            "level": "pose",
            "noise": problem.noise_source,
            "outlier_threshold_chi2_6": OUTLIER_CHI2,
            "batch_evaluations": batch.evaluations,
            "time_solve_s": t_solve - t0,
            "time_marginals_s": time.perf_counter() - t_solve,
            "chi2_per_dof": float(np.sum(after.mahalanobis2) / max(6 * len(obs) - P - 12, 1)),
        },
    )
