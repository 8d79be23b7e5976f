"""Kinematics of the spherical five-bar with errors (numpy only).

D-H geometry and the 14 errors, loop closure, forward and nominal inverse kinematics, the 6x14
sensitivity matrix, the observation model and identifiability.
"""

from spherical_calib.kinematics.closure import Chain, passive_joints, platform_pose, solve_loop
from spherical_calib.kinematics.geometry import (
    N_ERRORS,
    PARAMETER_NAMES,
    ErrorParameters,
    Geometry,
    load_geometry,
    save_geometry,
)
from spherical_calib.kinematics.identifiability import IdentifiabilityReport, identifiability
from spherical_calib.kinematics.ik import inverse_kinematics, pointing_direction
from spherical_calib.kinematics.sensitivity import pose_and_sensitivity, sensitivity

__all__ = [
    "N_ERRORS",
    "PARAMETER_NAMES",
    "Chain",
    "ErrorParameters",
    "Geometry",
    "IdentifiabilityReport",
    "identifiability",
    "inverse_kinematics",
    "load_geometry",
    "passive_joints",
    "platform_pose",
    "pointing_direction",
    "pose_and_sensitivity",
    "save_geometry",
    "sensitivity",
    "solve_loop",
]
