"""spherical_calib: kinematic calibration of a 2-DoF spherical parallel pointing device.

The minimal API of the SPEC (§4)::

    T_0_M = spherical_calib.platform_pose(q, errors=None, geometry=None)   # (..., 4, 4)
    J = spherical_calib.sensitivity(q, errors=None, geometry=None)         # (..., 6, 14)

``q`` has shape (..., 2) in rad; ``errors`` is a 14-vector in the order of
:data:`PARAMETER_NAMES` (rad and m) or a mapping from those names.

Other mechanisms (SPEC §5): :func:`load_mechanism` reads a mechanism TOML into a
:class:`Mechanism` (:class:`FiveBar`, :class:`SerialChain`, :class:`KnownPoses`). The entry
points that read files are in :mod:`spherical_calib.api` (``calibrate``, ``calibrate_dataset``).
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
from spherical_calib.kinematics.mechanism import (
    FiveBar,
    KnownPoses,
    Mechanism,
    load_mechanism,
    mechanism_from_dict,
)
from spherical_calib.kinematics.serial import SerialChain

__version__ = "0.1.0"

__all__ = [
    "PARAMETER_NAMES",
    "ConvergenceError",
    "ErrorParameters",
    "FiveBar",
    "Geometry",
    "InputError",
    "KinematicsError",
    "KnownPoses",
    "Mechanism",
    "SerialChain",
    "identifiability",
    "inverse_kinematics",
    "load_geometry",
    "load_mechanism",
    "mechanism_from_dict",
    "passive_joints",
    "platform_pose",
    "pointing_direction",
    "save_geometry",
    "sensitivity",
]
