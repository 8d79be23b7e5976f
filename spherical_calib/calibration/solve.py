"""Running a method at the pose level: the noise model estimated with the solve, and the
one robust path.

The solve alternates the method (the factor graph or the first-order method, at fixed row
covariances) with REML estimates of the noise model's variance components at its solution,
until they settle (:mod:`.noise_model`). Each row's covariance is its measurement noise (the
rows' ``cov_ij`` or sigmas, or ``--sigma-t/--sigma-r``; when nothing gives it, an isotropic
translation and rotation variance in the camera frame, estimated) plus the device's per-pose
error D_k Sigma_de D_k^T: one variance per joint reading and, when the measurement noise is
given, an isotropic platform translation and rotation error (for known poses always estimated;
for a chain, beyond its readings, kept only where a likelihood-ratio test supports it;
``per_pose_error="none"`` leaves the per-pose error out).
The result's ``info["noise"]`` says what was estimated, with each sigma's relative precision.

**Robust kernels find outliers; they never set the reported uncertainty.** With a kernel the
noise is settled first on all rows, the kernel (Huber or Cauchy, threshold scaled to each
factor's dimension, :mod:`factors.noise`) then names the rows its estimate's tests reject, and
a plain Gaussian solve on the other rows, with the noise settled again, gives the reported
estimate and covariance (repeated until the named rows are stable), so on clean data the
answer is the Gaussian one. ``refit_inliers=False`` reports the kernel's solve as it is (for
studies of the kernels themselves).
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import numpy as np

from spherical_calib.calibration.first_order import solve_first_order
from spherical_calib.calibration.graph import solve_factor_graph
from spherical_calib.calibration.noise_model import (
    PER_POSE_MODES,
    Linearisation,
    NoiseState,
    RowTests,
    Terms,
    pose_rows,
    pose_tests,
    settle,
    with_noise_info,
)
from spherical_calib.calibration.problem import Problem, fewest_rows
from spherical_calib.calibration.result import CalibrationResult
from spherical_calib.calibration.variance import covariance_correction, select
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.observation import pose_residual, predict, residual_jacobians
from spherical_calib.measurements import MeasurementNoise

#: Methods by name; "first-order-plain" is the literal update de = J dlambda (slow, see
#: :mod:`.first_order`), kept for comparison studies.
SOLVERS = {
    "factor-graph": solve_factor_graph,
    "first-order": solve_first_order,
    "first-order-plain": partial(solve_first_order, update="plain"),
}


def identifiability_summary(report) -> dict:
    """JSON-ready summary of an :class:`IdentifiabilityReport`."""
    return {
        "names": list(report.names),
        "singular_values": report.singular_values.tolist(),
        "scaling": "lengths in mm, angles in mrad; rows whitened by the noise",
        "condition_number": report.condition_number,
        "rank": report.rank,
        "weakest": [{"singular_value": c.singular_value, "terms": [list(t) for t in c.terms]}
                    for c in report.weakest],
        "crb_sigma": report.crb_sigma.tolist(),
        "correlations": [list(c) for c in report.correlations],
    }  # fmt: skip


def with_context(problem: Problem, result: CalibrationResult) -> CalibrationResult:
    """Add the rows (joints by name, images) and the identifiability summary to ``info``."""
    obs = problem.observations
    rows = {name: obs.joints[:, j].tolist() for j, name in enumerate(obs.joint_names)}
    if obs.image is not None:
        rows["image"] = list(obs.image)
    info = dict(
        result.info, rows=rows, identifiability=identifiability_summary(problem.identifiability)
    )
    return dataclasses.replace(result, info=info)


def prior_terms(problem: Problem, free_params: np.ndarray, n_unknowns: int):
    """(information, gradient, constant) of the parameter priors (mean 0) over the unknowns
    (the free parameters first), at the current free parameters."""
    info = np.zeros((n_unknowns, n_unknowns))
    ps = problem.prior_sigma[problem.free]
    idx = np.flatnonzero(np.isfinite(ps))
    info[idx, idx] = 1.0 / ps[idx] ** 2
    p = np.zeros(n_unknowns)
    p[: problem.n_free] = free_params
    g = info @ p
    return info, g, float(p @ g)


def pose_linearisation(problem: Problem, result: CalibrationResult, M: np.ndarray):
    """The pose rows linearised at ``result`` (:class:`~.noise_model.Linearisation`), with the
    known measurement covariance M (N, 6, 6)."""
    obs = problem.observations
    errors = result.errors.vector
    T_base_M, J = problem.mechanism.pose_and_jacobian(errors, obs.joints)
    X, Y = result.T_cam_base, result.T_M_target
    r = pose_residual(obs.T_cam_target, predict(X, T_base_M, Y))
    D, D_c, D_h = residual_jacobians(X, T_base_M, Y, np.eye(6), r[:, 3:])
    H = np.concatenate([D @ J[..., problem.free], D_c, D_h], axis=-1)
    extra = prior_terms(problem, errors[problem.free], H.shape[-1])
    return Linearisation(r, H, D, J, M, extra)


def _covariances(lin: Linearisation, terms: Terms, theta: np.ndarray) -> np.ndarray:
    """V_k = M_k + estimated measurement + D_k Sigma_de D_k^T (N, 6, 6)."""
    S = terms.covariance_de(theta, lin.J)
    measurement = terms.measurement_covariance(theta, len(lin.v))
    return (terms.covariance_factor(theta) * lin.M + measurement
            + lin.D @ S @ np.swapaxes(lin.D, -1, -2))  # fmt: skip


def tests_in_order(tests_of, rows: np.ndarray, n: int) -> RowTests:
    """Row tests computed for ``rows`` then the other rows, put back into row order."""
    others = np.setdiff1d(np.arange(n), rows)
    order = np.concatenate([rows, others])
    t = tests_of(rows, others)
    inv = np.empty(n, int)
    inv[order] = np.arange(n)
    return dataclasses.replace(t, statistic=t.statistic[inv], threshold=t.threshold[inv])


def describe_noise(measurement: str, result_ppe, mechanism) -> str:
    """info["noise"]: the measurement noise, then the per-pose error, in words."""
    angle = mechanism.joint_is_angle if result_ppe.joint_names else None
    return f"{measurement}; {result_ppe.describe(angle)}"


def solve(
    problem: Problem,
    method: str = "factor-graph",
    robust_kernel: str = "none",
    max_iterations: int = 100,
    refit_inliers: bool = True,
    per_pose_error: str = "estimate",
) -> CalibrationResult:
    """Solve with ``method`` and the noise model of the module docstring.

    Args:
        problem: From :func:`~.problem.prepare`.
        method: ``"factor-graph"``, ``"first-order"`` (or ``"first-order-plain"``).
        robust_kernel: ``"none"``, ``"huber"`` or ``"cauchy"``.
        max_iterations: The method's iteration cap.
        refit_inliers: With a kernel, refit without the outliers (see the module docstring).
        per_pose_error: ``"estimate"`` (default) or ``"none"``.
    """
    if per_pose_error not in PER_POSE_MODES:
        raise InputError(f"unknown per-pose error mode {per_pose_error!r}; choose from "
                         f"{', '.join(PER_POSE_MODES)}")  # fmt: skip
    solver = SOLVERS[method]
    n = len(problem.observations)
    estimated = problem.noise_estimated
    # Rows whose own full covariance is their noise (cov_ij: a detector's PnP covariance, which
    # its coherent errors make optimistic) get its scale estimated, as the corner level does.
    scale = problem.observations.covariance is not None and not estimated
    terms = Terms.of(problem.mechanism, per_pose=per_pose_error == "estimate",
                     platform=not estimated, measurement=estimated, scale=scale)  # fmt: skip
    M = np.zeros((n, 6, 6)) if estimated else problem.covariances
    theta0 = np.zeros(terms.n)
    for i, kind in enumerate(terms.kinds):
        if kind == "measurement t":
            theta0[i] = float(problem.covariances[0, 0, 0])
        elif kind == "measurement r":
            theta0[i] = float(problem.covariances[0, 3, 3])
    state0 = NoiseState(theta0, None, problem.covariances)

    def fit(state: NoiseState, rows, kernel, start):
        p = problem.with_covariances(state.covariances, problem.noise_source)
        return solver(
            p, robust_kernel=kernel, max_iterations=max_iterations, rows=rows,
            initial_errors=None if start is None else start.errors.vector,
            initial_poses=None if start is None else (start.T_cam_base, start.T_M_target),
        )  # fmt: skip

    def estimate(result, rows, prev: NoiseState) -> NoiseState:
        lin = pose_linearisation(problem, result, M)
        model = pose_rows(lin, terms, rows)
        reml = select(model, prev.theta, tested=terms.tested, reported=terms.reported)
        return NoiseState(reml.theta, reml, _covariances(lin, terms, reml.theta),
                          correction=covariance_correction(model, reml))  # fmt: skip

    def test(result, state: NoiseState, rows) -> RowTests:
        lin = pose_linearisation(problem, result, M)

        def tests_of(fitted, others):
            order = np.concatenate([fitted, others])
            return pose_tests(terms, pose_rows(lin, terms, fitted),
                              pose_rows(lin, terms, others) if others.size else None,
                              lin.D[order], lin.J[order], state.theta, state.fit)  # fmt: skip

        return tests_in_order(tests_of, np.asarray(rows, int), n)

    settled = settle(
        fit, estimate, test, state0, n, robust_kernel, refit_inliers,
        estimate_noise=terms.n > 0, min_rows=fewest_rows(problem.mechanism),
    )  # fmt: skip
    theta = settled.state.theta
    if estimated:
        st = math.sqrt(theta[terms.kinds.index("measurement t")])
        sr = math.sqrt(theta[terms.kinds.index("measurement r")])
        prec = settled.state.fit.relative_precision
        pt = prec[terms.kinds.index("measurement t")]
        pr = prec[terms.kinds.index("measurement r")]
        source = (f"estimated from the residuals: sigma_t = {st:.3g} m (±{100 * pt:.0f}%), "
                  f"sigma_r = {sr:.3g} rad (±{100 * pr:.0f}%), variance components (REML), "
                  f"the measurement's and the device's per-row error together")  # fmt: skip
        measurement = MeasurementNoise("estimated", st, sr)
        extra = {"noise_estimate": {"sigma_t_m": st, "sigma_r_rad": sr,
                                    "sigma_relative_precision_t": float(pt),
                                    "sigma_relative_precision_r": float(pr),
                                    "converged": settled.converged}}  # fmt: skip
    else:
        source = problem.noise_source
        obs = problem.observations
        given = obs.covariance is None and not np.any(np.isfinite(obs.sigma_t)
                                                      | np.isfinite(obs.sigma_r))  # fmt: skip
        factor = terms.covariance_factor(theta)
        if given:
            cov0 = problem.covariances[0]
            measurement = MeasurementNoise("given", math.sqrt(cov0[0, 0]), math.sqrt(cov0[3, 3]))
        else:
            measurement = MeasurementNoise("rows", covariance_factor=factor)
        if factor > 1:
            source += (f"; the rows' covariances scaled by {factor:.3g} (their errors are "
                       f"larger than they say)")  # fmt: skip
        extra = {}
    result = with_noise_info(settled.result, settled, terms, extra)
    info = dict(result.info, noise=describe_noise(source, result.per_pose_error,
                                                  problem.mechanism))  # fmt: skip
    result = dataclasses.replace(result, info=info, measurement_noise=measurement,
                                 robust=robust_kernel)  # fmt: skip
    final_problem = problem.with_covariances(settled.state.covariances, source)
    return with_context(final_problem, result)
