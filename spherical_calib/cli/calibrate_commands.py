"""``spherical-calib calibrate``: estimate the errors from observations (or a DATASET)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from spherical_calib.cli.common import add_mechanism_options, mechanism_from_args
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.geometry import PARAMETER_NAMES


def parse_prior_sigma(text: str | None, names=PARAMETER_NAMES) -> dict[str, float]:
    """'dd1=1e-4,dd5=2e-4' -> {name: sigma}; a bare number applies to all ``names``."""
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
        for n in [name.strip()] if name.strip() else names:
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
        "--per-pose-error",
        choices=("estimate", "none"),
        default="estimate",
        help="the device's own error at each pose (joint readings, platform), estimated from "
        "the data where it supports it (default), or none",
    )
    g.add_argument(
        "--prior-sigma",
        metavar="NAME=S,...",
        help="Gaussian priors (mean 0) in m or rad, e.g. dd1=1e-4,dd5=1e-4; "
        "a bare number applies to every parameter",
    )
    g.add_argument(
        "--fix",
        metavar="NAMES",
        default="",
        help="errors held at zero, comma separated, e.g. dd1,dd5",
    )
    add_mechanism_options(g)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="estimate the mechanism's errors, T_cam_base and T_M_target",
        description="Calibrate from an observations.csv (SPEC §2.1) or a DATASET folder.",
    )
    p.add_argument("input", metavar="OBSERVATIONS.csv|DATASET")
    add_calibration_options(p)
    g = p.add_argument_group("DATASET input (pictures)")
    g.add_argument(
        "--level",
        choices=("corner", "pose"),
        default=None,
        help="fit the detected corners (default with the factor graph) or the PnP poses with "
        "their covariances; the first-order method works on poses only",
    )
    g.add_argument(
        "--sigma-px",
        type=float,
        metavar="PX",
        help="corner noise std in px (default: estimated, see --corner-noise)",
    )
    g.add_argument(
        "--corner-noise",
        choices=("per-picture", "pooled"),
        default=None,
        help="corner noise model when --sigma-px is not given: each picture's own "
        "within-pose residual level shrunk towards the other pictures' (default), or one "
        "pooled level",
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


def _verb(flags: list[str]) -> str:
    return "applies" if len(flags) == 1 else "apply"


def check_noise_options(obs, sigma_t: float | None, sigma_r: float | None) -> None:
    """Refuse ``--sigma-t`` / ``--sigma-r`` that are not positive, or that no row would use
    because every row of the observations gives its own noise (cov_ij or sigma columns)."""
    import numpy as np

    for flag, value, name, column in (("--sigma-t", sigma_t, "sigma_t", obs.sigma_t),
                                      ("--sigma-r", sigma_r, "sigma_r", obs.sigma_r)):  # fmt: skip
        if value is None:
            continue
        if not (value > 0 and np.isfinite(value)):
            raise InputError(f"{flag} must be a positive number, got {value}")
        if obs.covariance is not None or np.all(np.isfinite(column)):
            cols = "cov_ij columns" if obs.covariance is not None else f"{name} column"
            raise InputError(
                f"{flag} does not apply: every row gives its own noise (its {cols})",
                obs.source,
            )


def _check_options(args: argparse.Namespace, is_dataset: bool) -> str:
    """Refuse options that do not apply to this input; returns the level to use."""
    if is_dataset:
        given = [f for f, v in (("--sigma-t", args.sigma_t), ("--sigma-r", args.sigma_r))
                 if v is not None]  # fmt: skip
        if given:
            raise InputError(
                f"{' and '.join(given)} {_verb(given)} to an observations.csv only; a DATASET's "
                f"detections carry their own pose covariances (set the corner noise with "
                f"--sigma-px instead)",
                args.input,
            )
        if args.method == "first-order":
            if args.level == "corner":
                raise InputError("--level corner needs --method factor-graph; the first-order "
                                 "method works on poses (--level pose)")  # fmt: skip
            level = "pose"
        else:
            level = args.level or "corner"
        if level == "pose":
            for flag, v in (("--sigma-px", args.sigma_px is not None),
                            ("--corner-noise", args.corner_noise is not None),
                            ("--refine-intrinsics", args.refine_intrinsics)):  # fmt: skip
                if v:
                    raise InputError(f"{flag} applies to the corner level only (--level corner "
                                     f"with the factor graph)")  # fmt: skip
        return level
    given = [f for f, v in (("--level", args.level is not None),
                            ("--sigma-px", args.sigma_px is not None),
                            ("--corner-noise", args.corner_noise is not None),
                            ("--refine-intrinsics", args.refine_intrinsics)) if v]  # fmt: skip
    if given:
        raise InputError(
            f"{', '.join(given)} {_verb(given)} to a DATASET folder only; with an "
            f"observations.csv the noise is its sigma_t, sigma_r or cov_ij columns, else "
            f"--sigma-t and --sigma-r",
            args.input,
        )
    return "pose"


def run(args: argparse.Namespace) -> int:
    from spherical_calib.api import calibrate
    from spherical_calib.io.observations import read_observations
    from spherical_calib.io.result_json import dumps_json
    from spherical_calib.outputs import StagedOutputs, check_outputs
    from spherical_calib.report.text import result_summary

    source = Path(args.input)
    is_dataset = source.is_dir()
    level = _check_options(args, is_dataset)
    outputs = [(args.output, "the result"), (args.report, "the report")]
    inputs = [source]
    detect_first = False
    if is_dataset:
        from spherical_calib.io.dataset import DETECTIONS_FILE, OBSERVATIONS_FILE

        found = [source / OBSERVATIONS_FILE, source / DETECTIONS_FILE]
        detect_first = not all(p.exists() for p in found)
        if detect_first:
            outputs += [(found[0], "the observations"), (found[1], "the detections")]
        else:
            inputs += found
    check_outputs(outputs, inputs)
    mechanism = mechanism_from_args(args)  # the mechanism and its rig, resolved once here
    joints = mechanism.joint_names
    fix = [n for n in args.fix.split(",") if n.strip()]
    priors = parse_prior_sigma(args.prior_sigma, mechanism.parameter_names)
    if is_dataset:
        from spherical_calib.api import calibrate_dataset

        if detect_first:
            from spherical_calib.pipeline import detect_dataset

            if not args.quiet:
                print(f"no detections in {source} yet: detecting first", file=sys.stderr)
            detected = detect_dataset(source, workers=args.workers, progress=sys.stderr.isatty(),
                                      joint_names=joints)  # fmt: skip
            if not args.quiet:
                print(detected.summary(), file=sys.stderr)
        result = calibrate_dataset(
            source, args.method, level=level, mechanism=mechanism, sigma_px=args.sigma_px,
            refine_intrinsics=args.refine_intrinsics, robust=args.robust, prior_sigma=priors,
            fix=fix, noise_model=args.corner_noise or "per-picture",
            per_pose_error=args.per_pose_error,
        )  # fmt: skip
        obs = read_observations(source / "observations.csv", joints)
    else:
        obs = read_observations(source, joints)
        check_noise_options(obs, args.sigma_t, args.sigma_r)
        result = calibrate(
            obs, args.method, mechanism=mechanism, sigma_t=args.sigma_t, sigma_r=args.sigma_r,
            robust=args.robust, prior_sigma=priors, fix=fix, per_pose_error=args.per_pose_error,
        )  # fmt: skip
    data = result.to_json_dict()
    data["input"] = os.fspath(source)
    if is_dataset:
        from spherical_calib.io.result_json import read_json_file
        from spherical_calib.workflow import measurement_summary_from_pictures

        detections = read_json_file(source / "detections.json")
        data["measurement"] = measurement_summary_from_pictures(detections["pictures"])
    text = dumps_json(data)
    report = None
    if args.report:
        from spherical_calib.report.html import build_report

        report = build_report(json.loads(text))
    with StagedOutputs() as out:  # both files or neither
        out.write_text(args.output, text, "the result")
        if report is not None:
            out.write_text(args.report, report, "the report")
    if args.json:
        print(text, end="")
    elif not args.quiet:
        print(result_summary(result, images=obs.image))
        from spherical_calib.report.text import standoff_note

        note = standoff_note(result)
        if note:
            print(note)
        print(f"\nwrote {args.output}" + (f" and {args.report}" if args.report else ""))
    return 0
