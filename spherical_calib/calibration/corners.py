"""Corner-level calibration: one pixel factor per picture, over any mechanism.

PnP's pose from one picture is far better determined laterally than in depth and tilt, so an
isotropic pose-level fit is inefficient. Fitting the detected corners themselves (the actual
measurements) with a fixed, calibrated camera reaches the corner-level Cramér–Rao bound.

Inputs are arrays (:class:`~spherical_calib.measurements.CornerData`) and the pose-level
:class:`~.problem.Problem` of the same rows (parameters, priors, start); the pose-level
solution is the start; then Levenberg–Marquardt on the corner factors of
:mod:`factors.corner_factor`. With ``refine_intrinsics`` the 9 intrinsics are unknowns too,
with the priors :data:`INTRINSICS_PRIOR` around the given camera.

**The corner noise model** (``noise_model``):

- ``"per-picture"`` (the default): picture k's corners have variance
  sigma_k^2 = phi s_k^2 + tau^2, where s_k^2 = SSR_k / (2 M_k - 6) is the picture's own PnP
  residual variance (the detector's noise differs by 2x between head-on and tilted boards),
  and the level is set by the calibration's own misfit: if the weighted chi-square per degree
  of freedom exceeds 1, a common per-corner variance tau^2 >= 0 (model misfit: lens or robot
  errors the model does not have) is added until it is 1; if it is below 1, phi < 1 scales
  the PnP variances down. The weights and the solve are iterated until tau and phi settle.
- ``"pooled"``: one sigma for every corner, from the calibration misfit,
  sigma^2 = SSR / (2 C - n_unknowns).
- a given ``sigma_px``: that sigma for every corner, nothing estimated.

**Per-picture pose errors.** Corner errors that are coherent within a picture (what is left of
the detector's sub-pixel bias, a lens or robot error the model lacks) reach the estimate as a
pose error of that picture, which no per-corner noise level shows: they barely change the
pooled corner misfit, but make each picture's PnP pose disagree with the calibrated model more
than the corner noise predicts. The ratio of that disagreement to its expectation,
:func:`pose_variance_factor` kappa (6 N - n_unknowns dof), scales the reported covariance by
max(kappa, 1) (never down: with few pictures kappa is noisy). On independent rendered devices
this is what brings the NEES to 1 (``benchmarks/corner_level.py``).

**Outliers** follow the package's rule (:mod:`.result`): a picture whose chi-square under the
fitted noise model exceeds the 99.9% quantile of chi2(2 M_k). ``benchmarks/corner_level.py``
measures the NEES and the false-outlier rate of each noise model on independent rendered
devices.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from factors import keys
from factors.corner_factor import CornerBatch, corner_factor, corner_jacobian
from factors.noise import robust
from spherical_calib.calibration.graph import (
    add_parameter_priors,
    free_parameters,
    initial_values,
    joint_covariance,
    run_lm,
)
from spherical_calib.calibration.problem import Problem
from spherical_calib.calibration.result import CalibrationResult, build_result
from spherical_calib.calibration.solve import robust_refit, with_context
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.identifiability import information
from spherical_calib.measurements import CornerData

#: Prior std of refined intrinsics, relative to fx, fy for the focal lengths, px for the
#: principal point, absolute for the distortion coefficients.
INTRINSICS_PRIOR = np.array([0.01, 0.01, 5.0, 5.0, 0.05, 0.05, 0.005, 0.005, 0.05])
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
NOISE_MODELS = ("per-picture", "pooled")
NOISE_ROUNDS = 6
NOISE_TOLERANCE = 1e-3


@dataclass(frozen=True)
class CornerNoise:
    """Per-picture corner noise std and how it was set.

    Attributes:
        sigma_px: Corner noise std of each picture, px. Shape (N,).
        description: In words, for the summary and result.json.
        model: "given", "pooled" or "per-picture". tau_px, phi: the misfit terms.
    """

    sigma_px: np.ndarray
    description: str
    model: str
    tau_px: float = 0.0
    phi: float = 1.0


def _batch(problem: Problem, corners: CornerData, refine_intrinsics: bool) -> CornerBatch:
    return CornerBatch(problem.model, problem.q, corners.picture, corners.points_target,
                       corners.pixels, corners.intrinsics, refine_intrinsics)  # fmt: skip


def corner_fisher(problem: Problem, corners: CornerData, errors, T_cam_base, T_M_target,
                  sigma_px) -> np.ndarray:  # fmt: skip
    """Fisher information of the P + 12 unknowns from the corners ([dt; dr] pose order).

    ``sigma_px`` is a scalar or one std per picture (N,).
    """
    A = corner_jacobian(
        problem.mechanism, np.asarray(errors, float), T_cam_base, T_M_target,
        corners.intrinsics, problem.q, corners.picture, corners.points_target,
    )  # fmt: skip
    s = np.broadcast_to(np.asarray(sigma_px, float), (corners.n_rows,))[corners.picture]
    return information(A / s[:, None, None])


def _pnp_variance(corners: CornerData) -> np.ndarray:
    """s_k^2 per picture from its own PnP fit, px^2 (NaN where unknown)."""
    dof = corners.pnp_dof
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(dof > 0, corners.pnp_ssr_px2 / dof, np.nan)


def _next_noise(model: str, ssr, m, s2, n_unknowns: int, rows) -> tuple[np.ndarray, float, float]:
    """(variance per picture, tau^2, phi) matching the misfit on the fitted rows."""
    dof = float(np.sum(2 * m[rows])) - n_unknowns
    if model == "pooled" or not np.all(np.isfinite(s2[rows])):
        var = float(np.sum(ssr[rows])) / max(dof, 1.0)
        return np.full(len(m), var), 0.0, 1.0
    chi2 = float(np.sum(ssr[rows] / s2[rows]))
    if chi2 <= dof:
        phi = chi2 / max(dof, 1.0)
        return phi * s2, 0.0, phi
    lo, hi = 0.0, float(np.max(ssr[rows] / (2 * m[rows])))
    for _ in range(100):  # sum ssr / (s2 + tau2) = dof, decreasing in tau2
        mid = 0.5 * (lo + hi)
        if np.sum(ssr[rows] / (s2[rows] + mid)) > dof:
            lo = mid
        else:
            hi = mid
    tau2 = 0.5 * (lo + hi)
    return s2 + tau2, tau2, 1.0


def solve_corner_level(
    problem: Problem,
    corners: CornerData,
    start: CalibrationResult,
    sigma_px: float | None = None,
    robust_kernel: str = "none",
    max_iterations: int = 100,
    refine_intrinsics: bool = False,
    noise_model: str = "per-picture",
    refit_inliers: bool = True,
) -> CalibrationResult:
    """The corner-level solve, with the noise model and the robust path of the module doc.

    Args:
        problem: The pose-level problem of the same rows (parameters, priors, residuals).
        corners: The detected corners (:class:`~spherical_calib.measurements.CornerData`).
        start: A pose-level result to start from.
        sigma_px: Corner noise std, px (default: estimated, see ``noise_model``).
        robust_kernel: ``"none"``, ``"huber"`` or ``"cauchy"`` on each picture's residual
            (threshold scaled to its dimension 2 M_k); finds outliers only.
        max_iterations: LM cap.
        refine_intrinsics: Estimate the 9 intrinsics too.
        noise_model: ``"per-picture"`` or ``"pooled"`` (when ``sigma_px`` is not given).
        refit_inliers: Gaussian refit on the inliers after a robust stage.

    Returns:
        A :class:`CalibrationResult` (``method="factor-graph"``, ``info["level"]="corner"``).
    """
    if noise_model not in NOISE_MODELS:
        raise InputError(f"unknown corner noise model {noise_model!r}; choose from "
                         f"{', '.join(NOISE_MODELS)}")  # fmt: skip
    if corners.n_rows != len(problem.observations):
        raise InputError("the corner data and the observations have different rows",
                         corners.source)  # fmt: skip
    m = corners.corners_per_picture()

    def solve_at(noise: CornerNoise, first: CalibrationResult) -> CalibrationResult:
        """The robust path at a fixed noise, every stage starting from ``first``."""
        return robust_refit(
            lambda rows, kernel, s: _fit(problem, corners, s or first, noise, rows, kernel,
                                         max_iterations, refine_intrinsics),
            corners.n_rows, robust_kernel, refit_inliers,
        )  # fmt: skip

    if sigma_px is not None:
        if not (float(sigma_px) > 0):
            raise InputError("the corner noise sigma_px must be positive (pass --sigma-px)")
        given = CornerNoise(np.full(corners.n_rows, float(sigma_px)),
                            f"given: sigma_px = {float(sigma_px):.4g} px", "given")  # fmt: skip
        return with_context(problem, solve_at(given, start))

    s2 = _pnp_variance(corners)
    model = noise_model if np.all(np.isfinite(s2)) else "pooled"
    var = s2 if model == "per-picture" else np.full(corners.n_rows, corners.pooled_sigma_px**2)
    if not np.all(np.isfinite(var) & (var > 0)):
        raise InputError("no per-picture PnP residuals to start the corner noise from; pass "
                         "--sigma-px", corners.source)  # fmt: skip
    noise = CornerNoise(np.sqrt(var), "PnP residuals (start)", model)
    n_unknowns = problem.n_free + 12 + (9 if refine_intrinsics else 0)
    result, history = start, []
    for _ in range(NOISE_ROUNDS):
        result = solve_at(noise, result)
        ssr = np.asarray(result.info["picture_ssr_px2"])
        # The noise is fitted to the rows the estimate is fitted to.
        rows = np.arange(corners.n_rows)
        if robust_kernel != "none" and refit_inliers:
            rows = np.setdiff1d(rows, result.outliers)
        new_var, tau2, phi = _next_noise(model, ssr, m, s2, n_unknowns, rows)
        change = np.max(np.abs(np.sqrt(new_var) / noise.sigma_px - 1.0))
        history.append({"tau_px": math.sqrt(tau2), "phi": phi, "max_change": float(change)})
        noise = CornerNoise(np.sqrt(new_var), _describe(model, new_var, tau2, phi), model,
                            math.sqrt(tau2), phi)  # fmt: skip
        if change < NOISE_TOLERANCE:
            break
    # The final solve at the settled noise (changes below tolerance: the estimate is the same).
    result = solve_at(noise, result)
    result = dataclasses.replace(result, info=dict(result.info, noise_rounds=history))
    return with_context(problem, result)


def pose_variance_factor(
    corners: CornerData, ssr: np.ndarray, sigma_px: np.ndarray, rows: np.ndarray, n_unknowns: int
) -> tuple[float, int]:
    """kappa = sum_k (SSR_k - SSR_pnp,k) / sigma_k^2 / (6 N - n_unknowns), and its dof.

    SSR_k - SSR_pnp,k is how much worse the calibrated model fits picture k than the picture's
    own PnP pose: the squared distance between the two poses in that picture's information
    metric. With independent corner errors its sum is chi2 with 6 N - n_unknowns dof; errors
    that are coherent within a picture (the detector's residual sub-pixel bias, a lens or robot
    error the model lacks) make it larger, and they reach the estimate as per-picture pose
    errors the per-corner noise does not show. NaN (and no scaling) without PnP residuals.
    """
    rows = np.asarray(rows, int)
    pnp = corners.pnp_ssr_px2[rows]
    dof = 6 * rows.size - n_unknowns
    if dof <= 0 or not np.all(np.isfinite(pnp)):
        return float("nan"), max(dof, 0)
    return float(np.sum((ssr[rows] - pnp) / sigma_px[rows] ** 2) / dof), dof


def _describe(model: str, var: np.ndarray, tau2: float, phi: float) -> str:
    s = np.sqrt(var)
    if model == "pooled":
        return f"estimated from the calibration misfit: sigma_px = {s[0]:.4g} px (pooled)"
    text = (
        f"per picture from its PnP residual ({np.min(s):.4g}–{np.max(s):.4g} px, median "
        f"{np.median(s):.4g} px)"
    )
    if tau2 > 0:
        text += f", plus {math.sqrt(tau2):.4g} px per corner of model misfit"
    elif phi < 1:
        text += f", scaled by {math.sqrt(phi):.3f} to the calibration misfit"
    return text


def _fit(
    problem: Problem,
    corners: CornerData,
    start: CalibrationResult,
    noise: CornerNoise,
    rows: np.ndarray | None,
    robust_kernel: str,
    max_iterations: int,
    refine_intrinsics: bool,
) -> CalibrationResult:
    """One LM run on the corner factors of ``rows`` (all by default), result over all rows."""
    t0 = time.perf_counter()
    rows = np.arange(corners.n_rows) if rows is None else np.asarray(rows, int)
    batch = _batch(problem, corners, refine_intrinsics)
    m = corners.corners_per_picture()
    graph = gtsam.NonlinearFactorGraph()
    for k in rows:
        base = gtsam.noiseModel.Isotropic.Sigma(int(2 * m[k]), float(noise.sigma_px[k]))
        graph.add(corner_factor(batch, k, robust(base, robust_kernel)))
    add_parameter_priors(graph, problem)
    values = initial_values(problem, start.errors.vector, (start.T_cam_base, start.T_M_target))
    k0 = batch.intrinsics
    if refine_intrinsics:
        start_k = start.info.get("intrinsics")
        k_init = np.array([start_k[n] for n in INTRINSIC_NAMES]) if start_k else k0
        prior = INTRINSICS_PRIOR * np.r_[abs(k0[0]), abs(k0[1]), np.ones(7)]
        values.insert(keys.INTRINSICS, k_init)
        graph.add(gtsam.PriorFactorVector(keys.INTRINSICS, k0,
                                          gtsam.noiseModel.Diagonal.Sigmas(prior)))  # fmt: skip
    lm = run_lm(graph, values, max_iterations)
    t_solve = time.perf_counter()
    est = lm.estimate
    cov = joint_covariance(graph, est, problem.n_free)
    X, Y = est.atPose3(keys.CAM_BASE).matrix(), est.atPose3(keys.M_TARGET).matrix()
    free = free_parameters(est, problem.n_free)
    kk = est.atVector(keys.INTRINSICS) if refine_intrinsics else k0
    r = batch.evaluate(free, X, Y, kk)[0]
    ssr = np.bincount(corners.picture, weights=np.sum(r**2, axis=-1), minlength=corners.n_rows)
    chi2 = ssr / noise.sigma_px**2
    kappa, kappa_dof = pose_variance_factor(
        corners, ssr, noise.sigma_px, rows, problem.n_free + 12 + (9 if refine_intrinsics else 0)
    )
    cov = cov * max(kappa, 1.0)
    info = {
        "level": "corner",
        "noise": "corner noise " + noise.description,
        "corner_noise": {"model": noise.model, "sigma_px": noise.sigma_px.tolist(),
                         "tau_px": noise.tau_px, "phi": noise.phi,
                         "pose_variance_factor": kappa, "pose_variance_dof": kappa_dof,
                         "covariance_scaled_by": max(kappa, 1.0)},
        "sigma_px": float(np.sqrt(np.mean(noise.sigma_px**2))),
        "picture_ssr_px2": ssr.tolist(),
        "pnp_ssr_px2": corners.pnp_ssr_px2.tolist(),
        "n_corners": int(m.sum()),
        "pixel_rms_after": float(np.sqrt(np.mean(r[np.isin(corners.picture, rows)] ** 2))),
        "time_solve_s": t_solve - t0,
        "time_marginals_s": time.perf_counter() - t_solve,
        "pose_level_start": {"iterations": start.iterations, "converged": start.converged},
    }  # fmt: skip
    if refine_intrinsics:
        info["intrinsics"] = dict(zip(INTRINSIC_NAMES, kk.tolist(), strict=True))
        kcov = gtsam.Marginals(graph, est).marginalCovariance(keys.INTRINSICS)
        info["intrinsics_sigma"] = dict(
            zip(INTRINSIC_NAMES, np.sqrt(np.diag(kcov)).tolist(), strict=True)
        )
    return build_result(
        problem,
        "factor-graph",
        free_params=free,
        T_cam_base=X,
        T_M_target=Y,
        covariance_free=cov,
        converged=lm.converged,
        convergence=lm.reason,
        iterations=lm.iterations,
        cost_initial=lm.cost_initial,
        cost_final=lm.cost_final,
        robust=robust_kernel,
        row_chi2=chi2,
        row_dof=2 * m,
        n_unknowns_extra=9 if refine_intrinsics else 0,
        rows_used=rows,
        info=info,
    )
