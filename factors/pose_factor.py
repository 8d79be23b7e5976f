"""Pose-level observation factors: one GTSAM factor per camera observation of the target.

Each factor links the error-parameter Vector (``keys.ERRORS``), T_cam_base and T_M_target
(``keys.CAM_BASE``, ``keys.M_TARGET``) and has residual

    r_k = [t_pred - t_meas; Log(R_pred R_meas^T)],   T_pred = T_C_0 · T_0_M(q_k; params) · T_M_T

with analytic Jacobians: the mechanism's de/dparams (SPEC §1.4) chained with the pose algebra,
pose columns in GTSAM's Pose3 tangent order [rotation; translation] (body frame, retract
T·Exp(xi)).

The pure function :func:`pose_residuals` evaluates all observations at once. The factors share a
:class:`PoseBatch` that caches that evaluation per linearisation point, so one GTSAM pass over N
factors costs one batched mechanism evaluation instead of N.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from factors import keys
from factors.mechanism import MechanismModel
from spherical_calib.kinematics.observation import pose_residual, predict, residual_jacobians

#: Reorders [dt; dr] pose columns to GTSAM's [dr; dt].
TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


def pose_residuals(
    model: MechanismModel,
    params: np.ndarray,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    joints: np.ndarray,
    T_cam_target_meas: np.ndarray,
    jacobians: bool = True,
):
    """Residuals of all pose observations (a pure function; no gtsam involved).

    Args:
        model: The mechanism model.
        params: Mechanism parameters (P,).
        T_cam_base: T_C_0 (4, 4). T_M_target: T_M_T (4, 4).
        joints: Joint values (N, J).
        T_cam_target_meas: Measured T_C_T (N, 4, 4).
        jacobians: Also return the Jacobians.

    Returns:
        r (N, 6); with jacobians also residual_D_params (N, 6, P), residual_D_cam_base
        (N, 6, 6) and residual_D_M_target (N, 6, 6), the pose ones in GTSAM's [dr; dt] order.
    """
    T_base_M, J = model.pose_and_jacobian(params, joints)
    r = pose_residual(T_cam_target_meas, predict(T_cam_base, T_base_M, T_M_target))
    if not jacobians:
        return r
    D_p, D_c, D_h = residual_jacobians(T_cam_base, T_base_M, T_M_target, J, r[:, 3:])
    return r, D_p, D_c[..., TO_GTSAM], D_h[..., TO_GTSAM]


class PoseBatch:
    """All pose observations, evaluated together and cached per linearisation point."""

    def __init__(self, model: MechanismModel, joints: np.ndarray, T_cam_target: np.ndarray):
        self.model = model
        self.joints = np.asarray(joints, dtype=float)
        self.T_cam_target = np.asarray(T_cam_target, dtype=float)
        self._key: bytes | None = None
        self._value = None
        self.evaluations = 0

    def __len__(self) -> int:
        return len(self.joints)

    def evaluate(self, params: np.ndarray, T_cam_base: np.ndarray, T_M_target: np.ndarray):
        """(r, D_params, D_cam_base, D_M_target) for all rows, cached on the inputs' bytes."""
        key = params.tobytes() + T_cam_base.tobytes() + T_M_target.tobytes()
        if key != self._key:
            self._value = pose_residuals(
                self.model, params, T_cam_base, T_M_target, self.joints, self.T_cam_target
            )
            self._key = key
            self.evaluations += 1
        return self._value

    def evaluate_values(self, values: gtsam.Values):
        """:meth:`evaluate` at the variables of a gtsam ``Values``."""
        return self.evaluate(
            keys.parameters_of(values, self.model.n_params),
            values.atPose3(keys.CAM_BASE).matrix(),
            values.atPose3(keys.M_TARGET).matrix(),
        )

    @property
    def keys(self) -> list[int]:
        """The factor keys: the parameters (when the model has any), then the two poses."""
        return keys.unknown_keys(self.model.n_params)


def _pose_error(batch: PoseBatch, index: int, this, values, H):
    r, D_p, D_c, D_h = batch.evaluate_values(values)
    if H is not None:
        blocks = ([D_p] if batch.model.n_params else []) + [D_c, D_h]
        for slot, D in enumerate(blocks):
            H[slot] = D[index]
    return r[index]


def pose_factor(batch: PoseBatch, index: int, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """The factor of observation ``index`` of the batch, with the given noise model."""
    return gtsam.CustomFactor(noise, batch.keys, partial(_pose_error, batch, index))


def _prior_error(indices: np.ndarray, mean: np.ndarray, n: int, this, values, H):
    e = values.atVector(keys.ERRORS)
    if H is not None:
        J = np.zeros((len(indices), n))
        J[np.arange(len(indices)), indices] = 1.0
        H[0] = J
    return e[indices] - mean


def parameter_prior(indices, mean, sigmas, n_params: int) -> gtsam.CustomFactor:
    """Gaussian prior on some components of the parameter vector: e[indices] ~ N(mean, sigmas)."""
    indices = np.asarray(indices, dtype=int)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))
    return gtsam.CustomFactor(
        noise,
        [keys.ERRORS],
        partial(_prior_error, indices, np.asarray(mean, dtype=float), n_params),
    )
