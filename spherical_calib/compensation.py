"""Pointing compensation: joint commands that point the real, calibrated platform axis.

The pointed axis is a direction fixed in {M} (D-H frame 2), ``axis_M``: the platform axis
z_M by default, or, with the camera on the platform (SPEC §9.1), the camera's optical axis
z_C = R_M_C e_z of the calibrated T_M_cam. In the base frame {0} it is
``u(q) = R_0_M(q) axis_M``. Given wanted directions in {0}, :func:`compensate` finds (q1, q5)
with ``u(q) = wanted`` on the *calibrated* forward model (the actual D-H table, nominal +
estimated errors, loop closure included):

1. start from the nominal closed-form inverse
   (:func:`~spherical_calib.kinematics.ik.inverse_kinematics`);
2. Gauss–Newton on the two joints with the 3-D residual ``r = u(q) - wanted`` (a zero-residual
   problem, so convergence is quadratic), until the angle between u(q) and the wanted direction
   is below ``tolerance`` (1e-10 rad by default).

The Jacobian is analytic: theta_1 = q1 + theta_1^0 + dtheta1 and theta_5 = q5 + theta_5^0 +
dtheta5, so the dtheta1 and dtheta5 columns of the sensitivity J (SPEC §1.4) are exactly the
platform's small rotations per unit q1 and q5, dphi_j (in {0}); a rotation dphi turns any axis
fixed in {M} by ``du = dphi x u``. Everything is batched; only the unconverged directions iterate.

:func:`pointing_study` measures what compensation buys on a simulated device whose true
geometry is known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from spherical_calib.exceptions import KinematicsError
from spherical_calib.kinematics.closure import platform_pose
from spherical_calib.kinematics.geometry import PARAMETER_NAMES, Geometry
from spherical_calib.kinematics.ik import check_joint_limits, inverse_kinematics, pointing_direction
from spherical_calib.kinematics.lie import cross
from spherical_calib.kinematics.observation import angle_between, axis_sigma
from spherical_calib.kinematics.sensitivity import pose_and_sensitivity

#: Columns of the sensitivity J that are the derivatives with respect to q1 and q5.
Q_COLUMNS = (PARAMETER_NAMES.index("dtheta1"), PARAMETER_NAMES.index("dtheta5"))
#: Default convergence threshold on the pointing angle, rad.
TOLERANCE_RAD = 1e-10
MAX_ITERATIONS = 20
#: Largest Gauss–Newton step per joint, rad (keeps a poor start from leaving the workspace).
MAX_STEP_RAD = 0.1
#: Smallest singular value of d(direction)/dq (rad of axis per rad of joint) accepted.
SINGULAR_VALUE_MIN = 1e-6
RAD_TO_ARCMIN = 180.0 / math.pi * 60.0


#: The platform axis z_M, the pointed axis without a camera on the platform.
Z_AXIS = np.array([0.0, 0.0, 1.0])


def pointing_direction_and_jacobian(
    q, geometry: Geometry, axis_M: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The pointed axis u(q) and its analytic derivative with respect to (q1, q5).

    Args:
        q: Actuated joints (q1, q5), rad. Shape (..., 2).
        geometry: The actual D-H table to evaluate (e.g. a calibrated geometry; no further
            errors are added).
        axis_M: The pointed axis in {M} (default z_M; the camera's optical axis R_M_C e_z
            with the camera on the platform). Shape (3,).

    Returns:
        (u (..., 3), u_D_q (..., 3, 2)): the unit axis z of {M} in {0} and, column j, the
        change of u per rad of q_j, ``dphi_j x u`` with dphi_j the rotation rows of J's
        dtheta1 / dtheta5 column.

    Raises:
        KinematicsError: where the loop cannot be closed (see
            :func:`~spherical_calib.kinematics.closure.solve_loop`).
    """
    T_base_M, J = pose_and_sensitivity(q, None, geometry)
    u = axis_direction(T_base_M, axis_M)
    dphi = np.swapaxes(J[..., 3:, Q_COLUMNS], -1, -2)  # (..., 2, 3): rows dphi_1, dphi_5
    u_D_q = np.swapaxes(cross(dphi, u[..., None, :]), -1, -2)
    return u, u_D_q


def axis_direction(T_base_M: np.ndarray, axis_M: np.ndarray | None = None) -> np.ndarray:
    """The unit axis ``axis_M`` of {M} (default z_M) in {0}: R_0_M axis_M. Shape (..., 3)."""
    if axis_M is None:
        return pointing_direction(T_base_M)
    a = np.asarray(axis_M, float)
    return T_base_M[..., :3, :3] @ (a / np.linalg.norm(a))


@dataclass(frozen=True)
class CompensationResult:
    """Joint commands for wanted pointing directions, and how well the model says they do.

    Attributes:
        directions: The wanted directions, normalised, base frame {0}. Shape (..., 3).
        q: Compensated joint commands (q1, q5), rad. Shape (..., 2).
        q_nominal: The nominal closed-form commands (the Newton start), rad. Shape (..., 2).
        achieved: The calibrated model's platform axis at ``q``, {0}. Shape (..., 3).
        residual_rad: Angle between ``achieved`` and ``directions``, rad. Shape (...,).
        nominal_error_rad: Angle the calibrated model predicts for the nominal command
            ``q_nominal`` (the error compensation removes), rad. Shape (...,).
        iterations: Gauss–Newton iterations per direction. Shape (...,), int.
    """

    directions: np.ndarray
    q: np.ndarray
    q_nominal: np.ndarray
    achieved: np.ndarray
    residual_rad: np.ndarray
    nominal_error_rad: np.ndarray
    iterations: np.ndarray

    @property
    def max_iterations(self) -> int:
        """Most iterations any direction needed."""
        return int(np.max(self.iterations, initial=0))


def _raise_mapped(exc: KinematicsError, active: np.ndarray, what: str):
    """Re-raise a kinematics error of a subset with indices into the full (flat) batch."""
    idx = active[list(exc.indices)] if exc.indices else active
    raise KinematicsError(exc.kind, f"{what}: {exc}", idx) from None


def compensate(
    directions,
    model_geometry: Geometry,
    nominal_geometry: Geometry | None = None,
    *,
    tolerance: float = TOLERANCE_RAD,
    max_iterations: int = MAX_ITERATIONS,
    check_limits: bool = True,
    axis_M: np.ndarray | None = None,
) -> CompensationResult:
    """Joint commands (q1, q5) that point the calibrated axis along ``directions``.

    Args:
        directions: Wanted directions of the pointed axis in the base frame {0}; normalised
            here. Shape (..., 3).
        model_geometry: The calibrated geometry: the actual D-H table, nominal + estimated
            errors (``CalibratedModel.calibrated_geometry``).
        nominal_geometry: The nominal geometry for the closed-form start (default: the built-in
            device).
        tolerance: Convergence threshold on the pointing angle, rad.
        max_iterations: Gauss–Newton iteration cap.
        check_limits: Raise ``out_of_limits`` for commands outside ``model_geometry``'s limits.
        axis_M: The pointed axis in {M} (default z_M; the calibrated camera axis
            R_M_C e_z with the camera on the platform). The closed-form start points z_M
            along the direction, close enough for an axis a few degrees off it.

    Returns:
        A :class:`CompensationResult`.

    Raises:
        ValueError: a direction that is zero or not finite.
        KinematicsError: ``unreachable`` (no assembly of the home branch points there),
            ``singular`` (at or near a singularity of the device or of the pointing map),
            ``out_of_limits``, or ``no_convergence``; ``indices`` names the directions (flat).
    """
    nominal_geometry = Geometry.nominal() if nominal_geometry is None else nominal_geometry
    d = np.asarray(directions, dtype=float)
    if d.shape[-1:] != (3,):
        raise ValueError(f"directions must have shape (..., 3), got {d.shape}")
    batch = d.shape[:-1]
    d = d.reshape(-1, 3)
    norm = np.linalg.norm(d, axis=-1)
    if not np.all(np.isfinite(norm)) or np.any(norm < 1e-12):
        raise ValueError("directions must be finite and non-zero")
    d = d / norm[:, None]
    n = len(d)

    q_nominal = inverse_kinematics(d, nominal_geometry, check_limits=False)
    q = q_nominal.copy()
    u = np.empty_like(d)
    iterations = np.zeros(n, dtype=int)
    nominal_error = np.empty(n)
    active = np.arange(n)
    for it in range(max_iterations + 1):
        try:
            u_a, A = pointing_direction_and_jacobian(q[active], model_geometry, axis_M)
        except KinematicsError as exc:
            _raise_mapped(exc, active, f"compensation, iteration {it}")
        u[active] = u_a
        angle = angle_between(u_a, d[active])
        if it == 0:
            nominal_error[:] = angle
        done = angle < tolerance
        active, u_a, A = active[~done], u_a[~done], A[~done]
        if not active.size or it == max_iterations:
            break
        # Gauss–Newton on r = u - d: (A^T A) dq = -A^T r, 2x2 per direction, closed form.
        r = u_a - d[active]
        AtA = np.swapaxes(A, -1, -2) @ A
        Atr = np.einsum("nji,nj->ni", A, r)
        det = AtA[:, 0, 0] * AtA[:, 1, 1] - AtA[:, 0, 1] ** 2
        tr = AtA[:, 0, 0] + AtA[:, 1, 1]
        lam_min = 0.5 * (tr - np.sqrt(np.maximum(tr * tr - 4.0 * det, 0.0)))
        singular = lam_min < SINGULAR_VALUE_MIN**2
        if np.any(singular):
            raise KinematicsError(
                "singular",
                f"{np.count_nonzero(singular)} direction(s) where the pointing map is singular "
                f"(axis rate below {SINGULAR_VALUE_MIN:g} rad/rad), first "
                f"{d[active[singular][0]].round(6).tolist()}",
                active[singular],
            )
        step = np.linalg.solve(AtA, -Atr[..., None])[..., 0]
        q[active] += np.clip(step, -MAX_STEP_RAD, MAX_STEP_RAD)
        iterations[active] += 1
    if active.size:
        worst = float(np.max(angle_between(u[active], d[active])))
        raise KinematicsError(
            "no_convergence",
            f"compensation did not reach {tolerance:g} rad in {max_iterations} iterations at "
            f"{active.size} direction(s) (worst {worst:.2e} rad), first "
            f"{d[active[0]].round(6).tolist()}",
            active,
        )
    if check_limits:
        check_joint_limits(q, model_geometry)
    return CompensationResult(
        directions=d.reshape(batch + (3,)),
        q=q.reshape(batch + (2,)),
        q_nominal=q_nominal.reshape(batch + (2,)),
        achieved=u.reshape(batch + (3,)),
        residual_rad=angle_between(u, d).reshape(batch),
        nominal_error_rad=nominal_error.reshape(batch),
        iterations=iterations.reshape(batch),
    )


def pointing_sigma(
    q, model_geometry: Geometry, covariance: np.ndarray, T_cam_M: np.ndarray | None = None
) -> np.ndarray:
    """RMS pointing uncertainty of the calibrated axis at joints q, from the errors' covariance.

    With de = J dlambda the platform turns by dphi = J_rot dlambda (SPEC §1.4) and the axis by
    ``dphi x u``; only dphi's part across u moves it. So the axis error covariance is
    ``P J_rot C J_rot^T P`` with ``P = I - u u^T``, and the RMS angle is the square root of its
    trace (the expected squared angle, first order).

    Args:
        q: Joint commands, rad. Shape (..., 2).
        model_geometry: The calibrated geometry (J is evaluated there).
        covariance: Covariance of the 14 errors (rad, m), or the 26x26 joint one (its leading
            14x14 block is used). Shape (14, 14) or (26, 26).
        T_cam_M: With the camera on the platform, the chain's X = T_C_M: the pointed axis is
            the camera's and its mount's uncertainty counts (``covariance`` then 26x26).

    Returns:
        RMS pointing error, rad. Shape (...,).
    """
    T_base_M, J = pose_and_sensitivity(q, None, model_geometry)
    return axis_sigma(T_base_M, J, covariance, T_cam_M)


def workspace_directions(
    rng: np.random.Generator,
    n: int,
    half_range_deg: float = 40.0,
    geometry: Geometry | None = None,
) -> np.ndarray:
    """Random wanted directions inside the workspace: the nominal axis at uniform random joints.

    Args:
        rng: Random generator.
        n: Number of directions.
        half_range_deg: Joints drawn uniformly in +-half_range_deg.
        geometry: Nominal geometry (default: the built-in device).

    Returns:
        Unit directions in {0}. Shape (n, 3).
    """
    q = rng.uniform(-1.0, 1.0, (n, 2)) * math.radians(half_range_deg)
    return pointing_direction(platform_pose(q, None, geometry))


@dataclass(frozen=True)
class PointingStudy:
    """The pointing error of a device whose true geometry is known, before and after.

    "before": the nominal closed-form command; "after": :func:`compensate` with a calibrated
    model. Both are measured on the *true* geometry: the angle between the true platform axis
    at the command and the wanted direction.

    Attributes:
        directions: Wanted directions, {0}. Shape (N, 3).
        before_rad: True pointing error of the nominal commands, rad. Shape (N,).
        after_rad: True pointing error of the compensated commands, rad. Shape (N,).
        model_residual_rad: What the calibrated model predicts for the compensated commands
            (the solver's residual), rad. Shape (N,).
        iterations: Gauss–Newton iterations per direction. Shape (N,).
        q: The compensated commands, rad. Shape (N, 2).
    """

    directions: np.ndarray
    before_rad: np.ndarray
    after_rad: np.ndarray
    model_residual_rad: np.ndarray
    iterations: np.ndarray
    q: np.ndarray | None = None

    @staticmethod
    def _stats(x: np.ndarray) -> dict[str, float]:
        a = x * RAD_TO_ARCMIN
        return {
            "rms": float(np.sqrt(np.mean(a**2))),
            "max": float(np.max(a)),
            "median": float(np.median(a)),
        }

    def summary(self) -> dict:
        """{"n", "before_arcmin": {"rms", "max", "median"}, "after_arcmin": {...}, "ratio_rms"}."""
        b, a = self._stats(self.before_rad), self._stats(self.after_rad)
        return {
            "n": len(self.directions),
            "before_arcmin": b,
            "after_arcmin": a,
            "ratio_rms": b["rms"] / a["rms"] if a["rms"] > 0 else math.inf,
        }

    def table(self) -> str:
        """A readable table of the figures, arcmin."""
        s = self.summary()
        lines = [
            f"pointing error on {s['n']} held-out directions (arcmin)",
            f"{'':<24}{'RMS':>10}{'median':>10}{'max':>10}",
        ]
        for title, key in (
            ("before (nominal IK)", "before_arcmin"),
            ("after (compensated)", "after_arcmin"),
        ):
            v = s[key]
            lines.append(f"{title:<24}{v['rms']:10.4f}{v['median']:10.4f}{v['max']:10.4f}")
        lines.append(f"{'RMS ratio before/after':<24}{s['ratio_rms']:10.1f}")
        return "\n".join(lines)


def pointing_study(
    directions,
    model_geometry: Geometry,
    true_geometry: Geometry,
    nominal_geometry: Geometry | None = None,
    *,
    model_axis_M: np.ndarray | None = None,
    true_axis_M: np.ndarray | None = None,
) -> PointingStudy:
    """True pointing errors before (nominal IK) and after compensation with a calibrated model.

    Args:
        directions: Wanted directions in {0}. Shape (N, 3).
        model_geometry: The calibrated geometry used to compensate.
        true_geometry: The device's true actual D-H table (nominal + true errors), which the
            errors are measured on.
        nominal_geometry: Nominal geometry (default: the built-in device).
        model_axis_M, true_axis_M: The pointed axis in {M} as calibrated and as it truly is
            (default z_M for both; with the camera on the platform, the calibrated and the
            true camera axis: "before" then assumes the nominal mount, z_C = z_M).

    Returns:
        A :class:`PointingStudy`.
    """
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    comp = compensate(d, model_geometry, nominal_geometry, axis_M=model_axis_M)
    u_before = axis_direction(platform_pose(comp.q_nominal, None, true_geometry), true_axis_M)
    u_after = axis_direction(platform_pose(comp.q, None, true_geometry), true_axis_M)
    return PointingStudy(
        directions=d,
        before_rad=angle_between(u_before, d),
        after_rad=angle_between(u_after, d),
        model_residual_rad=comp.residual_rad,
        iterations=comp.iterations,
        q=comp.q,
    )
