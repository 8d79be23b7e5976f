"""The rig: where the camera is (SPEC §9.1), folded into the mechanism every layer takes.

Two rigs observe the same device:

- ``fixed`` (SPEC §1.3, the default): a fixed camera sees a target on the platform,
  ``T_C_T(k) = T_C_0 · T_0_M(q_k) · T_M_T``; unknowns ``T_cam_base`` and ``T_M_target``;
- ``platform``: the camera rides the platform and sees a target fixed in the base frame,
  ``T_C_T(k) = T_M_C⁻¹ · T_0_M(q_k)⁻¹ · T_0_T``; unknowns ``T_M_cam`` = T_M_C and
  ``T_base_target`` = T_0_T.

**One chain for both.** Every layer above kinematics models a picture as the chain
``T_C_T = X · P(q) · Y``: a pose X on the camera's side, the mechanism's pose P(q) and its
parameter Jacobian, a pose Y on the target's side (the factors, both calibration methods, the
closed-form start, identifiability, the noise model, validation, planning and the renderer's
scenes). The platform rig is that chain with P(q) = T_M_0(q) = T_0_M(q)⁻¹, X = T_C_M and
Y = T_0_T. :class:`CameraOnPlatform` is the device seen so: a :class:`Mechanism` whose
``pose_and_jacobian`` returns T_M_0 and its Jacobian in the SPEC §1.4 convention (the change
of the origin of {0} and the small rotation, both in {M}). So the rig is resolved once, where
the mechanism is (its file's ``[rig]`` table or ``--camera-on``), and nothing below needs a
special case: with X = T_C_M fixed on the platform and Y = T_0_T fixed in the world, the
closed-form start is the eye-in-hand AX = ZB, identifiability finds what T_M_cam and
T_base_target absorb, and the first-order method's linear update de = J dλ is this chain's.

**The inverse's Jacobian.** With T_0_M = (R, p) and its first-order change p + dp,
Exp(dφ) R (SPEC §1.4), the inverse T_M_0 = (Rᵀ, -Rᵀ p) changes by

    dp' = -Rᵀ dp - Rᵀ [p]x dφ,        dφ' = -Rᵀ dφ

(``test_camera_on_platform_jacobian``: against central differences).

**The names users see.** The chain's X is T_C_M; users and result.json speak of its inverse
T_M_cam, with its own body-frame tangent (``T_M_cam.tx`` ... ``rz``): :func:`user_poses` and
:func:`user_tangent_map` convert at the edge (io, report), nowhere else.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from spherical_calib.kinematics.lie import pose_inverse, skew
from spherical_calib.kinematics.observation import POSE_TANGENT

#: The rigs of SPEC §9.1.
RIGS: tuple[str, ...] = ("fixed", "platform")
#: The two unknown poses' names, by rig: (camera side, target side), as in result.json.
POSE_KEYS: dict[str, tuple[str, str]] = {
    "fixed": ("T_cam_base", "T_M_target"),
    "platform": ("T_M_cam", "T_base_target"),
}

#: Every pose name a result or a scene may hold, in display order.
ALL_POSE_KEYS: tuple[str, ...] = POSE_KEYS["fixed"] + POSE_KEYS["platform"]


def rig_of(mechanism) -> str:
    """``"fixed"`` or ``"platform"``: the rig a mechanism is observed in."""
    return getattr(mechanism, "rig", "fixed")


def device_of(mechanism):
    """The device itself, without the rig (the mechanism a ``[mechanism]`` table describes)."""
    return mechanism.device if isinstance(mechanism, CameraOnPlatform) else mechanism


def with_rig(mechanism, rig: str):
    """The device observed in ``rig`` (``"fixed"`` or ``"platform"``).

    Raises:
        ValueError: an unknown rig.
    """
    if rig not in RIGS:
        raise ValueError(f"unknown rig {rig!r}; choose from {', '.join(RIGS)}")
    device = device_of(mechanism)
    return CameraOnPlatform(device) if rig == "platform" else device


#: The chain's poses X and Y by rig, as the calibration layer's covariance names them: for the
#: camera on the platform X is T_C_M, named ``T_cam_M`` (result.json speaks of its inverse).
CHAIN_POSE_NAMES: dict[str, tuple[str, str]] = {
    "fixed": ("T_cam_base", "T_M_target"),
    "platform": ("T_cam_M", "T_base_target"),
}


def chain_tangent_names(mechanism) -> tuple[str, ...]:
    """The twelve tangent names of the chain's X and Y (the calibration layer's covariance)."""
    a, b = CHAIN_POSE_NAMES[rig_of(mechanism)]
    return tuple(f"{a}.{c}" for c in POSE_TANGENT) + tuple(f"{b}.{c}" for c in POSE_TANGENT)


def pose_keys(mechanism) -> tuple[str, str]:
    """(camera-side, target-side) pose names of the mechanism's rig (SPEC §9.1)."""
    return POSE_KEYS[rig_of(mechanism)]


def pose_tangent_names(mechanism) -> tuple[str, ...]:
    """The twelve pose tangent names of result.json's covariance order, by rig."""
    a, b = pose_keys(mechanism)
    return tuple(f"{a}.{c}" for c in POSE_TANGENT) + tuple(f"{b}.{c}" for c in POSE_TANGENT)


def user_poses(mechanism, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The chain's (X, Y) as users name them: (T_cam_base, T_M_target) or
    (T_M_cam, T_base_target). Their own inverse: :func:`chain_poses`."""
    if rig_of(mechanism) == "platform":
        return pose_inverse(np.asarray(X, float)), np.asarray(Y, float)
    return np.asarray(X, float), np.asarray(Y, float)


def chain_poses(mechanism, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The chain's (X, Y) from the user's poses (the inverse of :func:`user_poses`)."""
    return user_poses(mechanism, A, B)  # inverting X is its own inverse


def inverse_tangent_map(T: np.ndarray) -> np.ndarray:
    """The 6x6 map of a body-frame tangent [dt; dr] of T (R = R̂ Exp(dr), t = t̂ + R̂ dt) to
    that of T⁻¹, to first order: ``[dt'; dr'] = M [dt; dr]``, M = [[-R, -[t]x R], [0, -R]].
    M is its own inverse when applied at T and then at T⁻¹."""
    R, t = T[:3, :3], T[:3, 3]
    M = np.zeros((6, 6))
    M[:3, :3] = -R
    M[:3, 3:] = -skew(t) @ R
    M[3:, 3:] = -R
    return M


def user_tangent_map(mechanism, X: np.ndarray) -> np.ndarray:
    """The 12x12 map of the chain's pose tangents (X, Y) to the user's (SPEC §9.1 names):
    the identity for the fixed rig; for the platform rig X = T_C_M's tangent becomes T_M_cam's.
    """
    L = np.eye(12)
    if rig_of(mechanism) == "platform":
        L[:6, :6] = inverse_tangent_map(np.asarray(X, float))
    return L


def covariance_to_user(mechanism, covariance: np.ndarray, X: np.ndarray) -> np.ndarray:
    """A (P+12)^2 covariance over the chain's unknowns as the rig names them (and back: the
    same map at the user's pose, X's inverse, undoes it)."""
    P = covariance.shape[0] - 12
    L = np.eye(P + 12)
    L[P:, P:] = user_tangent_map(mechanism, X)
    return L @ covariance @ L.T


def rows_to_user(mechanism, rows: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Rows (P+12, m) over the chain's unknowns, e.g. a cross-covariance, as the rig names them
    (and back, as :func:`covariance_to_user`)."""
    out = np.array(rows, dtype=float)
    out[-12:] = user_tangent_map(mechanism, X) @ out[-12:]
    return out


def pointed_axis_M(mechanism, X: np.ndarray) -> np.ndarray | None:
    """The axis a pointing device points, in {M}: None (the platform axis z_M) for the fixed
    rig; with the camera on the platform, its optical axis z_C = R_M_C e_z, from the chain's
    X = T_C_M. Shape (3,)."""
    if rig_of(mechanism) != "platform":
        return None
    return np.asarray(X, float)[2, :3].copy()  # R_M_C e_z = (R_C_M)^T e_z: X's third row


def pointed_direction(mechanism, X: np.ndarray, P: np.ndarray) -> np.ndarray:
    """The pointed axis in {0} (..., 3) from the chain's X and the mechanism's pose P(q)
    (..., 4, 4): z of T_0_M = P for the fixed rig; with the camera on the platform, the
    camera's optical axis z of T_0_C = P⁻¹ X⁻¹ (P = T_M_0, X = T_C_M)."""
    if rig_of(mechanism) != "platform":
        return P[..., :3, 2]
    T_base_cam = pose_inverse(P) @ pose_inverse(np.asarray(X, float))
    return T_base_cam[..., :3, 2]


def device_pose(mechanism, P: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_0_M (..., 4, 4) and its Jacobian (..., 6, P) in the base frame (SPEC §1.4) from the
    chain's pose P(q) and Jacobian: themselves for the fixed rig, their inverse (P = T_M_0)
    with the camera on the platform (the map of :func:`inverse_twist_map` is an involution)."""
    if rig_of(mechanism) != "platform":
        return P, J
    return pose_inverse(P), inverse_twist_map(P) @ J


def parse_rig_table(table, source: str) -> str:
    """The rig of a mechanism file's ``[rig]`` table (``camera = "fixed" | "platform"``).

    Raises:
        ValueError: not a table, an unknown key, or an unknown rig (the caller names the file).
    """
    if not isinstance(table, Mapping):
        raise ValueError('[rig] must be a table: [rig] camera = "fixed" | "platform"')
    unknown = sorted(set(table) - {"camera"})
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(unknown)} in [rig]; known: camera")
    camera = table.get("camera", "fixed")
    if camera not in RIGS:
        raise ValueError(f"[rig] camera = {camera!r}; choose from {', '.join(RIGS)}")
    return str(camera)


@dataclass(frozen=True)
class CameraOnPlatform:
    """A device whose camera rides its platform (SPEC §9.1 ``platform``), as the chain sees it.

    It is a :class:`~spherical_calib.kinematics.mechanism.Mechanism` with the device's
    parameters, joints and limits, whose platform pose is T_M_0 = T_0_M⁻¹ (module docstring).

    Attributes:
        device: The device itself (five-bar, serial chain or known poses).
    """

    device: object

    rig = "platform"

    # ---- the device's description, unchanged --------------------------------------------------
    @property
    def kind(self) -> str:
        return self.device.kind

    @property
    def name(self) -> str:
        return self.device.name

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.device.parameter_names

    @property
    def parameter_is_length(self) -> np.ndarray:
        return self.device.parameter_is_length

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.device.joint_names

    @property
    def joint_is_angle(self) -> np.ndarray:
        return self.device.joint_is_angle

    @property
    def joint_limits(self):
        return self.device.joint_limits

    @property
    def is_pointing(self) -> bool:
        return self.device.is_pointing

    @property
    def joint_parameter_index(self) -> tuple[int, ...]:
        return self.device.joint_parameter_index

    @property
    def n_params(self) -> int:
        return self.device.n_params

    @property
    def geometry(self):
        """The five-bar's geometry (None for other devices)."""
        return getattr(self.device, "geometry", None)

    def within_limits(self, joints, slack: float = 0.0) -> np.ndarray:
        return self.device.within_limits(joints, slack)

    def workspace_grid(self, n: int) -> np.ndarray:
        return self.device.workspace_grid(n)

    # ---- what the camera on the platform sees ----------------------------------------------------
    def pose_and_jacobian(self, params, joints):
        """T_M_0 (N, 4, 4) and its Jacobian (N, 6, P) in the SPEC §1.4 convention."""
        T, J = self.device.pose_and_jacobian(params, joints)
        return pose_inverse(T), inverse_twist_map(T) @ J

    def with_parameters(self, params) -> CameraOnPlatform:
        return CameraOnPlatform(self.device.with_parameters(params))

    def to_toml_dict(self) -> dict:
        out = dict(self.device.to_toml_dict())
        out["rig"] = {"camera": "platform"}
        return out


def inverse_twist_map(T: np.ndarray) -> np.ndarray:
    """(..., 6, 6): the SPEC §1.4 twist [dp; dφ] of T_0_M to that of its inverse T_M_0,
    [[-Rᵀ, -Rᵀ [p]x], [0, -Rᵀ]] (module docstring)."""
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = -Rt
    out[..., :3, 3:] = -Rt @ skew(T[..., :3, 3])
    out[..., 3:, 3:] = -Rt
    return out


__all__ = [
    "ALL_POSE_KEYS",
    "CHAIN_POSE_NAMES",
    "chain_tangent_names",
    "POSE_KEYS",
    "RIGS",
    "CameraOnPlatform",
    "chain_poses",
    "covariance_to_user",
    "device_of",
    "device_pose",
    "inverse_tangent_map",
    "inverse_twist_map",
    "parse_rig_table",
    "pointed_axis_M",
    "pointed_direction",
    "pose_keys",
    "pose_tangent_names",
    "rig_of",
    "user_poses",
    "user_tangent_map",
    "with_rig",
]
