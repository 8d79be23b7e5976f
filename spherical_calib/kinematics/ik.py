"""Nominal inverse kinematics: pointing direction -> actuated joints, in closed form.

The pointing direction u is the platform's z axis (z of {M} = D-H frame 2, joint 3's axis) in
the base frame. On the spherical part of the geometry (twists and angle offsets), joint 2's
axis z1 lies on the cone of half-angle alpha1 about z0 and on the cone of half-angle alpha2
about u; joint 4's axis z3 on the cone of alpha4 about z4 (fixed in the base) and the cone of
alpha3 about u. Each pair of cones meets in two lines; the assembly branch of the home
configuration picks one. q1 and q5 then follow from z1 and z3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spherical_calib.exceptions import KinematicsError
from spherical_calib.kinematics.closure import _frames, _spherical_guess, dh_matrices
from spherical_calib.kinematics.geometry import Geometry

#: A direction within this angle (rad) of a cone axis where the IK degenerates is singular.
SINGULAR_ANGLE = 1e-6


@dataclass(frozen=True)
class _Branches:
    s1: float
    s3: float


def _cone_intersection(axis: np.ndarray, u: np.ndarray, ca: float, cb: float, sign):
    """Unit vectors z with z.axis = ca and z.u = cb: z = a axis + b u + c (axis x u).

    Returns (z (..., 3), remainder (...,) [< 0: the cones do not meet], |axis x u|^2).
    """
    g = np.sum(axis * u, axis=-1)
    n = np.cross(axis, u)
    nn = np.sum(n * n, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (ca - g * cb) / nn
        b = (cb - g * ca) / nn
        rem = 1.0 - (a * a + b * b + 2 * a * b * g)
        c = np.sqrt(np.maximum(rem, 0.0) / nn)
    z = a[..., None] * axis + b[..., None] * u + (sign * c)[..., None] * n
    return z, rem, nn


def check_joint_limits(q: np.ndarray, geometry: Geometry) -> None:
    """Raise ``out_of_limits`` for the directions whose joints q (N, 2) leave the limits."""
    out = ~geometry.within_limits(q)
    if np.any(out):
        idx = np.flatnonzero(out)
        raise KinematicsError(
            "out_of_limits",
            f"{len(idx)} direction(s) need joints outside the limits "
            f"{np.degrees(geometry.q_limits).round(3).tolist()} deg, first q = "
            f"{np.degrees(q[idx[0]]).round(4).tolist()} deg",
            idx,
        )


def _branches(geometry: Geometry) -> _Branches:
    home = _frames(geometry, np.zeros(2), np.concatenate([geometry.home_passive, np.zeros(3)]))
    z0, z1, u, z3, z4 = (home[i, :3, 2] for i in range(5))
    return _Branches(
        s1=1.0 if np.dot(z1, np.cross(z0, u)) >= 0 else -1.0,
        s3=1.0 if np.dot(z3, np.cross(z4, u)) >= 0 else -1.0,
    )


def pointing_direction(T_base_M: np.ndarray) -> np.ndarray:
    """The platform axis (z of {M}) in {0}, from T_0_M (..., 4, 4) -> (..., 3)."""
    return np.asarray(T_base_M)[..., :3, 2]


def inverse_kinematics(direction, geometry: Geometry | None = None, check_limits: bool = True):
    """Actuated joints (q1, q5) that point the nominal platform axis along ``direction``.

    Args:
        direction: Wanted platform axis in the base frame {0} (normalised here). Shape (..., 3).
        geometry: Nominal geometry; only its spherical part (twists, angle offsets) is used.
        check_limits: Raise ``out_of_limits`` for solutions outside the joint limits.

    Returns:
        q (..., 2), rad.

    Raises:
        KinematicsError: ``singular`` (the direction is on a cone axis, or the five-bar is
            singular there), ``unreachable`` (no assembly of the home branch points there),
            ``out_of_limits``; ``indices`` names the offending directions (flat).
    """
    geometry = Geometry.nominal() if geometry is None else geometry
    u = np.asarray(direction, dtype=float)
    batch = u.shape[:-1]
    u = u.reshape(-1, 3)
    norm = np.linalg.norm(u, axis=-1)
    if np.any(~np.isfinite(norm)) or np.any(norm < 1e-12):
        raise ValueError("direction must be finite and non-zero")
    u = u / norm[:, None]
    al = geometry.alpha
    br = _branches(geometry)
    z0 = np.array([0.0, 0.0, 1.0])
    z4 = dh_matrices(0.0, 0.0, 0.0, -al[4])[:3, :3] @ z0  # Rx(-alpha5) e_z
    z1, rem1, nn1 = _cone_intersection(z0, u, np.cos(al[0]), np.cos(al[1]), br.s1)
    z3, rem3, nn3 = _cone_intersection(z4, u, np.cos(al[3]), np.cos(al[2]), br.s3)
    singular = (nn1 < SINGULAR_ANGLE**2) | (nn3 < SINGULAR_ANGLE**2)
    if np.any(singular):
        idx = np.flatnonzero(singular)
        raise KinematicsError(
            "singular", f"{len(idx)} direction(s) along a base joint axis (IK singular)", idx
        )
    unreachable = (rem1 < -1e-12) | (rem3 < -1e-12)
    s1 = np.sign(np.sin(al[0])) or 1.0
    t1 = np.arctan2(s1 * z1[:, 0], -s1 * z1[:, 1])
    w = (dh_matrices(0.0, 0.0, 0.0, al[4])[:3, :3] @ z3[..., None])[..., 0]  # Rx(alpha5) z3
    s4 = np.sign(np.sin(al[3])) or 1.0
    t5 = np.arctan2(s4 * w[:, 0], s4 * w[:, 1])
    q = np.stack([t1 - geometry.theta_offset[0], t5 - geometry.theta_offset[4]], axis=-1)
    q = (q + np.pi) % (2 * np.pi) - np.pi
    # The five-bar's own branch must point along +u (not -u) there.
    passive, _, bad_asm, bad_sing = _spherical_guess(geometry, q, None)
    frames = _frames(geometry, q, passive)
    along = np.sum(frames[:, 2, :3, 2] * u, axis=-1)
    unreachable |= bad_asm | (along < 1.0 - 1e-9)
    if np.any(unreachable & ~bad_sing):
        idx = np.flatnonzero(unreachable & ~bad_sing)
        raise KinematicsError(
            "unreachable",
            f"{len(idx)} direction(s) not reachable on the assembly branch, first "
            f"{u[idx[0]].round(6).tolist()}",
            idx,
        )
    if np.any(bad_sing):
        idx = np.flatnonzero(bad_sing)
        raise KinematicsError("singular", f"{len(idx)} direction(s) at a five-bar singularity", idx)
    if check_limits:
        check_joint_limits(q, geometry)
    return q.reshape(batch + (2,))
