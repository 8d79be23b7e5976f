"""spherical_calib: kinematic calibration of a 2-DoF spherical parallel pointing device.

The minimal API of the SPEC (§4)::

    T_0_M = spherical_calib.platform_pose(q, errors=None, geometry=None)   # (..., 4, 4)
    J = spherical_calib.sensitivity(q, errors=None, geometry=None)         # (..., 6, 14)

``q`` has shape (..., 2) in rad; ``errors`` is a 14-vector in the order of
:data:`PARAMETER_NAMES` (rad and m) or a mapping from those names.
"""

from spherical_calib.exceptions import ConvergenceError, InputError, KinematicsError
from spherical_calib.kinematics import (
    PARAMETER_NAMES,
    ErrorParameters,
    Geometry,
    identifiability,
    inverse_kinematics,
    load_geometry,
    passive_joints,
    platform_pose,
    pointing_direction,
    save_geometry,
    sensitivity,
)

__version__ = "0.1.0"

__all__ = [
    "PARAMETER_NAMES",
    "ConvergenceError",
    "ErrorParameters",
    "Geometry",
    "InputError",
    "KinematicsError",
    "identifiability",
    "inverse_kinematics",
    "load_geometry",
    "passive_joints",
    "platform_pose",
    "pointing_direction",
    "save_geometry",
    "sensitivity",
]
