"""The default measurement scene: where the camera and the target sit (SPEC §1.3 frames).

At home (q = 0) the platform axis z_M points along -x of the base. The camera stands
``distance_m`` away on that axis and looks back at the spherical centre O (z_C = +x_0, image
"up" = +z_0); the target faces the camera (z_T = z_C, OpenCV's board frame points into the
board), centred on the platform axis ``standoff_m`` out from O. A small fixed rotation keeps
the scene away from exact alignments.
"""

from __future__ import annotations

import numpy as np

from spherical_calib.kinematics.lie import make_pose, pose_inverse, so3_exp


def default_T_cam_base(distance_m: float = 0.25) -> np.ndarray:
    """T_C_0 of the default scene (camera ``distance_m`` from O, looking at it). (4, 4)."""
    R_base_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R_base_cam = so3_exp(np.array([0.02, -0.03, 0.01])) @ R_base_cam
    p_base_cam = np.array([-distance_m, 0.004, -0.003])
    return pose_inverse(make_pose(R_base_cam, p_base_cam))


def default_T_M_target(
    board_size_m: tuple[float, float] = (0.032, 0.024), standoff_m: float = 0.012
) -> np.ndarray:
    """T_M_T of the default scene: the board centred on the platform axis, facing the camera.

    Args:
        board_size_m: Board width (x) and height (y) in m, to centre it on the axis.
        standoff_m: Distance of the board plane from O along z_M, m.
    """
    # z_T = -z_M (the board faces out along +z_M towards the camera, its normal points in).
    R_M_T = so3_exp(np.array([0.01, 0.015, -0.02])) @ np.diag([1.0, -1.0, -1.0])
    centre_T = np.array([board_size_m[0] / 2, board_size_m[1] / 2, 0.0])
    p_M_T = np.array([0.0007, -0.0005, standoff_m]) - R_M_T @ centre_T
    return make_pose(R_M_T, p_M_T)


def workspace_grid(n: int = 8, half_range_deg: float = 40.0) -> np.ndarray:
    """An n x n grid of (q1, q5) over +-half_range_deg, rad. Shape (n * n, 2)."""
    g = np.radians(np.linspace(-half_range_deg, half_range_deg, n))
    return np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)


def joint_grid(mechanism, n: int, half_range_deg: float = 30.0, half_range_m: float = 0.05):
    """An n-per-joint grid around the zero reading: +-half_range_deg on revolute joints,
    +-half_range_m on prismatic ones, clipped to the joint limits. Shape (n**J, J)."""
    limits = mechanism.joint_limits
    half = np.where(mechanism.joint_is_angle, np.radians(half_range_deg), half_range_m)
    lo = np.maximum(-half, limits[:, 0])
    hi = np.minimum(half, limits[:, 1])
    axes = [np.linspace(a, b, n) for a, b in zip(lo, hi, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(limits))


def scene_facing(
    T_base_M: np.ndarray,
    board_size_m: tuple[float, float],
    focal_px: float,
    image_width_px: float,
    fill: float = 0.35,
    standoff_m: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """A placement that sees a board carried by any mechanism: (T_cam_base, T_M_target).

    The board is centred on the platform's z axis, ``standoff_m`` out, facing along +z_M (as in
    the five-bar's default scene); the camera looks at the mean board centre over the poses,
    from along the mean platform axis, at the distance where the board spans ``fill`` of the
    image width, or farther where the boards' spread over the poses needs it (every board
    within 80% of the half width from the image centre).

    Args:
        T_base_M: The platform poses the pictures will be taken at (N, 4, 4).
        board_size_m: Board width and height, m. focal_px, image_width_px: the camera.
    """
    R_M_T = np.diag([1.0, -1.0, -1.0])
    centre_T = np.array([board_size_m[0] / 2, board_size_m[1] / 2, 0.0])
    T_M_target = make_pose(R_M_T, np.array([0.0, 0.0, standoff_m]) - R_M_T @ centre_T)
    centres = T_base_M[:, :3, :3] @ np.array([0.0, 0.0, standoff_m]) + T_base_M[:, :3, 3]
    c = centres.mean(axis=0)
    z = T_base_M[:, :3, 2].mean(axis=0)
    z /= np.linalg.norm(z)
    lateral = centres - c - np.outer((centres - c) @ z, z)
    reach = np.max(np.linalg.norm(lateral, axis=-1)) + 0.5 * np.hypot(*board_size_m)
    distance = max(focal_px * board_size_m[0] / (fill * image_width_px),
                   focal_px * reach / (0.8 * image_width_px / 2))  # fmt: skip
    z_cam = -z
    helper = np.array([0.0, 0.0, 1.0]) if abs(z_cam[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x_cam = np.cross(helper, z_cam)
    x_cam /= np.linalg.norm(x_cam)
    y_cam = np.cross(z_cam, x_cam)
    T_base_cam = make_pose(np.stack([x_cam, y_cam, z_cam], axis=1), c + distance * z)
    return pose_inverse(T_base_cam), T_M_target


# ---- the camera on the platform (SPEC §9.1) ---------------------------------------------------
#: Distance of the fixed board from the platform's camera at home in the default scene, m.
PLATFORM_BOARD_DISTANCE_M = 0.45


def default_T_M_cam(standoff_m: float = 0.015) -> np.ndarray:
    """T_M_C of the default camera-on-platform scene: the camera ``standoff_m`` out along the
    platform axis z_M, looking along it (z_C = z_M, a small fixed rotation off exact
    alignment). (4, 4)."""
    R_M_C = so3_exp(np.array([0.012, -0.009, 0.02]))
    return make_pose(R_M_C, np.array([0.0006, -0.0004, standoff_m]))


def default_T_base_target(
    T_base_M_home: np.ndarray,
    T_M_cam: np.ndarray,
    board_size_m: tuple[float, float],
    distance_m: float = PLATFORM_BOARD_DISTANCE_M,
) -> np.ndarray:
    """T_0_T of the default camera-on-platform scene: the board fixed in the world, centred on
    the camera's optical axis at home (q = 0) ``distance_m`` in front of the camera, facing it
    (z_T = z_C: OpenCV's board frame points into the board), turned by a small fixed rotation.

    Args:
        T_base_M_home: T_0_M at home (4, 4). T_M_cam: T_M_C (4, 4).
        board_size_m: Board width (x) and height (y), m. distance_m: camera to board, m.
    """
    T_base_cam = T_base_M_home @ T_M_cam
    R = T_base_cam[:3, :3] @ so3_exp(np.array([-0.03, 0.025, 0.015]))
    centre = T_base_cam[:3, 3] + distance_m * T_base_cam[:3, 2]
    corner = centre - R @ np.array([board_size_m[0] / 2, board_size_m[1] / 2, 0.0])
    return make_pose(R, corner)


def default_platform_placement(
    mechanism,
    board_size_m: tuple[float, float],
    T_M_cam: np.ndarray | None = None,
    distance_m: float = PLATFORM_BOARD_DISTANCE_M,
) -> tuple[np.ndarray, np.ndarray]:
    """The chain's (X, Y) of the default camera-on-platform scene for any device: the camera
    on its platform (:func:`default_T_M_cam` unless given) looking at a board fixed
    ``distance_m`` ahead of it at home (q = 0), :func:`default_T_base_target`. Returns
    (T_C_M, T_0_T), the chain's poses (:mod:`~spherical_calib.kinematics.rig`)."""
    from spherical_calib.kinematics.rig import chain_poses, device_of, with_rig

    device = device_of(mechanism)
    T_M_cam = default_T_M_cam() if T_M_cam is None else np.asarray(T_M_cam, float)
    home = np.zeros((1, len(device.joint_names)))
    T_home = device.pose_and_jacobian(np.zeros(device.n_params), home)[0][0]
    T_base_target = default_T_base_target(T_home, T_M_cam, board_size_m, distance_m)
    return chain_poses(with_rig(device, "platform"), T_M_cam, T_base_target)
