"""Closed-form robot-world / hand-eye initialisation and the pose refinement with fixed errors.

Observations satisfy ``A_k = X B_k Y`` with A_k = T_C_T(k) (measured), B_k = T_0_M(q_k) (from
the current model), X = T_C_0 and Y = T_M_T unknown. Relative motions remove Y:

    A_i A_j^-1 = X (B_i B_j^-1) X^-1                           (AX = XB)

so the rotation vectors satisfy alpha_ij = R_X beta_ij: R_X by orthogonal Procrustes (Kabsch)
on all pairs (Park & Martin's solution; the vectors' lengths weight large motions), then t_X by
linear least squares on (R_Aij - I) t_X = R_X t_Bij - t_Aij, and Y as the chordal mean of
(X B_k)^-1 A_k. A Levenberg–Marquardt refinement on the 12 pose parameters with the errors
held fixed (:func:`refine_poses`) follows; it is step 1 of the first-order method as well.
"""

from __future__ import annotations

import numpy as np

from spherical_calib.exceptions import ConvergenceError
from spherical_calib.kinematics.lie import make_pose, pose_inverse, so3_exp, so3_log
from spherical_calib.kinematics.observation import pose_residual, predict, residual_jacobians

MAX_PAIRS = 2000


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _pairs(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(n, 1)
    if i.size > MAX_PAIRS:
        keep = rng.choice(i.size, MAX_PAIRS, replace=False)
        i, j = i[keep], j[keep]
    return i, j


def robot_world_hand_eye(
    T_cam_target: np.ndarray, T_base_M: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form T_cam_base and T_M_target from A_k = X B_k Y.

    Args:
        T_cam_target: Measured T_C_T, (N, 4, 4), N >= 3 with rotations about >= 2 axes.
        T_base_M: Modelled T_0_M at the same joints, (N, 4, 4).

    Returns:
        (T_cam_base (4, 4), T_M_target (4, 4)).
    """
    A, B = np.asarray(T_cam_target, float), np.asarray(T_base_M, float)
    i, j = _pairs(len(A), np.random.default_rng(0))
    Aij = A[i] @ pose_inverse(A[j])
    Bij = B[i] @ pose_inverse(B[j])
    alpha = so3_log(Aij[:, :3, :3])
    beta = so3_log(Bij[:, :3, :3])
    R_X = _project_so3(alpha.T @ beta)  # maximises sum alpha . (R beta)
    M = (Aij[:, :3, :3] - np.eye(3)).reshape(-1, 3)
    rhs = (np.einsum("ij,kj->ki", R_X, Bij[:, :3, 3]) - Aij[:, :3, 3]).reshape(-1)
    t_X = np.linalg.lstsq(M, rhs, rcond=None)[0]
    X = make_pose(R_X, t_X)
    Yk = pose_inverse(X @ B) @ A
    Y = make_pose(_project_so3(Yk[:, :3, :3].sum(axis=0)), Yk[:, :3, 3].mean(axis=0))
    return X, Y


def _body_update(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """T · (Exp(dr), dt) for delta = [dt; dr] (the package's body-frame pose chart)."""
    R = T[:3, :3]
    return make_pose(R @ so3_exp(delta[3:]), T[:3, 3] + R @ delta[:3])


def refine_poses(
    T_cam_target: np.ndarray,
    T_base_M: np.ndarray,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    whiten: np.ndarray,
    max_iterations: int = 50,
    tolerance: float = 1e-12,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Weighted least squares on T_cam_base and T_M_target with the platform poses fixed
    (Levenberg–Marquardt: Gauss–Newton steps, damped where they would raise the cost).

    Args:
        T_cam_target: Measured poses (N, 4, 4). T_base_M: modelled platform poses (N, 4, 4).
        T_cam_base, T_M_target: Starting values (4, 4).
        whiten: Per-row whitening matrices (N, 6, 6) for the residual [t; r].
        max_iterations: Iteration cap. tolerance: stop when the step (m, rad) is below it.

    Returns:
        (T_cam_base, T_M_target, iterations).
    """
    X, Y = T_cam_base.copy(), T_M_target.copy()
    zeroJ = np.zeros((len(T_base_M), 6, 0))

    def whitened(X, Y):
        r = pose_residual(T_cam_target, predict(X, T_base_M, Y))
        return r, np.einsum("nij,nj->ni", whiten, r)

    r, rw = whitened(X, Y)
    cost = float(np.sum(rw**2))
    lam = 1e-6
    for it in range(1, max_iterations + 1):
        _, D_x, D_y = residual_jacobians(X, T_base_M, Y, zeroJ, r[:, 3:])
        Jw = (whiten @ np.concatenate([D_x, D_y], axis=-1)).reshape(-1, 12)
        H, g = Jw.T @ Jw, Jw.T @ rw.reshape(-1)
        # Levenberg-Marquardt: the Gauss-Newton step, damped while it raises the cost. From
        # a poor start (three pictures, the closed form on few motions) plain Gauss-Newton
        # overshoots the rotations and crawls along the valley it lands in.
        for _ in range(60):
            step = np.linalg.lstsq(H + lam * np.diag(np.diag(H)), -g, rcond=None)[0]
            Xn, Yn = _body_update(X, step[:6]), _body_update(Y, step[6:])
            rn, rwn = whitened(Xn, Yn)
            new_cost = float(np.sum(rwn**2))
            if new_cost <= cost:
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
        else:
            return X, Y, it  # no step lowers the cost: at the minimum to working precision
        X, Y, r, rw, cost = Xn, Yn, rn, rwn, new_cost
        if np.max(np.abs(step)) < tolerance:
            return X, Y, it
    if np.max(np.abs(step)) > 1e-8:
        raise ConvergenceError(
            f"hand-eye refinement did not converge in {max_iterations} iterations "
            f"(last step {np.max(np.abs(step)):.2e})"
        )
    return X, Y, max_iterations
