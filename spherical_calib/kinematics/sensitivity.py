"""The first-order error model: the 6x14 sensitivity matrix (SPEC §1.4).

Differentiating the loop closure ``H_1 ... H_5 = I`` gives, with S the spatial twists of the
D-H quantities at the solved configuration (see :func:`~.closure.joint_twists`),

    S_passive · d(passive) + S_errors · d(lambda) = 0
    =>  d(passive) = -S_passive^{-1} S_errors d(lambda)                       (implicit diff.)

and the platform {M} = frame 2 moves by the twist of the quantities of joints 1 and 2:

    xi_M = S_errors^{(1,2)} d(lambda) + S_(theta2, d2) d(theta2, d2)

Converted to the SPEC's de = [dp, dphi] (origin displacement and rotation, in {0}):
dp = v + w x p_M, dphi = w. Valid at any errors, batched over poses.
"""

from __future__ import annotations

import numpy as np

from spherical_calib.kinematics.closure import (
    Chain,
    joint_twists,
    passive_twists,
    solve_loop,
    solve_passive_system,
)
from spherical_calib.kinematics.geometry import PARAMETER_TARGETS, Geometry
from spherical_calib.kinematics.lie import cross

_ERR_QUANTITY = [q for q, _ in PARAMETER_TARGETS]
_ERR_JOINT = np.array([j for _, j in PARAMETER_TARGETS])
#: Error parameters that sit in H_1 or H_2 and so move the platform frame directly.
_IN_PLATFORM_CHAIN = _ERR_JOINT <= 1


def error_twists(twists: dict[str, np.ndarray]) -> np.ndarray:
    """Spatial twists of the 14 error parameters, (..., 6, 14), columns in SPEC order."""
    cols = [twists[qty][..., j, :] for qty, j in PARAMETER_TARGETS]
    return np.stack(cols, axis=-1)


def sensitivity_from_chain(chain: Chain) -> tuple[np.ndarray, np.ndarray]:
    """Sensitivity J (..., 6, 14) and passive-joint sensitivity (..., 6, 14) from a solved chain.

    Returns:
        (J, D_passive): J maps d(lambda) to de = [dp; dphi] of the platform in {0};
        D_passive maps d(lambda) to d(theta2, theta3, theta4, d2, d3, d4).
    """
    tw = joint_twists(chain.frames)
    S_err = error_twists(tw)
    S_pas = passive_twists(tw)
    D_passive = -solve_passive_system(chain.frames, S_err)
    # Twist of frame 2: joint-1/2 error columns plus passive theta2 and d2.
    xi = S_err * _IN_PLATFORM_CHAIN
    xi = xi + S_pas[..., :, [0, 3]] @ D_passive[..., [0, 3], :]
    p = chain.frames[..., 2, :3, 3]
    J = np.empty_like(xi)
    J[..., 3:, :] = xi[..., 3:, :]
    # v + w x p for every column: w x p = -(p x w).
    w_cols = np.swapaxes(xi[..., 3:, :], -1, -2)
    J[..., :3, :] = xi[..., :3, :] - np.swapaxes(cross(p[..., None, :], w_cols), -1, -2)
    return J, D_passive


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
    return sensitivity_from_chain(solve_loop(q, errors, geometry))[0]


def pose_and_sensitivity(q, errors=None, geometry: Geometry | None = None):
    """(T_0_M (..., 4, 4), J (..., 6, 14)) from one loop solve."""
    chain = solve_loop(q, errors, geometry)
    return chain.T_base_M, sensitivity_from_chain(chain)[0]
