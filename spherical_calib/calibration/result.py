"""The calibration result object, shared by both methods, and its result.json form (SPEC §2.3)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from spherical_calib.kinematics.geometry import (
    IS_LENGTH,
    PARAMETER_NAMES,
    ErrorParameters,
    Geometry,
)
from spherical_calib.kinematics.identifiability import UNKNOWN_NAMES

RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0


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


@dataclass(frozen=True)
class CalibrationResult:
    """Estimates, their joint covariance and diagnostics of one calibration.

    Attributes:
        method: ``"factor-graph"`` or ``"first-order"``.
        converged: Whether the solver met its convergence criterion.
        iterations: Solver iterations.
        errors: Estimated 14 errors (rad, m).
        covariance: Joint covariance of the 26 unknowns over :data:`UNKNOWN_NAMES` (the 14
            errors, then T_cam_base and T_M_target tangents [dt; dr], body frame: R = R_hat
            Exp(dr), t = t_hat + R_hat dt). Fixed parameters have zero rows. Shape (26, 26).
        T_cam_base: Estimated T_C_0 (4, 4). T_M_target: estimated T_M_T (4, 4).
        residuals_before: Residuals with the nominal model (errors 0, poses re-fitted).
        residuals_after: Residuals with the estimate.
        outliers: 0-based row indices whose squared whitened residual exceeds the threshold.
        cost_initial: Cost 0.5 * sum of squared whitened residuals at the start.
        cost_final: The same at the estimate (robust cost when a kernel is used).
        fixed: Names of the parameters held fixed.
        priors: Name -> prior sigma of the parameters with Gaussian priors.
        robust: Robust kernel used.
        info: Anything else worth keeping (timings, settings, noise assumptions).
        geometry: The nominal geometry the errors are relative to.
    """

    method: str
    converged: bool
    iterations: int
    errors: ErrorParameters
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
    geometry: Geometry = field(default_factory=Geometry.nominal)

    @property
    def calibrated_geometry(self) -> Geometry:
        """The actual D-H table: nominal geometry plus the estimated errors."""
        return self.geometry.with_errors(self.errors)

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviations of the 14 errors (rad, m). Shape (14,)."""
        return np.sqrt(np.maximum(np.diag(self.covariance)[:14], 0.0))

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix of the 26 unknowns (NaN rows for fixed ones). Shape (26, 26)."""
        s = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(s, s)

    def to_json_dict(self) -> dict:
        """The SPEC §2.3 result.json content (plus extra keys)."""
        sig = self.sigma
        n = len(self.residuals_after.r)
        inliers = np.setdiff1d(np.arange(n), self.outliers)
        params = {}
        for k, name in enumerate(PARAMETER_NAMES):
            entry = {"value": float(self.errors.vector[k]), "sigma": float(sig[k])}
            entry["unit"] = "m" if IS_LENGTH[k] else "rad"
            if name in self.fixed:
                entry["fixed"] = True
            if name in self.priors:
                entry["prior_sigma"] = self.priors[name]
            params[name] = entry
        return {
            "method": self.method,
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "error_parameters": params,
            "covariance": {
                "order": list(UNKNOWN_NAMES),
                "convention": "errors in rad/m; poses: body-frame tangent [dt; dr], "
                "R = R_hat Exp(dr), t = t_hat + R_hat dt",
                "matrix": self.covariance.tolist(),
            },
            "T_cam_base": {"matrix": self.T_cam_base.tolist()},
            "T_M_target": {"matrix": self.T_M_target.tolist()},
            "residuals": {
                "convention": "r = [t_pred - t_meas; Log(R_pred R_meas^T)] in the camera frame",
                "before": self.residuals_before.summary(inliers),
                "after": self.residuals_after.summary(inliers),
                "rms_over": "inlier rows",
            },
            "outliers": [int(i) for i in self.outliers],
            "cost": {"initial": self.cost_initial, "final": self.cost_final},
            "robust": self.robust,
            "fixed": list(self.fixed),
            "info": self.info,
            "nominal_geometry": self.geometry.to_toml_dict(),
            "calibrated_geometry": self.calibrated_geometry.to_toml_dict(),
        }
