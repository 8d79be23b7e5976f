"""The first-order error model: the 6x14 sensitivity matrix (SPEC §1.4).

Differentiating the loop closure ``H_1 ... H_5 = I`` gives, with S the spatial twists of the
D-H quantities at the solved configuration (see :func:`~.closure.joint_twists`),

    S_passive · d(passive) + S_errors · d(lambda) = 0
    =>  d(passive) = -S_passive^{-1} S_errors d(lambda)                       (implicit diff.)

and the platform {M} = frame 2 moves by the twist of the quantities of joints 1 and 2:

    xi_M = S_errors^{(1,2)} d(lambda) + S_(theta2, d2) d(theta2, d2)

Converted to the SPEC's de = [dp, dphi] (origin displacement and rotation, in {0}):
dp = v + w x p_M, dphi = w. Valid at any errors, batched over poses.

Structure used for speed: the 14 error columns come in 7 pairs, a rotation about an axis u
through a point p (twist [p x u; u]: dtheta1, dalpha_i, dtheta5) followed by a slide along the
same axis (twist [u; 0]: dd1, da_i, dd5); see :data:`_PAIRS`. S_passive^{-1} is known in closed
form (:func:`~.closure._passive_inverse`), and J needs only its theta2 and d2 rows. The
arithmetic is component-major over the batch, like the loop solver's.
"""

from __future__ import annotations

import numpy as np

from spherical_calib.kinematics.closure import (
    Chain,
    _cross,
    _dot,
    _FrameVectors,
    _passive_inverse,
    _solve,
)
from spherical_calib.kinematics.geometry import PARAMETER_TARGETS, Geometry

_ERR_QUANTITY = [q for q, _ in PARAMETER_TARGETS]
_ERR_JOINT = np.array([j for _, j in PARAMETER_TARGETS])
#: Error parameters that sit in H_1 or H_2 and so move the platform frame directly.
_IN_PLATFORM_CHAIN = _ERR_JOINT <= 1


def _axis_of(quantity: str, joint: int) -> tuple[str, int]:
    """(axis column, frame index) of the twist of a D-H quantity of joint ``joint`` (0-based):
    theta and d turn / slide about z of the parent frame, alpha and a about x of the own frame.
    """
    return ("z", joint) if quantity in ("theta", "d") else ("x", joint + 1)


#: The error columns 2k (a rotation: dtheta or dalpha) and 2k+1 (a slide: dd or da) share one
#: axis u and point p; for each pair k, the (axis column, frame index) giving u and p.
_PAIRS = tuple(_axis_of(*target) for target in PARAMETER_TARGETS[0::2])
assert all(q in ("theta", "alpha") for q, _ in PARAMETER_TARGETS[0::2])
assert tuple(_axis_of(*target) for target in PARAMETER_TARGETS[1::2]) == _PAIRS
#: Pairs whose parameters sit in H_1 or H_2 (columns 0..5).
_N_PLATFORM_PAIRS = int(np.sum(_IN_PLATFORM_CHAIN)) // 2


def error_twists(twists: dict[str, np.ndarray]) -> np.ndarray:
    """Spatial twists of the 14 error parameters, (..., 6, 14), columns in SPEC order."""
    cols = [twists[qty][..., j, :] for qty, j in PARAMETER_TARGETS]
    return np.stack(cols, axis=-1)


def _pose_major(rot: np.ndarray, slide: np.ndarray) -> np.ndarray:
    """Interleave rotation and slide columns, each (rows, 7, N), into (N, rows, 14)."""
    out = np.empty((rot.shape[-1], rot.shape[0], 7, 2))
    out[..., 0] = rot.transpose(2, 0, 1)
    out[..., 1] = slide.transpose(2, 0, 1)
    return out.reshape(out.shape[:2] + (14,))


def _sensitivity(frames: _FrameVectors, with_passive: bool):
    """J (N, 6, 14) and, if asked, D_passive (N, 6, 14) at solved frames (N poses).

    Notation (component-major, see the module docstring): U (3, 7, N) the pair axes u, M
    (3, 7, N) their moments p x u, so the rotation columns are r = [M; U] and the slide columns
    r = [U; 0]. With S_passive^-1 = [[0, Z^-1], [Z^-1, -K]] and D = -S_passive^-1 S_errors:

        rotation:  D_theta = -Z^-1 U,   D_d = K U - Z^-1 M
        slide:     D_theta = 0,         D_d = -Z^-1 U
    """
    U = np.stack([getattr(frames, ax)[f] for ax, f in _PAIRS], axis=1)
    M = _cross(np.stack([frames.p[f] for _, f in _PAIRS], axis=1), U)
    Zinv, K = _passive_inverse(frames, slice(None) if with_passive else slice(0, 1))
    ZU = _dot(Zinv[:, :, None], U[:, None])  # (rows, 7, N)
    d_theta_rot = -ZU
    d_d_rot = _dot(K[:, :, None], U[:, None]) - _dot(Zinv[:, :, None], M[:, None])
    d_d_slide = -ZU
    # Twist of frame 2: the pair's own twist if it sits in H_1 H_2, plus theta2 and d2 of the
    # passive joint 2, whose twists are [p1 x z1; z1] and [z1; 0].
    z1 = frames.z[1][:, None]  # (3, 1, N)
    m1 = _cross(frames.p[1], frames.z[1])[:, None]
    a, b, b_slide = d_theta_rot[0], d_d_rot[0], d_d_slide[0]  # theta2, d2 rows: (7, N)
    w_rot = a * z1
    v_rot = a * m1 + b * z1
    v_slide = b_slide * z1
    k = _N_PLATFORM_PAIRS
    w_rot[:, :k] += U[:, :k]
    v_rot[:, :k] += M[:, :k]
    v_slide[:, :k] += U[:, :k]
    # SPEC's de = [dp; dphi]: dp = v + w x p_M = v - p_M x w, dphi = w (slides: w = 0).
    v_rot -= _cross(frames.p[2][:, None], w_rot)
    J = _pose_major(
        np.concatenate([v_rot, w_rot]), np.concatenate([v_slide, np.zeros_like(v_slide)])
    )
    if not with_passive:
        return J, None
    D = _pose_major(
        np.concatenate([d_theta_rot, d_d_rot]),
        np.concatenate([np.zeros_like(d_d_slide), d_d_slide]),
    )
    return J, D


def sensitivity_from_chain(chain: Chain) -> tuple[np.ndarray, np.ndarray]:
    """Sensitivity J (..., 6, 14) and passive-joint sensitivity (..., 6, 14) from a solved chain.

    Returns:
        (J, D_passive): J maps d(lambda) to de = [dp; dphi] of the platform in {0};
        D_passive maps d(lambda) to d(theta2, theta3, theta4, d2, d3, d4).
    """
    batch = chain.frames.shape[:-3]
    J, D = _sensitivity(_FrameVectors.from_homogeneous(chain.frames), with_passive=True)
    return J.reshape(batch + (6, 14)), D.reshape(batch + (6, 14))


def sensitivity(q, errors=None, geometry: Geometry | None = None) -> np.ndarray:
    """The 6x14 sensitivity matrix J(q, lambda) of SPEC §1.4, batched.

    Args:
        q: Actuated joints (q1, q5), rad. Shape (..., 2).
        errors: The current errors lambda (14-vector, mapping or None for nominal).
        geometry: Nominal geometry (default: the built-in device).

    Returns:
        J with de = J dlambda, de = [dx, dy, dz (m), dphi_x, dphi_y, dphi_z (rad)] in {0}.
        Shape (..., 6, 14).
    """
    sol = _solve(q, errors, geometry)
    return _sensitivity(sol.frames, with_passive=False)[0].reshape(sol.batch + (6, 14))


def pose_and_sensitivity(q, errors=None, geometry: Geometry | None = None):
    """(T_0_M (..., 4, 4), J (..., 6, 14)) from one loop solve."""
    sol = _solve(q, errors, geometry)
    J = _sensitivity(sol.frames, with_passive=False)[0]
    return sol.frames.homogeneous(2).reshape(sol.batch + (4, 4)), J.reshape(sol.batch + (6, 14))
