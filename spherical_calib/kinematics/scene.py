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
