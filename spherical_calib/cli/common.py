"""Options several commands share: which mechanism (SPEC §5) and which rig (SPEC §9.1).

The mechanism and the rig are resolved once, here, at the command's boundary, into the one
:class:`~spherical_calib.kinematics.mechanism.Mechanism` every layer below takes (with the
camera on the platform, the device as that camera sees it:
:class:`~spherical_calib.kinematics.rig.CameraOnPlatform`).
"""

from __future__ import annotations

import argparse

from spherical_calib.exceptions import InputError


def add_mechanism_options(group) -> None:
    """``--mechanism FILE`` (any mechanism, SPEC §5), ``--geometry TOML`` (the five-bar's
    D-H table; at most one of the two) and ``--camera-on fixed|platform`` (SPEC §9.1)."""
    group.add_argument("--mechanism", metavar="FILE",
                       help="mechanism TOML (SPEC §5: five-bar, serial chain or known platform "
                       "poses, and its [rig]; default the built-in five-bar)")  # fmt: skip
    group.add_argument("--geometry", metavar="TOML",
                       help="the five-bar's nominal geometry (default built-in)")  # fmt: skip
    add_rig_option(group)


def add_rig_option(group) -> None:
    """``--camera-on fixed|platform`` (SPEC §9.1; wins over the mechanism file's [rig])."""
    group.add_argument("--camera-on", choices=("fixed", "platform"), default=None,
                       help="where the camera is: 'fixed' (it sees a target on the platform; "
                       "the default) or 'platform' (it rides the platform and sees a fixed "
                       "target); wins over the mechanism file's [rig]")  # fmt: skip


def mechanism_from_args(args: argparse.Namespace):
    """The mechanism of ``--mechanism`` / ``--geometry`` in the rig of ``--camera-on``.

    Args:
        args: The parsed arguments.

    Returns:
        The mechanism every layer takes (the built-in five-bar when no file is given).
    """
    from spherical_calib.kinematics.geometry import load_geometry
    from spherical_calib.kinematics.mechanism import FiveBar, load_mechanism
    from spherical_calib.kinematics.rig import with_rig

    mechanism = getattr(args, "mechanism", None)
    geometry = getattr(args, "geometry", None)
    if mechanism and geometry:
        raise InputError("give --mechanism or --geometry, not both (a five-bar mechanism TOML "
                         "holds its geometry)")  # fmt: skip
    if mechanism:
        mech = load_mechanism(mechanism)
    elif geometry:
        mech = FiveBar(load_geometry(geometry))
    else:
        mech = FiveBar()
    rig = getattr(args, "camera_on", None)
    return mech if rig is None else with_rig(mech, rig)
