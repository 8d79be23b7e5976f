"""``spherical-calib calibrate``: estimate the errors from observations (or a DATASET)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.geometry import PARAMETER_NAMES


def parse_prior_sigma(text: str | None) -> dict[str, float]:
    """'dd1=1e-4,dd5=2e-4' -> {name: sigma}; a bare number applies to all 14 (m or rad)."""
    if not text:
        return {}
    out: dict[str, float] = {}
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        name, sep, value = part.partition("=")
        if not sep:
            name, value = "", name
        try:
            sigma = float(value)
        except ValueError:
            raise InputError(f"--prior-sigma: {part!r} is not NAME=SIGMA or SIGMA") from None
        for n in [name.strip()] if name.strip() else PARAMETER_NAMES:
            out[n] = sigma
    return out


def add_calibration_options(p: argparse.ArgumentParser) -> None:
    """The options calibrate and demo share."""
    g = p.add_argument_group("estimation")
    g.add_argument(
        "--method",
        choices=("factor-graph", "first-order"),
        default="factor-graph",
        help="estimator (default factor-graph)",
    )
    g.add_argument(
        "--sigma-t",
        type=float,
        metavar="M",
        help="translation noise std in m where rows give none (default 2e-5)",
    )
    g.add_argument(
        "--sigma-r",
        type=float,
        metavar="RAD",
        help="rotation noise std in rad where rows give none (default 1e-4)",
    )
    g.add_argument(
        "--robust",
        choices=("none", "huber", "cauchy"),
        default="none",
        help="robust kernel (default none)",
    )
    g.add_argument(
        "--prior-sigma",
        metavar="NAME=S,...",
        help="Gaussian priors (mean 0) in m or rad, e.g. dd1=1e-4,dd5=1e-4; "
        "a bare number applies to all 14",
    )
    g.add_argument(
        "--fix",
        metavar="NAMES",
        default="",
        help="errors held at zero, comma separated, e.g. dd1,dd5",
    )
    g.add_argument("--geometry", metavar="TOML", help="nominal geometry (default built-in)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="estimate the 14 errors, T_cam_base and T_M_target",
        description="Calibrate from an observations.csv (SPEC §2.1) or a DATASET folder.",
    )
    p.add_argument("input", metavar="OBSERVATIONS.csv|DATASET")
    add_calibration_options(p)
    g = p.add_argument_group("DATASET input (pictures)")
    g.add_argument(
        "--level",
        choices=("corner", "pose"),
        default="corner",
        help="fit the detected corners (default) or the PnP poses with their "
        "covariances; the first-order method always works on poses",
    )
    g.add_argument(
        "--sigma-px",
        type=float,
        metavar="PX",
        help="corner noise std in px (default: pooled from the PnP residuals)",
    )
    g.add_argument(
        "--refine-intrinsics",
        action="store_true",
        help="also estimate the camera intrinsics (weak priors around camera.json)",
    )
    g.add_argument("--workers", type=int, default=2, help="detection processes (default 2)")
    p.add_argument("-o", "--output", metavar="result.json", default="result.json",
                   help="where to write the result (default ./result.json)")  # fmt: skip
    p.add_argument("--report", metavar="report.html", help="also write the HTML report")
    p.add_argument("--json", action="store_true", help="print the result JSON instead of a table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from spherical_calib.api import calibrate
    from spherical_calib.io.observations import read_observations
    from spherical_calib.io.result_json import write_json
    from spherical_calib.kinematics.geometry import load_geometry
    from spherical_calib.report.text import result_summary

    source = Path(args.input)
    geometry = load_geometry(args.geometry) if args.geometry else None
    fix = [n for n in args.fix.split(",") if n.strip()]
    priors = parse_prior_sigma(args.prior_sigma)
    if source.is_dir():
        from spherical_calib.api import calibrate_dataset

        if not (source / "observations.csv").exists() or not (source / "detections.json").exists():
            from spherical_calib.vision.pipeline import detect_dataset

            if not args.quiet:
                print(f"no detections in {source} yet: detecting first", file=sys.stderr)
            detected = detect_dataset(source, workers=args.workers, progress=sys.stderr.isatty())
            if not args.quiet:
                print(detected.summary(), file=sys.stderr)
        result = calibrate_dataset(
            source, args.method, level=args.level, geometry=geometry, sigma_px=args.sigma_px,
            refine_intrinsics=args.refine_intrinsics, robust=args.robust, prior_sigma=priors,
            fix=fix,
        )  # fmt: skip
        obs = read_observations(source / "observations.csv")
    else:
        obs = read_observations(source)
        result = calibrate(
            obs, args.method, geometry=geometry, sigma_t=args.sigma_t, sigma_r=args.sigma_r,
            robust=args.robust, prior_sigma=priors, fix=fix,
        )  # fmt: skip
    data = result.to_json_dict()
    data["input"] = os.fspath(source)
    if Path(args.input).is_dir():
        from spherical_calib.io.result_json import read_json_file
        from spherical_calib.workflow import measurement_summary_from_pictures

        detections = read_json_file(Path(args.input) / "detections.json")
        data["measurement"] = measurement_summary_from_pictures(detections["pictures"])
    write_json(data, args.output)
    if args.report:
        from spherical_calib.report.html import write_report

        write_report(data, args.report)
    if args.json:
        print(json.dumps(data, indent=2))
    elif not args.quiet:
        print(result_summary(result, images=obs.image))
        print(f"\nwrote {args.output}" + (f" and {args.report}" if args.report else ""))
    return 0
