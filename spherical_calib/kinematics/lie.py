"""Batched SO(3) / SE(3) helpers in numpy (rotation matrices, rotation vectors, quaternions).

Conventions: poses are homogeneous (..., 4, 4) matrices; a rotation vector ``phi`` (..., 3) maps
to ``Exp(phi)``; quaternions are Hamilton, scalar first, (w, x, y, z). Everything is batched
over leading axes.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9

#: Angle (rad) beyond which :func:`so3_log` takes the axis from the symmetric part of R.
NEAR_PI_LOG = 0.75 * np.pi


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis, broadcast (a lean np.cross for small vectors)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices [v]x, (..., 3) -> (..., 3, 3), so that skew(a) @ b = a x b."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices Exp(phi), (..., 3) -> (..., 3, 3) (Rodrigues)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors Log(R), (..., 3, 3) -> (..., 3), angle in [0, pi].

    The angle is ``atan2(|w| / 2, (tr R - 1) / 2)`` with ``w`` the axial vector of R - R^T
    (= 2 sin(theta) axis): unlike ``arccos`` of the trace it keeps full precision near 0 and
    near pi. Up to ``NEAR_PI_LOG`` the vector is ``theta / (2 sin theta) w``; beyond it, where
    ``w`` shrinks like ``pi - theta`` and its rounding would tilt the axis, the axis comes from
    the symmetric part (R + R^T) / 2 - cos(theta) I = (1 - cos theta) axis axis^T (its largest
    column, normalised) with the sign of ``w``. At exactly pi both signs are the same rotation.
    """
    R = np.asarray(R, dtype=float)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * np.linalg.norm(w, axis=-1)
    theta = np.arctan2(sin, cos)
    small = theta < 1e-6
    scale = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    out = scale[..., None] * w
    near_pi = theta > NEAR_PI_LOG
    if np.any(near_pi):
        Rn = R[near_pi]
        B = (Rn + np.swapaxes(Rn, -1, -2)) / 2.0 - cos[near_pi][:, None, None] * np.eye(3)
        idx = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        column = B[np.arange(len(idx)), :, idx]
        axis = column / np.linalg.norm(column, axis=-1, keepdims=True)
        sign = np.where(np.sum(axis * w[near_pi], axis=-1) < 0, -1.0, 1.0)
        out[near_pi] = axis * (theta[near_pi] * sign)[:, None]
    return out


def so3_left_jacobian_inverse(phi: np.ndarray) -> np.ndarray:
    """J_l^{-1}(phi), (..., 3) -> (..., 3, 3): d Log(Exp(d) Exp(phi)) / d d at d = 0."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    small = theta < 1e-5
    th = np.where(small, 1.0, theta)
    c = np.where(small, 1.0 / 12.0, (1.0 / th**2) - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th)))
    return np.eye(3) - 0.5 * K + c * (K @ K)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), (..., 4) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (w, x, y, z) with w >= 0, (..., 4)."""
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=-2, axis2=-1)
    # Candidates 4*q_i^2 from the diagonal; take the largest for numerical stability.
    cand = np.stack(
        [1 + tr, 1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], -1
    )
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(cand[np.arange(len(k)), k], _EPS)) * 2.0  # 4 * |q_k|
    q = np.empty((len(k), 4))
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    rows = {
        0: (s / 4, d21 / s, d02 / s, d10 / s),
        1: (d21 / s, s / 4, s01 / s, s02 / s),
        2: (d02 / s, s01 / s, s / 4, s12 / s),
        3: (d10 / s, s02 / s, s12 / s, s / 4),
    }
    for j, comps in rows.items():
        sel = k == j
        q[sel] = np.stack([c[sel] for c in comps], -1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(R.shape[:-2] + (4,))


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous poses from rotations (..., 3, 3) and translations (..., 3) -> (..., 4, 4)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms, (..., 4, 4) -> (..., 4, 4)."""
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def pose_exp(xi: np.ndarray) -> np.ndarray:
    """Small-motion helper: pose (Exp(r), t) from a [t (3), r (3)] vector (SPEC order), (..., 6).

    This is the *decoupled* chart (rotation and translation separately), the one the package
    uses for all pose perturbations: T = (Exp(r) R, t + dt) for the left/spatial form.
    """
    xi = np.asarray(xi, dtype=float)
    return make_pose(so3_exp(xi[..., 3:]), xi[..., :3])
