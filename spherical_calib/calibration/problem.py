"""What both calibration methods share: validated data, noise, parameter set-up, start values.

:func:`prepare` turns observations, a mechanism (default: the five-bar) and options into a
:class:`Problem`, raising :class:`~spherical_calib.exceptions.InputError` for anything the
data cannot support: too few rows, joint columns that are not the mechanism's, joints outside
the limits or where the mechanism cannot be assembled, and unknowns the data cannot determine
(named, with the remedies ``--fix`` and ``--prior-sigma``).

**Which parameters are estimated.** The user's ``fix`` list is held at ``fixed_values``. Of
the rest, the base parameters are found from the data (see
:func:`~spherical_calib.kinematics.identifiable.identifiable_parameters`): a parameter the
observations cannot tell apart from T_cam_base, T_M_target or the other parameters is

- held at zero, with the reason, when it is dependent for *every* pose set — the same test on
  a generic grid over the joint limits finds it dependent too (a structural dependency, such
  as a serial chain's last-joint offsets absorbed by T_M_target);
- refused, naming it, when only this pose set fails to determine it (more poses would): the
  user chooses between better data, ``--fix`` and ``--prior-sigma``.

A parameter with a prior (``prior_sigma``) is always estimated.

**Noise.** Per-row covariances, per-row sigmas or the given sigma_t / sigma_r weight the rows.
When none is given, the noise is *estimated from the data* (``noise_estimated``): the solve
starts from :data:`DEFAULT_SIGMA_T` / :data:`DEFAULT_SIGMA_R` and :mod:`.solve` estimates one
variance component for translation and one for rotation from the residuals.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from factors.mechanism import FreeSubset
from spherical_calib.calibration.handeye import refine_poses, robot_world_hand_eye
from spherical_calib.calibration.result import Residuals
from spherical_calib.exceptions import InputError, KinematicsError
from spherical_calib.kinematics.geometry import Geometry
from spherical_calib.kinematics.identifiability import (
    IdentifiabilityReport,
    identifiability,
    stacked_jacobian,
    unknown_names,
    whitening_from_covariance,
)
from spherical_calib.kinematics.identifiable import identifiable_parameters
from spherical_calib.kinematics.mechanism import READING_SLACK, FiveBar, Mechanism
from spherical_calib.kinematics.observation import pose_residual, predict
from spherical_calib.measurements import Observations

#: Fewest observations accepted for the five-bar (identifiability decides more); in general
#: :func:`fewest_rows`.
MIN_ROWS = 5


def fewest_rows(mechanism) -> int:
    """Fewest rows for P + 12 unknowns at 6 equations a row, and never fewer than three
    (the closed-form hand-eye start needs motions about two axes)."""
    return max(3, math.ceil((mechanism.n_params + 12) / 6))


DEFAULT_SIGMA_T = 20e-6
DEFAULT_SIGMA_R = 1e-4
#: Poses per joint of the generic grid that tells structural from data dependencies.
GENERIC_GRID_POINTS = {1: 64, 2: 8, 3: 4}
FIX_REASON = "held fixed by the user (--fix)"


def as_mechanism(mechanism: Mechanism | Geometry | None) -> Mechanism:
    """A mechanism from a mechanism, a five-bar geometry, or None (the built-in five-bar).

    Only the entry points resolve what a caller gave (the file-taking API, the array API's
    ``calibrate``, the command line's :func:`~spherical_calib.cli.common.mechanism_from_args`):
    every layer below takes the one :class:`Mechanism`, its rig included."""
    if mechanism is None:
        return FiveBar(Geometry.nominal())
    if isinstance(mechanism, Geometry):
        return FiveBar(mechanism)
    return mechanism


@dataclass(frozen=True)
class Problem:
    """A validated calibration problem.

    Attributes:
        observations: The data.
        mechanism: The device model (its nominal description; parameters are errors on it).
        whiten: Per-row whitening matrices L^-1 for the residual [t; r]. Shape (N, 6, 6).
        covariances: Per-row residual covariance over [t; r]. Shape (N, 6, 6).
        noise_source: How the noise was set: "per-row pose covariance", "defaults"...
        free: Mask of estimated parameters. Shape (P,).
        fixed_values: Values of the held parameters (others ignored). Shape (P,).
        prior_sigma: Prior std per parameter, inf where none. Shape (P,).
        model: The mechanism model over the free parameters.
        T_cam_base0, T_M_target0: Start values from the closed form at the nominal model.
        identifiability: Identifiability of the estimated unknowns at the start values.
        fixed_reasons: Name -> why a held parameter is held.
        noise_estimated: True when no noise was given and :mod:`.solve` estimates it.
    """

    observations: Observations
    mechanism: Mechanism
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
    fixed_reasons: dict[str, str] = field(default_factory=dict)
    noise_estimated: bool = False

    @property
    def q(self) -> np.ndarray:
        """Joint readings (N, J)."""
        return self.observations.joints

    @property
    def names(self) -> tuple[str, ...]:
        """All the mechanism's parameter names (P,)."""
        return tuple(self.mechanism.parameter_names)

    @property
    def n_params(self) -> int:
        return self.mechanism.n_params

    @property
    def n_free(self) -> int:
        return int(np.count_nonzero(self.free))

    @property
    def geometry(self) -> Geometry | None:
        """The five-bar's nominal geometry (None for other mechanisms)."""
        return getattr(self.mechanism, "geometry", None)

    @property
    def fixed_names(self) -> tuple[str, ...]:
        return tuple(n for n, f in zip(self.names, self.free, strict=True) if not f)

    @property
    def priors(self) -> dict[str, float]:
        return {n: float(s) for n, s in zip(self.names, self.prior_sigma, strict=True)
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

    def with_covariances(self, covariances: np.ndarray, noise_source: str) -> Problem:
        """The same problem with other per-row noise covariances (N, 6, 6)."""
        return dataclasses.replace(
            self,
            covariances=covariances,
            whiten=whitening_from_covariance(covariances),
            noise_source=noise_source,
        )

    def full_errors(self, free_params: np.ndarray) -> np.ndarray:
        """The full parameter vector (P,) from the free parameters."""
        return self.model.expand(free_params)

    def start_errors(self, initial=None) -> np.ndarray:
        """Full parameter vector (P,) to start from: ``initial`` (default 0), held ones fixed."""
        e0 = np.zeros(self.n_params) if initial is None else np.asarray(initial, float)
        return np.where(self.free, e0, self.fixed_values)

    def residuals(self, errors: np.ndarray, T_cam_base, T_M_target) -> Residuals:
        """Residuals of every row at the given parameters (P,) and poses."""
        T_base_M, _ = self.mechanism.pose_and_jacobian(np.asarray(errors, float), self.q)
        r = pose_residual(self.observations.T_cam_target, predict(T_cam_base, T_base_M, T_M_target))
        rw = np.einsum("nij,nj->ni", self.whiten, r)
        return Residuals(r=r, mahalanobis2=np.sum(rw * rw, axis=-1))


def _noise(obs: Observations, sigma_t, sigma_r, use_covariance: bool):
    """(covariances (N, 6, 6), description, estimated-from-data flag)."""
    n = len(obs)
    if obs.covariance is not None and use_covariance:
        return obs.covariance.copy(), "per-row pose covariance", False
    for name, value in (("--sigma-t", sigma_t), ("--sigma-r", sigma_r)):
        if value is not None and not (float(value) > 0):
            raise InputError(f"{name} must be positive, got {value}")
    st = np.where(np.isfinite(obs.sigma_t), obs.sigma_t, np.nan)
    sr = np.where(np.isfinite(obs.sigma_r), obs.sigma_r, np.nan)
    rows_t, rows_r = bool(np.all(np.isfinite(st))), bool(np.all(np.isfinite(sr)))
    estimated = False
    if rows_t and rows_r:
        source = "per-row sigma_t, sigma_r"
    elif sigma_t is None and sigma_r is None and not np.any(np.isfinite(st) | np.isfinite(sr)):
        estimated = True
        source = "estimated from the residuals"
    else:
        source = (
            f"sigma_t = {DEFAULT_SIGMA_T if sigma_t is None else sigma_t:g} m, "
            f"sigma_r = {DEFAULT_SIGMA_R if sigma_r is None else sigma_r:g} rad"
            + (" (defaults where not given)" if sigma_t is None or sigma_r is None else "")
        )
    st = np.where(np.isfinite(st), st, DEFAULT_SIGMA_T if sigma_t is None else float(sigma_t))
    sr = np.where(np.isfinite(sr), sr, DEFAULT_SIGMA_R if sigma_r is None else float(sigma_r))
    cov = np.zeros((n, 6, 6))
    cov[:, [0, 1, 2], [0, 1, 2]] = (st**2)[:, None]
    cov[:, [3, 4, 5], [3, 4, 5]] = (sr**2)[:, None]
    return cov, source, estimated


def parse_parameter_names(
    names: Sequence[str], what: str, known: Sequence[str] | None = None
) -> list[str]:
    """Validate parameter names given on the command line (default: the five-bar's)."""
    if known is None:
        known = FiveBar().parameter_names
    out = []
    for n in names:
        n = n.strip()
        if not n:
            continue
        if n not in known:
            raise InputError(
                f"{what}: unknown parameter {n!r}; known: {', '.join(known) or '(none)'}"
            )
        out.append(n)
    return out


def checked_platform_poses(
    obs: Observations,
    mechanism: Mechanism,
    errors=None,
    min_rows: int | None = None,
) -> np.ndarray:
    """T_0_M (N, 4, 4) of the observation rows, after checking that the data can be used.

    Raises:
        InputError: fewer than ``min_rows`` rows, joint columns that are not the mechanism's,
            joints outside its limits, or joints where it cannot be assembled (naming the file
            and the 1-based row).
    """
    mech = mechanism
    min_rows = fewest_rows(mech) if min_rows is None else min_rows
    src = obs.source
    if tuple(obs.joint_names) != tuple(mech.joint_names):
        raise InputError(
            f"the joint columns {','.join(obs.joint_names)} are not those of the {mech.name} "
            f"({','.join(mech.joint_names)}); pass the right --mechanism",
            src,
        )
    if len(obs) < min_rows:
        raise InputError(f"{len(obs)} observation(s); at least {min_rows} are needed", src)
    outside = np.flatnonzero(~mech.within_limits(obs.joints, READING_SLACK))
    if outside.size:
        r = int(outside[0])
        limits = mech.joint_limits
        where = (
            f"outside the limits {_limits_text(mech)} (by more than {100 * READING_SLACK:.2g}% "
            f"of the span)"
            if limits is not None
            else "not a valid platform pose (finite position, unit quaternion)"
        )
        raise InputError(
            f"joint values {', '.join(mech.joint_names)} = {_joints_text(mech, obs.joints[r])} "
            f"are {where}",
            src,
            r + 1,
        )
    params = np.zeros(mech.n_params) if errors is None else np.asarray(errors, float)
    try:
        return mech.pose_and_jacobian(params, obs.joints)[0]
    except KinematicsError as exc:
        row = exc.indices[0] + 1 if exc.indices else None
        raise InputError(f"the loop cannot close at these joint values ({exc})", src, row) from None


#: How much better the other rig's closed-form fit must be, in both position and rotation RMS,
#: for :func:`check_rig` to refuse the data (a device's own errors leave the right rig's nominal
#: fit a few times the noise; the wrong rig misses by centimetres and degrees).
WRONG_RIG_FACTOR = 5.0


def _start_rms(obs: Observations, T_base_M: np.ndarray, X, Y) -> np.ndarray:
    r = pose_residual(obs.T_cam_target, predict(X, T_base_M, Y))
    return np.sqrt([np.mean(np.sum(r[:, :3] ** 2, -1)), np.mean(np.sum(r[:, 3:] ** 2, -1))])


def check_rig(obs: Observations, mech: Mechanism, T_base_M: np.ndarray, X, Y) -> None:
    """Refuse data that the other rig (SPEC §9.1) explains far better: pictures of a camera on
    the platform calibrated as a fixed camera (or the reverse) would otherwise fit a wrong
    model, its solve wander where the device cannot be assembled, and every row be named an
    outlier. Both rigs' closed-form starts at the nominal model are compared
    (:data:`WRONG_RIG_FACTOR`).

    Raises:
        InputError: naming the rig the data fit, with the residuals of both.
    """
    from spherical_calib.kinematics.rig import RIGS, rig_of, with_rig

    rig = rig_of(mech)
    other = next(r for r in RIGS if r != rig)
    alt = with_rig(mech, other)
    T_alt = alt.pose_and_jacobian(np.zeros(alt.n_params), obs.joints)[0]
    here = _start_rms(obs, T_base_M, X, Y)
    X2, Y2 = robot_world_hand_eye(obs.T_cam_target, T_alt)
    there = _start_rms(obs, T_alt, X2, Y2)
    if np.all(here > WRONG_RIG_FACTOR * there):
        camera = {"fixed": "a fixed camera", "platform": "the camera on the platform"}
        raise InputError(
            f"the poses do not fit {camera[rig]} (nominal fit {1e3 * here[0]:.3g} mm, "
            f"{math.degrees(here[1]):.3g} deg RMS) but fit {camera[other]} "
            f"({1e3 * there[0]:.3g} mm, {math.degrees(there[1]):.3g} deg): give --camera-on "
            f'{other} (or [rig] camera = "{other}" in the mechanism file)',
            obs.source,
        )


def _joints_text(mech: Mechanism, q: np.ndarray) -> str:
    vals = [
        f"{math.degrees(v):.4g} deg" if a else f"{v:.6g}"
        for v, a in zip(q, mech.joint_is_angle, strict=True)
    ]
    return "(" + ", ".join(vals) + ")"


def _limits_text(mech: Mechanism) -> str:
    parts = []
    for (lo, hi), a in zip(mech.joint_limits, mech.joint_is_angle, strict=True):
        parts.append(
            f"[{math.degrees(lo):.4g}, {math.degrees(hi):.4g}] deg" if a else f"[{lo:g}, {hi:g}] m"
        )
    return ", ".join(parts)


def _generic_joints(mech: Mechanism) -> np.ndarray | None:
    """A generic pose set over the joint limits (None without limits)."""
    limits = mech.joint_limits
    if limits is None:
        return None
    n = GENERIC_GRID_POINTS.get(len(limits), 3)
    # Avoid the exact ends (a +-180 deg revolute grid would repeat a pose) and exact symmetry.
    span = limits[:, 1] - limits[:, 0]
    inner = np.stack([limits[:, 0] + 0.03 * span, limits[:, 1] - 0.05 * span], axis=-1)
    return np.stack(
        np.meshgrid(*[np.linspace(lo, hi, n) for lo, hi in inner], indexing="ij"), axis=-1
    ).reshape(-1, len(limits))


def _dependent(mech, joints, X, Y, whiten, params, candidates):
    """(mask (P,) of dependent candidates, name -> reason) at these joints."""
    cols = np.concatenate([np.flatnonzero(candidates), mech.n_params + np.arange(12)])
    A = whiten @ stacked_jacobian(joints, X, Y, params, mechanism=mech)
    names = unknown_names(mech)
    found = identifiable_parameters(
        A[..., cols], [names[c] for c in cols], int(np.count_nonzero(candidates))
    )
    dependent = np.array([n in found.fixed for n in mech.parameter_names]) & candidates
    return dependent, found.fixed


def _parameter_set(mech, obs, X, Y, whiten, free_user, fixed_values, prior_sigma, check):
    """(free mask, reasons) after finding the structurally dependent parameters."""
    free = free_user.copy()
    reasons = {n: FIX_REASON for n, f in zip(mech.parameter_names, free_user, strict=True) if not f}
    if mech.n_params == 0:
        return free, reasons
    candidates = free_user & ~np.isfinite(prior_sigma)
    params = fixed_values * ~free_user
    dependent, why = _dependent(mech, obs.joints, X, Y, whiten, params, candidates)
    if not dependent.any():
        return free, reasons
    generic = _generic_joints(mech)
    structural = dependent.copy()
    if generic is not None:
        try:
            w = np.broadcast_to(np.mean(whiten, axis=0), (len(generic), 6, 6))
            gen, _ = _dependent(mech, generic, X, Y, w, params, candidates)
            structural = dependent & gen
        except KinematicsError:
            pass  # a generic pose the mechanism cannot take: judge by the data alone
    for j in np.flatnonzero(structural):
        free[j] = False
        reasons[mech.parameter_names[j]] = why[mech.parameter_names[j]]
    data_only = [mech.parameter_names[j] for j in np.flatnonzero(dependent & ~structural)]
    if data_only and check:
        raise InputError(
            f"the data cannot determine {', '.join(data_only)} "
            f"({'; '.join(why[n] for n in data_only)}): add poses spread over the "
            f"workspace, hold parameters fixed (--fix) or give priors (--prior-sigma)",
            obs.source,
        )
    return free, reasons


def prepare(
    obs: Observations,
    mechanism: Mechanism | None = None,
    sigma_t: float | None = None,
    sigma_r: float | None = None,
    fix: Sequence[str] = (),
    fixed_values: Mapping[str, float] | None = None,
    prior_sigma: Mapping[str, float] | None = None,
    use_covariance: bool = True,
    check_identifiability: bool = True,
) -> Problem:
    """Validate observations and options and compute the start values.

    Args:
        obs: The observations (joint columns of ``mechanism``).
        mechanism: The device in its rig, as resolved at the caller's boundary
            (:func:`as_mechanism`; default: the built-in five-bar, camera fixed).
        sigma_t, sigma_r: Noise std (m, rad) where the rows give none; with neither given
            anywhere the noise is estimated from the data (see the module docstring).
        fix: Names of parameters held at ``fixed_values`` (default 0).
        fixed_values: Values of held parameters, name -> value.
        prior_sigma: Gaussian priors (mean 0), name -> std (m or rad).
        use_covariance: Use the rows' full covariances where present.
        check_identifiability: Refuse data that cannot determine the unknowns.

    Raises:
        InputError: too few rows, wrong joint columns, joints outside the limits or where the
            loop cannot close (naming the row), unknown parameter names, or unknowns the data
            cannot determine.
    """
    mech = mechanism if mechanism is not None else FiveBar()
    names = tuple(mech.parameter_names)
    P = mech.n_params
    src = obs.source
    T_base_M0 = checked_platform_poses(obs, mech)
    cov, noise_source, estimated = _noise(obs, sigma_t, sigma_r, use_covariance)
    whiten = whitening_from_covariance(cov)

    fix = parse_parameter_names(fix, "--fix", names)
    free_user = np.array([n not in fix for n in names], dtype=bool)
    fv = np.zeros(P)
    for name, value in (fixed_values or {}).items():
        fv[names.index(parse_parameter_names([name], "fixed value", names)[0])] = float(value)
    ps = np.full(P, np.inf)
    for name, s in (prior_sigma or {}).items():
        if not (float(s) > 0):
            raise InputError(f"--prior-sigma for {name} must be positive, got {s}")
        ps[names.index(parse_parameter_names([name], "--prior-sigma", names)[0])] = float(s)

    X, Y = robot_world_hand_eye(obs.T_cam_target, T_base_M0)
    check_rig(obs, mech, T_base_M0, X, Y)
    X, Y, _ = refine_poses(obs.T_cam_target, T_base_M0, X, Y, whiten)
    free, reasons = _parameter_set(
        mech, obs, X, Y, whiten, free_user, fv, ps, check_identifiability
    )
    model = FreeSubset(mech, free, fv)
    report = identifiability(
        obs.joints, X, Y, errors=fv * ~free, covariance=cov, mechanism=mech,
        free=np.concatenate([free, np.ones(12, bool)]),
        prior_sigma=np.concatenate([ps, np.full(12, np.inf)]),
    )  # fmt: skip
    if check_identifiability and report.rank < len(report.names):
        bad = report.unobservable_parameters()
        err_names = [n for n in bad if n in names]
        raise InputError(
            f"the data cannot determine {len(report.names) - report.rank} combination(s) of the "
            f"unknowns, involving {', '.join(err_names or bad)}: add poses spread over the "
            f"workspace, hold parameters fixed (--fix) or give priors (--prior-sigma)",
            src,
        )
    return Problem(
        observations=obs, mechanism=mech, whiten=whiten, covariances=cov,
        noise_source=noise_source, free=free, fixed_values=fv, prior_sigma=ps, model=model,
        T_cam_base0=X, T_M_target0=Y, identifiability=report, fixed_reasons=reasons,
        noise_estimated=estimated,
    )  # fmt: skip
