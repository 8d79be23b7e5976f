"""Running a method on a prepared problem, with the robust search and the inlier refit.

With a robust kernel the solve is done in two stages:

1. the kernel (Huber or Cauchy, :mod:`factors.noise`) keeps gross errors from pulling the
   estimate while the rows whose squared whitened residual exceeds ``OUTLIER_CHI2`` (the 99.9%
   quantile of chi2 with 6 dof) are named outliers;
2. a plain Gaussian refit on the remaining rows, started from stage 1, gives the reported
   estimate and covariance. (A kernel's down-weighting of good rows costs efficiency — Huber
   keeps an outlier's bounded pull, Cauchy also down-weights inliers — and its re-weighted
   covariance is no longer the estimate's; the refit restores both.)

``refit_inliers=False`` reports stage 1 as it is.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import numpy as np

from spherical_calib.calibration.first_order import solve_first_order
from spherical_calib.calibration.graph import solve_factor_graph
from spherical_calib.calibration.problem import Problem
from spherical_calib.calibration.result import CalibrationResult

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


def _with_context(problem: Problem, result: CalibrationResult) -> CalibrationResult:
    obs = problem.observations
    rows = {"q1": obs.q[:, 0].tolist(), "q5": obs.q[:, 1].tolist()}
    if obs.image is not None:
        rows["image"] = list(obs.image)
    info = dict(
        result.info, rows=rows, identifiability=identifiability_summary(problem.identifiability)
    )
    return dataclasses.replace(result, info=info)


def solve(
    problem: Problem,
    method: str = "factor-graph",
    robust_kernel: str = "none",
    max_iterations: int = 100,
    refit_inliers: bool = True,
) -> CalibrationResult:
    """Solve with ``method`` (see the module docstring for the robust two-stage procedure)."""
    solver = SOLVERS[method]
    first = solver(problem, robust_kernel=robust_kernel, max_iterations=max_iterations)
    if robust_kernel == "none" or not refit_inliers or not first.outliers:
        return _with_context(problem, first)
    inliers = np.setdiff1d(np.arange(len(problem.observations)), first.outliers)
    refit = solver(
        problem.subset(inliers),
        robust_kernel="none",
        max_iterations=max_iterations,
        initial_errors=first.errors.vector,
        initial_poses=(first.T_cam_base, first.T_M_target),
    )
    after = problem.residuals(refit.errors.vector, refit.T_cam_base, refit.T_M_target)
    info = dict(refit.info)
    info.update(
        n_observations=len(problem.observations),
        robust_stage={"iterations": first.iterations, "cost_final": first.cost_final,
                      "converged": first.converged},
        refit="Gaussian refit on the rows not named outliers",
    )  # fmt: skip
    return _with_context(
        problem,
        dataclasses.replace(
            refit,
            converged=first.converged and refit.converged,
            iterations=first.iterations + refit.iterations,
            residuals_before=first.residuals_before,
            residuals_after=after,
            outliers=first.outliers,
            cost_initial=first.cost_initial,
            robust=robust_kernel,
            info=info,
        ),
    )
