"""Loop closure and forward kinematics of the five-bar with errors (SPEC §1.1, §1.3).

Given the actuated joints (q1, q5) and the 14 errors, the six passive variables
(theta2, theta3, theta4, d2, d3, d4) solve ``H_1 H_2 H_3 H_4 H_5 = I``. We start from the
closed-form solution of the *spherical* part of the geometry (twists and angle offsets; all
axes through one point) on the assembly branch, then run Newton on the 6-D loop residual with
the analytic Jacobian from the joint twists. Everything is batched over poses.

Twists are written translation first, ``[v; w]`` (6,), in the base frame {0}: a left
perturbation ``exp([v; w]^) T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spherical_calib.exceptions import KinematicsError
from spherical_calib.kinematics.geometry import ErrorParameters, Geometry
from spherical_calib.kinematics.lie import cross, so3_log

#: Newton stops when the loop residual (m and rad) is below this.
LOOP_TOLERANCE = 1e-12
MAX_NEWTON_ITERATIONS = 30
#: Poses where the sine of the angle between joint axes 2 and 4 (z1, z3) is below this are
#: singular: the passive Jacobian's condition grows like its inverse.
SINGULARITY_SINE = 1e-6


def dh_matrices(theta, d, a, alpha) -> np.ndarray:
    """Standard D-H transforms ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``, broadcast -> (..., 4, 4)."""
    theta, d, a, alpha = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (theta, d, a, alpha))
    )
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    H = np.zeros(theta.shape + (4, 4))
    H[..., 0, 0], H[..., 0, 1], H[..., 0, 2], H[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    H[..., 1, 0], H[..., 1, 1], H[..., 1, 2], H[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    H[..., 2, 1], H[..., 2, 2], H[..., 2, 3] = sa, ca, d
    H[..., 3, 3] = 1.0
    return H


@dataclass(frozen=True)
class Chain:
    """The solved loop at a batch of poses.

    Attributes:
        q: Actuated joints (q1, q5), rad. Shape (..., 2).
        passive: (theta2, theta3, theta4, d2, d3, d4), rad and m. Shape (..., 6).
        frames: Poses of D-H frames 0..5 in the base frame {0} (frame 5 == frame 0 up to the
            loop residual). Shape (..., 6, 4, 4).
        residual: Final loop residual [p; log R] of H1..H5, m and rad. Shape (..., 6).
        iterations: Newton iterations used (max over the batch).
    """

    q: np.ndarray
    passive: np.ndarray
    frames: np.ndarray
    residual: np.ndarray
    iterations: int

    @property
    def T_base_M(self) -> np.ndarray:
        """Pose of the platform {M} = D-H frame 2 in {0}. Shape (..., 4, 4)."""
        return self.frames[..., 2, :, :]


def _joint_values(table: Geometry, q: np.ndarray, passive: np.ndarray):
    """theta, d (each (..., 5)) from the actuated and passive joint values."""
    theta = np.empty(q.shape[:-1] + (5,))
    d = np.empty_like(theta)
    theta[..., 0] = q[..., 0] + table.theta_offset[0]
    theta[..., 4] = q[..., 1] + table.theta_offset[4]
    theta[..., 1:4] = passive[..., 0:3]
    d[..., 0], d[..., 4] = table.d[0], table.d[4]
    d[..., 1:4] = passive[..., 3:6]
    return theta, d


def _frames(table: Geometry, q: np.ndarray, passive: np.ndarray) -> np.ndarray:
    """Prefix products A_0 = I, A_i = H_1 ... H_i for i = 1..5. Shape (..., 6, 4, 4)."""
    theta, d = _joint_values(table, q, passive)
    H = dh_matrices(theta, d, table.a, table.alpha)
    A = np.empty(q.shape[:-1] + (6, 4, 4))
    A[..., 0, :, :] = np.eye(4)
    for i in range(5):
        A[..., i + 1, :, :] = A[..., i, :, :] @ H[..., i, :, :]
    return A


def joint_twists(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Spatial unit twists [v; w] of every D-H quantity, from the frames (..., 6, 4, 4).

    Returns a dict ``{"theta": (..., 5, 6), "d": ..., "a": ..., "alpha": ...}``: the twist
    produced by a unit increase of that quantity of joint i (index 0..4), in {0}.
    """
    p = frames[..., :, :3, 3]
    z = frames[..., :, :3, 2]
    x = frames[..., :, :3, 0]
    zp, pp = z[..., 0:5, :], p[..., 0:5, :]  # parent frames i-1 of joints i = 1..5
    xj, pj = x[..., 1:6, :], p[..., 1:6, :]  # own frames i
    zeros = np.zeros_like(zp)
    return {
        "theta": np.concatenate([cross(pp, zp), zp], axis=-1),
        "d": np.concatenate([zp, zeros], axis=-1),
        "a": np.concatenate([xj, zeros], axis=-1),
        "alpha": np.concatenate([cross(pj, xj), xj], axis=-1),
    }


def passive_twists(twists: dict[str, np.ndarray]) -> np.ndarray:
    """Columns for (theta2, theta3, theta4, d2, d3, d4): shape (..., 6, 6)."""
    cols = np.concatenate([twists["theta"][..., 1:4, :], twists["d"][..., 1:4, :]], axis=-2)
    return np.swapaxes(cols, -1, -2)


def solve_passive_system(frames: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve S_passive x = rhs, with S_passive (..., 6, 6) of :func:`passive_twists`.

    S_passive = [[A, Z], [Z, 0]] in [v; w] rows and (theta2..4, d2..4) columns, where
    Z = [z1 z2 z3] holds the passive axes and A = [p_j x z_j]; so w-rows give
    ``x_theta = Z^-1 rhs_w`` and then ``x_d = Z^-1 (rhs_v - A x_theta)``. Z^-1 is the adjugate
    over the determinant, which vanishes exactly at the five-bar's singularities.

    Args:
        frames: Solved D-H frames (..., 6, 4, 4).
        rhs: Right-hand sides (..., 6, k).

    Returns:
        x (..., 6, k).
    """
    z = frames[..., 1:4, :3, 2]  # z1, z2, z3 (rows)
    p = frames[..., 1:4, :3, 3]
    adj = cross(z[..., [1, 2, 0], :], z[..., [2, 0, 1], :])  # rows z2xz3, z3xz1, z1xz2
    det = np.sum(z[..., 0, :] * adj[..., 0, :], axis=-1)[..., None, None]
    Zinv = adj / det  # Z^-1 with Z = z^T (columns z_j): (Z^-1)_ij = adj_i . e_j
    A = np.swapaxes(cross(p, z), -1, -2)
    x_theta = Zinv @ rhs[..., 3:, :]
    x_d = Zinv @ (rhs[..., :3, :] - A @ x_theta)
    return np.concatenate([x_theta, x_d], axis=-2)


def _loop_residual(frames: np.ndarray) -> np.ndarray:
    P = frames[..., 5, :, :]
    return np.concatenate([P[..., :3, 3], so3_log(P[..., :3, :3])], axis=-1)


def _spherical_guess(table: Geometry, q: np.ndarray, branch: float | None):
    """Closed-form passive angles of the spherical part of the geometry (a = d = 0).

    The platform axis z2 lies on the cone of half-angle alpha2 about z1 and on the cone of
    half-angle alpha3 about z3; ``branch`` (+1/-1) picks one of the two intersections (None:
    use the branch of the home configuration). Returns (passive (..., 6), branch, mask of poses
    that cannot be assembled, mask of singular poses).
    """
    al = table.alpha
    t1 = q[..., 0] + table.theta_offset[0]
    t5 = q[..., 1] + table.theta_offset[4]
    R01 = dh_matrices(t1, 0.0, 0.0, al[0])[..., :3, :3]
    R5 = dh_matrices(t5, 0.0, 0.0, al[4])[..., :3, :3]  # frame 5 (= 0) in frame 4
    R04 = np.swapaxes(R5, -1, -2)
    z1 = R01[..., :, 2]
    # z3 = R04 Rx(-alpha4) e_z, independent of theta4.
    z3 = np.einsum("...ij,j->...i", R04, np.array([0.0, np.sin(al[3]), np.cos(al[3])]))
    g = np.sum(z1 * z3, axis=-1)
    n = cross(z1, z3)
    nn = np.sum(n * n, axis=-1)
    c2, c3 = np.cos(al[1]), np.cos(al[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        ca = (c2 - g * c3) / nn
        cb = (c3 - g * c2) / nn
        rem = 1.0 - (ca * ca + cb * cb + 2 * ca * cb * g)
        cc = np.sqrt(np.maximum(rem, 0.0) / nn)
    if branch is None:
        # Branch of the home configuration, from the given home passive angles.
        home = _frames(table, np.zeros(2), np.concatenate([table.home_passive, np.zeros(3)]))
        n_home = cross(home[1, :3, 2], home[3, :3, 2])
        branch = 1.0 if float(np.dot(home[2, :3, 2], n_home)) >= 0 else -1.0
    with np.errstate(invalid="ignore"):
        z2 = ca[..., None] * z1 + cb[..., None] * z3 + (branch * cc)[..., None] * n
    bad_singular = nn < SINGULARITY_SINE**2
    bad_assembly = (rem < -1e-12) & ~bad_singular
    # theta2 from z2 in frame 1: R01^T z2 = Rz(theta2) (0, -sin a2, cos a2).
    w = np.einsum("...ji,...j->...i", R01, z2)
    s2 = np.sign(np.sin(al[1])) or 1.0
    th2 = np.arctan2(s2 * w[..., 0], -s2 * w[..., 1])
    R02 = R01 @ dh_matrices(th2, 0.0, 0.0, al[1])[..., :3, :3]
    w = np.einsum("...ji,...j->...i", R02, z3)
    s3 = np.sign(np.sin(al[2])) or 1.0
    th3 = np.arctan2(s3 * w[..., 0], -s3 * w[..., 1])
    R03 = R02 @ dh_matrices(th3, 0.0, 0.0, al[2])[..., :3, :3]
    # Rz(theta4) Rx(alpha4) = R03^T R04.
    M = np.swapaxes(R03, -1, -2) @ R04 @ dh_matrices(0.0, 0.0, 0.0, -al[3])[:3, :3]
    th4 = np.arctan2(M[..., 1, 0], M[..., 0, 0])
    passive = np.stack([th2, th3, th4] + [np.zeros_like(th2)] * 3, axis=-1)
    passive[..., 0:3] = _wrap_near(passive[..., 0:3], table.home_passive)
    return passive, branch, bad_assembly, bad_singular


def _wrap_near(angles: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Angles shifted by multiples of 2 pi to lie within pi of the reference."""
    return reference + (angles - reference + np.pi) % (2 * np.pi) - np.pi


def solve_loop(q, errors=None, geometry: Geometry | None = None) -> Chain:
    """Solve the loop closure for a batch of actuated joint values.

    Args:
        q: Actuated joints (q1, q5), rad. Shape (..., 2).
        errors: The 14 errors (vector in SPEC order, mapping, ErrorParameters or None).
        geometry: Nominal geometry (default: the SPEC's built-in device).

    Returns:
        The solved :class:`Chain`.

    Raises:
        KinematicsError: ``unreachable`` where the loop cannot be assembled, ``singular`` at or
            near a singular configuration, ``no_convergence`` if Newton fails to reach
            :data:`LOOP_TOLERANCE`; ``indices`` names the poses (flat batch indices).
    """
    geometry = Geometry.nominal() if geometry is None else geometry
    table = geometry.with_errors(ErrorParameters.coerce(errors))
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (2,):
        raise ValueError(f"q must have shape (..., 2), got {q.shape}")
    batch = q.shape[:-1]
    qf = q.reshape(-1, 2)
    passive, _, bad_assembly, bad_singular = _spherical_guess(table, qf, None)
    if np.any(bad_singular):
        idx = np.flatnonzero(bad_singular)
        raise KinematicsError(
            "singular",
            f"{len(idx)} pose(s) at or near a singularity (joint axes 2 and 4 within "
            f"{SINGULARITY_SINE:g} rad of parallel), first q = "
            f"{np.degrees(qf[idx[0]]).round(4).tolist()} deg",
            idx,
        )
    if np.any(bad_assembly):
        idx = np.flatnonzero(bad_assembly)
        raise KinematicsError(
            "unreachable",
            f"the loop cannot be assembled at {len(idx)} pose(s), first q = "
            f"{np.degrees(qf[idx[0]]).round(4).tolist()} deg",
            idx,
        )
    it = 0
    for it in range(1, MAX_NEWTON_ITERATIONS + 1):  # noqa: B007 (it is reported)
        frames = _frames(table, qf, passive)
        r = _loop_residual(frames)
        err = np.max(np.abs(r), axis=-1)
        active = err > LOOP_TOLERANCE
        if not np.any(active):
            break
        # Newton with the twist matrix S as Jacobian: it differs from d residual / d passive
        # by O(residual) terms (w x p, J_l^-1), so convergence stays quadratic.
        passive[active] -= solve_passive_system(frames[active], r[active][..., None])[..., 0]
    else:
        frames = _frames(table, qf, passive)
        r = _loop_residual(frames)
        idx = np.flatnonzero(np.max(np.abs(r), axis=-1) > LOOP_TOLERANCE)
        if idx.size:
            raise KinematicsError(
                "no_convergence",
                f"loop closure did not converge to {LOOP_TOLERANCE:g} at {len(idx)} pose(s) "
                f"(worst residual {np.abs(r).max():.2e}), first q = "
                f"{np.degrees(qf[idx[0]]).round(4).tolist()} deg",
                idx,
            )
    # Continuity with the home branch: passive angles within pi of the home values.
    passive[:, 0:3] = _wrap_near(passive[:, 0:3], geometry.home_passive)
    return Chain(
        q=q,
        passive=passive.reshape(batch + (6,)),
        frames=frames.reshape(batch + (6, 4, 4)),
        residual=r.reshape(batch + (6,)),
        iterations=it,
    )


def platform_pose(q, errors=None, geometry: Geometry | None = None) -> np.ndarray:
    """T_0_M: pose of the platform {M} (D-H frame 2) in the base {0}, SPEC §4.

    Args:
        q: Actuated joints (q1, q5), rad. Shape (..., 2).
        errors: 14-vector in SPEC order, or a mapping from the names, or None (nominal).
        geometry: Nominal geometry (default: the built-in device).

    Returns:
        Homogeneous transforms, metres. Shape (..., 4, 4).
    """
    return solve_loop(q, errors, geometry).T_base_M


def passive_joints(q, errors=None, geometry: Geometry | None = None) -> np.ndarray:
    """Passive joint values (theta2, theta3, theta4 [rad], d2, d3, d4 [m]). Shape (..., 6).

    The slides d2..d4 are zero on an ideal device; their size shows how far the real device is
    from spherical.
    """
    return solve_loop(q, errors, geometry).passive
