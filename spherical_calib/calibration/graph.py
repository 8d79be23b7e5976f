"""The factor-graph calibration: one pose factor per observation, Levenberg–Marquardt, marginals.

Variables: the free mechanism parameters (a Vector; absent when there are none, as for known
platform poses), T_cam_base and T_M_target (Pose3). Each observation is a
:func:`factors.pose_factor.pose_factor` with its own (optionally robust) noise model; priors
(``prior_sigma``) are Gaussian factors on single parameters; held parameters are not variables
at all. The start comes from the closed-form hand-eye solution on the nominal model (see
:mod:`.handeye`), so no guess from the user is needed.

**Convergence** (:func:`run_lm`) is GTSAM's own: the run has converged when the last
iteration's relative decrease of the cost is below :data:`RELATIVE_TOLERANCE` or its absolute
decrease below :data:`ABSOLUTE_TOLERANCE`. Stopping on the iteration cap, or because the
damping lambda reached its upper bound (no step lowers the cost any more, before either
tolerance was met) gives ``converged = False`` with that reason.

**Damping.** LM damps with lambda times the diagonal of the information (``diagonal damping``,
scale-invariant: a parameter in metres and one in radians are damped alike) rather than lambda
times the identity; ``benchmarks/lm_damping.py`` compares the two from good and poor starts.

The joint covariance of all unknowns is GTSAM's marginal covariance at the solution, converted
to the package's pose tangent order [dt; dr].
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from factors import keys
from factors.noise import gaussian, robust
from factors.pose_factor import PoseBatch, parameter_prior, pose_factor
from spherical_calib.calibration.problem import Problem
from spherical_calib.calibration.result import CalibrationResult, build_result
from spherical_calib.exceptions import ConvergenceError

log = logging.getLogger(__name__)
#: Pose tangent reorder: GTSAM [dr; dt] -> package [dt; dr] (an involution).
FROM_GTSAM = np.array([3, 4, 5, 0, 1, 2])
RELATIVE_TOLERANCE = 1e-10
ABSOLUTE_TOLERANCE = 1e-12
LAMBDA_UPPER_BOUND = 1e10
DIAGONAL_DAMPING = True


@dataclass(frozen=True)
class LMOutcome:
    """What a Levenberg–Marquardt run gives.

    Attributes:
        estimate: The final values. iterations: iterations run.
        cost_initial, cost_final: 0.5 * sum of squared whitened residuals (robust cost).
        converged: GTSAM's tolerance criteria met. reason: why the run stopped, in words.
        lambda_final: The damping at the end.
    """

    estimate: gtsam.Values
    iterations: int
    cost_initial: float
    cost_final: float
    converged: bool
    reason: str
    lambda_final: float


#: What GTSAM's variables are, for its errors (factors/keys.py's symbols).
_VARIABLE_NAMES = {"e": "the error parameters", "c": "T_cam_base", "h": "T_M_target",
                   "k": "the camera intrinsics"}  # fmt: skip


def _indeterminate(exc: RuntimeError, what: str) -> Exception:
    """GTSAM's indeterminate-system error as a :class:`ConvergenceError` naming the
    variable in the package's terms; any other error as it is."""
    text = str(exc)
    if "ndetermin" not in text:
        return exc
    m = re.search(r"Symbol: ([a-z])\d+", text)
    name = _VARIABLE_NAMES.get(m.group(1), m.group(0)) if m else "a variable"
    return ConvergenceError(
        f"{what} is indeterminate near {name}: these rows hardly "
        f"determine it (too few pictures, or poses too alike); add pictures that turn about "
        f"other axes, or hold parameters with --fix / --prior-sigma"
    )


def run_lm(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    max_iterations: int,
    diagonal_damping: bool = DIAGONAL_DAMPING,
) -> LMOutcome:
    """Levenberg–Marquardt with the package's tolerances and an honest convergence verdict."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(RELATIVE_TOLERANCE)
    params.setAbsoluteErrorTol(ABSOLUTE_TOLERANCE)
    params.setErrorTol(0.0)
    params.setlambdaUpperBound(LAMBDA_UPPER_BOUND)
    params.setDiagonalDamping(diagonal_damping)
    history: list[tuple[float, float]] = []

    def hook(it, before, after):
        history.append((float(before), float(after)))
        log.debug("  LM iteration %d: cost %.6g -> %.6g", it, before, after)

    params.iterationHook = hook
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    cost_initial = float(graph.error(values))
    est = optimizer.optimize()  # (an indeterminate step only raises its damping)
    iterations = int(optimizer.iterations())
    cost_final = float(graph.error(est))
    lam = float(optimizer.lambda_())
    before, after = history[-1] if history else (cost_initial, cost_final)
    decrease = before - after
    met = cost_final <= ABSOLUTE_TOLERANCE or (
        decrease >= 0
        and (decrease <= ABSOLUTE_TOLERANCE or decrease <= RELATIVE_TOLERANCE * abs(before))
    )
    if lam >= LAMBDA_UPPER_BOUND:
        converged, reason = (
            False,
            (
                f"stopped: the damping reached its upper bound ({LAMBDA_UPPER_BOUND:g}) with no "
                f"step lowering the cost"
            ),
        )
    elif met:
        converged = True
        reason = (
            f"converged: cost decrease {decrease:.3g} below the tolerances (relative "
            f"{RELATIVE_TOLERANCE:g}, absolute {ABSOLUTE_TOLERANCE:g}) after {iterations} "
            f"iteration(s)"
        )
    elif iterations >= max_iterations:
        converged, reason = False, f"stopped: iteration cap {max_iterations} reached"
    else:
        converged, reason = False, "stopped before meeting the tolerances"
    return LMOutcome(est, iterations, cost_initial, cost_final, converged, reason, lam)


def joint_covariance(graph: gtsam.NonlinearFactorGraph, est: gtsam.Values, n_free: int,
                     extra: tuple[tuple[int, int], ...] = ()):  # fmt: skip
    """Marginal covariance of (free parameters, T_cam_base, T_M_target), poses [dt; dr], then
    the variables of ``extra`` ((key, dimension) pairs, e.g. the refined intrinsics) in its
    order.

    GTSAM's Marginals (a sparse Cholesky factor) refuses an information matrix too poorly
    conditioned for it (three pictures whose motions leave a pose nearly free; intrinsics
    whose prior is eight orders weaker than the corners); the inverse of the dense
    information by its eigen-decomposition then gives the covariance, as wide as those rows
    leave it, unless that matrix is singular to working precision."""
    wanted = keys.unknown_keys(n_free) + [k for k, _ in extra]
    n_extra = sum(d for _, d in extra)
    try:
        marginal = gtsam.Marginals(graph, est).jointMarginalCovariance(gtsam.KeyVector(wanted))
        cov = np.block([[marginal.at(a, b) for b in wanted] for a in wanted])
    except RuntimeError as exc:
        cov = _dense_marginal(graph, est, wanted, n_free + 12 + n_extra, exc)
    order = np.concatenate([np.arange(n_free), n_free + FROM_GTSAM, n_free + 6 + FROM_GTSAM,
                            n_free + 12 + np.arange(n_extra)])  # fmt: skip
    return cov[np.ix_(order, order)]


def _dense_marginal(graph: gtsam.NonlinearFactorGraph, est: gtsam.Values, wanted: list[int],
                    n: int, exc: RuntimeError) -> np.ndarray:  # fmt: skip
    """The leading n x n block of the inverse dense information, ``wanted`` ordered first."""
    if "ndetermin" not in str(exc):
        raise exc
    ordering = gtsam.Ordering()
    for k in wanted:
        ordering.push_back(k)
    for k in est.keys():
        if k not in wanted:
            ordering.push_back(k)
    H = graph.linearize(est).hessian(ordering)[0]
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    if w[0] <= 1e-14 * w[-1]:
        raise _indeterminate(exc, "the estimate's information matrix") from exc
    return (V[:n] / w) @ V[:n].T


def add_parameter_priors(graph: gtsam.NonlinearFactorGraph, problem: Problem) -> None:
    """Gaussian priors (mean 0) on the free parameters that have a prior sigma."""
    pidx = np.flatnonzero(np.isfinite(problem.prior_sigma[problem.free]))
    if pidx.size:
        sigmas = problem.prior_sigma[problem.free][pidx]
        graph.add(parameter_prior(pidx, np.zeros(pidx.size), sigmas, problem.n_free))


def initial_values(problem: Problem, initial_errors=None, initial_poses=None) -> gtsam.Values:
    """Values holding the free parameters (default nominal) and the two poses."""
    e0 = problem.start_errors(initial_errors)
    X0, Y0 = initial_poses or (problem.T_cam_base0, problem.T_M_target0)
    values = gtsam.Values()
    if problem.n_free:
        values.insert(keys.ERRORS, e0[problem.free])
    values.insert(keys.CAM_BASE, gtsam.Pose3(X0))
    values.insert(keys.M_TARGET, gtsam.Pose3(Y0))
    return values


def free_parameters(values: gtsam.Values, n_free: int) -> np.ndarray:
    """The free parameters held in ``values`` (empty when there are none)."""
    return keys.parameters_of(values, n_free)


def solve_factor_graph(
    problem: Problem,
    robust_kernel: str = "none",
    max_iterations: int = 100,
    initial_errors: np.ndarray | None = None,
    initial_poses: tuple[np.ndarray, np.ndarray] | None = None,
    rows: np.ndarray | None = None,
) -> CalibrationResult:
    """Levenberg–Marquardt on the factor graph of a prepared problem.

    Args:
        problem: From :func:`~spherical_calib.calibration.problem.prepare`.
        robust_kernel: ``"none"``, ``"huber"`` or ``"cauchy"`` (see :mod:`factors.noise`).
        max_iterations: LM iteration cap.
        initial_errors: Start for the parameters (P,) (default: nominal, zero).
        initial_poses: Start (T_cam_base, T_M_target) (default: the problem's closed form).
        rows: Fit these rows only (0-based; default all); residuals cover every row.

    Returns:
        The :class:`CalibrationResult` (``method="factor-graph"``).
    """
    t0 = time.perf_counter()
    obs = problem.observations
    rows = np.arange(len(obs)) if rows is None else np.asarray(rows, int)
    batch = PoseBatch(problem.model, obs.joints, obs.T_cam_target)
    graph = gtsam.NonlinearFactorGraph()
    for k in rows:
        noise = robust(gaussian(covariance=problem.covariances[k]), robust_kernel, dim=6)
        graph.add(pose_factor(batch, k, noise))
    add_parameter_priors(graph, problem)
    values = initial_values(problem, initial_errors, initial_poses)
    lm = run_lm(graph, values, max_iterations)
    t_solve = time.perf_counter()
    cov = joint_covariance(graph, lm.estimate, problem.n_free)
    return build_result(
        problem,
        "factor-graph",
        free_params=free_parameters(lm.estimate, problem.n_free),
        T_cam_base=lm.estimate.atPose3(keys.CAM_BASE).matrix(),
        T_M_target=lm.estimate.atPose3(keys.M_TARGET).matrix(),
        covariance_free=cov,
        converged=lm.converged,
        convergence=lm.reason,
        iterations=lm.iterations,
        cost_initial=lm.cost_initial,
        cost_final=lm.cost_final,
        robust=robust_kernel,
        rows_used=rows,
        info={
            "batch_evaluations": batch.evaluations,
            "time_solve_s": t_solve - t0,
            "time_marginals_s": time.perf_counter() - t_solve,
            "lm_lambda_final": lm.lambda_final,
        },
    )
