"""What both calibration methods share: validated data, noise, parameter set-up, start values.

:func:`prepare` turns observations and options into a :class:`Problem`, raising
:class:`~spherical_calib.exceptions.InputError` for anything the data cannot support: too few
rows, joints outside the limits or where the loop does not close, and unknowns the data cannot
determine (named, with the remedies ``--fix`` and ``--prior-sigma``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from factors.mechanism import FreeSubset
from spherical_calib.calibration.handeye import refine_poses, robot_world_hand_eye
from spherical_calib.calibration.model import FiveBarModel
from spherical_calib.calibration.result import Residuals
from spherical_calib.exceptions import InputError, KinematicsError
from spherical_calib.io.observations import Observations
from spherical_calib.kinematics.geometry import N_ERRORS, PARAMETER_NAMES, Geometry
from spherical_calib.kinematics.identifiability import IdentifiabilityReport, identifiability
from spherical_calib.kinematics.observation import pose_residual, predict
from spherical_calib.kinematics.sensitivity import pose_and_sensitivity

#: Fewest observations accepted (26 unknowns, 6 equations each; identifiability decides more).
MIN_ROWS = 5
DEFAULT_SIGMA_T = 20e-6
DEFAULT_SIGMA_R = 1e-4


@dataclass(frozen=True)
class Problem:
    """A validated calibration problem.

    Attributes:
        observations: The data.
        geometry: Nominal geometry.
        whiten: Per-row whitening matrices L^-1 for the residual [t; r]. Shape (N, 6, 6).
        covariances: Per-row residual covariance over [t; r]. Shape (N, 6, 6).
        noise_source: How the noise was set: "covariance", "per-row sigmas", "defaults"...
        free: Mask of estimated error parameters. Shape (14,).
        fixed_values: Values of the fixed parameters (others ignored). Shape (14,).
        prior_sigma: Prior std per error parameter, inf where none. Shape (14,).
        model: The mechanism model over the free parameters.
        T_cam_base0, T_M_target0: Start values from the closed form at the nominal model.
        identifiability: Identifiability at the start values.
    """

    observations: Observations
    geometry: Geometry
    whiten: np.ndarray
    covariances: np.ndarray
    noise_source: str
    free: np.ndarray
    fixed_values: np.ndarray
    prior_sigma: np.ndarray
    model: FreeSubset
    T_cam_base0: np.ndarray
    T_M_target0: np.ndarray
    identifiability: IdentifiabilityReport

    @property
    def q(self) -> np.ndarray:
        return self.observations.q

    @property
    def n_free(self) -> int:
        return int(np.count_nonzero(self.free))

    @property
    def fixed_names(self) -> tuple[str, ...]:
        return tuple(n for n, f in zip(PARAMETER_NAMES, self.free, strict=True) if not f)

    @property
    def priors(self) -> dict[str, float]:
        return {n: float(s) for n, s in zip(PARAMETER_NAMES, self.prior_sigma, strict=True)
                if math.isfinite(s)}  # fmt: skip

    def subset(self, rows) -> Problem:
        """The same problem on some rows only (0-based indices)."""
        rows = np.asarray(rows, dtype=int)
        return dataclasses.replace(
            self,
            observations=self.observations.subset(rows),
            whiten=self.whiten[rows],
            covariances=self.covariances[rows],
        )

    def full_errors(self, free_params: np.ndarray) -> np.ndarray:
        """The 14-vector from the free parameters."""
        return self.model.expand(free_params)

    def residuals(self, errors: np.ndarray, T_cam_base, T_M_target) -> Residuals:
        """Residuals of every row at the given 14 errors and poses."""
        T_base_M, _ = pose_and_sensitivity(self.q, errors, self.geometry)
        r = pose_residual(self.observations.T_cam_target, predict(T_cam_base, T_base_M, T_M_target))
        rw = np.einsum("nij,nj->ni", self.whiten, r)
        return Residuals(r=r, mahalanobis2=np.sum(rw * rw, axis=-1))


def _noise(obs: Observations, sigma_t, sigma_r, use_covariance: bool):
    n = len(obs)
    if obs.covariance is not None and use_covariance:
        return obs.covariance.copy(), "per-row pose covariance"
    st = np.where(np.isfinite(obs.sigma_t), obs.sigma_t, np.nan)
    sr = np.where(np.isfinite(obs.sigma_r), obs.sigma_r, np.nan)
    from_rows = bool(np.all(np.isfinite(st)) and np.all(np.isfinite(sr)))
    given_t = DEFAULT_SIGMA_T if sigma_t is None else float(sigma_t)
    given_r = DEFAULT_SIGMA_R if sigma_r is None else float(sigma_r)
    if not (given_t > 0 and given_r > 0):
        raise InputError("--sigma-t and --sigma-r must be positive")
    st = np.where(np.isfinite(st), st, given_t)
    sr = np.where(np.isfinite(sr), sr, given_r)
    if from_rows:
        source = "per-row sigma_t, sigma_r"
    elif sigma_t is None or sigma_r is None:
        source = f"assumed sigma_t = {given_t:g} m, sigma_r = {given_r:g} rad (defaults)"
    else:
        source = f"sigma_t = {given_t:g} m, sigma_r = {given_r:g} rad"
    cov = np.zeros((n, 6, 6))
    cov[:, [0, 1, 2], [0, 1, 2]] = (st**2)[:, None]
    cov[:, [3, 4, 5], [3, 4, 5]] = (sr**2)[:, None]
    return cov, source


def parse_parameter_names(names: Sequence[str], what: str) -> list[str]:
    """Validate parameter names given on the command line."""
    out = []
    for n in names:
        n = n.strip()
        if not n:
            continue
        if n not in PARAMETER_NAMES:
            raise InputError(
                f"{what}: unknown parameter {n!r}; known: {', '.join(PARAMETER_NAMES)}"
            )
        out.append(n)
    return out


def checked_platform_poses(
    obs: Observations, geometry: Geometry, errors=None, min_rows: int = MIN_ROWS
) -> np.ndarray:
    """T_0_M (N, 4, 4) of the observation rows, after checking that the data can be used.

    Raises:
        InputError: fewer than ``min_rows`` rows, joints outside the geometry's limits, or
            joints where the loop cannot close (naming the file and the 1-based row).
    """
    src = obs.source
    if len(obs) < min_rows:
        raise InputError(f"{len(obs)} observation(s); at least {min_rows} are needed", src)
    outside = np.flatnonzero(~geometry.within_limits(obs.q))
    if outside.size:
        r = int(outside[0])
        raise InputError(
            f"joint values q1, q5 = {np.degrees(obs.q[r]).round(4).tolist()} deg are outside the "
            f"limits {np.degrees(geometry.q_limits).round(3).tolist()} deg",
            src,
            r + 1,
        )
    try:
        return pose_and_sensitivity(obs.q, errors, geometry)[0]
    except KinematicsError as exc:
        row = exc.indices[0] + 1 if exc.indices else None
        raise InputError(f"the loop cannot close at these joint values ({exc})", src, row) from None


def prepare(
    obs: Observations,
    geometry: Geometry | None = None,
    sigma_t: float | None = None,
    sigma_r: float | None = None,
    fix: Sequence[str] = (),
    fixed_values: Mapping[str, float] | None = None,
    prior_sigma: Mapping[str, float] | None = None,
    use_covariance: bool = True,
    check_identifiability: bool = True,
) -> Problem:
    """Validate observations and options and compute the start values.

    Raises:
        InputError: too few rows, joints outside the limits or where the loop cannot close
            (naming the row), unknown parameter names, or unknowns the data cannot determine.
    """
    geometry = Geometry.nominal() if geometry is None else geometry
    src = obs.source
    T_base_M0 = checked_platform_poses(obs, geometry)
    cov, noise_source = _noise(obs, sigma_t, sigma_r, use_covariance)
    whiten = np.linalg.inv(np.linalg.cholesky(cov))

    fix = parse_parameter_names(fix, "--fix")
    free = np.array([n not in fix for n in PARAMETER_NAMES])
    fv = np.zeros(N_ERRORS)
    for name, value in (fixed_values or {}).items():
        fv[PARAMETER_NAMES.index(parse_parameter_names([name], "fixed value")[0])] = float(value)
    ps = np.full(N_ERRORS, np.inf)
    for name, s in (prior_sigma or {}).items():
        if not (float(s) > 0):
            raise InputError(f"--prior-sigma for {name} must be positive, got {s}")
        ps[PARAMETER_NAMES.index(parse_parameter_names([name], "--prior-sigma")[0])] = float(s)
    model = FreeSubset(FiveBarModel(geometry), free, fv)

    X, Y = robot_world_hand_eye(obs.T_cam_target, T_base_M0)
    X, Y, _ = refine_poses(obs.T_cam_target, T_base_M0, X, Y, whiten)
    report = identifiability(
        obs.q, X, Y, geometry=geometry, covariance=cov,
        free=np.concatenate([free, np.ones(12, bool)]),
        prior_sigma=np.concatenate([ps, np.full(12, np.inf)]),
    )  # fmt: skip
    if check_identifiability and report.rank < len(report.names):
        names = report.unobservable_parameters()
        err_names = [n for n in names if n in PARAMETER_NAMES]
        raise InputError(
            f"the data cannot determine {len(report.names) - report.rank} combination(s) of the "
            f"unknowns, involving {', '.join(err_names or names)}: add poses spread over the "
            f"workspace, hold parameters fixed (--fix) or give priors (--prior-sigma)",
            src,
        )
    return Problem(
        observations=obs, geometry=geometry, whiten=whiten, covariances=cov,
        noise_source=noise_source, free=free, fixed_values=fv, prior_sigma=ps, model=model,
        T_cam_base0=X, T_M_target0=Y, identifiability=report,
    )  # fmt: skip
