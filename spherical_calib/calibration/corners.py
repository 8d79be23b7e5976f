"""Corner-level calibration: one pixel factor per picture, over any mechanism.

PnP's pose from one picture is far better determined laterally than in depth and tilt, so an
isotropic pose-level fit is inefficient. Fitting the detected corners themselves (the actual
measurements) with a fixed, calibrated camera reaches the corner-level Cramér–Rao bound.

Inputs are arrays (:class:`~spherical_calib.measurements.CornerData`) and the pose-level
:class:`~.problem.Problem` of the same rows (parameters, priors, start); the pose-level
solution is the start; then Levenberg–Marquardt on the corner factors of
:mod:`factors.corner_factor`. With ``refine_intrinsics`` the 9 intrinsics are unknowns too,
with the priors :data:`INTRINSICS_PRIOR` around the given camera.

**The noise model** (:mod:`.noise_model`). Picture k's corners have the covariance

    V_k = sigma_k^2 I + D_k Sigma_de,k D_k^T

- sigma_k, the picture's corner noise: its own within-pose residual (the residual of the
  picture fitted with a free pose, at the current intrinsics: 2 M_k - 6 degrees of freedom)
  shrunk towards the other pictures' by an empirical-Bayes prior
  (:func:`~.variance.moderated_variances`; the detector's noise differs by about 2x between a
  head-on and a tilted board, so the prior's scale follows each board's tilt and distance,
  :func:`~spherical_calib.measurements.corner_noise_covariates`, where there are enough
  pictures). ``noise_model="pooled"`` uses one level for every picture; a given ``sigma_px``
  fixes it;
- D_k Sigma_de,k D_k^T, the device's per-pose error, coherent over all corners of the picture:
  joint reading errors and an isotropic platform error (:mod:`spherical_calib.kinematics
  .per_pose`), their variances estimated by REML with the solve, each term kept only where the
  data support it. This is also where errors that are coherent within a picture but come from
  the measurement (the detector's residual sub-pixel bias) go: they reach the estimate as a
  pose error of that picture, which no per-corner noise level can describe.

**Outliers** follow the tests of :mod:`.noise_model`: a picture's pose against the model
under the per-pose error (its pose shift, each joint reading's offset), and its corners
against its own pose under the corner noise prior (F(2 M_k - 6, nu0); the prior is fitted to
every picture the tests do not reject, the tested one included, which makes the test a little
conservative for a bad picture).
``benchmarks/corner_level.py`` measures the NEES, the estimated per-pose error against the
truth, the false-outlier rate and the held-out predictive chi-square on independent rendered
devices.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors import keys
from factors.corner_factor import CornerBatch, corner_factor, corner_jacobian, corner_linearisation
from factors.noise import full_covariance, robust
from spherical_calib.calibration.graph import (
    add_parameter_priors,
    free_parameters,
    initial_values,
    joint_covariance,
    run_lm,
)
from spherical_calib.calibration.noise_model import (
    PER_POSE_MODES,
    TEST_SIZE,
    CornerRows,
    Linearisation,
    NoiseState,
    RowTests,
    Terms,
    pose_tests,
    settle,
    with_noise_info,
)
from spherical_calib.calibration.problem import Problem, fewest_rows
from spherical_calib.calibration.result import CalibrationResult, build_result
from spherical_calib.calibration.solve import (
    describe_noise,
    prior_terms,
    tests_in_order,
    with_context,
)
from spherical_calib.calibration.variance import (
    CornerNoisePrior,
    covariance_correction,
    moderated_variances,
    select,
)
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.identifiability import (
    identifiability_of_jacobian,
)
from spherical_calib.kinematics.mechanism import Parameters
from spherical_calib.measurements import CornerData, MeasurementNoise, corner_noise_covariates
from spherical_calib.stats import f_quantile

#: Prior std of refined intrinsics, relative to fx, fy for the focal lengths, px for the
#: principal point, absolute for the distortion coefficients.
INTRINSICS_PRIOR = np.array([0.01, 0.01, 5.0, 5.0, 0.05, 0.05, 0.005, 0.005, 0.05])
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
NOISE_MODELS = ("per-picture", "pooled")


def _batch(problem: Problem, corners: CornerData, refine_intrinsics: bool) -> CornerBatch:
    return CornerBatch(problem.model, problem.q, corners.picture, corners.points_target,
                       corners.pixels, corners.intrinsics, refine_intrinsics)  # fmt: skip


@dataclass(frozen=True)
class CornerStart:
    """Where the corner-level solve starts when no pose-level result is given: the nominal
    parameters (the held ones at their values) and the closed-form hand-eye poses of the PnP
    poses at the nominal model (:func:`~.problem.prepare`'s start). It needs no pose-level
    solve, so a first batch of a few pictures calibrates whenever its corners determine the
    unknowns, however poorly its PnP poses alone would.

    Attributes mirror the :class:`CalibrationResult` fields the solve reads.
    """

    errors: Parameters
    T_cam_base: np.ndarray
    T_M_target: np.ndarray
    info: dict = field(default_factory=dict)
    iterations: int = 0
    converged: bool = True

    @staticmethod
    def of(problem: Problem) -> CornerStart:
        return CornerStart(Parameters(problem.names, problem.start_errors()),
                           problem.T_cam_base0, problem.T_M_target0,
                           {"start": "nominal parameters, closed-form hand-eye poses"})  # fmt: skip


def corner_identifiability(problem: Problem, corners: CornerData, start, sigma2: np.ndarray):
    """The identifiability of the unknowns from the corners at ``start`` (each picture's
    corners whitened by its noise), as :func:`~spherical_calib.kinematics.identifiability
    .identifiability` reports it for poses."""
    A = corner_jacobian(problem.mechanism, start.errors.vector, start.T_cam_base,
                        start.T_M_target, corners.intrinsics, problem.q, corners.picture,
                        corners.points_target)  # fmt: skip
    A = A / np.sqrt(sigma2)[corners.picture, None, None]
    free = np.concatenate([problem.free, np.ones(12, bool)])
    prior = np.concatenate([problem.prior_sigma, np.full(12, np.inf)])
    return identifiability_of_jacobian(A.reshape(-1, A.shape[-1]), problem.mechanism,
                                       corners.n_rows, free, prior)  # fmt: skip


@dataclass(frozen=True)
class FreePoses:
    """Each picture's pose fitted to its own corners alone (PnP by Gauss–Newton, numpy).

    Attributes:
        T_cam_target: The poses T_C_T (N, 4, 4).
        covariance: Their covariance over [t; r] (camera frame, t' = t + dt, R' = Exp(dr) R:
            the observation noise convention), from each picture's own residual (N, 6, 6).
        variance_px2: Each picture's residual variance per coordinate, SSR / (2 M - 6) (N,).
        dof: 2 M - 6 (N,).
        d_intrinsics: Each pose's derivative [dt; dr] by the intrinsics it was fitted at, in
            :data:`INTRINSIC_NAMES` order (N, 6, 9): a pose solved at refined intrinsics
            carries their error, which the calibration's poses share.
    """

    T_cam_target: np.ndarray
    covariance: np.ndarray
    variance_px2: np.ndarray
    dof: np.ndarray
    d_intrinsics: np.ndarray


def free_pose_fit(corners: CornerData, T_start: np.ndarray, iterations: int = 20) -> FreePoses:
    """Fit every picture's pose to its corners with the corners' camera (``corners.intrinsics``,
    e.g. a calibration's refined ones), by Gauss–Newton from ``T_start`` (N, 4, 4)."""
    from factors.camera import pixel_from_camera_point
    from spherical_calib.kinematics.lie import skew, so3_exp

    T = np.array(T_start, dtype=float)
    pic, N = corners.picture, corners.n_rows
    for _ in range(iterations):
        q = np.einsum("cij,cj->ci", T[pic, :3, :3], corners.points_target)
        uv, D_p, _ = pixel_from_camera_point(q + T[pic, :3, 3], corners.intrinsics, True)
        r = uv - corners.pixels
        G = np.concatenate([D_p, -D_p @ skew(q)], axis=-1)  # (C, 2, 6)
        GtG = np.zeros((N, 6, 6))
        Gtr = np.zeros((N, 6))
        np.add.at(GtG, pic, np.einsum("cma,cmb->cab", G, G))
        np.add.at(Gtr, pic, np.einsum("cma,cm->ca", G, r))
        step = -np.linalg.solve(GtG, Gtr[..., None])[..., 0]
        T[:, :3, 3] += step[:, :3]
        T[:, :3, :3] = so3_exp(step[:, 3:]) @ T[:, :3, :3]
        if np.max(np.abs(step)) < 1e-13:
            break
    q = np.einsum("cij,cj->ci", T[pic, :3, :3], corners.points_target)
    uv, D_p, D_k = pixel_from_camera_point(q + T[pic, :3, 3], corners.intrinsics, True)
    r = uv - corners.pixels
    G = np.concatenate([D_p, -D_p @ skew(q)], axis=-1)
    GtG = np.zeros((N, 6, 6))
    GtK = np.zeros((N, 6, 9))
    np.add.at(GtG, pic, np.einsum("cma,cmb->cab", G, G))
    np.add.at(GtK, pic, np.einsum("cma,cmk->cak", G, D_k))
    dof = (2 * corners.corners_per_picture() - 6).astype(float)
    s2 = np.bincount(pic, np.sum(r * r, axis=-1), N) / dof
    # The normal equations sum_c G_c^T r_c(a, k) = 0 moved with k (Gauss-Newton, to first order).
    d_k = -np.linalg.solve(GtG, GtK)
    return FreePoses(T, s2[:, None, None] * np.linalg.inv(GtG), s2, dof, d_k)


def intrinsics_of(result: CalibrationResult, corners: CornerData) -> np.ndarray:
    """The camera of ``result`` (its refined intrinsics, in :data:`INTRINSIC_NAMES` order),
    else the corners' own."""
    k = result.info.get("intrinsics")
    return np.array([k[n] for n in INTRINSIC_NAMES]) if k else corners.intrinsics


def intrinsics_prior(k0: np.ndarray) -> np.ndarray:
    """The refined intrinsics' prior std about camera.json's k0 (:data:`INTRINSICS_PRIOR`)."""
    return INTRINSICS_PRIOR * np.r_[abs(k0[0]), abs(k0[1]), np.ones(7)]


def within_pose_ssr(corners: CornerData, intrinsics: np.ndarray, T_start: np.ndarray) -> np.ndarray:
    """Each picture's corners against its own best pose at these intrinsics: its least sum of
    squared pixel residuals over a free pose (its PnP residual there, nested in the
    calibration's; :func:`free_pose_fit` from ``T_start``, the detections' own poses), px^2
    (N,)."""
    own_camera = dataclasses.replace(corners, intrinsics=np.asarray(intrinsics, float))
    within = free_pose_fit(own_camera, T_start)
    return within.variance_px2 * within.dof


def corner_rows_linearisation(problem: Problem, corners: CornerData, result: CalibrationResult,
                              refine_intrinsics: bool,
                              within_ssr: np.ndarray | None = None) -> Linearisation:  # fmt: skip
    """The pictures linearised at ``result``: every picture's 2 M_k pixel residuals (padded
    to the largest picture), their Jacobians over the unknowns (free parameters, T_cam_base,
    T_M_target [dt; dr], and the intrinsics when refined) and their derivative by the
    platform error de; with each picture's :func:`within_pose_ssr` at the result's intrinsics
    (``within_ssr`` when the caller has it for them)."""
    errors = result.errors.vector
    k = intrinsics_of(result, corners)
    r, D_de, J, D_cb, D_mt, D_k = corner_linearisation(
        problem.mechanism, errors, result.T_cam_base, result.T_M_target, k, problem.q,
        corners.picture, corners.points_target, corners.pixels,
    )  # fmt: skip
    pic = corners.picture
    blocks = [(D_de @ J[pic])[..., problem.free], D_cb, D_mt] + ([D_k] if refine_intrinsics
                                                                 else [])  # fmt: skip
    Hc = np.concatenate(blocks, axis=-1)
    n_unknowns = Hc.shape[-1]
    m = corners.corners_per_picture()
    N, width = corners.n_rows, 2 * int(m.max())
    slot = np.arange(len(pic)) - np.searchsorted(pic, pic)
    v = np.zeros((N, width))
    H = np.zeros((N, width, n_unknowns))
    D = np.zeros((N, width, 6))
    for c in (0, 1):
        v[pic, 2 * slot + c] = r[:, c]
        H[pic, 2 * slot + c] = Hc[:, c]
        D[pic, 2 * slot + c] = D_de[:, c]
    info, grad, const = prior_terms(problem, errors[problem.free], n_unknowns)
    if refine_intrinsics:
        w = 1.0 / intrinsics_prior(corners.intrinsics) ** 2
        d = k - corners.intrinsics
        sl = slice(n_unknowns - 9, n_unknowns)
        info[sl, sl] += np.diag(w)
        grad[sl] += w * d
        const += float(np.sum(w * d * d))
    # Each picture's corners against its own best pose: the projection above is that residual
    # to first order only, and at a point off by the per-pose error (mm, tenths of a degree)
    # its second-order part is as large as a sharp picture's corner noise and moves with the
    # solution, which then feeds back into the corner variances.
    if within_ssr is None:
        within_ssr = within_pose_ssr(corners, k, problem.observations.T_cam_target)
    return Linearisation(v, H, D, J, None, (info, grad, const), within_ssr)


def pixel_covariances(lin: Linearisation, terms: Terms, theta: np.ndarray,
                      sigma2: np.ndarray, m: np.ndarray) -> list[np.ndarray]:  # fmt: skip
    """V_k = sigma_k^2 (I + theta_c Q_k Q_k^T) + D_k Sigma_de,k D_k^T per picture, (2 M_k,
    2 M_k) each (Q_k an orthonormal basis of the picture's pose directions D_k)."""
    S = terms.covariance_de(theta, lin.J)
    c = terms.covariance_factor(theta) - 1.0
    out = []
    for k in range(len(m)):
        Dk = lin.D[k, : 2 * m[k]]
        V = sigma2[k] * np.eye(2 * m[k]) + Dk @ S[k] @ Dk.T
        if c > 0:
            Q, _ = np.linalg.qr(Dk)
            V += c * sigma2[k] * (Q @ Q.T)
        out.append(V)
    return out


def solve_corner_level(
    problem: Problem,
    corners: CornerData,
    start: CalibrationResult | None = None,
    sigma_px: float | None = None,
    robust_kernel: str = "none",
    max_iterations: int = 100,
    refine_intrinsics: bool = False,
    noise_model: str = "per-picture",
    refit_inliers: bool = True,
    per_pose_error: str = "estimate",
) -> CalibrationResult:
    """The corner-level solve, with the noise model and the robust path of the module doc.

    Args:
        problem: The pose-level problem of the same rows (parameters, priors, residuals).
        corners: The detected corners (:class:`~spherical_calib.measurements.CornerData`).
        start: A result to start from (default :class:`CornerStart`: nominal parameters and
            the closed-form hand-eye poses).
        sigma_px: Corner noise std, px (default: estimated, see ``noise_model``).
        robust_kernel: ``"none"``, ``"huber"`` or ``"cauchy"`` on each picture's residual
            (threshold scaled to its dimension 2 M_k); finds outliers only.
        max_iterations: LM cap.
        refine_intrinsics: Estimate the 9 intrinsics too.
        noise_model: ``"per-picture"`` or ``"pooled"`` (when ``sigma_px`` is not given).
        refit_inliers: Gaussian refit on the inliers after a robust stage.
        per_pose_error: ``"estimate"`` (default) or ``"none"``.

    Returns:
        A :class:`CalibrationResult` (``method="factor-graph"``, ``info["level"]="corner"``).

    Raises:
        InputError: bad options, or pictures whose corners cannot determine the unknowns
            (naming them).
    """
    if noise_model not in NOISE_MODELS:
        raise InputError(f"unknown corner noise model {noise_model!r}; choose from "
                         f"{', '.join(NOISE_MODELS)}")  # fmt: skip
    if per_pose_error not in PER_POSE_MODES:
        raise InputError(f"unknown per-pose error mode {per_pose_error!r}; choose from "
                         f"{', '.join(PER_POSE_MODES)}")  # fmt: skip
    if corners.n_rows != len(problem.observations):
        raise InputError("the corner data and the observations have different rows",
                         corners.source)  # fmt: skip
    if sigma_px is not None and not (float(sigma_px) > 0):
        raise InputError("the corner noise sigma_px must be positive (pass --sigma-px)")
    m = corners.corners_per_picture()
    if np.any(m < 4):
        raise InputError("every picture needs at least 4 corners for the corner level",
                         corners.source)  # fmt: skip
    dof = 2 * m - 6
    n = corners.n_rows
    terms = Terms.of(problem.mechanism, per_pose=per_pose_error == "estimate", platform=True,
                     measurement=False, coherent=True)  # fmt: skip

    # what each picture's corner noise may scale with: its board's tilt and distance
    covariates = corner_noise_covariates(problem.observations.T_cam_target)

    def corner_noise(cr: CornerRows) -> tuple[np.ndarray, CornerNoisePrior | None]:
        if sigma_px is not None:
            return np.full(n, float(sigma_px) ** 2), None
        prior = moderated_variances(np.maximum(cr.ssr / dof, 1e-30), dof,
                                    pooled=noise_model == "pooled",
                                    covariates=covariates)  # fmt: skip
        return prior.posterior_var_px2, prior

    def fit(state: NoiseState, rows, kernel, first):
        return _fit(problem, corners, first or start, state, rows, kernel, max_iterations,
                    refine_intrinsics)  # fmt: skip

    within: dict[bytes, np.ndarray] = {}  # each camera's within-pose residuals, once

    def linearise(result) -> Linearisation:
        k = intrinsics_of(result, corners)
        if k.tobytes() not in within:
            within[k.tobytes()] = within_pose_ssr(corners, k, problem.observations.T_cam_target)
        return corner_rows_linearisation(problem, corners, result, refine_intrinsics,
                                         within[k.tobytes()])  # fmt: skip

    def estimate(result, rows, prev: NoiseState) -> NoiseState:
        lin = linearise(result)
        cr = CornerRows.of(lin)
        sigma2, prior = corner_noise(cr)
        model = cr.rows(terms, sigma2, rows, lin.extra)
        reml = select(model, prev.theta, tested=terms.tested, reported=terms.reported)
        return NoiseState(reml.theta, reml, pixel_covariances(lin, terms, reml.theta, sigma2, m),
                          sigma2, prior, covariance_correction(model, reml))  # fmt: skip

    def test(result, state: NoiseState, rows) -> RowTests:
        lin = linearise(result)
        cr = CornerRows.of(lin)

        def tests_of(fitted, others):
            order = np.concatenate([fitted, others])
            fit_rows = cr.rows(terms, state.corner_sigma2, fitted, lin.extra)
            other_rows = cr.rows(terms, state.corner_sigma2, others, lin.extra) if others.size \
                else None  # fmt: skip
            # each picture's corner variance is its own estimate (its residual orthogonal to
            # its pose, shrunk to the prior): 2 M_k - 6 + nu0 dof
            scale_dof = None if state.corner_prior is None else \
                dof[order] + state.corner_prior.prior_dof  # fmt: skip
            return pose_tests(terms, fit_rows, other_rows, cr.R[order], cr.J[order],
                              state.theta, state.fit, scale_dof)  # fmt: skip

        t = tests_in_order(tests_of, np.asarray(rows, int), n)
        return _with_corner_test(t, cr.ssr / dof, dof, state, sigma_px)

    start = start if start is not None else CornerStart.of(problem)
    lin0 = linearise(start)
    sigma2, prior = corner_noise(CornerRows.of(lin0))
    report = corner_identifiability(problem, corners, start, sigma2)
    if report.rank < len(report.names):
        bad = [n for n in report.unobservable_parameters() if n in problem.names]
        raise InputError(
            f"the corners of these {n} pictures cannot determine "
            f"{len(report.names) - report.rank} combination(s) of the unknowns, involving "
            f"{', '.join(bad or report.unobservable_parameters())}: add pictures spread over "
            f"the workspace, hold parameters fixed (--fix) or give priors (--prior-sigma)",
            corners.source,
        )
    problem = dataclasses.replace(problem, identifiability=report)
    state0 = NoiseState(np.zeros(terms.n), None,
                        pixel_covariances(lin0, terms, np.zeros(terms.n), sigma2, m), sigma2,
                        prior)  # fmt: skip
    settled = settle(fit, estimate, test, state0, n, robust_kernel, refit_inliers,
                     min_rows=fewest_rows(problem.mechanism))  # fmt: skip
    state = settled.state
    factor = terms.covariance_factor(state.theta)
    if sigma_px is not None:
        measurement = MeasurementNoise("corners given", sigma_px=float(sigma_px),
                                       covariance_factor=factor)  # fmt: skip
        text = f"corner noise given: sigma_px = {float(sigma_px):.4g} px"
    else:
        p = state.corner_prior
        measurement = MeasurementNoise("corners", s0_px=p.s0_px, prior_dof=p.prior_dof,
                                       trend=tuple(p.trend.tolist()),
                                       centre=tuple(p.centre.tolist()),
                                       covariance_factor=factor)  # fmt: skip
        text = _describe_corners(p, noise_model)
    corner_noise = None
    if state.corner_prior is not None:
        # each picture's geometry beside its noise (the report plots one against the other)
        corner_noise = dict(state.corner_prior.to_json_dict(),
                            tilt_deg=np.degrees(np.arccos(np.exp(covariates[:, 0]))).tolist(),
                            distance_m=np.exp(covariates[:, 1]).tolist())  # fmt: skip
    result = with_noise_info(settled.result, settled, terms, {"corner_noise": corner_noise})
    if factor > 1:
        i = terms.kinds.index("coherent")
        p = state.fit.relative_precision[i] if state.fit is not None else math.nan
        excess = factor - 1.0  # the variance's excess, relative; sd(theta) = 2 p theta
        text += (f"; coherent corner error: each picture's pose varies {math.sqrt(factor):.3g}x "
                 f"as much as its corners' noise says (the variance's excess {excess:.2g} ± "
                 f"{2 * p * excess:.2g})")  # fmt: skip
    info = dict(result.info, noise=describe_noise(text, result.per_pose_error, problem.mechanism))
    result = dataclasses.replace(result, info=info, measurement_noise=measurement,
                                 robust=robust_kernel)  # fmt: skip
    return with_context(problem, result)


def _with_corner_test(t: RowTests, s2: np.ndarray, dof: np.ndarray, state: NoiseState,
                      sigma_px: float | None) -> RowTests:  # fmt: skip
    """Add each picture's corner test: s_k^2 / s0_k^2 against F(2 M_k - 6, nu0) (module
    doc)."""
    if sigma_px is not None:
        s0sq, nu0 = float(sigma_px) ** 2, math.inf
    else:
        s0sq, nu0 = state.corner_prior.s0sq_px2, state.corner_prior.prior_dof
    stat = s2 / s0sq
    q = f_quantile(1 - TEST_SIZE, dof, nu0)
    nu0_text = "inf" if not math.isfinite(nu0) else f"{nu0:.3g}"
    return RowTests(
        t.names + ("corners",),
        np.column_stack([t.statistic, stat]),
        np.column_stack([t.threshold, q]),
        t.dof + (f"F(2M-6, {nu0_text})",),
        np.concatenate([t.level, [TEST_SIZE]]),
    )


def _describe_corners(prior: CornerNoisePrior, noise_model: str) -> str:
    s = np.sqrt(prior.posterior_var_px2)
    trend = ""
    if prior.trend.size:
        # sigma0 ~ cos(tilt)^(b1 / 2) distance^(b2 / 2)
        b = 0.5 * prior.trend
        trend = (f", scaled as cos(tilt)^{b[0]:.2g} · distance^{b[1]:.2g} over the "
                 f"pictures")  # fmt: skip
    if noise_model == "pooled" or not math.isfinite(prior.prior_dof):
        every = "for every picture" if not trend else "at the mean tilt and distance" + trend
        return (f"corner noise {prior.s0_px:.4g} px {every} (pooled over the pictures' "
                f"within-pose residuals)")  # fmt: skip
    return (f"corner noise per picture from its within-pose residual, shrunk to the other "
            f"pictures' (prior {prior.s0_px:.4g} px with {prior.prior_dof:.3g} dof{trend}): "
            f"{np.min(s):.4g}–{np.max(s):.4g} px, median {np.median(s):.4g} px")  # fmt: skip


def _fit(
    problem: Problem,
    corners: CornerData,
    start: CalibrationResult,
    noise: NoiseState,
    rows: np.ndarray | None,
    robust_kernel: str,
    max_iterations: int,
    refine_intrinsics: bool,
) -> CalibrationResult:
    """One LM run on the corner factors of ``rows`` (all by default) at the noise's picture
    covariances, the result over all rows."""
    t0 = time.perf_counter()
    rows = np.arange(corners.n_rows) if rows is None else np.asarray(rows, int)
    batch = _batch(problem, corners, refine_intrinsics)
    m = corners.corners_per_picture()
    graph = gtsam.NonlinearFactorGraph()
    for k in rows:
        V = noise.covariances[k]
        if np.allclose(V, V[0, 0] * np.eye(len(V)), rtol=0, atol=1e-15 * V[0, 0]):
            base = gtsam.noiseModel.Isotropic.Sigma(int(2 * m[k]), float(math.sqrt(V[0, 0])))
        else:
            base = full_covariance(V)
        graph.add(corner_factor(batch, k, robust(base, robust_kernel)))
    add_parameter_priors(graph, problem)
    values = initial_values(problem, start.errors.vector, (start.T_cam_base, start.T_M_target))
    k0 = batch.intrinsics
    if refine_intrinsics:
        values.insert(keys.INTRINSICS, intrinsics_of(start, corners))
        graph.add(gtsam.PriorFactorVector(keys.INTRINSICS, k0, gtsam.noiseModel.Diagonal.Sigmas(
            intrinsics_prior(k0))))  # fmt: skip
    lm = run_lm(graph, values, max_iterations)
    t_solve = time.perf_counter()
    est = lm.estimate
    extra = ((keys.INTRINSICS, 9),) if refine_intrinsics else ()
    cov = joint_covariance(graph, est, problem.n_free, extra)
    n_unknowns = problem.n_free + 12
    cov, kcov, ucov = (cov[:n_unknowns, :n_unknowns], cov[n_unknowns:, n_unknowns:],
                       cov[:n_unknowns, n_unknowns:])  # fmt: skip
    X, Y = est.atPose3(keys.CAM_BASE).matrix(), est.atPose3(keys.M_TARGET).matrix()
    free = free_parameters(est, problem.n_free)
    kk = est.atVector(keys.INTRINSICS) if refine_intrinsics else k0
    r = batch.evaluate(free, X, Y, kk)[0]
    ssr = np.bincount(corners.picture, weights=np.sum(r**2, axis=-1), minlength=corners.n_rows)
    chi2 = np.array([float(rk @ np.linalg.solve(Vk, rk)) for rk, Vk in
                     zip((r[s].reshape(-1) for s in batch.slices), noise.covariances,
                         strict=True)])  # fmt: skip
    sigma2 = noise.corner_sigma2
    info = {
        "level": "corner",
        "sigma_px": float(np.sqrt(np.mean(sigma2))),
        "picture_sigma_px": np.sqrt(sigma2).tolist(),
        "picture_ssr_px2": ssr.tolist(),
        "picture_n_corners": m.tolist(),
        "n_corners": int(m.sum()),
        "pixel_rms_after": float(np.sqrt(np.mean(r[np.isin(corners.picture, rows)] ** 2))),
        "time_solve_s": t_solve - t0,
        "time_marginals_s": time.perf_counter() - t_solve,
        "pose_level_start": {"iterations": start.iterations, "converged": start.converged},
    }  # fmt: skip
    if refine_intrinsics:
        info["intrinsics"] = dict(zip(INTRINSIC_NAMES, kk.tolist(), strict=True))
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
        intrinsics_covariance=(kcov, ucov) if refine_intrinsics else None,
    )
