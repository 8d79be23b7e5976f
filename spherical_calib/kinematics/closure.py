"""Loop closure and forward kinematics of the five-bar with errors (SPEC §1.1, §1.3).

Given the actuated joints (q1, q5) and the 14 errors, the six passive variables
(theta2, theta3, theta4, d2, d3, d4) solve ``H_1 H_2 H_3 H_4 H_5 = I``. We start from the
closed-form solution of the *spherical* part of the geometry (twists and angle offsets; all
axes through one point) on the assembly branch, then run Newton on the 6-D loop residual with
the analytic Jacobian from the joint twists. Everything is batched over poses.

Twists are written translation first, ``[v; w]`` (6,), in the base frame {0}: a left
perturbation ``exp([v; w]^) T``.

Internal layout (for speed; the public functions take and return the usual pose-major
``(..., 4, 4)`` / ``(..., 6)`` arrays): the solver works on a flat batch of N poses stored
*component-major*, a vector per pose as a (3, N) array and a stack of them as (k, 3, N), so that
every arithmetic operation runs over contiguous length-N rows. (numpy's stacked small matmuls
and broadcasts over a trailing axis of length 3 cost several times more per pose.) The 4x4
frames are assembled once, at the end, and only where they are asked for.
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


@dataclass(frozen=True)
class _FrameVectors:
    """Columns of the D-H frames 0..5 in {0}, component-major (see the module docstring).

    Attributes:
        x, y, z: Axes of frames 0..5 (unit vectors). Shape (6, 3, N).
        p: Origins of frames 0..5, m. Shape (6, 3, N).
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    p: np.ndarray

    @staticmethod
    def from_homogeneous(frames: np.ndarray) -> _FrameVectors:
        """From 4x4 frames (..., 6, 4, 4), the batch flattened (a copy)."""
        f = np.asarray(frames, dtype=float).reshape(-1, 6, 4, 4)
        return _FrameVectors(
            *(np.ascontiguousarray(f[:, :, :3, k].transpose(1, 2, 0)) for k in range(4))
        )

    def homogeneous(self, index=slice(None)) -> np.ndarray:
        """The frames ``index`` (an int or a slice of 0..5) as 4x4 poses, (N, 4, 4) or
        (N, k, 4, 4)."""
        cols = [np.moveaxis(v[index], -1, 0) for v in (self.x, self.y, self.z, self.p)]
        T = np.empty(cols[0].shape[:-1] + (4, 4))
        for k, col in enumerate(cols):
            T[..., :3, k] = col
        T[..., 3, :3] = 0.0
        T[..., 3, 3] = 1.0
        return T

    def rotation(self, i: int) -> np.ndarray:
        """Rotation of frame i in {0}, (N, 3, 3)."""
        return np.stack([self.x[i], self.y[i], self.z[i]], axis=-1).transpose(1, 0, 2)

    def take(self, index: np.ndarray) -> _FrameVectors:
        """The same frames at a subset of the poses (an index into N, or a slice)."""
        return _FrameVectors(*(v[..., index] for v in (self.x, self.y, self.z, self.p)))


def _frame_vectors(table: Geometry, cs1: tuple, cs5: tuple, passive: np.ndarray) -> _FrameVectors:
    """Prefix products A_0 = I, A_i = H_1 ... H_i (i = 1..5) as frame columns, component-major.

    Instead of 4x4 products, each step applies ``H = Rz(theta) Tz(d) Tx(a) Rx(alpha)`` to the
    columns of the parent frame (x, y, z, p):

        x' = c x + s y,   y_r = c y - s x             (Rz(theta); z unchanged)
        p' = p + d z + a x'                           (Tz(d) Tx(a), in the rotated frame)
        y' = ca y_r + sa z,   z' = ca z - sa y_r      (Rx(alpha))

    Args:
        table: The actual D-H table (nominal + errors).
        cs1, cs5: (cos, sin) of theta_1 and theta_5, each (N,) (fixed during Newton).
        passive: (theta2, theta3, theta4, d2, d3, d4), rad and m. Shape (6, N).
    """
    n = passive.shape[-1]
    x, y, z, p = (np.empty((6, 3, n)) for _ in range(4))
    x[0], y[0], z[0], p[0] = np.eye(3)[:, 0:1], np.eye(3)[:, 1:2], np.eye(3)[:, 2:3], 0.0
    cos_sin = [cs1, *((np.cos(t), np.sin(t)) for t in passive[0:3]), cs5]
    d = [table.d[0], passive[3], passive[4], passive[5], table.d[4]]
    for i in range(5):
        c, s = cos_sin[i]
        ca, sa = np.cos(table.alpha[i]), np.sin(table.alpha[i])
        x[i + 1] = c * x[i] + s * y[i]
        y_r = c * y[i] - s * x[i]
        y[i + 1] = ca * y_r + sa * z[i]
        z[i + 1] = ca * z[i] - sa * y_r
        p[i + 1] = p[i] + d[i] * z[i] + table.a[i] * x[i + 1]
    return _FrameVectors(x, y, z, p)


def _actuated_cos_sin(table: Geometry, q: np.ndarray):
    """(cos, sin) of theta_1 and theta_5 for q (N, 2): two tuples of (N,) arrays."""
    t1 = q[:, 0] + table.theta_offset[0]
    t5 = q[:, 1] + table.theta_offset[4]
    return (np.cos(t1), np.sin(t1)), (np.cos(t5), np.sin(t5))


def _frames(table: Geometry, q: np.ndarray, passive: np.ndarray) -> np.ndarray:
    """Prefix products A_0 = I, A_i = H_1 ... H_i for i = 1..5. Shape (..., 6, 4, 4)."""
    q = np.asarray(q, dtype=float)
    passive = np.asarray(passive, dtype=float)
    batch = np.broadcast_shapes(q.shape[:-1], passive.shape[:-1])
    qf = np.broadcast_to(q, batch + (2,)).reshape(-1, 2)
    pf = np.broadcast_to(passive, batch + (6,)).reshape(-1, 6)
    vectors = _frame_vectors(table, *_actuated_cos_sin(table, qf), np.ascontiguousarray(pf.T))
    return vectors.homogeneous().reshape(batch + (6, 4, 4))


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


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the leading component axis of (3, ...) arrays, broadcast -> (...)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the leading component axis of (3, ...) arrays, broadcast."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _passive_inverse(frames: _FrameVectors, rows) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the inverse of S_passive (see :func:`solve_passive_system`), component-major.

    With S_passive = [[A, Z], [Z, 0]] (rows [v; w], columns (theta2..4, d2..4)),

        S_passive^-1 = [[0, Z^-1], [Z^-1, -K]],   K = Z^-1 A Z^-1,

    so ``x_theta = Z^-1 r_w`` and ``x_d = Z^-1 r_v - K r_w``.

    Args:
        frames: The frames at the poses (N of them).
        rows: Which rows (0, 1, 2 for joints 2, 3, 4) of Z^-1 and K to return (a slice).

    Returns:
        (Zinv, K), each (3, r, N): ``Zinv[:, i, n]`` is row i of Z^-1 at pose n (component
        first, so that ``_dot(Zinv, b[:, None])`` is Z^-1 b for b (3, N)).
    """
    z, p = frames.z[1:4], frames.p[1:4]  # axes and origins of the passive joints 2, 3, 4
    # Z^-1 = adj(Z) / det(Z), Z = [z1 z2 z3]: its rows are z2 x z3, z3 x z1, z1 x z2 over det.
    adj = np.stack([_cross(z[1], z[2]), _cross(z[2], z[0]), _cross(z[0], z[1])], axis=1)
    Zinv = adj / _dot(z[0], adj[:, 0])
    moment = np.stack([_cross(p[j], z[j]) for j in range(3)], axis=1)  # A's columns p_j x z_j
    # (Z^-1 A)[i, j] = Zinv_i . (p_j x z_j), then K[i] = sum_j (Z^-1 A)[i, j] Zinv_j.
    ZA = _dot(Zinv[:, rows, None], moment[:, None, :])  # (r, 3, N)
    K = np.sum(ZA[None] * Zinv[:, None], axis=2)
    return Zinv[:, rows], K


def _loop_residual(frames: _FrameVectors) -> np.ndarray:
    """Loop residual [p; log R] of frame 5 (which should be frame 0), m and rad. Shape (6, N)."""
    return np.concatenate([frames.p[5], so3_log(frames.rotation(5)).T])


def _spherical_guess_cm(table: Geometry, cs1: tuple, cs5: tuple, branch: float | None):
    """:func:`_spherical_guess` for a flat batch, component-major: passive (6, N), ...

    The rotations of frames 1, 2, 3 and of frame 4's first column are written out by columns
    (see :func:`_frame_vectors`); the geometry is explained in :func:`_spherical_guess`.
    """
    al = table.alpha
    ca, sa = np.cos(al), np.sin(al)
    (c1, s1), (c5, s5) = cs1, cs5
    zero = np.zeros_like(c1)
    # Frame 1 in {0}: R01 = Rz(theta1) Rx(alpha1).
    x1 = np.array([c1, s1, zero])
    y1 = np.array([-s1 * ca[0], c1 * ca[0], np.full_like(c1, sa[0])])
    z1 = np.array([s1 * sa[0], -c1 * sa[0], np.full_like(c1, ca[0])])
    # z3 = R04 Rx(-alpha4) e_z with R04 = R5^T, R5 = Rz(theta5) Rx(alpha5): independent of theta4.
    z3 = np.array(
        [s5 * sa[3], c5 * ca[4] * sa[3] + sa[4] * ca[3], ca[4] * ca[3] - c5 * sa[4] * sa[3]]
    )
    g = _dot(z1, z3)
    n = _cross(z1, z3)
    nn = _dot(n, n)
    c2, c3 = ca[1], ca[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        cone1 = (c2 - g * c3) / nn
        cone3 = (c3 - g * c2) / nn
        rem = 1.0 - (cone1 * cone1 + cone3 * cone3 + 2 * cone1 * cone3 * g)
        cc = np.sqrt(np.maximum(rem, 0.0) / nn)
    if branch is None:
        # Branch of the home configuration, from the given home passive angles.
        home_passive = np.concatenate([table.home_passive, np.zeros(3)])[:, None]
        home = _frame_vectors(table, *_actuated_cos_sin(table, np.zeros((1, 2))), home_passive)
        n_home = _cross(home.z[1], home.z[3])
        branch = 1.0 if float(_dot(home.z[2], n_home)[0]) >= 0 else -1.0
    with np.errstate(invalid="ignore"):
        z2 = cone1 * z1 + cone3 * z3 + (branch * cc) * n
    bad_singular = nn < SINGULARITY_SINE**2
    bad_assembly = (rem < -1e-12) & ~bad_singular
    # theta2 from z2 in frame 1: R01^T z2 = Rz(theta2) (0, -sin a2, cos a2).
    s_2 = np.sign(sa[1]) or 1.0
    th2 = np.arctan2(s_2 * _dot(x1, z2), -s_2 * _dot(y1, z2))
    # Frame 2: R02 = R01 Rz(theta2) Rx(alpha2); then theta3 from z3 in frame 2, likewise.
    c, s = np.cos(th2), np.sin(th2)
    x2 = c * x1 + s * y1
    y_r = c * y1 - s * x1
    y2, z2 = ca[1] * y_r + sa[1] * z1, ca[1] * z1 - sa[1] * y_r
    s_3 = np.sign(sa[2]) or 1.0
    th3 = np.arctan2(s_3 * _dot(x2, z3), -s_3 * _dot(y2, z3))
    # Frame 3 (x, y only): R03 = R02 Rz(theta3) Rx(alpha3).
    c, s = np.cos(th3), np.sin(th3)
    x3 = c * x2 + s * y2
    y3 = ca[2] * (c * y2 - s * x2) + sa[2] * z2
    # Rz(theta4) Rx(alpha4) = R03^T R04; its first column is R03^T (R04 e_x), and
    # R04 e_x = R5^T e_x = the first row of R5.
    r = np.array([c5, -s5 * ca[4], s5 * sa[4]])
    th4 = np.arctan2(_dot(y3, r), _dot(x3, r))
    passive = np.zeros((6, c1.size))
    passive[0:3] = _wrap_near(np.array([th2, th3, th4]), table.home_passive[:, None])
    return passive, branch, bad_assembly, bad_singular


def _spherical_guess(table: Geometry, q: np.ndarray, branch: float | None):
    """Closed-form passive angles of the spherical part of the geometry (a = d = 0).

    The platform axis z2 lies on the cone of half-angle alpha2 about z1 and on the cone of
    half-angle alpha3 about z3; ``branch`` (+1/-1) picks one of the two intersections (None:
    use the branch of the home configuration). Returns (passive (..., 6), branch, mask of poses
    that cannot be assembled, mask of singular poses).
    """
    q = np.asarray(q, dtype=float)
    batch = q.shape[:-1]
    passive, branch, bad_assembly, bad_singular = _spherical_guess_cm(
        table, *_actuated_cos_sin(table, q.reshape(-1, 2)), branch
    )
    return (
        np.ascontiguousarray(passive.T).reshape(batch + (6,)),
        branch,
        bad_assembly.reshape(batch),
        bad_singular.reshape(batch),
    )


def _wrap_near(angles: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Angles shifted by multiples of 2 pi to lie within pi of the reference."""
    return reference + (angles - reference + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class _Solution:
    """What :func:`_solve` finds for a flat batch of N poses (component-major)."""

    batch: tuple
    frames: _FrameVectors
    passive: np.ndarray  # (6, N)
    residual: np.ndarray  # (6, N)
    iterations: int


def _solve(q, errors, geometry: Geometry | None) -> _Solution:
    """The loop solve behind :func:`solve_loop` (same arguments and errors raised)."""
    geometry = Geometry.nominal() if geometry is None else geometry
    table = geometry.with_errors(ErrorParameters.coerce(errors))
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (2,):
        raise ValueError(f"q must have shape (..., 2), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("q has non-finite entries")
    batch = q.shape[:-1]
    qf = q.reshape(-1, 2)
    cs1, cs5 = _actuated_cos_sin(table, qf)
    passive, _, bad_assembly, bad_singular = _spherical_guess_cm(table, cs1, cs5, None)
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
        frames = _frame_vectors(table, cs1, cs5, passive)
        r = _loop_residual(frames)
        err = np.max(np.abs(r), axis=0)
        active = err > LOOP_TOLERANCE
        if not np.any(active):
            break
        # Newton with the twist matrix S as Jacobian: it differs from d residual / d passive
        # by O(residual) terms (w x p, J_l^-1), so convergence stays quadratic.
        # x = S_passive^-1 r in closed form (see _passive_inverse); only unconverged poses move.
        idx = slice(None) if np.all(active) else np.flatnonzero(active)
        Zinv, K = _passive_inverse(frames.take(idx), slice(None))
        r_v, r_w = r[:3, None, idx], r[3:, None, idx]
        passive[:, idx] -= np.concatenate([_dot(Zinv, r_w), _dot(Zinv, r_v) - _dot(K, r_w)])
    else:
        frames = _frame_vectors(table, cs1, cs5, passive)
        r = _loop_residual(frames)
        idx = np.flatnonzero(np.max(np.abs(r), axis=0) > LOOP_TOLERANCE)
        if idx.size:
            raise KinematicsError(
                "no_convergence",
                f"loop closure did not converge to {LOOP_TOLERANCE:g} at {len(idx)} pose(s) "
                f"(worst residual {np.abs(r).max():.2e}), first q = "
                f"{np.degrees(qf[idx[0]]).round(4).tolist()} deg",
                idx,
            )
    # Continuity with the home branch: passive angles within pi of the home values.
    passive[0:3] = _wrap_near(passive[0:3], geometry.home_passive[:, None])
    return _Solution(batch, frames, passive, r, it)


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
    sol = _solve(q, errors, geometry)
    return Chain(
        q=np.asarray(q, dtype=float),
        passive=np.ascontiguousarray(sol.passive.T).reshape(sol.batch + (6,)),
        frames=sol.frames.homogeneous().reshape(sol.batch + (6, 4, 4)),
        residual=np.ascontiguousarray(sol.residual.T).reshape(sol.batch + (6,)),
        iterations=sol.iterations,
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
    sol = _solve(q, errors, geometry)
    return sol.frames.homogeneous(2).reshape(sol.batch + (4, 4))


def passive_joints(q, errors=None, geometry: Geometry | None = None) -> np.ndarray:
    """Passive joint values (theta2, theta3, theta4 [rad], d2, d3, d4 [m]). Shape (..., 6).

    The slides d2..d4 are zero on an ideal device; their size shows how far the real device is
    from spherical.
    """
    return solve_loop(q, errors, geometry).passive
