"""Validation of a calibration on data it was not fitted to (numpy only).

Given a calibrated model (14 errors, T_cam_base, T_M_target) and observations, nothing is
re-fitted for the "after" figures: the prediction is ``T_cam_base · T_0_M(q; errors) ·
T_M_target`` with every estimate held fixed, and the residual is the package's
``r = [t_pred - t_meas; Log(R_pred R_meas^T)]`` (camera frame,
:mod:`spherical_calib.kinematics.observation`).

"Before" is the nominal model (errors 0). Holding the calibrated T_cam_base / T_M_target fixed
for it would blame the nominal model for pose errors it never had a chance to fit, so for the
residuals the two poses are re-fitted to the validation data with the nominal kinematics: the
closed-form robot-world / hand-eye solution then the weighted Gauss–Newton refinement of
:mod:`spherical_calib.calibration.handeye` (what calibrate reports as "before" too).

Pointing: the measured platform pose is ``T_0_M^meas = T_cam_base^-1 · T_cam_target ·
T_M_target^-1`` and its axis z of {M} in {0} is compared with the model's axis at the
commanded q; the angle is the pointing error (arcmin). Both columns use the *calibrated*
T_cam_base and T_M_target to turn the measurement into {0}: they are the best estimate of where
the device's base and platform frames are, so "before" and "after" compare the nominal and the
calibrated kinematics against one and the same measured axis. (The nominal re-fit would let the
base pose soak up part of the kinematic error and so define a different {0}.) This is the
pointing error the compensation removes (:mod:`~spherical_calib.compensation`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from spherical_calib.calibration.handeye import refine_poses, robot_world_hand_eye
from spherical_calib.calibration.problem import as_mechanism, checked_platform_poses
from spherical_calib.calibration.result import Residuals
from spherical_calib.exceptions import ConvergenceError, InputError
from spherical_calib.io.observations import read_observations
from spherical_calib.kinematics.identifiability import whitening
from spherical_calib.kinematics.ik import pointing_direction
from spherical_calib.kinematics.lie import pose_inverse
from spherical_calib.kinematics.observation import angle_between, pose_residual, predict
from spherical_calib.measurements import Observations

RAD_TO_ARCMIN = 180.0 / math.pi * 60.0

#: Fewest observations for the nominal re-fit of the two poses (12 unknowns, 6 rows each).
MIN_ROWS = 3
#: Noise assumed where the rows give none (the calibrate command's defaults), m and rad.
DEFAULT_SIGMA_T = 20e-6
DEFAULT_SIGMA_R = 1e-4


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else math.nan


@dataclass(frozen=True)
class ValidationResult:
    """Residuals and pointing errors of a calibration on held-out data.

    Attributes:
        residuals_before: Per-row residuals of the nominal model (errors 0) with T_cam_base and
            T_M_target re-fitted to these data; camera frame, m and rad.
        residuals_after: Per-row residuals of the calibrated model, nothing re-fitted.
        pointing_before_rad: Angle between the measured platform axis and the nominal model's
            axis at the commanded q, rad; empty for a device that does not point. Shape (N,).
        pointing_after_rad: The same with the calibrated model, rad. Shape (N,).
        T_cam_base_nominal: T_C_0 re-fitted with the nominal model (4, 4).
        T_M_target_nominal: T_M_T re-fitted with the nominal model (4, 4).
        source: Where the observations came from.
    """

    residuals_before: Residuals
    residuals_after: Residuals
    pointing_before_rad: np.ndarray
    pointing_after_rad: np.ndarray
    T_cam_base_nominal: np.ndarray
    T_M_target_nominal: np.ndarray
    source: str = "<memory>"

    @property
    def n_poses(self) -> int:
        return len(self.residuals_after.r)

    @property
    def has_pointing(self) -> bool:
        return len(self.pointing_after_rad) > 0

    @property
    def pointing_before_arcmin(self) -> np.ndarray:
        """Pointing error of the nominal model per row, arcmin. Shape (N,)."""
        return self.pointing_before_rad * RAD_TO_ARCMIN

    @property
    def pointing_after_arcmin(self) -> np.ndarray:
        """Pointing error of the calibrated model per row, arcmin. Shape (N,)."""
        return self.pointing_after_rad * RAD_TO_ARCMIN

    def to_json_dict(self) -> dict:
        """JSON-ready figures (RMS over all rows)."""
        b, a = self.residuals_before, self.residuals_after
        pb, pa = self.pointing_before_arcmin, self.pointing_after_arcmin
        out = {
            "n_poses": self.n_poses,
            "position_rms_um": {"before": b.rms_position_um(), "after": a.rms_position_um()},
            "position_mean_um": {
                "before": float(np.mean(b.position_um)),
                "after": float(np.mean(a.position_um)),
            },
            "rotation_rms_arcsec": {
                "before": b.rms_rotation_arcsec(),
                "after": a.rms_rotation_arcsec(),
            },
            "rotation_mean_arcsec": {
                "before": float(np.mean(b.rotation_arcsec)),
                "after": float(np.mean(a.rotation_arcsec)),
            },
            "per_row": {
                "position_um": {"before": b.position_um.tolist(), "after": a.position_um.tolist()},
                "rotation_arcsec": {
                    "before": b.rotation_arcsec.tolist(),
                    "after": a.rotation_arcsec.tolist(),
                },
            },
            "conventions": {
                "residual": "r = [t_pred - t_meas; Log(R_pred R_meas^T)] in the camera frame",
                "before": "nominal model (errors 0), T_cam_base and T_M_target re-fitted to these "
                "data (closed form + Gauss-Newton)",
                "after": "calibrated errors, T_cam_base and T_M_target, nothing re-fitted",
                "pointing": "angle between z of T_0_M^meas = T_cam_base^-1 T_cam_target "
                "T_M_target^-1 (calibrated poses) and the model's platform axis at q",
            },
            "source": self.source,
        }
        if self.has_pointing:
            out["pointing_arcmin"] = {"before": pb.tolist(), "after": pa.tolist()}
            out["pointing_rms_arcmin"] = {"before": _rms(pb), "after": _rms(pa)}
            out["pointing_max_arcmin"] = {"before": float(np.max(pb)), "after": float(np.max(pa))}
        return out

    def table(self) -> str:
        """A readable summary table."""
        b, a = self.residuals_before, self.residuals_after
        pb, pa = self.pointing_before_arcmin, self.pointing_after_arcmin
        rows = [
            ("position mean", "µm", float(np.mean(b.position_um)), float(np.mean(a.position_um))),
            ("position RMS", "µm", b.rms_position_um(), a.rms_position_um()),
            ("rotation mean", "arcsec", float(np.mean(b.rotation_arcsec)),
             float(np.mean(a.rotation_arcsec))),
            ("rotation RMS", "arcsec", b.rms_rotation_arcsec(), a.rms_rotation_arcsec()),
        ]  # fmt: skip
        if self.has_pointing:
            rows += [
                ("pointing RMS", "arcmin", _rms(pb), _rms(pa)),
                ("pointing max", "arcmin", float(np.max(pb)), float(np.max(pa))),
            ]
        lines = [
            f"Validation on {self.n_poses} held-out poses ({self.source})",
            f"{'':<16}{'unit':<8}{'before':>12}{'after':>12}",
        ]
        lines += [f"{n:<16}{u:<8}{x:12.3f}{y:12.3f}" for n, u, x, y in rows]
        lines.append(
            "before: nominal model, T_cam_base/T_M_target re-fitted; after: calibrated, fixed"
        )
        return "\n".join(lines)


def _observation_noise(obs: Observations, sigma_t: float | None, sigma_r: float | None):
    """Whitening matrices (N, 6, 6): the rows' covariance or sigmas, else the given/defaults."""
    if obs.covariance is not None:
        return whitening(None, None, obs.covariance)
    st = np.where(np.isfinite(obs.sigma_t), obs.sigma_t, sigma_t or DEFAULT_SIGMA_T)
    sr = np.where(np.isfinite(obs.sigma_r), obs.sigma_r, sigma_r or DEFAULT_SIGMA_R)
    return whitening(st, sr, n=len(obs))


def validate(
    model,
    observations: Observations | str | os.PathLike,
    *,
    sigma_t: float | None = None,
    sigma_r: float | None = None,
) -> ValidationResult:
    """Residuals and pointing errors of a calibration on observations it was not fitted to.

    Args:
        model: A calibrated model: anything with ``errors`` (a parameter vector or an object
            with ``.vector``), ``mechanism`` (or, for the five-bar, ``geometry``),
            ``T_cam_base`` and ``T_M_target`` (4, 4) —
            a :class:`~spherical_calib.io.result_json.CalibratedModel` or a
            :class:`~spherical_calib.calibration.result.CalibrationResult`.
        observations: An :class:`Observations` or the path of an ``observations.csv``.
        sigma_t: Translation noise std (m) for the nominal re-fit's weights where the rows
            give none (default 20 µm).
        sigma_r: Rotation noise std (rad), likewise (default 1e-4 rad).

    Returns:
        A :class:`ValidationResult`.

    Raises:
        InputError: unreadable observations, too few rows, joints outside the limits or where
            the loop cannot close (naming the row), or a nominal re-fit that does not converge.
    """
    mech = getattr(model, "mechanism", None)
    mech = as_mechanism(mech if mech is not None else getattr(model, "geometry", None))
    obs = observations
    if not isinstance(obs, Observations):
        obs = read_observations(obs, mech.joint_names)
    src = obs.source
    params = getattr(model, "parameters", None)  # a CalibratedModel (any mechanism)
    if params is None:
        params = getattr(model.errors, "vector", model.errors)
    errors = np.asarray(params, dtype=float)
    X = np.asarray(model.T_cam_base, dtype=float)
    Y = np.asarray(model.T_M_target, dtype=float)
    A = obs.T_cam_target
    whiten = _observation_noise(obs, sigma_t, sigma_r)
    T_nominal = checked_platform_poses(obs, mech, min_rows=MIN_ROWS)
    T_model = checked_platform_poses(obs, mech, errors, min_rows=MIN_ROWS)

    def residuals(T_base_M, T_cam_base, T_M_target) -> Residuals:
        r = pose_residual(A, predict(T_cam_base, T_base_M, T_M_target))
        rw = np.einsum("nij,nj->ni", whiten, r)
        return Residuals(r=r, mahalanobis2=np.sum(rw * rw, axis=-1))

    try:
        X0, Y0 = robot_world_hand_eye(A, T_nominal)
        X0, Y0, _ = refine_poses(A, T_nominal, X0, Y0, whiten)
    except (ConvergenceError, np.linalg.LinAlgError) as exc:
        raise InputError(f"cannot fit T_cam_base / T_M_target to these data ({exc})", src) from None

    if mech.is_pointing:
        u_measured = pointing_direction(pose_inverse(X) @ A @ pose_inverse(Y))
        before = angle_between(pointing_direction(T_nominal), u_measured)
        after = angle_between(pointing_direction(T_model), u_measured)
    else:
        before = after = np.zeros(0)
    return ValidationResult(
        residuals_before=residuals(T_nominal, X0, Y0),
        residuals_after=residuals(T_model, X, Y),
        pointing_before_rad=before,
        pointing_after_rad=after,
        T_cam_base_nominal=X0,
        T_M_target_nominal=Y0,
        source=src,
    )
