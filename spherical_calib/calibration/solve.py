"""Running a method: the one robust path, and the noise estimated from the data.

**Robust kernels find outliers; they never set the reported uncertainty.** With a kernel the
solve has two stages (:func:`robust_refit`, used at the pose and at the corner level alike):

1. the kernel (Huber or Cauchy, threshold scaled to each factor's dimension,
   :mod:`factors.noise`) keeps gross errors from pulling the estimate while the outlier rule
   (:mod:`.result`) names the rows that fail it;
2. a plain Gaussian solve on the remaining rows, started from stage 1, gives the reported
   estimate and covariance — always, also when no outlier was named. A kernel's
   down-weighting of good rows costs efficiency and its re-weighted covariance is not the
   estimate's; the refit restores both, so sigma(robust) = sigma(Gaussian) on clean data.

``refit_inliers=False`` reports stage 1 as it is (for studies of the kernels themselves).

**Noise from the data** (``problem.noise_estimated``: no sigmas in the rows or the options):
one variance component for the translations and one for the rotations (Helmert/Förstner
variance-component estimation). At a solution with whitened residuals v and whitened
Jacobian A over the estimated unknowns, the redundancy of residual component i is
1 - h_ii with h_ii = a_i^T (A^T A)^-1 a_i; for each group g the factor
phi_g = sum_g v_i^2 / sum_g (1 - h_ii) scales that group's variance, and the solve is repeated
until both factors are within :data:`VCE_TOLERANCE` of 1. The result's ``info["noise"]`` then
says so and gives the estimated sigmas with their relative precision sqrt(1 / (2 r_g)).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import partial

import numpy as np

from spherical_calib.calibration.first_order import solve_first_order
from spherical_calib.calibration.graph import solve_factor_graph
from spherical_calib.calibration.problem import Problem
from spherical_calib.calibration.result import CalibrationResult
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.observation import residual_jacobians

#: Methods by name; "first-order-plain" is the literal update de = J dlambda (slow, see
#: :mod:`.first_order`), kept for comparison studies.
SOLVERS = {
    "factor-graph": solve_factor_graph,
    "first-order": solve_first_order,
    "first-order-plain": partial(solve_first_order, update="plain"),
}
VCE_TOLERANCE = 1e-3
VCE_MAX_ROUNDS = 8

#: fit(rows, robust_kernel, start) -> a result over all rows, fitted to ``rows`` (None: all).
Fit = Callable[[np.ndarray | None, str, CalibrationResult | None], CalibrationResult]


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


def robust_refit(fit: Fit, n_rows: int, robust_kernel: str, refit: bool = True):
    """The one robust path (see the module docstring): kernel, then Gaussian refit."""
    first = fit(None, robust_kernel, None)
    if robust_kernel == "none" or not refit:
        return first
    inliers = np.setdiff1d(np.arange(n_rows), first.outliers)
    if inliers.size < max(3, n_rows // 2):
        raise InputError(
            f"the robust kernel named {len(first.outliers)} of {n_rows} rows outliers: the "
            f"noise model ({first.info.get('noise')}) is far from the data; check the sigmas"
        )
    final = fit(inliers, "none", first)
    info = dict(final.info)
    info.update(
        robust_stage={"kernel": robust_kernel, "iterations": first.iterations,
                      "cost_final": first.cost_final, "converged": first.converged,
                      "convergence": first.convergence},
        refit="Gaussian refit on the rows not named outliers",
    )  # fmt: skip
    return dataclasses.replace(
        final,
        converged=first.converged and final.converged,
        convergence=final.convergence if first.converged else "robust stage " + first.convergence,
        iterations=first.iterations + final.iterations,
        residuals_before=first.residuals_before,
        outliers=first.outliers,
        cost_initial=first.cost_initial,
        robust=robust_kernel,
        info=info,
    )


def variance_factors(problem: Problem, result: CalibrationResult, rows: np.ndarray):
    """(phi_t, phi_r, redundancy_t, redundancy_r) at a pose-level solution (module docstring)."""
    sub = problem.subset(rows)
    errors = result.errors.vector
    T_base_M, J = sub.mechanism.pose_and_jacobian(errors, sub.q)
    r = sub.residuals(errors, result.T_cam_base, result.T_M_target).r
    D_e, D_c, D_h = residual_jacobians(result.T_cam_base, T_base_M, result.T_M_target, J, r[:, 3:])
    A = sub.whiten @ np.concatenate([D_e[..., sub.free], D_c, D_h], axis=-1)
    v = np.einsum("nij,nj->ni", sub.whiten, r)
    keep = np.concatenate([sub.free, np.ones(12, bool)])
    C = result.covariance[np.ix_(keep, keep)]
    h = np.einsum("nia,ab,nib->ni", A, C, A)
    red_t, red_r = float(np.sum(1 - h[:, :3])), float(np.sum(1 - h[:, 3:]))
    phi_t = float(np.sum(v[:, :3] ** 2)) / max(red_t, 1e-12)
    phi_r = float(np.sum(v[:, 3:] ** 2)) / max(red_r, 1e-12)
    return phi_t, phi_r, red_t, red_r


def _estimate_noise(problem: Problem, fit_problem, robust_kernel, refit):
    """Solve with variance components re-estimated until they settle (module docstring)."""
    sigma_t = float(np.sqrt(problem.covariances[0, 0, 0]))
    sigma_r = float(np.sqrt(problem.covariances[0, 3, 3]))
    n = len(problem.observations)
    history = []
    kernel = "none"  # the noise level first, from all rows; then the kernel at that level
    done = False
    for _ in range(VCE_MAX_ROUNDS):
        result = robust_refit(partial(fit_problem, problem), n, kernel, refit)
        rows = np.arange(n)
        if kernel != "none" and refit:
            rows = np.setdiff1d(rows, result.outliers)
        phi_t, phi_r, red_t, red_r = variance_factors(problem, result, rows)
        history.append((sigma_t, sigma_r, phi_t, phi_r))
        done = abs(phi_t - 1) < VCE_TOLERANCE and abs(phi_r - 1) < VCE_TOLERANCE
        if done and kernel == robust_kernel:
            break
        if done:
            kernel = robust_kernel
            continue
        sigma_t, sigma_r = float(sigma_t * np.sqrt(phi_t)), float(sigma_r * np.sqrt(phi_r))
        cov = np.zeros((n, 6, 6))
        cov[:, [0, 1, 2], [0, 1, 2]] = sigma_t**2
        cov[:, [3, 4, 5], [3, 4, 5]] = sigma_r**2
        problem = problem.with_covariances(
            cov,
            f"estimated from the residuals: sigma_t = {sigma_t:.3g} m (±"
            f"{100 * np.sqrt(0.5 / max(red_t, 1)):.0f}%), sigma_r = {sigma_r:.3g} rad (±"
            f"{100 * np.sqrt(0.5 / max(red_r, 1)):.0f}%), variance components",
        )
    info = dict(result.info)
    info["noise"] = problem.noise_source
    info["noise_estimate"] = {
        "sigma_t_m": sigma_t, "sigma_r_rad": sigma_r,
        "redundancy_t": red_t, "redundancy_r": red_r,
        "sigma_relative_precision_t": float(np.sqrt(0.5 / max(red_t, 1))),
        "sigma_relative_precision_r": float(np.sqrt(0.5 / max(red_r, 1))),
        "rounds": [{"sigma_t_m": a, "sigma_r_rad": b, "phi_t": c, "phi_r": d}
                   for a, b, c, d in history],
        "converged": bool(done),
    }  # fmt: skip
    return problem, dataclasses.replace(result, info=info)


def solve(
    problem: Problem,
    method: str = "factor-graph",
    robust_kernel: str = "none",
    max_iterations: int = 100,
    refit_inliers: bool = True,
) -> CalibrationResult:
    """Solve with ``method`` (see the module docstring for the robust path and the noise)."""
    solver = SOLVERS[method]

    def fit_problem(p: Problem, rows, kernel, start):
        return solver(
            p, robust_kernel=kernel, max_iterations=max_iterations, rows=rows,
            initial_errors=None if start is None else start.errors.vector,
            initial_poses=None if start is None else (start.T_cam_base, start.T_M_target),
        )  # fmt: skip

    if problem.noise_estimated:
        problem, result = _estimate_noise(problem, fit_problem, robust_kernel, refit_inliers)
    else:
        n = len(problem.observations)
        result = robust_refit(partial(fit_problem, problem), n, robust_kernel, refit_inliers)
    return with_context(problem, result)
