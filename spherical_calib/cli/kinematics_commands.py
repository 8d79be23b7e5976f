"""``spherical-calib identifiability``: how well a set of poses determines the 26 unknowns."""

from __future__ import annotations

import argparse
import json

from spherical_calib.kinematics import identifiability, load_geometry
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target, workspace_grid


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identifiability",
        help="singular values, weakest combinations and correlations for a set of poses",
        description="Identifiability of the 14 errors, T_cam_base and T_M_target from camera "
        "pose observations at the given joint poses (default: a grid over the workspace), "
        "in the default scene (camera 0.25 m from the device).",
    )
    p.add_argument("--poses", metavar="CSV", help="CSV with q1,q5 columns (rad), e.g. joints.csv")
    p.add_argument("--grid", type=int, default=8, metavar="N", help="N x N grid (default 8)")
    p.add_argument("--range-deg", type=float, default=40.0, help="grid half range (default 40)")
    p.add_argument(
        "--sigma-t",
        type=float,
        default=20e-6,
        metavar="M",
        help="translation noise std in m (default 2e-5)",
    )
    p.add_argument(
        "--sigma-r",
        type=float,
        default=1e-4,
        metavar="RAD",
        help="rotation noise std in rad (default 1e-4)",
    )
    p.add_argument("--geometry", metavar="TOML", help="nominal geometry (default: built-in)")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from spherical_calib.io.joints import read_joint_columns

    geometry = load_geometry(args.geometry) if args.geometry else None
    q = read_joint_columns(args.poses) if args.poses else workspace_grid(args.grid, args.range_deg)
    report = identifiability(
        q, default_T_cam_base(), default_T_M_target(), geometry=geometry,
        sigma_t=args.sigma_t, sigma_r=args.sigma_r,
    )  # fmt: skip
    if args.json:
        print(json.dumps({
            "names": report.names,
            "singular_values": report.singular_values.tolist(),
            "condition_number": report.condition_number,
            "rank": report.rank,
            "weakest": [{"singular_value": c.singular_value, "terms": dict(c.terms)}
                        for c in report.weakest],
            "crb_sigma": dict(zip(report.names, report.crb_sigma.tolist(), strict=True)),
            "correlations": [list(c) for c in report.correlations],
        }, indent=2))  # fmt: skip
    else:
        print(report.table())
    return 0
