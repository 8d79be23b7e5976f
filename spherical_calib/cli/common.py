"""Options several commands share: which mechanism (SPEC §5)."""

from __future__ import annotations

import argparse

from spherical_calib.exceptions import InputError


def add_mechanism_options(group) -> None:
    """``--mechanism FILE`` (any mechanism, SPEC §5) and ``--geometry TOML`` (the five-bar's
    D-H table), at most one of them."""
    group.add_argument("--mechanism", metavar="FILE",
                       help="mechanism TOML (SPEC §5: five-bar, serial chain or known platform "
                       "poses; default the built-in five-bar)")  # fmt: skip
    group.add_argument("--geometry", metavar="TOML",
                       help="the five-bar's nominal geometry (default built-in)")  # fmt: skip


def mechanism_from_args(args: argparse.Namespace):
    """The mechanism of ``--mechanism`` / ``--geometry`` (None: the built-in five-bar)."""
    from spherical_calib.kinematics.geometry import load_geometry
    from spherical_calib.kinematics.mechanism import FiveBar, load_mechanism

    mechanism = getattr(args, "mechanism", None)
    geometry = getattr(args, "geometry", None)
    if mechanism and geometry:
        raise InputError("give --mechanism or --geometry, not both (a five-bar mechanism TOML "
                         "holds its geometry)")  # fmt: skip
    if mechanism:
        return load_mechanism(mechanism)
    if geometry:
        return FiveBar(load_geometry(geometry))
    return None
