"""Identifiability of the unknowns from a set of poses (mechanism parameters and both poses).

The stacked Jacobian of the observation residual (see :mod:`.observation`) with respect to
all P + 12 unknowns (the mechanism's P parameters, then T_cam_base and T_M_target), with rows
whitened by the measurement noise, is the square root of the Fisher information:
``F = A^T A`` (:func:`information`). Its inverse is the Cramér–Rao bound on the estimates
(:func:`covariance_from_information`). Every Fisher information and whitening in the package
goes through these functions.

Which parameters can be estimated at all (the "base parameters") is
:mod:`.identifiable`'s question.

For the singular values and the condition number the columns are scaled to their units: a
length counts in millimetres and an angle in milliradians (``LENGTH_SCALE_M``,
``ANGLE_SCALE_RAD``), so a singular value s means the weakest combination is determined to
about 1/s mm-or-mrad.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spherical_calib.kinematics.geometry import IS_LENGTH, PARAMETER_NAMES, Geometry
from spherical_calib.kinematics.mechanism import FiveBar, Mechanism
from spherical_calib.kinematics.observation import POSE_TANGENT, residual_jacobians

LENGTH_SCALE_M = 1e-3
ANGLE_SCALE_RAD = 1e-3
#: Relative singular value below which a direction counts as unobservable.
UNOBSERVABLE_RCOND = 1e-9
#: Singular values (scaled) below which a direction counts as weak: sigma > 1 mm or 1 mrad.
WEAK_SINGULAR_VALUE = 1.0

POSE_UNKNOWN_NAMES: tuple[str, ...] = tuple(f"T_cam_base.{c}" for c in POSE_TANGENT) + tuple(
    f"T_M_target.{c}" for c in POSE_TANGENT
)
POSE_IS_LENGTH = np.array([True] * 3 + [False] * 3 + [True] * 3 + [False] * 3)
#: The five-bar's 26 unknowns (14 errors, then the pose tangents).
UNKNOWN_NAMES: tuple[str, ...] = PARAMETER_NAMES + POSE_UNKNOWN_NAMES
UNKNOWN_IS_LENGTH = np.concatenate([IS_LENGTH, POSE_IS_LENGTH])


def scaled_rank(A: np.ndarray, scales: np.ndarray, rcond: float = UNOBSERVABLE_RCOND):
    """The rank rule of the calibration and of the planner: the numerical rank of A's rows
    (R, n) with their columns in the units ``scales`` (n,), singular values above ``rcond``
    times the largest counting. Returns (rank, the singular values, Vt) of the scaled A."""
    A = np.asarray(A, dtype=float) * np.asarray(scales, dtype=float)
    if A.shape[0] == 0:
        return 0, np.zeros(0), np.zeros((0, A.shape[-1]))
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    rank = int(np.count_nonzero(s > rcond * s[0])) if s[0] > 0 else 0
    return rank, s, Vt


def unknown_names(mechanism: Mechanism) -> tuple[str, ...]:
    """The P + 12 unknowns of a mechanism: its parameters, then the two pose tangents."""
    from spherical_calib.kinematics.rig import chain_tangent_names

    return tuple(mechanism.parameter_names) + chain_tangent_names(mechanism)


def unknown_scales(mechanism: Mechanism | None = None) -> np.ndarray:
    """Unit scale of each unknown (m or rad): 1 mm or 1 mrad. Shape (P + 12,)."""
    is_len = (
        UNKNOWN_IS_LENGTH
        if mechanism is None
        else np.concatenate([mechanism.parameter_is_length, POSE_IS_LENGTH])
    )
    return np.where(is_len, LENGTH_SCALE_M, ANGLE_SCALE_RAD)


def whitening_from_covariance(covariance: np.ndarray) -> np.ndarray:
    """Whitening matrices L^{-1} (..., n, n) with L L^T = covariance (..., n, n)."""
    return np.linalg.inv(np.linalg.cholesky(np.asarray(covariance, dtype=float)))


def information(A_whitened: np.ndarray, prior_sigma: np.ndarray | None = None) -> np.ndarray:
    """Fisher information A^T A of whitened residual Jacobian rows, plus Gaussian priors.

    Args:
        A_whitened: Whitened Jacobian, any leading shape, last axis the n unknowns.
        prior_sigma: Prior std per unknown (n,), inf where none.

    Returns:
        The information matrix (n, n).
    """
    A = np.asarray(A_whitened, dtype=float)
    A = A.reshape(-1, A.shape[-1])
    F = A.T @ A
    if prior_sigma is not None:
        ps = np.asarray(prior_sigma, dtype=float)
        k = np.flatnonzero(np.isfinite(ps))
        F[k, k] += 1.0 / ps[k] ** 2
    return F


def covariance_from_information(F: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
    """(Pseudo-)inverse of an information matrix, computed on unit-scaled unknowns.

    Scaling by ``scales`` (e.g. :func:`unknown_scales`) keeps lengths and angles comparable;
    directions with relative singular value below :data:`UNOBSERVABLE_RCOND` get zero variance.
    """
    s = np.ones(len(F)) if scales is None else np.asarray(scales, dtype=float)
    Fs = F * s[:, None] * s[None, :]
    cov = np.linalg.pinv(Fs, rcond=UNOBSERVABLE_RCOND**2, hermitian=True)
    return s[:, None] * cov * s[None, :]


def whitening(sigma_t, sigma_r, covariance=None, n: int = 1) -> np.ndarray:
    """Whitening matrices L^{-1} (n, 6, 6) with L L^T the residual covariance over [t; r]."""
    if covariance is not None:
        return whitening_from_covariance(np.asarray(covariance, dtype=float).reshape(-1, 6, 6))
    st = np.broadcast_to(np.asarray(sigma_t, dtype=float), (n,))
    sr = np.broadcast_to(np.asarray(sigma_r, dtype=float), (n,))
    W = np.zeros((n, 6, 6))
    idx = np.arange(3)
    W[:, idx, idx] = 1.0 / st[:, None]
    W[:, idx + 3, idx + 3] = 1.0 / sr[:, None]
    return W


def _mechanism(mechanism: Mechanism | None, geometry: Geometry | None) -> Mechanism:
    if mechanism is not None:
        return mechanism
    return FiveBar(Geometry.nominal() if geometry is None else geometry)


def stacked_jacobian(
    q,
    T_cam_base,
    T_M_target,
    errors=None,
    geometry: Geometry | None = None,
    mechanism: Mechanism | None = None,
):
    """Un-whitened stacked Jacobian of the residuals w.r.t. the P + 12 unknowns.

    Args:
        q: Joint readings (N, J). T_cam_base, T_M_target: (4, 4).
        errors: Mechanism parameters (P,) at which to linearise (None: nominal, zero).
        geometry: Five-bar geometry (when ``mechanism`` is None). mechanism: the mechanism.

    Returns:
        Shape (N, 6, P + 12), pose columns [dt; dr] body frame.
    """
    mech = _mechanism(mechanism, geometry)
    params = np.zeros(mech.n_params) if errors is None else _as_vector(errors, mech)
    q = np.asarray(q, dtype=float).reshape(-1, len(mech.joint_names))
    T_base_M, J = mech.pose_and_jacobian(params, q)
    D_err, D_cb, D_mt = residual_jacobians(T_cam_base, T_base_M, T_M_target, J)
    return np.concatenate([D_err, D_cb, D_mt], axis=-1)


def _as_vector(errors, mech: Mechanism) -> np.ndarray:
    if hasattr(errors, "vector"):
        return np.asarray(errors.vector, dtype=float)
    if isinstance(errors, dict):
        return np.array([float(errors.get(n, 0.0)) for n in mech.parameter_names])
    return np.asarray(errors, dtype=float).reshape(mech.n_params)


@dataclass(frozen=True)
class Combination:
    """A weak direction of the unknowns: a right singular vector, named.

    Attributes:
        singular_value: Scaled singular value (1/s ~ its std in mm or mrad).
        terms: (name, coefficient) with |coefficient| >= 0.15, largest first.
    """

    singular_value: float
    terms: tuple[tuple[str, float], ...]

    def __str__(self) -> str:
        inner = " ".join(f"{c:+.2f}*{n}" for n, c in self.terms)
        return f"s={self.singular_value:.3g}: {inner}"


@dataclass(frozen=True)
class IdentifiabilityReport:
    """Identifiability of the unknowns from a set of poses.

    Attributes:
        names: Names of the unknowns (the 14 errors, then the pose tangents). Shape (P,).
        singular_values: Of the whitened, unit-scaled Jacobian, descending. Shape (P,).
        condition_number: max / min scaled singular value (inf where rank deficient).
        rank: Numerical rank (relative threshold :data:`UNOBSERVABLE_RCOND`).
        weakest: The weakest directions (unobservable first), named.
        crb_covariance: Cramér–Rao bound (pseudo-inverse of the Fisher information) in SI
            units over ``names``. Shape (P, P).
        crb_sigma: Its square-rooted diagonal (m or rad). Shape (P,).
        correlations: The strongest correlations (name_a, name_b, rho), |rho| descending.
        n_poses: Number of poses.
        is_length: True where an unknown is a length (m), else an angle (rad). Shape (P,).
    """

    names: tuple[str, ...]
    singular_values: np.ndarray
    condition_number: float
    rank: int
    weakest: tuple[Combination, ...]
    crb_covariance: np.ndarray
    crb_sigma: np.ndarray
    correlations: tuple[tuple[str, str, float], ...]
    n_poses: int
    is_length: np.ndarray | None = None

    @property
    def unobservable(self) -> tuple[Combination, ...]:
        """Directions the data cannot determine at all."""
        return self.weakest[: len(self.names) - self.rank]

    def unobservable_parameters(self) -> list[str]:
        """Names taking part in the unobservable directions (largest coefficients)."""
        out: list[str] = []
        for comb in self.unobservable:
            for name, _ in comb.terms:
                if name not in out:
                    out.append(name)
        return out

    def table(self) -> str:
        """A readable multi-line summary."""
        lines = [
            f"Identifiability over {self.n_poses} poses ({len(self.names)} unknowns; "
            f"lengths in mm, angles in mrad)",
            f"  rank {self.rank}/{len(self.names)}, condition number {self.condition_number:.3g}",
            "  singular values: " + " ".join(f"{s:.3g}" for s in self.singular_values),
            "  weakest combinations:",
        ]
        lines += [f"    {c}" for c in self.weakest]
        lines.append("  Cramér–Rao sigma of the parameters:")
        is_length = (
            self.is_length if self.is_length is not None else np.zeros(len(self.names), bool)
        )
        for name, s, is_len in zip(self.names, self.crb_sigma, is_length, strict=True):
            if name.startswith("T_"):  # a pose tangent, T_cam_base.tx ...
                continue
            val = f"{s * 1e6:10.2f} µm" if is_len else f"{np.degrees(s) * 1e3:10.3f} mdeg"
            lines.append(f"    {name:<8} {val}")
        lines.append("  strongest correlations:")
        lines += [f"    {a:<16} {b:<16} {r:+.3f}" for a, b, r in self.correlations]
        return "\n".join(lines)


def identifiability(
    q,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    errors=None,
    geometry: Geometry | None = None,
    sigma_t: float | np.ndarray = 20e-6,
    sigma_r: float | np.ndarray = 1e-4,
    covariance: np.ndarray | None = None,
    free: np.ndarray | None = None,
    prior_sigma: np.ndarray | None = None,
    n_weakest: int = 4,
    n_correlations: int = 8,
    mechanism: Mechanism | None = None,
) -> IdentifiabilityReport:
    """Identifiability analysis of the observation model at the given poses.

    Args:
        q: Joint readings (N, J) (the five-bar's actuated joints, rad).
        T_cam_base: T_C_0, (4, 4). T_M_target: T_M_T, (4, 4).
        errors: Parameters at which to linearise (None: nominal).
        geometry: Nominal five-bar geometry (when ``mechanism`` is None).
        sigma_t: Translation noise std, m (scalar or (N,)). sigma_r: rotation noise, rad.
        covariance: Optional per-pose 6x6 covariance over [t; r] (N, 6, 6), overrides sigmas.
        free: Optional boolean mask (P + 12,) of the unknowns that are estimated; the others
            are taken as known (e.g. parameters held fixed).
        prior_sigma: Optional Gaussian prior std per unknown (P + 12,), inf where none.
        n_weakest: How many weak directions to name. n_correlations: how many pairs.
        mechanism: The mechanism (default: the five-bar of ``geometry``).

    Returns:
        An :class:`IdentifiabilityReport`.
    """
    mech = _mechanism(mechanism, geometry)
    q = np.asarray(q, dtype=float).reshape(-1, len(mech.joint_names))
    n = q.shape[0]
    A = stacked_jacobian(q, T_cam_base, T_M_target, errors, mechanism=mech)
    A = whitening(sigma_t, sigma_r, covariance, n) @ A
    return identifiability_of_jacobian(A.reshape(-1, A.shape[-1]), mech, n, free, prior_sigma,
                                       n_weakest, n_correlations)  # fmt: skip


def identifiability_of_jacobian(
    A: np.ndarray,
    mechanism: Mechanism,
    n_poses: int,
    free: np.ndarray | None = None,
    prior_sigma: np.ndarray | None = None,
    n_weakest: int = 4,
    n_correlations: int = 8,
) -> IdentifiabilityReport:
    """:func:`identifiability` from any whitened Jacobian of the P + 12 unknowns (rows: any
    measurements, e.g. a picture's corners), shape (R, P + 12)."""
    mech = mechanism
    n = n_poses
    if prior_sigma is not None:
        ps = np.asarray(prior_sigma, dtype=float)
        rows = np.flatnonzero(np.isfinite(ps))
        P = np.zeros((rows.size, A.shape[-1]))
        P[np.arange(rows.size), rows] = 1.0 / ps[rows]
        A = np.concatenate([A, P], axis=0)
    names = np.array(unknown_names(mech))
    scales = unknown_scales(mech)
    is_length = np.concatenate([mech.parameter_is_length, POSE_IS_LENGTH])
    if free is not None:
        free = np.asarray(free, dtype=bool)
        A, names, scales, is_length = A[:, free], names[free], scales[free], is_length[free]
    rank, s, Vt = scaled_rank(A, scales)
    tol = UNOBSERVABLE_RCOND * s[0] if s.size else 0.0
    cond = float(s[0] / s[-1]) if s[-1] > tol else float("inf")
    weak = []
    for k in range(len(s) - 1, max(len(s) - 1 - max(n_weakest, len(s) - rank), -1), -1):
        v = Vt[k] / np.max(np.abs(Vt[k]))  # largest coefficient +-1
        order = np.argsort(-np.abs(v))
        terms = tuple((str(names[i]), float(v[i])) for i in order if abs(v[i]) >= 0.15)
        weak.append(Combination(float(s[k]), terms))
    # CRB in SI units: (A^T A)^+ = S (As^T As)^+ S with As = A S.
    inv_s = np.where(s > tol, 1.0 / np.where(s > tol, s, 1.0), 0.0)
    cov = (Vt.T * inv_s**2) @ Vt
    cov = scales[:, None] * cov * scales[None, :]
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = cov / np.outer(sig, sig)
    iu = np.triu_indices(len(names), 1)
    pairs = np.argsort(-np.abs(np.nan_to_num(rho[iu])))[:n_correlations]
    corr = tuple((str(names[iu[0][p]]), str(names[iu[1][p]]), float(rho[iu][p])) for p in pairs)
    return IdentifiabilityReport(
        names=tuple(str(x) for x in names),
        singular_values=s,
        condition_number=cond,
        rank=rank,
        weakest=tuple(weak),
        crb_covariance=cov,
        crb_sigma=sig,
        correlations=corr,
        n_poses=n,
        is_length=is_length,
    )
