"""The calibration result, its one builder, the outlier rule, and its result.json form.

Every method (factor graph, first-order, corner level) ends in :func:`build_result`, which
computes the residuals before and after, the chi-square per degree of freedom, the outliers
and the embedded covariance the same way for all of them.

**Outlier rule.** A row (a pose observation, or a picture at the corner level) is an outlier
when its squared whitened residual exceeds the 99.9% quantile of chi-square with that row's
degrees of freedom (6 for a pose, 2 M for a picture of M corners); the quantile is exact
(:func:`chi2_quantile`). The test uses the noise model the estimate was computed with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from spherical_calib.kinematics.geometry import Geometry
from spherical_calib.kinematics.mechanism import FiveBar, Mechanism, Parameters
from spherical_calib.kinematics.per_pose import PerPoseError
from spherical_calib.kinematics.rig import (
    chain_tangent_names,
    covariance_to_user,
    pointed_axis_M,
    pose_keys,
    pose_tangent_names,
    rig_of,
    rows_to_user,
    user_poses,
)
from spherical_calib.measurements import MeasurementNoise
from spherical_calib.stats import chi2_quantile

RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0
#: Probability of the outlier test's quantile.
OUTLIER_PROBABILITY = 0.999
OUTLIER_RULE = "squared whitened residual of a row above the 99.9% quantile of chi2(its dof)"


def outlier_rows(chi2: np.ndarray, dof: np.ndarray) -> tuple[int, ...]:
    """Rows whose chi-square exceeds its :data:`OUTLIER_PROBABILITY` quantile."""
    threshold = chi2_quantile(np.asarray(dof), OUTLIER_PROBABILITY)
    return tuple(int(i) for i in np.flatnonzero(chi2 > threshold))


# ---- residuals -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Residuals:
    """Per-row pose residuals r = [t_pred - t_meas; Log(R_pred R_meas^T)] (camera frame).

    Attributes:
        r: Residual vectors, m and rad. Shape (N, 6).
        mahalanobis2: Squared whitened norms (under the rows' noise models). Shape (N,).
    """

    r: np.ndarray
    mahalanobis2: np.ndarray

    @property
    def position_um(self) -> np.ndarray:
        """Position residual norm per row, µm. Shape (N,)."""
        return np.linalg.norm(self.r[:, :3], axis=-1) * 1e6

    @property
    def rotation_arcsec(self) -> np.ndarray:
        """Rotation residual angle per row, arcsec. Shape (N,)."""
        return np.linalg.norm(self.r[:, 3:], axis=-1) * RAD_TO_ARCSEC

    def rms_position_um(self, rows=None) -> float:
        p = self.position_um if rows is None else self.position_um[rows]
        return float(np.sqrt(np.mean(p**2))) if p.size else math.nan

    def rms_rotation_arcsec(self, rows=None) -> float:
        a = self.rotation_arcsec if rows is None else self.rotation_arcsec[rows]
        return float(np.sqrt(np.mean(a**2))) if a.size else math.nan

    def summary(self, inliers=None) -> dict:
        """RMS figures and per-row values for result.json."""
        return {
            "rms_position_um": self.rms_position_um(inliers),
            "rms_rotation_arcsec": self.rms_rotation_arcsec(inliers),
            "per_row": {
                "position_um": self.position_um.tolist(),
                "rotation_arcsec": self.rotation_arcsec.tolist(),
                "mahalanobis2": self.mahalanobis2.tolist(),
            },
        }


# ---- the result ------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationResult:
    """Estimates, their joint covariance and diagnostics of one calibration.

    Attributes:
        method: ``"factor-graph"`` or ``"first-order"``.
        converged: Whether the solver met its convergence criterion (not an iteration cap or
            a damping bound); ``convergence`` says which criterion ended it.
        iterations: Solver iterations.
        errors: Estimated parameters (rad, m), held ones at their fixed values.
        covariance: Joint covariance of the P + 12 unknowns over :attr:`unknown_names` (the
            parameters, then T_cam_base and T_M_target tangents [dt; dr], body frame: R = R_hat
            Exp(dr), t = t_hat + R_hat dt). Held parameters have zero rows. Shape (P+12, P+12).
        T_cam_base: Estimated T_C_0 (4, 4). T_M_target: estimated T_M_T (4, 4).
        residuals_before: Residuals with the nominal model (parameters 0, poses re-fitted).
        residuals_after: Residuals with the estimate.
        outliers: 0-based rows named outliers by the outlier rule (module docstring).
        cost_initial: Cost 0.5 * sum of squared whitened residuals at the start.
        cost_final: The same at the estimate (robust cost when a kernel is used).
        fixed: Names of the parameters held fixed.
        priors: Name -> prior sigma of the parameters with Gaussian priors.
        robust: Robust kernel used to find the outliers.
        info: Anything else worth keeping (timings, settings, noise assumptions).
        mechanism: The nominal mechanism the parameters are relative to.
        fixed_reasons: Name -> why a held parameter is held.
        convergence: Why the solver stopped, in words.
        per_pose_error: The device's per-pose error the noise model estimated
            (:mod:`spherical_calib.kinematics.per_pose`); none for a solve without it.
        measurement_noise: The measurement noise as it applies to a new row.
        intrinsics_covariance: With the intrinsics refined in the solve, (C_kk, C_uk): their
            covariance (9, 9) and their cross-covariance with the P + 12 unknowns (P+12, 9),
            in :attr:`covariance`'s tangents (held parameters zero rows), for predictions of
            poses solved at the refined intrinsics, which share their error (result.json's
            ``intrinsics_covariance``, its rows over ``covariance.order``); None otherwise.
    """

    method: str
    converged: bool
    iterations: int
    errors: Parameters
    covariance: np.ndarray
    T_cam_base: np.ndarray
    T_M_target: np.ndarray
    residuals_before: Residuals
    residuals_after: Residuals
    outliers: tuple[int, ...] = ()
    cost_initial: float = math.nan
    cost_final: float = math.nan
    fixed: tuple[str, ...] = ()
    priors: dict[str, float] = field(default_factory=dict)
    robust: str = "none"
    info: dict = field(default_factory=dict)
    mechanism: Mechanism = field(default_factory=FiveBar)
    fixed_reasons: dict[str, str] = field(default_factory=dict)
    convergence: str = ""
    per_pose_error: PerPoseError = field(default_factory=PerPoseError)
    measurement_noise: MeasurementNoise = field(default_factory=lambda: MeasurementNoise("rows"))
    intrinsics_covariance: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names (P,)."""
        return tuple(self.mechanism.parameter_names)

    @property
    def unknown_names(self) -> tuple[str, ...]:
        """Names of the covariance's rows: the parameters, then the pose tangents."""
        return self.names + chain_tangent_names(self.mechanism)

    @property
    def n_params(self) -> int:
        return self.mechanism.n_params

    @property
    def rig(self) -> str:
        """``"fixed"`` or ``"platform"`` (SPEC §9.1)."""
        return rig_of(self.mechanism)

    @property
    def user_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """The two estimated poses as the rig names them (SPEC §9.1): (T_cam_base,
        T_M_target) for the fixed camera, (T_M_cam, T_base_target) for the camera on the
        platform. (``T_cam_base`` and ``T_M_target`` are the chain's X and Y, see
        :mod:`~spherical_calib.kinematics.rig`.)"""
        return user_poses(self.mechanism, self.T_cam_base, self.T_M_target)

    @property
    def pointed_axis_M(self) -> np.ndarray | None:
        """The axis a pointing device points, in {M}: None for the platform axis z_M (a fixed
        camera); the calibrated camera's optical axis with the camera on the platform."""
        return pointed_axis_M(self.mechanism, self.T_cam_base)

    @property
    def T_M_cam(self) -> np.ndarray:
        """The camera in the platform frame T_M_C (4, 4); camera-on-platform results only."""
        self._require_rig("platform", "T_M_cam")
        return self.user_poses[0]

    @property
    def T_base_target(self) -> np.ndarray:
        """The fixed target in the base frame T_0_T (4, 4); camera-on-platform results only."""
        self._require_rig("platform", "T_base_target")
        return self.user_poses[1]

    def _require_rig(self, rig: str, what: str) -> None:
        if self.rig != rig:
            raise AttributeError(f"{what} is a pose of the {rig} rig; this result's camera is "
                                 f"{self.rig}")  # fmt: skip

    @property
    def user_unknown_names(self) -> tuple[str, ...]:
        """The unknowns as result.json names them: the parameters, then the rig's pose
        tangents (``T_M_cam.tx`` ... for the camera on the platform)."""
        return self.names + pose_tangent_names(self.mechanism)

    @property
    def user_covariance(self) -> np.ndarray:
        """:attr:`covariance` over :attr:`user_unknown_names` (the chain's camera-side tangent
        mapped to that of T_M_cam for the camera on the platform). Shape (P+12, P+12)."""
        return covariance_to_user(self.mechanism, self.covariance, self.T_cam_base)

    @property
    def geometry(self) -> Geometry | None:
        """The five-bar's nominal geometry (None for other mechanisms)."""
        return getattr(self.mechanism, "geometry", None)

    @property
    def calibrated_mechanism(self) -> Mechanism:
        """The nominal description plus the estimated parameters."""
        return self.mechanism.with_parameters(self.errors.vector)

    @property
    def calibrated_geometry(self) -> Geometry | None:
        """The five-bar's actual D-H table: nominal geometry plus the estimated errors."""
        return getattr(self.calibrated_mechanism, "geometry", None)

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviations of the parameters (rad, m), 0 for held ones. Shape (P,)."""
        return np.sqrt(np.maximum(np.diag(self.covariance)[: self.n_params], 0.0))

    @property
    def estimated(self) -> np.ndarray:
        """Mask of the estimated parameters. Shape (P,)."""
        return np.array([n not in self.fixed for n in self.names], dtype=bool)

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix of the unknowns (NaN rows for held ones). Shape (P+12, P+12)."""
        s = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(s, s)

    def to_json_dict(self) -> dict:
        """The SPEC §2.3 / §5.3 result.json content (plus extra keys)."""
        sig = self.sigma
        n = len(self.residuals_after.r)
        inliers = np.setdiff1d(np.arange(n), self.outliers)
        params = {}
        is_len = self.mechanism.parameter_is_length
        for k, name in enumerate(self.names):
            entry = {"value": float(self.errors.vector[k]), "sigma": float(sig[k])}
            entry["unit"] = "m" if is_len[k] else "rad"
            if name in self.fixed:
                entry["sigma"] = 0.0
                entry["fixed"] = True
                entry["reason"] = self.fixed_reasons.get(name, "held fixed")
            if name in self.priors:
                entry["prior_sigma"] = self.priors[name]
            params[name] = entry
        keep = np.concatenate([self.estimated, np.ones(12, bool)])
        key_a, key_b = pose_keys(self.mechanism)
        A, B = self.user_poses
        out = {
            "method": self.method,
            "converged": bool(self.converged),
            "convergence": self.convergence,
            "iterations": int(self.iterations),
            "mechanism": self.mechanism.to_toml_dict()["mechanism"],
            "rig": {"camera": rig_of(self.mechanism)},
            "error_parameters": params,
            "covariance": {
                "order": [u for u, k in zip(self.user_unknown_names, keep, strict=True) if k],
                "convention": "parameters in rad/m; poses: body-frame tangent [dt; dr], "
                "R = R_hat Exp(dr), t = t_hat + R_hat dt",
                "matrix": self.user_covariance[np.ix_(keep, keep)].tolist(),
            },
            key_a: {"matrix": A.tolist()},
            key_b: {"matrix": B.tolist()},
            "residuals": {
                "convention": "r = [t_pred - t_meas; Log(R_pred R_meas^T)] in the camera frame",
                "before": self.residuals_before.summary(inliers),
                "after": self.residuals_after.summary(inliers),
                "rms_over": "inlier rows",
            },
            "outliers": [int(i) for i in self.outliers],
            "outlier_rule": self.info.get("outlier_rule", OUTLIER_RULE),
            "cost": {"initial": self.cost_initial, "final": self.cost_final},
            "robust": self.robust,
            "fixed": [
                {"name": n, "reason": self.fixed_reasons.get(n, "held fixed")} for n in self.fixed
            ],
            "noise": self.info.get("noise"),
            "per_pose_error": self.per_pose_error.to_json_dict(
                self.mechanism.joint_is_angle if self.per_pose_error.joint_names else None
            ),
            "measurement_noise": self.measurement_noise.to_json_dict(),
            "fitted_rows": self.fitted_rows(),
            "info": self.info,
        }
        if self.intrinsics_covariance is not None:
            C_kk, C_uk = self.intrinsics_covariance
            out["intrinsics_covariance"] = {
                "names": list(self.info["intrinsics"]),
                "matrix": C_kk.tolist(),
                "cross_order": out["covariance"]["order"],
                "cross": rows_to_user(self.mechanism, C_uk, self.T_cam_base)[keep].tolist(),
            }
        if self.geometry is not None:
            out["nominal_geometry"] = self.geometry.to_toml_dict()
            out["calibrated_geometry"] = self.calibrated_geometry.to_toml_dict()
        return out

    def fitted_rows(self) -> list[dict]:
        """SPEC §7: for each row the estimate was fitted to, its image (where there is one)
        and its joint values (empty when the rows are not known)."""
        rows = self.info.get("rows")
        if not rows:
            return []
        fitted = self.info.get("rows_fitted", range(len(self.residuals_after.r)))
        names = [n for n in self.mechanism.joint_names if n in rows]
        out = []
        for k in fitted:
            entry = {}
            if "image" in rows:
                entry["image"] = rows["image"][k]
            entry.update({n: float(rows[n][k]) for n in names})
            out.append(entry)
        return out


def require_usable(result: CalibrationResult, source: str | None = None) -> CalibrationResult:
    """The result, or ConvergenceError when it is not one: a non-finite estimate, covariance
    or residual, or every row an outlier (a wrong model or wrong data, not a calibration).

    Raises:
        ConvergenceError: naming ``source`` and what failed.
    """
    from spherical_calib.exceptions import ConvergenceError

    where = f"{source}: " if source else ""
    n = len(result.residuals_after.r)
    finite = (
        np.all(np.isfinite(result.errors.vector))
        and np.all(np.isfinite(result.covariance))
        and np.all(np.isfinite(result.T_cam_base))
        and np.all(np.isfinite(result.T_M_target))
        and np.all(np.isfinite(result.residuals_after.r))
    )
    if not finite:
        raise ConvergenceError(f"{where}the calibration failed: its estimate, covariance or "
                               "residuals are not finite")  # fmt: skip
    if n and len(result.outliers) >= n:
        raise ConvergenceError(
            f"{where}the calibration failed: all {n} rows are outliers of its fit (a wrong "
            "model for these data: the mechanism, its geometry, or the rig (--camera-on)?)"
        )
    return result


def with_tests(result: CalibrationResult, tests, rows_fitted) -> CalibrationResult:
    """The result with its outliers from the rows' tests (:class:`~.noise_model.RowTests`)
    and the rows it was fitted to: the second step after :func:`build_result`, once the
    noise model has settled."""
    import dataclasses

    info = dict(result.info)
    info.update(
        outlier_rule=tests.rule(),
        row_tests=tests.to_json_dict(),
        rows_fitted=[int(i) for i in rows_fitted],
        n_rows_fitted=int(len(rows_fitted)),
    )
    return dataclasses.replace(result, outliers=tuple(int(i) for i in tests.failing), info=info)


def embed(free: np.ndarray, cov_free: np.ndarray) -> np.ndarray:
    """(P+12)^2 covariance with zero rows/columns for the held parameters."""
    n = np.asarray(free).size + 12
    out = np.zeros((n, n))
    idx = _unknown_index(free)
    out[np.ix_(idx, idx)] = cov_free
    return out


def embed_rows(free: np.ndarray, rows_free: np.ndarray) -> np.ndarray:
    """(P+12, m) rows over the unknowns from (P_free + 12, m), zero for the held parameters."""
    out = np.zeros((np.asarray(free).size + 12, rows_free.shape[1]))
    out[_unknown_index(free)] = rows_free
    return out


def _unknown_index(free: np.ndarray) -> np.ndarray:
    """Where the free parameters and the 12 pose tangents sit among the P + 12 unknowns."""
    free = np.asarray(free, dtype=bool)
    return np.concatenate([np.flatnonzero(free), free.size + np.arange(12)])


def build_result(
    problem,
    method: str,
    *,
    free_params: np.ndarray,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    covariance_free: np.ndarray,
    converged: bool,
    convergence: str,
    iterations: int,
    cost_initial: float,
    cost_final: float,
    robust: str = "none",
    row_chi2: np.ndarray | None = None,
    row_dof: np.ndarray | None = None,
    n_unknowns_extra: int = 0,
    rows_used: np.ndarray | None = None,
    info: dict | None = None,
    intrinsics_covariance: tuple[np.ndarray, np.ndarray] | None = None,
) -> CalibrationResult:
    """The one place a :class:`CalibrationResult` is assembled.

    Args:
        problem: The :class:`~.problem.Problem` that was solved (pose-level rows).
        method: Method name.
        free_params: Estimated free parameters (P_free,).
        T_cam_base, T_M_target: Estimated poses (4, 4).
        covariance_free: Covariance over (free parameters, T_cam_base, T_M_target), pose
            tangents [dt; dr]. Shape (P_free + 12, P_free + 12).
        converged, convergence: The solver's verdict and its reason.
        iterations, cost_initial, cost_final: Solver figures.
        robust: Robust kernel used to find outliers.
        row_chi2: Squared whitened residual per row under the fitted noise model (default:
            the pose-level Mahalanobis norms). Shape (N,).
        row_dof: Degrees of freedom of each row (default 6). Shape (N,).
        n_unknowns_extra: Unknowns beyond parameters and poses (e.g. refined intrinsics).
        rows_used: The rows the estimate was fitted to (default all); chi2/dof counts these.
        info: Method-specific extras.
        intrinsics_covariance: Refined intrinsics' (C_kk (9, 9), C_uk (P_free + 12, 9)) over
            the free unknowns (:attr:`CalibrationResult.intrinsics_covariance`).
    """
    errors = problem.full_errors(np.asarray(free_params, float))
    before = problem.residuals(problem.start_errors(), problem.T_cam_base0, problem.T_M_target0)
    after = problem.residuals(errors, T_cam_base, T_M_target)
    chi2 = after.mahalanobis2 if row_chi2 is None else np.asarray(row_chi2, float)
    dof = np.full(len(chi2), 6) if row_dof is None else np.asarray(row_dof, int)
    n_unknowns = problem.n_free + 12 + n_unknowns_extra
    used = np.arange(len(chi2)) if rows_used is None else np.asarray(rows_used, int)
    thresholds = np.atleast_1d(chi2_quantile(dof, OUTLIER_PROBABILITY))
    if np.all(dof == dof[0]):
        rule = (f"squared whitened residual of a row above {thresholds[0]:.2f}, the 99.9% "
                f"quantile of chi2({int(dof[0])})")  # fmt: skip
    else:
        rule = (f"squared whitened residual of a picture above the 99.9% quantile of chi2(2 M), "
                f"M its corners ({thresholds.min():.1f}–{thresholds.max():.1f} here)")  # fmt: skip
    full_info = {
        "n_observations": len(problem.observations),
        "n_rows_fitted": int(used.size),
        "level": "pose",
        "noise": problem.noise_source,
        "outlier_rule": rule,
        "row_chi2": chi2.tolist(),
        "row_chi2_threshold": thresholds.tolist(),
        "chi2_per_dof": float(chi2[used].sum() / max(int(dof[used].sum()) - n_unknowns, 1)),
    }
    full_info.update(info or {})
    return CalibrationResult(
        method=method,
        converged=bool(converged),
        iterations=int(iterations),
        errors=Parameters(problem.names, errors),
        covariance=embed(problem.free, covariance_free),
        T_cam_base=np.asarray(T_cam_base, float),
        T_M_target=np.asarray(T_M_target, float),
        residuals_before=before,
        residuals_after=after,
        outliers=outlier_rows(chi2, dof),
        cost_initial=float(cost_initial),
        cost_final=float(cost_final),
        fixed=problem.fixed_names,
        priors=problem.priors,
        robust=robust,
        info=full_info,
        mechanism=problem.mechanism,
        fixed_reasons=dict(problem.fixed_reasons),
        convergence=convergence,
        intrinsics_covariance=None
        if intrinsics_covariance is None
        else (np.asarray(intrinsics_covariance[0], float),
              embed_rows(problem.free, np.asarray(intrinsics_covariance[1], float))),
    )  # fmt: skip
