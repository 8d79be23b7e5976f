"""The camera observation model (SPEC §1.3) and its residual, in numpy.

    T_C_T(k) = T_C_0 · T_0_M(q_k; lambda) · T_M_T

Residual of a measured pose against the predicted one, in the measurement's tangent space with
the SPEC's noise convention (t_meas = t + n_t, R_meas = Exp(n_r) R, both in the camera frame):

    r = [t_pred - t_meas ; Log(R_pred R_meas^T)]            (6,), m and rad, frame {C}

so an isotropic (sigma_t, sigma_r) or a full 6x6 covariance over [t; r] whitens it directly.

Perturbations (all first order):
- errors: d lambda (14) acting through de = J d lambda on the platform (SPEC §1.4);
- poses T_C_0 and T_M_T: body-frame, ``T = T_hat · (Exp(dr), dt)``, i.e. R = R_hat Exp(dr),
  t = t_hat + R_hat dt, stacked [dt; dr] (translation first, the package's convention; GTSAM's
  Pose3 tangent is [dr; dt] and the factors reorder at the edge).
"""

from __future__ import annotations

import numpy as np

from spherical_calib.kinematics.lie import cross, skew, so3_left_jacobian_inverse, so3_log

#: Names of the pose tangent coordinates, in the package's [dt; dr] order.
POSE_TANGENT = ("tx", "ty", "tz", "rx", "ry", "rz")


def angle_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle between directions (..., 3) and (..., 3), rad, accurate at small angles. (...,)."""
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    return np.arctan2(np.linalg.norm(cross(u, v), axis=-1), np.sum(u * v, axis=-1))


def predict(T_cam_base: np.ndarray, T_base_M: np.ndarray, T_M_target: np.ndarray) -> np.ndarray:
    """T_cam_target = T_cam_base @ T_base_M @ T_M_target, broadcast over (..., 4, 4)."""
    return T_cam_base @ T_base_M @ T_M_target


def pose_residual(T_meas: np.ndarray, T_pred: np.ndarray) -> np.ndarray:
    """r = [t_pred - t_meas; Log(R_pred R_meas^T)], (..., 6), camera frame, m and rad."""
    dR = T_pred[..., :3, :3] @ np.swapaxes(T_meas[..., :3, :3], -1, -2)
    return np.concatenate([T_pred[..., :3, 3] - T_meas[..., :3, 3], so3_log(dR)], axis=-1)


def residual_jacobians(
    T_cam_base: np.ndarray,
    T_base_M: np.ndarray,
    T_M_target: np.ndarray,
    J_platform: np.ndarray,
    r_rot: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobians of :func:`pose_residual` with respect to the unknowns.

    Args:
        T_cam_base: T_C_0, (..., 4, 4).
        T_base_M: T_0_M at the current errors, (..., 4, 4).
        T_M_target: T_M_T, (..., 4, 4).
        J_platform: Sensitivity J (SPEC §1.4) at the current errors, (..., 6, 14).
        r_rot: Current rotation residual (..., 3) for the exact J_l^{-1} factor; None at zero
            residual (identity), as for the Fisher information.

    Returns:
        (residual_D_errors (..., 6, 14), residual_D_cam_base (..., 6, 6),
        residual_D_M_target (..., 6, 6)); pose columns in [dt; dr] body-frame order.
    """
    R_c = T_cam_base[..., :3, :3]
    R_0M = T_base_M[..., :3, :3]
    t_MT = T_M_target[..., :3, 3]
    R_ct = R_c @ R_0M @ T_M_target[..., :3, :3]
    w = np.einsum("...ij,...j->...i", R_0M, t_MT)  # target origin offset from {M}, in {0}
    t_0T = w + T_base_M[..., :3, 3]
    Jl = np.eye(3) if r_rot is None else so3_left_jacobian_inverse(r_rot)

    shape = np.broadcast_shapes(R_c.shape[:-2], R_0M.shape[:-2], t_MT.shape[:-1])
    # Platform twist de = [dp; dphi] in {0} -> residual.
    D_de = np.zeros(shape + (6, 6))
    D_de[..., :3, :3] = R_c
    D_de[..., :3, 3:] = -R_c @ skew(w)
    D_de[..., 3:, 3:] = Jl @ R_c
    D_err = D_de @ J_platform
    D_cb = np.zeros(shape + (6, 6))
    D_cb[..., :3, :3] = R_c
    D_cb[..., :3, 3:] = -R_c @ skew(t_0T)
    D_cb[..., 3:, 3:] = Jl @ R_c
    D_mt = np.zeros(shape + (6, 6))
    D_mt[..., :3, :3] = R_ct
    D_mt[..., 3:, 3:] = Jl @ R_ct
    return D_err, D_cb, D_mt


def axis_sigma(
    T_base_M: np.ndarray,
    J_platform: np.ndarray,
    covariance: np.ndarray,
    T_cam_M: np.ndarray | None = None,
) -> np.ndarray:
    """RMS angle error of the pointed axis from the unknowns' covariance (first order).

    With de = J dlambda the platform turns by dphi = J_rot dlambda (SPEC §1.4) and an axis u
    fixed in {M} by ``dphi x u``: only dphi's part across u moves it, so the axis error
    covariance is ``P G C G^T P`` with ``P = I - u u^T``, G = J_rot, and the RMS angle is the
    square root of its trace. The axis is the platform axis z_M, or, given ``T_cam_M`` (the
    chain's X = T_C_M of a camera on the platform, SPEC §9.1), the camera's optical axis
    R_0_M R_M_C e_z: a body-frame turn dr of X turns it by ``-R_0_M dr`` as well, so G gains
    the columns of X's tangent [dt; dr] = [0, -R_0_M] and C must be the joint covariance.

    Args:
        T_base_M: Platform poses T_0_M (..., 4, 4). J_platform: their parameter Jacobians
            (..., 6, P).
        covariance: Covariance of the P parameters (rad, m), or a larger joint one whose
            leading P x P block is theirs (with ``T_cam_M``: the (P + 12)^2 one, X's tangent
            next).
        T_cam_M: X = T_C_M for the camera's optical axis, None for z_M. Shape (4, 4).

    Returns:
        RMS angle, rad. Shape (...,).
    """
    P_ = J_platform.shape[-1]
    R = T_base_M[..., :3, :3]
    G = J_platform[..., 3:, :]
    if T_cam_M is None:
        u = T_base_M[..., :3, 2]
        C = np.asarray(covariance, dtype=float)[:P_, :P_]
    else:
        u = R @ np.asarray(T_cam_M, float)[2, :3]
        C = np.asarray(covariance, dtype=float)[: P_ + 6, : P_ + 6]
        G = np.concatenate([G, np.zeros(G.shape[:-1] + (3,)), -R], axis=-1)
    proj = np.eye(3) - u[..., :, None] * u[..., None, :]
    cov_u = proj @ G @ C @ np.swapaxes(G, -1, -2) @ proj
    return np.sqrt(np.maximum(np.trace(cov_u, axis1=-2, axis2=-1), 0.0))
