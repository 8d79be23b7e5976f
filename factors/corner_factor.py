"""Corner-level observation factors: one GTSAM factor per picture, over all its corners.

Picture k shows target corners P_j (target frame {T}) at measured pixels u_j. Prediction:

    p_C = T_C_0 · T_0_M(q_k; params) · T_M_T · P_j,    u_hat = pixel_from_camera_point(p_C, K)

and the residual of the picture is [u_hat_j - u_j] stacked (2 M_k,), in pixels. It links the
parameter Vector, T_cam_base and T_M_target (and the intrinsics when refined). Jacobians are
analytic: the camera model's d pixel / d p_C chained with

- errors:   d p_C = R_C0 (dp - [w - p_0M]x dphi),  de = [dp; dphi] = J d params,  w the
  corner in {0};
- T_C_0 (body [dt; dr]): d p_C = R_C0 dt - R_C0 [w]x dr;
- T_M_T (body [dt; dr]): d p_C = R_CT dt - R_CT [P]x dr,

pose columns reordered to GTSAM's [dr; dt]. As for the pose factors, a shared
:class:`CornerBatch` evaluates all pictures at once per linearisation point.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from factors import keys
from factors.camera import pixel_from_camera_point
from factors.mechanism import MechanismModel
from factors.pose_factor import TO_GTSAM
from spherical_calib.kinematics.lie import skew


def corner_residuals(
    model: MechanismModel,
    params: np.ndarray,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    intrinsics: np.ndarray,
    joints: np.ndarray,
    picture: np.ndarray,
    points_target: np.ndarray,
    pixels: np.ndarray,
    jacobians: bool = True,
):
    """Pixel residuals of all corners of all pictures (a pure function).

    Args:
        model: Mechanism model. params: its parameters (P,).
        T_cam_base, T_M_target: (4, 4). intrinsics: (9,) (see :mod:`factors.camera`).
        joints: Joint values per picture (N, J).
        picture: Picture index of each corner (C,), int.
        points_target: Corner positions in {T}, m (C, 3). pixels: measured pixels (C, 2).

    Returns:
        r (C, 2); with jacobians also D_params (C, 2, P), D_cam_base (C, 2, 6),
        D_M_target (C, 2, 6) (pose columns in GTSAM's [dr; dt]) and D_intrinsics (C, 2, 9).
    """
    if not jacobians:
        T_base_M, _ = model.pose_and_jacobian(params, joints)
        p_C = _camera_points(T_cam_base, T_base_M, T_M_target, picture, points_target)[0]
        return pixel_from_camera_point(p_C, intrinsics) - pixels
    r, D_de, J, D_cb, D_mt, D_k = corner_linearisation(
        model, params, T_cam_base, T_M_target, intrinsics, joints, picture, points_target, pixels
    )
    return r, D_de @ J[picture], D_cb[..., TO_GTSAM], D_mt[..., TO_GTSAM], D_k


def _camera_points(T_cam_base, T_base_M, T_M_target, picture, points_target):
    """(p_C (C, 3), w: the corners in {0} (C, 3), p_0M: the platform origins (C, 3))."""
    R_c, t_c = T_cam_base[:3, :3], T_cam_base[:3, 3]
    R_mt, t_mt = T_M_target[:3, :3], T_M_target[:3, 3]
    R_0M, p_0M = T_base_M[picture, :3, :3], T_base_M[picture, :3, 3]
    p_M = points_target @ R_mt.T + t_mt
    w = np.einsum("cij,cj->ci", R_0M, p_M) + p_0M
    return w @ R_c.T + t_c, w, p_0M


def corner_linearisation(
    model: MechanismModel,
    params: np.ndarray,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    intrinsics: np.ndarray,
    joints: np.ndarray,
    picture: np.ndarray,
    points_target: np.ndarray,
    pixels: np.ndarray,
):
    """The corner residuals and every derivative the calibration and its noise model need.

    Same arguments as :func:`corner_residuals`.

    Returns:
        (r (C, 2), D_de (C, 2, 6): d pixel / d de, the platform error [dp; dphi] of the
        corner's picture (base frame), J (N, 6, P): de / d params per picture, D_cam_base
        (C, 2, 6) and D_M_target (C, 2, 6) in the package's [dt; dr] order, D_intrinsics
        (C, 2, 9)).
    """
    T_base_M, J = model.pose_and_jacobian(params, joints)
    p_C, w, p_0M = _camera_points(T_cam_base, T_base_M, T_M_target, picture, points_target)
    uv, D_pix, D_k = pixel_from_camera_point(p_C, intrinsics, jacobians=True)
    R_c = T_cam_base[:3, :3]
    A = D_pix @ R_c  # d pixel / d w, (C, 2, 3)
    D_de = np.concatenate([A, -A @ skew(w - p_0M)], axis=-1)  # (C, 2, 6) over [dp; dphi]
    D_cb = np.concatenate([A, -A @ skew(w)], axis=-1)
    R_ct = R_c @ T_base_M[picture, :3, :3] @ T_M_target[:3, :3]
    B = D_pix @ R_ct
    D_mt = np.concatenate([B, -B @ skew(points_target)], axis=-1)
    return uv - pixels, D_de, J, D_cb, D_mt, D_k


def corner_jacobian(
    model: MechanismModel,
    params: np.ndarray,
    T_cam_base: np.ndarray,
    T_M_target: np.ndarray,
    intrinsics: np.ndarray,
    joints: np.ndarray,
    picture: np.ndarray,
    points_target: np.ndarray,
) -> np.ndarray:
    """d pixel / d [params, T_cam_base, T_M_target] of every corner, pose columns in the
    package's [dt; dr] order (the Fisher information's rows; the Jacobian does not depend on
    the measured pixels). Shape (C, 2, P + 12)."""
    _, D_de, J, D_c, D_h, _ = corner_linearisation(
        model, params, T_cam_base, T_M_target, intrinsics, joints, picture, points_target,
        np.zeros((len(picture), 2)),
    )  # fmt: skip
    return np.concatenate([D_de @ J[picture], D_c, D_h], axis=-1)


class CornerBatch:
    """All corners of all pictures, evaluated together and cached per linearisation point."""

    def __init__(
        self, model, joints, picture, points_target, pixels, intrinsics, refine_intrinsics=False
    ):
        self.model = model
        self.joints = np.asarray(joints, dtype=float)
        self.picture = np.asarray(picture, dtype=int)
        self.points_target = np.asarray(points_target, dtype=float)
        self.pixels = np.asarray(pixels, dtype=float)
        self.intrinsics = np.asarray(intrinsics, dtype=float)
        self.refine_intrinsics = refine_intrinsics
        order = np.argsort(self.picture, kind="stable")
        if np.any(order != np.arange(len(order))):
            raise ValueError("corners must be grouped by picture, in picture order")
        bounds = np.searchsorted(self.picture, np.arange(len(self.joints) + 1))
        self.slices = [slice(bounds[k], bounds[k + 1]) for k in range(len(self.joints))]
        self._key: bytes | None = None
        self._value = None
        self.evaluations = 0

    def evaluate(self, params, T_cam_base, T_M_target, intrinsics):
        key = params.tobytes() + T_cam_base.tobytes() + T_M_target.tobytes() + intrinsics.tobytes()
        if key != self._key:
            self._value = corner_residuals(
                self.model, params, T_cam_base, T_M_target, intrinsics, self.joints,
                self.picture, self.points_target, self.pixels,
            )  # fmt: skip
            self._key = key
            self.evaluations += 1
        return self._value

    def evaluate_values(self, values: gtsam.Values):
        k = values.atVector(keys.INTRINSICS) if self.refine_intrinsics else self.intrinsics
        return self.evaluate(
            keys.parameters_of(values, self.model.n_params),
            values.atPose3(keys.CAM_BASE).matrix(),
            values.atPose3(keys.M_TARGET).matrix(),
            k,
        )

    @property
    def keys(self) -> list[int]:
        base = keys.unknown_keys(self.model.n_params)
        return base + [keys.INTRINSICS] if self.refine_intrinsics else base


def _corner_error(batch: CornerBatch, k: int, this, values, H):
    r, D_p, D_c, D_h, D_k = batch.evaluate_values(values)
    s = batch.slices[k]
    if H is not None:
        m = s.stop - s.start
        blocks = ([D_p] if batch.model.n_params else []) + [D_c, D_h]
        blocks += [D_k] if batch.refine_intrinsics else []
        for slot, D in enumerate(blocks):
            H[slot] = D[s].reshape(2 * m, -1)
    return r[s].reshape(-1)


def corner_factor(batch: CornerBatch, k: int, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """The factor of picture ``k`` (residual dimension 2 x its corner count)."""
    return gtsam.CustomFactor(noise, batch.keys, partial(_corner_error, batch, k))
