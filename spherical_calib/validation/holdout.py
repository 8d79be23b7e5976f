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

**Predicted against actual.** Each row's "after" residual is compared with the covariance the
calibration predicts for it (:func:`predicted_covariance`): the estimate's own uncertainty
(H C H^T over every unknown), the device's per-pose error (D Sigma_de D^T,
:mod:`spherical_calib.kinematics.per_pose`) and the measurement's noise (the row's own
covariance as the result's noise model applies it to a new row, e.g. a picture's PnP
covariance rescaled to its moderated corner noise). Its chi-square r^T S^-1 r has 6 degrees
of freedom when the model is right: the mean chi2 / 6 over held-out rows is 1.

**Its reference.** S holds estimates: the device's per-pose error and, where the noise is
estimated, the measurement's (a picture's corner variance from its own 2 M - 6 dof and the
prior's). With few dof behind them, chi2 / 6 of a new row is F(6, nu), not chi2(6) / 6:
nu from Satterthwaite's match of S's variance, through the result's Cov(theta) of its variance
components (:func:`prediction_dof`), as the outlier tests refer a fitted row. Each row then
has its p-value and its chi2 / 6 *equivalent* (the chi2(6) / 6 value of the same p: mean 1
when honest, whatever nu); mean chi2 / 6 itself is nu / (nu - 2) when honest, and infinite for
nu <= 2. With many rows behind the noise model nu is large and the two agree.

**Held out, or in sample.** A result records the rows it was fitted to (``fitted_rows``); a
row is held out only when it is not one of them (the same joint values, and the same image
where both have one). Validating on fitted rows is refused unless asked for (``in_sample``),
and then everything is labelled in-sample: a fitted row's residual is smaller than a new
row's, so its figures would flatter the calibration.

**The nominal baseline** re-fits T_cam_base and T_M_target weighted by the noise model the
result used (its estimated measurement noise where it estimated one, plus its per-pose error).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from spherical_calib.calibration.handeye import refine_poses, robot_world_hand_eye
from spherical_calib.calibration.problem import checked_platform_poses
from spherical_calib.calibration.result import Residuals
from spherical_calib.exceptions import ConvergenceError, InputError
from spherical_calib.io.observations import read_observations
from spherical_calib.kinematics.identifiability import whitening
from spherical_calib.kinematics.lie import pose_inverse
from spherical_calib.kinematics.mechanism import FiveBar
from spherical_calib.kinematics.observation import (
    angle_between,
    pose_residual,
    predict,
    residual_jacobians,
)
from spherical_calib.kinematics.per_pose import PerPoseError
from spherical_calib.kinematics.rig import pointed_direction
from spherical_calib.measurements import MeasurementNoise, Observations
from spherical_calib.stats import dof_range_text, f_as_chi2, f_sf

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
            T_M_target re-fitted to these data; camera frame, m and rad. None for fewer than
            :data:`MIN_ROWS` rows (too few to re-fit the two poses).
        residuals_after: Per-row residuals of the calibrated model, nothing re-fitted.
        pointing_before_rad: Angle between the measured platform axis and the nominal model's
            axis at the commanded q, rad; empty for a device that does not point. Shape (N,).
        pointing_after_rad: The same with the calibrated model, rad. Shape (N,).
        T_cam_base_nominal: T_C_0 re-fitted with the nominal model (4, 4) (None with too few
            rows). T_M_target_nominal: T_M_T likewise.
        source: Where the observations came from.
        predicted_covariance: The covariance the calibration predicts for each "after"
            residual (module docstring). Shape (N, 6, 6).
        chi2: Each row's r^T S^-1 r (6 dof). Shape (N,).
        chi2_dof: The degrees of freedom nu of each row's chi2 / 6 as F(6, nu), from what the
            noise model estimated (:func:`prediction_dof`; inf: chi2(6)). Shape (N,).
        images: The rows' pictures, where they have them.
        label: ``"held-out"`` or ``"in-sample"`` (some rows were fitted).
        in_sample_rows: The rows that were fitted (0-based), when in-sample.
    """

    residuals_before: Residuals | None
    residuals_after: Residuals
    pointing_before_rad: np.ndarray
    pointing_after_rad: np.ndarray
    T_cam_base_nominal: np.ndarray | None
    T_M_target_nominal: np.ndarray | None
    source: str = "<memory>"
    predicted_covariance: np.ndarray | None = None
    chi2: np.ndarray | None = None
    chi2_dof: np.ndarray | None = None
    images: tuple[str, ...] | None = None
    label: str = "held-out"
    in_sample_rows: tuple[int, ...] = ()

    @property
    def mean_chi2_per_dof(self) -> float:
        """Mean of chi2 / 6 over the rows (1 when the predicted uncertainty is honest)."""
        return float(np.mean(self.chi2) / 6.0) if self.chi2 is not None else math.nan

    @property
    def p_value(self) -> np.ndarray | None:
        """Each row's P(F(6, nu) > chi2 / 6): uniform when the predictions are honest."""
        return None if self.chi2 is None else chi2_reference(self.chi2, self.chi2_dof)[1]

    @property
    def chi2_equivalent(self) -> np.ndarray | None:
        """Each row's chi2 / 6 referred to F(6, nu) and put on the chi2(6) / 6 scale
        (:func:`~spherical_calib.stats.f_as_chi2`): mean 1 when honest, whatever nu."""
        return None if self.chi2 is None else chi2_reference(self.chi2, self.chi2_dof)[2]

    @property
    def mean_chi2_equivalent_per_dof(self) -> float:
        e = self.chi2_equivalent
        return float(np.mean(e)) if e is not None else math.nan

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
        """JSON-ready figures (RMS over all rows; "before" is None without a nominal re-fit)."""
        b, a = self.residuals_before, self.residuals_after
        pb, pa = self.pointing_before_arcmin, self.pointing_after_arcmin

        def pair(f_before, f_after):
            return {"before": None if b is None else f_before(b), "after": f_after(a)}

        out = {
            "n_poses": self.n_poses,
            "position_rms_um": pair(Residuals.rms_position_um, Residuals.rms_position_um),
            "position_mean_um": pair(
                lambda x: float(np.mean(x.position_um)), lambda x: float(np.mean(x.position_um))
            ),  # fmt: skip
            "rotation_rms_arcsec": pair(
                Residuals.rms_rotation_arcsec, Residuals.rms_rotation_arcsec
            ),  # fmt: skip
            "rotation_mean_arcsec": pair(
                lambda x: float(np.mean(x.rotation_arcsec)),
                lambda x: float(np.mean(x.rotation_arcsec)),
            ),  # fmt: skip
            "per_row": {
                "position_um": pair(
                    lambda x: x.position_um.tolist(), lambda x: x.position_um.tolist()
                ),  # fmt: skip
                "rotation_arcsec": pair(
                    lambda x: x.rotation_arcsec.tolist(), lambda x: x.rotation_arcsec.tolist()
                ),  # fmt: skip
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
            "label": self.label,
        }
        if self.in_sample_rows:
            out["in_sample_rows"] = list(self.in_sample_rows)
        if self.chi2 is not None:
            nu, p, eq = chi2_reference(self.chi2, self.chi2_dof)
            out["rows"] = [
                {"image": None if self.images is None else self.images[k],
                 "residual": a.r[k].tolist(),
                 "predicted_covariance": self.predicted_covariance[k].tolist(),
                 "chi2": float(self.chi2[k]),
                 "reference_dof": float(nu[k]) if math.isfinite(nu[k]) else "inf",
                 "p_value": float(p[k]),
                 "chi2_equivalent_per_dof": float(eq[k])}
                for k in range(self.n_poses)
            ]  # fmt: skip
            out["mean_chi2_per_dof"] = self.mean_chi2_per_dof
            out["mean_chi2_equivalent_per_dof"] = self.mean_chi2_equivalent_per_dof
            out["conventions"]["predicted_covariance"] = (
                "the estimate's uncertainty + the device's per-pose error + the measurement's "
                "noise, over the residual [t; r]; chi2 = r^T S^-1 r (6 dof)"
            )
            out["conventions"]["reference"] = (
                "chi2 / 6 against F(6, reference_dof): the dof of what the noise model "
                "estimated in S (Satterthwaite; inf: chi2(6)); p_value = P(F > chi2 / 6); "
                "chi2_equivalent_per_dof: the chi2(6) / 6 value of the same p (mean 1 when "
                "the predictions are honest)"
            )
        if self.has_pointing:
            before = b is not None and pb.size
            out["pointing_arcmin"] = {"before": pb.tolist() if before else None,
                                      "after": pa.tolist()}  # fmt: skip
            out["pointing_rms_arcmin"] = {"before": _rms(pb) if before else None,
                                          "after": _rms(pa)}  # fmt: skip
            out["pointing_max_arcmin"] = {"before": float(np.max(pb)) if before else None,
                                          "after": float(np.max(pa))}  # fmt: skip
        return out

    def table(self) -> str:
        """A readable summary table."""
        b, a = self.residuals_before, self.residuals_after
        pb, pa = self.pointing_before_arcmin, self.pointing_after_arcmin
        nan = math.nan
        rows = [
            ("position mean", "µm", float(np.mean(b.position_um)) if b else nan,
             float(np.mean(a.position_um))),
            ("position RMS", "µm", b.rms_position_um() if b else nan, a.rms_position_um()),
            ("rotation mean", "arcsec", float(np.mean(b.rotation_arcsec)) if b else nan,
             float(np.mean(a.rotation_arcsec))),
            ("rotation RMS", "arcsec", b.rms_rotation_arcsec() if b else nan,
             a.rms_rotation_arcsec()),
        ]  # fmt: skip
        if self.has_pointing:
            rows += [
                ("pointing RMS", "arcmin", _rms(pb) if b else nan, _rms(pa)),
                ("pointing max", "arcmin", float(np.max(pb)) if b else nan, float(np.max(pa))),
            ]
        where = ("held-out poses" if self.label == "held-out"
                 else "poses, IN-SAMPLE (rows the calibration was fitted to)")  # fmt: skip
        lines = [
            f"Validation on {self.n_poses} {where} ({self.source})",
            f"{'':<16}{'unit':<8}{'before':>12}{'after':>12}",
        ]
        lines += [f"{n:<16}{u:<8}{x:12.3f}{y:12.3f}".replace("         nan", "           —")
                  for n, u, x, y in rows]  # fmt: skip
        lines.append(
            "before: nominal model, T_cam_base/T_M_target re-fitted; after: calibrated, fixed"
        )
        if self.chi2 is not None:
            lines.append(
                f"predicted against actual: mean chi2/6 = {self.mean_chi2_per_dof:.2f} "
                f"(1 when the predicted uncertainty is honest; median "
                f"{np.median(self.chi2) / 6:.2f})"
            )
            nu = chi2_reference(self.chi2, self.chi2_dof)[0]
            if np.any(np.isfinite(nu)):
                lines.append(
                    f"  referred to F(6, nu) (what the noise model estimated, nu = "
                    f"{dof_range_text(nu)}): mean chi2/6 equivalent "
                    f"{self.mean_chi2_equivalent_per_dof:.2f} (1 when honest), smallest p "
                    f"{np.min(self.p_value):.3g}"
                )
        return "\n".join(lines)


def chi2_reference(chi2: np.ndarray, chi2_dof: np.ndarray | None):
    """(nu, p, equivalent) of held-out rows' chi2 (6 dof) with their reference dof nu (None:
    all inf, chi2(6)): p = P(F(6, nu) > chi2 / 6), and chi2 / 6 on the chi2(6) / 6 scale
    (:func:`~spherical_calib.stats.f_as_chi2`)."""
    x = np.asarray(chi2, float) / 6.0
    nu = np.full(x.shape, np.inf) if chi2_dof is None else np.asarray(chi2_dof, float)
    return nu, f_sf(x, 6.0, nu), f_as_chi2(x, 6.0, nu)


def _measurement(model) -> MeasurementNoise:
    return getattr(model, "measurement_noise", None) or MeasurementNoise("rows")


def _per_pose(model) -> PerPoseError:
    ppe = getattr(model, "per_pose_error", None)
    return ppe if ppe is not None else PerPoseError.none()


def measurement_covariance(model, obs: Observations, sigma_t=None, sigma_r=None,
                           corner_variance=None) -> np.ndarray:  # fmt: skip
    """The measurement covariance (N, 6, 6) of the rows under the result's noise model: its
    estimated or given sigmas, else the rows' own covariance or sigmas (the given ``sigma_t``,
    ``sigma_r`` or the defaults where the rows have none), rescaled to the result's corner
    noise where ``corner_variance`` = (own variance px^2 (N,), dof (N,)) is known."""
    noise = _measurement(model)
    n = len(obs)
    if noise.kind in ("given", "estimated"):
        return noise.pose_covariance(n)
    if obs.covariance is not None:
        cov = obs.covariance
    else:
        st = np.where(np.isfinite(obs.sigma_t), obs.sigma_t, sigma_t or DEFAULT_SIGMA_T)
        sr = np.where(np.isfinite(obs.sigma_r), obs.sigma_r, sigma_r or DEFAULT_SIGMA_R)
        cov = np.zeros((n, 6, 6))
        cov[:, [0, 1, 2], [0, 1, 2]] = (st**2)[:, None]
        cov[:, [3, 4, 5], [3, 4, 5]] = (sr**2)[:, None]
    own, dof = corner_variance if corner_variance is not None else (None, None)
    return noise.pose_covariance(n, cov, own, dof, obs.T_cam_target)


def predicted_covariance(
    model, joints: np.ndarray, T_meas: np.ndarray, measurement: np.ndarray, mechanism=None
) -> tuple[np.ndarray, np.ndarray]:
    """(residual r (N, 6), its predicted covariance S (N, 6, 6)) of rows under a calibrated
    model (module docstring).

    Args:
        model: A CalibratedModel or CalibrationResult (parameters, poses, covariance over the
            P + 12 unknowns, per_pose_error).
        joints: The rows' joints (N, J). T_meas: their measured T_C_T (N, 4, 4).
        measurement: Their measurement covariance (N, 6, 6) (:func:`measurement_covariance`).
        mechanism: The model's mechanism (default ``model.mechanism``).

    A model without a covariance (e.g. a simulated truth) contributes none.
    """
    r, S, _, _ = _prediction(
        model, joints, T_meas, measurement, mechanism if mechanism is not None else model.mechanism
    )
    return r, S


def _prediction(model, joints, T_meas, measurement, mech, d_intrinsics=None):
    """(r, S, D, J) of :func:`predicted_covariance`, with the residual's derivative D by the
    platform error (N, 6, 6) and the parameter Jacobians J (N, 6, P). ``d_intrinsics``: the
    measured poses' derivative by the intrinsics they were solved at (N, 6, 9), when those are
    the result's refined ones: their error, shared with the estimate, then enters S."""
    errors = _parameters(model)
    X = np.asarray(model.T_cam_base, float)
    Y = np.asarray(model.T_M_target, float)
    T_base_M, J = mech.pose_and_jacobian(errors, joints)
    r = pose_residual(T_meas, predict(X, T_base_M, Y))
    D, D_c, D_h = residual_jacobians(X, T_base_M, Y, np.eye(6), r[:, 3:])
    H = np.concatenate([D @ J, D_c, D_h], axis=-1)
    C = getattr(model, "covariance", None)
    C = np.zeros((H.shape[-1],) * 2) if C is None else np.asarray(C, float)
    ppe = _per_pose(model)
    S_de = ppe.covariance_de(J, mech.joint_parameter_index if ppe.joint_names else ())
    S = H @ C @ np.swapaxes(H, -1, -2) + D @ S_de @ np.swapaxes(D, -1, -2) + measurement
    shared = getattr(model, "intrinsics_covariance", None)
    if d_intrinsics is not None and shared is not None:
        # r moves by H du - G dk (the measured pose by G dk): Cov adds G Ckk G^T - H Cuk G^T
        # - G Cuk^T H^T, the intrinsics' error counted once where prediction and pose share it.
        C_kk, C_uk = shared
        G = np.asarray(d_intrinsics, float)
        cross = H @ C_uk @ np.swapaxes(G, -1, -2)
        S = S + G @ C_kk @ np.swapaxes(G, -1, -2) - cross - np.swapaxes(cross, -1, -2)
    return r, S, D, J


def _noise_components(model):
    """(names, Cov(theta)) of the variance components the result estimated, from its noise
    model record; None for a result that does not record them (noise given, or written before
    the package recorded Cov(theta)).

    Raises:
        InputError: the record is malformed (a hand-edited result.json).
    """
    info = getattr(model, "info", None)
    if info is None:
        info = (getattr(model, "data", None) or {}).get("info") or {}
    record = (info or {}).get("noise_model") or {}
    cov = record.get("covariance")
    if not cov:
        return None
    try:
        names = [str(n) for n in cov["names"]]
        C = np.asarray(cov["matrix"], float).reshape(len(names), len(names))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"info.noise_model.covariance is malformed ({exc})",
                         getattr(model, "source", None)) from None  # fmt: skip
    return names, C


def prediction_dof(model, mech, S: np.ndarray, D: np.ndarray, J: np.ndarray,
                   measurement: np.ndarray, corner_variance=None) -> np.ndarray:  # fmt: skip
    """Degrees of freedom nu of each new row's chi2 / 6 as F(6, nu) (module docstring): what
    the result's estimated variance components (their Cov(theta)) and, at the corner level,
    the picture's own corner variance (its 2 M - 6 dof plus the prior's) leave uncertain in
    its predicted covariance S (:func:`~spherical_calib.calibration.variance.prediction_dof`).
    inf where nothing in S was estimated (chi2(6)); the estimate's own uncertainty H C H^T is
    taken as known (its dependence on theta is O(1/N))."""
    from spherical_calib.calibration.noise_model import (
        COHERENT,
        MEASUREMENT_R,
        MEASUREMENT_T,
        PLATFORM_R,
        PLATFORM_T,
        SCALE,
    )
    from spherical_calib.calibration.variance import prediction_dof as satterthwaite

    n = len(S)
    comps = _noise_components(model)
    noise = _measurement(model)
    joints = tuple(mech.joint_names) if mech.joint_parameter_index else ()
    idx = mech.joint_parameter_index if joints else ()
    Dt = np.swapaxes(D, -1, -2)
    dS, keep = [], []
    if comps is not None:
        names, C = comps
        for i, name in enumerate(names):
            unit = None
            if name.endswith(" reading") and name[: -len(" reading")] in joints:
                sig = np.zeros(len(joints))
                sig[joints.index(name[: -len(" reading")])] = 1.0
                unit = PerPoseError(joints, sig)
            elif name in (PLATFORM_T, PLATFORM_R):
                unit = PerPoseError(joints, np.zeros(len(joints)), float(name == PLATFORM_T),
                                    float(name == PLATFORM_R))  # fmt: skip
            if unit is not None:
                dS.append(D @ unit.covariance_de(J, idx) @ Dt)
            elif name in (MEASUREMENT_T, MEASUREMENT_R):
                g = np.zeros((n, 6, 6))
                sel = np.arange(3) if name == MEASUREMENT_T else np.arange(3, 6)
                g[:, sel, sel] = 1.0
                dS.append(g)
            elif name in (COHERENT, SCALE):
                dS.append(measurement / noise.covariance_factor)
            else:
                continue
            keep.append(i)
        C = C[np.ix_(keep, keep)]
    else:
        C = np.zeros((0, 0))
    own = None
    if (corner_variance is not None and noise.kind == "corners"
            and math.isfinite(noise.prior_dof)):  # fmt: skip
        dof = np.asarray(corner_variance[1], float)
        own = (measurement, 2.0 / (dof + noise.prior_dof))
    return satterthwaite(S, np.array(dS).reshape(len(dS), n, 6, 6), C, own)


def _parameters(model) -> np.ndarray:
    params = getattr(model, "parameters", None)  # a CalibratedModel (any mechanism)
    if params is None:
        params = getattr(model.errors, "vector", model.errors)
    return np.asarray(params, dtype=float)


def fitted_overlap(model, obs: Observations) -> np.ndarray:
    """Rows of ``obs`` the model was fitted to (0-based): the same joint values and, where both
    have images, the same image (a picture of another data set with the same file name is a
    different row). Empty when the model does not record its rows."""
    rows = getattr(model, "fitted_rows", None)  # a CalibratedModel's tuple or a result's method
    if callable(rows):
        rows = rows()
    if not rows:
        return np.zeros(0, int)
    names = obs.joint_names
    fitted = np.array([[r[n] for n in names] for r in rows], float)
    same = np.all(np.isclose(obs.joints[:, None, :], fitted[None], rtol=1e-12, atol=1e-15),
                  axis=-1)  # fmt: skip
    if obs.image is not None and all("image" in r for r in rows):
        same &= np.array(obs.image)[:, None] == np.array([r["image"] for r in rows])[None]
    return np.flatnonzero(np.any(same, axis=1))


def validate(
    model,
    observations: Observations | str | os.PathLike,
    *,
    sigma_t: float | None = None,
    sigma_r: float | None = None,
    in_sample: bool = False,
    corner_variance: tuple[np.ndarray, np.ndarray] | None = None,
    intrinsics_jacobian: np.ndarray | None = None,
) -> ValidationResult:
    """Residuals and pointing errors of a calibration on observations it was not fitted to.

    Args:
        model: A calibrated model: anything with ``errors`` (a parameter vector or an object
            with ``.vector``), ``mechanism`` (or, for the five-bar, ``geometry``),
            ``T_cam_base`` and ``T_M_target`` (4, 4), ``covariance`` and ``per_pose_error``
            — a :class:`~spherical_calib.io.result_json.CalibratedModel` or a
            :class:`~spherical_calib.calibration.result.CalibrationResult`.
        observations: An :class:`Observations` or the path of an ``observations.csv``.
        sigma_t: Translation noise std (m) where the rows give none and the result has no
            noise of its own (default 20 µm).
        sigma_r: Rotation noise std (rad), likewise (default 1e-4 rad).
        in_sample: Accept rows the model was fitted to (then labelled in-sample).
        corner_variance: Each row's own corner residual variance (px^2) and its dof, to apply
            the result's corner noise model to the rows' PnP covariances.
        intrinsics_jacobian: When the rows' poses were solved at the result's refined
            intrinsics (:func:`~spherical_calib.validation.crossval.free_pose_rows`), each
            pose's derivative by them (N, 6, 9): the poses then share the intrinsics' error
            with the estimate, and the prediction's covariance counts it once (the result's
            :attr:`~spherical_calib.calibration.result.CalibrationResult.intrinsics_covariance`).

    Returns:
        A :class:`ValidationResult`.

    Raises:
        InputError: unreadable observations, too few rows, joints outside the limits or where
            the loop cannot close (naming the row), rows the model was fitted to (without
            ``in_sample``), or a nominal re-fit that does not converge.
    """
    # Resolved where the model was made or read, its rig included (a simulated Device of the
    # five-bar leaves it None: its geometry's five-bar).
    mech = model.mechanism if model.mechanism is not None else FiveBar(model.geometry)
    obs = observations
    if not isinstance(obs, Observations):
        obs = read_observations(obs, mech.joint_names)
    src = obs.source
    overlap = fitted_overlap(model, obs)
    if overlap.size and not in_sample:
        names = ([obs.image[k] for k in overlap[:4]] if obs.image is not None
                 else [f"row {k + 1}" for k in overlap[:4]])  # fmt: skip
        more = f" and {overlap.size - 4} more" if overlap.size > 4 else ""
        raise InputError(
            f"{overlap.size} of {len(obs)} rows were fitted by this calibration "
            f"({', '.join(names)}{more}): validate on rows it never saw, or pass --in-sample "
            f"to report in-sample figures",
            src,
        )
    errors = _parameters(model)
    X = np.asarray(model.T_cam_base, dtype=float)
    Y = np.asarray(model.T_M_target, dtype=float)
    A = obs.T_cam_target
    T_nominal = checked_platform_poses(obs, mech, min_rows=1)
    T_model = checked_platform_poses(obs, mech, errors, min_rows=1)
    meas = measurement_covariance(model, obs, sigma_t, sigma_r, corner_variance)
    residual, S, D, J = _prediction(model, obs.joints, A, meas, mech, intrinsics_jacobian)
    chi2 = np.einsum("ni,ni->n", residual, np.linalg.solve(S, residual[..., None])[..., 0])
    chi2_dof = prediction_dof(model, mech, S, D, J, meas, corner_variance)
    # The nominal baseline's weights: the measurement noise plus the per-pose error at nominal.
    _, J0 = mech.pose_and_jacobian(np.zeros(mech.n_params), obs.joints)
    ppe = _per_pose(model)
    D0 = residual_jacobians(X, T_nominal, Y, np.eye(6))[0]
    S0 = ppe.covariance_de(J0, mech.joint_parameter_index if ppe.joint_names else ())
    whiten = whitening(None, None, meas + D0 @ S0 @ np.swapaxes(D0, -1, -2))

    def residuals(T_base_M, T_cam_base, T_M_target) -> Residuals:
        r = pose_residual(A, predict(T_cam_base, T_base_M, T_M_target))
        rw = np.einsum("nij,nj->ni", whiten, r)
        return Residuals(r=r, mahalanobis2=np.sum(rw * rw, axis=-1))

    X0 = Y0 = None
    if len(obs) >= MIN_ROWS:
        try:
            X0, Y0 = robot_world_hand_eye(A, T_nominal)
            X0, Y0, _ = refine_poses(A, T_nominal, X0, Y0, whiten)
        except (ConvergenceError, np.linalg.LinAlgError) as exc:
            raise InputError(f"cannot fit T_cam_base / T_M_target to these data ({exc})",
                             src) from None  # fmt: skip

    if mech.is_pointing:
        u_measured = pointed_direction(mech, X, pose_inverse(X) @ A @ pose_inverse(Y))
        before = angle_between(pointed_direction(mech, X, T_nominal), u_measured)
        after = angle_between(pointed_direction(mech, X, T_model), u_measured)
    else:
        before = after = np.zeros(0)
    return ValidationResult(
        residuals_before=None if X0 is None else residuals(T_nominal, X0, Y0),
        residuals_after=residuals(T_model, X, Y),
        pointing_before_rad=before,
        pointing_after_rad=after,
        T_cam_base_nominal=X0,
        T_M_target_nominal=Y0,
        source=src,
        predicted_covariance=S,
        chi2=chi2,
        chi2_dof=chi2_dof,
        images=obs.image,
        label="in-sample" if overlap.size else "held-out",
        in_sample_rows=tuple(int(k) for k in overlap),
    )
