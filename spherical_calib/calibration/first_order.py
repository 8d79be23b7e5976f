r"""The paper's first-order iterative method, beside the factor graph.

Each iteration, with the current errors lambda:

1. **Hand-eye.** Estimate T_C_0 = X and T_M_T = Y for the current model: closed form
   (:func:`~.handeye.robot_world_hand_eye`, first iteration) and a weighted Gauss–Newton
   refinement (:func:`~.handeye.refine_poses`).
2. **Pose errors.** The measured platform poses T_0_M^meas(k) = X^-1 A_k Y^-1 against the
   modelled T_0_M(q_k; lambda) give de_k = [p^meas - p; log(R^meas R^T)] in the base frame.
3. **Linear update.** Solve the stacked, weighted system de = J dlambda (J the 6xP parameter
   Jacobian of the mechanism, the five-bar's 6x14 sensitivity of SPEC §1.4) and set
   lambda <- lambda + dlambda. Nothing here is particular to a mechanism: any mechanism's J
   serves, and with no parameters (known platform poses) the method is step 1 alone.

**Weights.** Measurement noise n = [n_t; n_r] on A_k (camera frame, SPEC §2.1) reaches de_k as
G_k n with G_k = [[R_X^T, -R_X^T [c_k]x], [0, R_X^T]], c_k = R_A,k t(Y^-1); each row is
whitened by the inverse Cholesky factor of G_k Sigma_k G_k^T.

**Derivation.** To first order T_0_M(q; lambda + dl) = Exp(J dl) T_0_M(q; lambda) (SPEC §1.4),
so the model matches the measured platform pose when J dl = de. With X and Y re-estimated in
step 1, the fixed point of the iteration has zero gradient of the weighted pose cost with
respect to lambda *and* the poses, i.e. it is a stationary point of the same maximum-likelihood
problem the factor graph solves.

**The coupling of errors and poses (``update``).** Several errors act on the observations
almost as the unknown poses do (e.g. dtheta1 against a rotation of the camera about z_0,
correlation 0.999+). If step 3 ignores that (``update="plain"``), step 1 undoes most of each
update and the iteration converges linearly at a rate near the squared canonical correlation
of the two blocks, needing thousands of iterations. By default (``update="projected"``) step 3
solves the same linear system with the first-order effect of the poses on de_k added as
columns, [J, D_X, D_Y] [dl; dX; dY] = de, and applies dl only: the projection of de onto what
the poses cannot explain. A change dX = [dt; dr] of X in its body frame ({0}) moves
T_0_M^meas by the spatial twist -[dt; dr]; a change dY of Y by the {M}-frame twist -Ad_Y dY.
The step is then a Gauss–Newton step in lambda, and the iteration converges quadratically.

**Convergence.** Stop when the largest update |dlambda_i| is below ``tolerance`` (default
1e-10 rad or m), or after ``max_iterations`` (then ``converged`` is false). The covariance
reported is that of the final linearisation of all P + 12 unknowns, (A^T A)^-1 with A the
whitened Jacobian of the camera-frame residuals, plus any priors
(:func:`~spherical_calib.kinematics.identifiability.information`).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from factors.noise import ROBUST_K, robust_weight
from spherical_calib.calibration.handeye import refine_poses
from spherical_calib.calibration.problem import Problem
from spherical_calib.calibration.result import CalibrationResult, build_result
from spherical_calib.kinematics.identifiability import (
    covariance_from_information,
    information,
    unknown_scales,
    whitening_from_covariance,
)
from spherical_calib.kinematics.lie import pose_inverse, skew, so3_log
from spherical_calib.kinematics.observation import residual_jacobians

log = logging.getLogger(__name__)
UPDATES = ("projected", "plain")


def _platform_errors(A, X, Y, T_base_M):
    """de_k (N, 6) in {0} and the measured platform poses (N, 4, 4)."""
    T_meas = pose_inverse(X) @ A @ pose_inverse(Y)
    dR = T_meas[:, :3, :3] @ np.swapaxes(T_base_M[:, :3, :3], -1, -2)
    de = np.concatenate([T_meas[:, :3, 3] - T_base_M[:, :3, 3], so3_log(dR)], axis=-1)
    return de, T_meas


def _de_whitening(A, X, Y, covariances):
    """Whitening of de_k: inverse Cholesky factor of G Sigma G^T (see the module docstring)."""
    RXt = X[:3, :3].T
    c = np.einsum("nij,j->ni", A[:, :3, :3], pose_inverse(Y)[:3, 3])
    G = np.zeros((len(A), 6, 6))
    G[:, :3, :3] = RXt
    G[:, :3, 3:] = -RXt @ skew(c)
    G[:, 3:, 3:] = RXt
    return whitening_from_covariance(G @ covariances @ np.swapaxes(G, -1, -2))


def _pose_columns(T_meas, Y):
    """d de / d[dX; dY] (N, 6, 12): the measured platform pose's response to the poses."""
    n = len(T_meas)
    p = T_meas[:, :3, 3]
    D = np.zeros((n, 6, 12))
    # X <- X Exp(xi): T_meas <- Exp(-xi) T_meas; de = [dp; dphi] = [-dt - dr x p; -dr].
    D[:, :3, :3] = -np.eye(3)
    D[:, :3, 3:6] = skew(p)
    D[:, 3:, 3:6] = -np.eye(3)
    # Y <- Y Exp(eta): T_meas <- T_meas Exp(-Ad_Y eta), a body twist in {M}.
    R_Y, t_Y = Y[:3, :3], Y[:3, 3]
    R_M = T_meas[:, :3, :3]
    # body twist zeta = -[R_Y eta_t + t_Y x (R_Y eta_r); R_Y eta_r]; in {0}: dphi = R_M zeta_w,
    # dp = R_M zeta_v (the origin of {M} moves by R_M zeta_v).
    D[:, :3, 6:9] = -R_M @ R_Y
    D[:, :3, 9:12] = -R_M @ skew(t_Y) @ R_Y
    D[:, 3:, 9:12] = -R_M @ R_Y
    return D


def _covariance(problem: Problem, errors, X, Y) -> np.ndarray:
    """Covariance of the final linearisation over (free parameters, poses)."""
    T_base_M, J = problem.mechanism.pose_and_jacobian(errors, problem.q)
    D_e, D_c, D_h = residual_jacobians(X, T_base_M, Y, J)
    Aw = problem.whiten @ np.concatenate([D_e[..., problem.free], D_c, D_h], axis=-1)
    prior = np.concatenate([problem.prior_sigma[problem.free], np.full(12, np.inf)])
    scales = unknown_scales(problem.mechanism)[np.r_[problem.free, np.ones(12, bool)]]
    return covariance_from_information(information(Aw, prior), scales)


def solve_first_order(
    problem: Problem,
    robust_kernel: str = "none",
    max_iterations: int = 100,
    tolerance: float = 1e-10,
    update: str = "projected",
    initial_errors: np.ndarray | None = None,
    initial_poses: tuple[np.ndarray, np.ndarray] | None = None,
    rows: np.ndarray | None = None,
) -> CalibrationResult:
    """The first-order iterative method on a prepared problem (see the module docstring).

    Args:
        problem: From :func:`~spherical_calib.calibration.problem.prepare`.
        robust_kernel: ``"none"``, ``"huber"`` or ``"cauchy"``: iteratively re-weighted rows.
        max_iterations: Iteration cap.
        tolerance: Convergence threshold on max |dlambda_i| (rad or m).
        update: ``"projected"`` (default) or ``"plain"`` (de = J dlambda only).
        initial_errors: Start for the parameters (P,) (default: nominal).
        initial_poses: Start (T_cam_base, T_M_target) (default: the problem's closed form).
        rows: Fit these rows only (0-based; default all); residuals cover every row.

    Returns:
        The :class:`CalibrationResult` (``method="first-order"``).
    """
    full = problem
    rows = np.arange(len(problem.observations)) if rows is None else np.asarray(rows, int)
    problem = problem.subset(rows)
    if update not in UPDATES:
        raise ValueError(f"update must be one of {UPDATES}")
    t0 = time.perf_counter()
    A = problem.observations.T_cam_target
    free = problem.free
    lam = problem.start_errors(initial_errors).copy()
    X, Y = initial_poses or (problem.T_cam_base0, problem.T_M_target0)
    weights = np.ones(len(A))
    ps = problem.prior_sigma[free]
    pk = np.flatnonzero(np.isfinite(ps))
    converged = False
    it = 0
    step = np.zeros(0)
    for it in range(1, max_iterations + 1):
        T_base_M, J = problem.mechanism.pose_and_jacobian(lam, problem.q)
        sw = np.sqrt(weights)[:, None, None]
        X, Y, _ = refine_poses(A, T_base_M, X, Y, problem.whiten * sw)
        if problem.n_free == 0:  # nothing but the poses: step 1 is the whole method
            converged = True
            break
        de, T_meas = _platform_errors(A, X, Y, T_base_M)
        W = _de_whitening(A, X, Y, problem.covariances)
        if robust_kernel != "none":
            m2 = np.sum(np.einsum("nij,nj->ni", W, de) ** 2, axis=-1)
            weights = robust_weight(m2, robust_kernel, ROBUST_K)
            sw = np.sqrt(weights)[:, None, None]
        cols = J[..., free]
        if update == "projected":
            cols = np.concatenate([cols, _pose_columns(T_meas, Y)], axis=-1)
        M = (sw * W @ cols).reshape(-1, cols.shape[-1])
        b = (sw[..., 0] * np.einsum("nij,nj->ni", W, de)).reshape(-1)
        if pk.size:  # priors: rows (lambda_k + dl_k) / sigma_k ~ 0
            P = np.zeros((pk.size, cols.shape[-1]))
            P[np.arange(pk.size), pk] = 1.0 / ps[pk]
            M = np.concatenate([M, P])
            b = np.concatenate([b, -lam[free][pk] / ps[pk]])
        step = np.linalg.lstsq(M, b, rcond=None)[0][: problem.n_free]
        lam[free] += step
        log.debug("  first-order iteration %d: max |dlambda| = %.3g", it, np.max(np.abs(step)))
        if np.max(np.abs(step)) < tolerance:
            converged = True
            break
    T_base_M, _ = problem.mechanism.pose_and_jacobian(lam, problem.q)
    X, Y, _ = refine_poses(A, T_base_M, X, Y, problem.whiten * np.sqrt(weights)[:, None, None])
    if converged:
        reason = (
            f"converged: largest update {np.max(np.abs(step), initial=0.0):.3g} below "
            f"{tolerance:g} after {it} iteration(s)"
        )
    else:
        reason = (
            f"stopped: iteration cap {max_iterations} reached (last update "
            f"{np.max(np.abs(step), initial=0.0):.3g})"
        )
    start = problem.residuals(problem.start_errors(), problem.T_cam_base0, problem.T_M_target0)
    after = problem.residuals(lam, X, Y)
    return build_result(
        full,
        "first-order",
        free_params=lam[free],
        T_cam_base=X,
        T_M_target=Y,
        covariance_free=_covariance(problem, lam, X, Y),
        converged=converged,
        convergence=reason,
        iterations=it,
        cost_initial=0.5 * float(np.sum(start.mahalanobis2)),
        cost_final=0.5 * float(np.sum(weights * after.mahalanobis2)),
        robust=robust_kernel,
        rows_used=rows,
        info={"update": update, "tolerance": tolerance, "time_solve_s": time.perf_counter() - t0},
    )


__all__ = ["solve_first_order"]
