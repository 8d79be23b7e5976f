"""Simulated devices and pose observations (numpy): the truth behind tests, demo and studies.

Noise follows SPEC §2.1: t_meas = t + n_t, R_meas = Exp(n_r) R, n ~ N(0, sigma^2 I), camera
frame. Gross outliers replace a row's pose error by one of millimetre and degree size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spherical_calib.kinematics.closure import platform_pose
from spherical_calib.kinematics.geometry import IS_LENGTH, ErrorParameters, Geometry
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.kinematics.mechanism import FiveBar, Mechanism, Parameters
from spherical_calib.kinematics.observation import predict
from spherical_calib.kinematics.rig import pointed_axis_M, pose_keys, user_poses
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target
from spherical_calib.measurements import Observations


@dataclass(frozen=True)
class Device:
    """A simulated device and scene: the truth.

    Attributes:
        errors: True errors (the five-bar's ErrorParameters, or any mechanism's Parameters).
        T_cam_base: True T_C_0 (4, 4). T_M_target: true T_M_T (4, 4). With the camera on the
            platform (``mechanism`` a CameraOnPlatform) they are the chain's T_C_M and T_0_T
            (:mod:`~spherical_calib.kinematics.rig`; :attr:`user_poses` names them).
        geometry: The five-bar's nominal geometry (when ``mechanism`` is None).
        mechanism: Another mechanism (SPEC §5) whose parameters ``errors`` are.
    """

    errors: ErrorParameters | Parameters
    T_cam_base: np.ndarray = field(default_factory=default_T_cam_base)
    T_M_target: np.ndarray = field(default_factory=default_T_M_target)
    geometry: Geometry = field(default_factory=Geometry.nominal)
    mechanism: Mechanism | None = None

    @property
    def model(self) -> Mechanism:
        """The nominal mechanism (the five-bar of ``geometry`` unless another is given)."""
        return FiveBar(self.geometry) if self.mechanism is None else self.mechanism

    @property
    def user_poses(self) -> tuple[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
        """((name, name), (pose, pose)): the two placement poses as the rig names them
        (``T_cam_base``, ``T_M_target`` or, camera on the platform, ``T_M_cam``,
        ``T_base_target``; SPEC §9.1). ``T_cam_base`` and ``T_M_target`` are the chain's."""
        return pose_keys(self.model), user_poses(self.model, self.T_cam_base, self.T_M_target)

    @property
    def pointed_axis_M(self) -> np.ndarray | None:
        """The axis the device points, in {M}: None for the platform axis z_M (a fixed
        camera), the camera's optical axis R_M_C e_z with the camera on the platform."""
        return pointed_axis_M(self.model, self.T_cam_base)

    def T_cam_target(self, q: np.ndarray) -> np.ndarray:
        """Noise-free T_C_T at joints q (N, J) -> (N, 4, 4)."""
        if self.mechanism is None:
            T_base_M = platform_pose(q, self.errors, self.geometry)
        else:
            T_base_M = self.mechanism.pose_and_jacobian(self.errors.vector, np.asarray(q))[0]
        return predict(self.T_cam_base, T_base_M, self.T_M_target)


def random_errors(rng: np.random.Generator, length_m: float = 3e-4, angle_deg: float = 0.3):
    """Realistic manufacturing errors: normal with std length_m / angle_deg (SPEC order)."""
    scale = np.where(IS_LENGTH, length_m, np.radians(angle_deg))
    return ErrorParameters(rng.normal(0.0, 1.0, 14) * scale)


def random_parameters(mechanism: Mechanism, rng: np.random.Generator, length_m: float = 3e-4,
                      angle_deg: float = 0.3) -> Parameters:  # fmt: skip
    """Errors of any mechanism: normal with std length_m / angle_deg."""
    scale = np.where(mechanism.parameter_is_length, length_m, np.radians(angle_deg))
    names = tuple(mechanism.parameter_names)
    return Parameters(names, rng.normal(0.0, 1.0, len(names)) * scale)


def random_device(rng: np.random.Generator, length_m: float = 3e-4, angle_deg: float = 0.3,
                  scene_jitter: float = 0.0) -> Device:  # fmt: skip
    """A device with random errors in the default scene (optionally jittered by
    ``scene_jitter`` rad / 10 x scene_jitter m... small random changes of both poses)."""
    X, Y = default_T_cam_base(), default_T_M_target()
    if scene_jitter:
        X = X @ make_pose(
            so3_exp(rng.normal(0, scene_jitter, 3)), rng.normal(0, scene_jitter * 1e-2, 3)
        )
        Y = Y @ make_pose(
            so3_exp(rng.normal(0, scene_jitter, 3)), rng.normal(0, scene_jitter * 1e-2, 3)
        )
    return Device(random_errors(rng, length_m, angle_deg), X, Y)


def add_pose_noise(T: np.ndarray, sigma_t, sigma_r, rng: np.random.Generator) -> np.ndarray:
    """Noisy copies of poses (N, 4, 4): t + n_t, Exp(n_r) R (camera frame, SPEC §2.1)."""
    n = len(T)
    st = np.broadcast_to(np.asarray(sigma_t, float), (n,))[:, None]
    sr = np.broadcast_to(np.asarray(sigma_r, float), (n,))[:, None]
    nt = rng.normal(size=(n, 3)) * st
    nr = rng.normal(size=(n, 3)) * sr
    return make_pose(so3_exp(nr) @ T[:, :3, :3], T[:, :3, 3] + nt)


def add_outliers(T: np.ndarray, rows, rng: np.random.Generator, size_m: float = 2e-3,
                 size_deg: float = 1.0) -> np.ndarray:  # fmt: skip
    """Replace the given rows by gross errors: a few mm and about a degree, random directions."""
    T = T.copy()
    for k in np.asarray(rows, dtype=int):
        dt = rng.normal(size=3)
        dr = rng.normal(size=3)
        dt *= size_m * rng.uniform(0.5, 1.5) / np.linalg.norm(dt)
        dr *= np.radians(size_deg) * rng.uniform(0.5, 1.5) / np.linalg.norm(dr)
        T[k] = make_pose(so3_exp(dr) @ T[k, :3, :3], T[k, :3, 3] + dt)
    return T


def simulate_observations(
    device: Device,
    q: np.ndarray,
    sigma_t: float,
    sigma_r: float,
    rng: np.random.Generator,
    n_outliers: int = 0,
) -> tuple[Observations, np.ndarray]:
    """Noisy pose observations of a device; returns (observations, outlier rows)."""
    T = add_pose_noise(device.T_cam_target(q), sigma_t, sigma_r, rng)
    rows = (
        np.sort(rng.choice(len(q), n_outliers, replace=False)) if n_outliers else np.zeros(0, int)
    )
    T = add_outliers(T, rows, rng)
    return Observations.from_arrays(q, T, sigma_t, sigma_r,
                                    joint_names=device.model.joint_names), rows  # fmt: skip
