"""An independent reference for the degrees of freedom nu of a new row's chi2 / 6.

A held-out row's statistic r^T S^-1 r / 6 is F(6, nu) when S's estimated variance components
theta (with covariance Cov(theta)) are the only uncertain part of S. Satterthwaite matches
S's relative variance to a scaled Wishart's:

    2 / nu = (1 / 6) sum_ij Cov_ij <S^-1/2 dS_i S^-1/2, S^-1/2 dS_j S^-1/2>_F ,

dS_i = dS / dtheta_i. Here dS_i is built from its definition, not from the package's
matrices: a joint reading's variance moves S by g g^T, g the residual's derivative by that
reading taken by central differences of the prediction; the measurement's translation
(rotation) variance by the identity on the residual's translation (rotation) part. The
whitening is a Cholesky factor and the sum a Frobenius inner product, another route than
the package's traces of products.
"""

from __future__ import annotations

import numpy as np

from spherical_calib.kinematics.observation import pose_residual, predict

MEASUREMENT = {"measurement translation": slice(0, 3), "measurement rotation": slice(3, 6)}


def _parameters(model) -> np.ndarray:
    params = getattr(model, "parameters", None)
    if params is None:
        params = getattr(model.errors, "vector", model.errors)
    return np.asarray(params, float)


def residual_by_readings(model, mech, joints: np.ndarray, T_meas: np.ndarray,
                         h: float = 1e-6) -> np.ndarray:  # fmt: skip
    """d r / d q_j by central differences (N, 6, J): r = [t_pred - t_meas; Log(R_pred R^T)]."""
    X, Y = np.asarray(model.T_cam_base, float), np.asarray(model.T_M_target, float)
    p = _parameters(model)
    out = np.zeros((len(joints), 6, joints.shape[1]))
    for j in range(joints.shape[1]):
        step = np.zeros(joints.shape[1])
        step[j] = h
        plus = pose_residual(T_meas, predict(X, mech.pose_and_jacobian(p, joints + step)[0], Y))
        minus = pose_residual(T_meas, predict(X, mech.pose_and_jacobian(p, joints - step)[0], Y))
        out[:, :, j] = (plus - minus) / (2 * h)
    return out


def satterthwaite_dof(S: np.ndarray, names, cov_theta: np.ndarray, joint_names,
                      dr_dq: np.ndarray) -> np.ndarray:  # fmt: skip
    """nu of each row (N,) from its predicted covariance S (N, 6, 6), the components' names
    and Cov(theta), and the residual's derivative by the joint readings dr_dq (N, 6, J)."""
    n = len(S)
    dS = []
    for name in names:
        g = np.zeros((n, 6, 6))
        if name in MEASUREMENT:
            sel = MEASUREMENT[name]
            g[:, sel, sel] = np.eye(3)
        elif name.endswith(" reading"):
            a = dr_dq[:, :, list(joint_names).index(name[: -len(" reading")])]
            g = a[:, :, None] * a[:, None, :]
        else:
            raise NotImplementedError(f"no reference for the component {name!r}")
        dS.append(g)
    L = np.linalg.cholesky(S)
    W = np.array([np.linalg.solve(L, np.swapaxes(np.linalg.solve(L, g), -1, -2)) for g in dS])
    inner = np.einsum("ikab,jkab->kij", W, W)  # <W_i, W_j>_F per row
    rel = np.einsum("kij,ij->k", inner, cov_theta) / 6.0
    return np.where(rel > 0, 2.0 / np.where(rel > 0, rel, 1.0), np.inf)


def reference_dof(model, mech, observations, S: np.ndarray) -> np.ndarray:
    """nu of rows of ``observations`` predicted by ``model`` with covariance S (N, 6, 6), from
    the result's recorded Cov(theta) (info.noise_model.covariance)."""
    info = getattr(model, "info", None) or (getattr(model, "data", None) or {}).get("info")
    cov = info["noise_model"]["covariance"]
    names = list(cov["names"])
    C = np.asarray(cov["matrix"], float).reshape(len(names), len(names))
    dr = residual_by_readings(model, mech, observations.joints, observations.T_cam_target)
    return satterthwaite_dof(S, names, C, mech.joint_names, dr)
