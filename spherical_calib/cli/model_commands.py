"""The calibrated model in use: ``export-geometry``, ``compensate`` and ``validate``.

All three read a ``result.json`` written by ``calibrate`` (``--model``). Directions are unit
vectors (normalised if not) of the platform axis, z of {M}, in the base frame {0} (D-H frame 0:
z0 along joint 1's axis).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError, KinematicsError
from spherical_calib.io.csvtable import read_csv_table
from spherical_calib.kinematics.rig import device_of, pointed_axis_M

DIRECTION_COLUMNS = ("x", "y", "z")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export-geometry",
        help="write the calibrated D-H table (five-bar: a geometry TOML for --geometry; other "
        "mechanisms: a mechanism TOML for --mechanism)",
        description="Write the calibrated geometry (nominal D-H table + estimated errors) of a "
        "result.json as a geometry TOML that --geometry and the device controller accept.",
    )
    p.add_argument("--model", metavar="result.json", required=True, help="calibration result")
    p.add_argument(
        "-o",
        "--output",
        metavar="TOML",
        default="calibrated_geometry.toml",
        help="where to write (default ./calibrated_geometry.toml)",
    )
    p.set_defaults(func=run_export)

    p = sub.add_parser(
        "compensate",
        help="joint commands that point the calibrated platform axis along wanted directions",
        description="Joint commands (q1, q5) that point the calibrated platform axis (z of {M}) "
        "along wanted directions given in the base frame {0}: the nominal closed-form inverse "
        "as the start, then Gauss-Newton on the calibrated forward model (to 1e-10 rad).",
    )
    p.add_argument("--model", metavar="result.json", required=True, help="calibration result")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument(
        "--direction",
        metavar="X,Y,Z",
        help="one wanted direction in {0}; with a leading minus write --direction=-1,0,0",
    )
    g.add_argument(
        "--directions", metavar="CSV", help="CSV with columns x,y,z (one direction in {0} per row)"
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="CSV",
        help="with --directions: write the joint-command CSV here (default: stdout)",
    )
    p.add_argument(
        "--no-limits", action="store_true", help="do not refuse commands outside the joint limits"
    )
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run_compensate)

    p = sub.add_parser(
        "validate",
        help="residuals and pointing error of a calibration on held-out data",
        description="Residuals (µm, arcsec) and pointing errors (arcmin) of a calibration on "
        "observations it was not fitted to, before (nominal model, T_cam_base and T_M_target "
        "re-fitted) and after (calibrated model, nothing re-fitted).",
    )
    p.add_argument("input", metavar="OBSERVATIONS.csv|DATASET")
    p.add_argument("--model", metavar="result.json", required=True, help="calibration result")
    p.add_argument(
        "--sigma-t",
        type=float,
        metavar="M",
        help="translation noise std in m where rows give none (default 2e-5)",
    )
    p.add_argument(
        "--sigma-r",
        type=float,
        metavar="RAD",
        help="rotation noise std in rad where rows give none (default 1e-4)",
    )
    p.add_argument(
        "--mechanism",
        metavar="FILE",
        help="the mechanism TOML (SPEC §7; the result records its own: this must be it)",
    )
    p.add_argument(
        "--in-sample",
        action="store_true",
        help="accept rows the calibration was fitted to (the figures are then labelled "
        "in-sample: a fitted row is predicted better than a new one)",
    )
    p.add_argument("-o", "--output", metavar="validation.json", help="also write the JSON here")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run_validate)


# ---- export-geometry --------------------------------------------------------------------------
def run_export(args: argparse.Namespace) -> int:
    from spherical_calib.io.result_json import read_result
    from spherical_calib.kinematics.geometry import toml_text
    from spherical_calib.outputs import check_outputs, write_text_atomic

    out = check_outputs([(args.output, "the geometry")], [args.model])[0]
    from spherical_calib.kinematics.mechanism import FiveBar

    model = read_result(args.model)
    five_bar = isinstance(device_of(model.mechanism), FiveBar)
    data = model.data
    what = (
        "Calibrated geometry of a spherical five-bar (for --geometry)"
        if five_bar
        else f"Calibrated {model.mechanism.kind} mechanism '{model.mechanism.name}' (for "
        f"--mechanism)"
    )
    comment = "\n".join(
        [
            f"{what}: nominal D-H table + estimated errors.",
            f"source: {os.path.abspath(args.model)}",
            f"date: {datetime.now(UTC).isoformat(timespec='seconds')}",
            f"method: {data.get('method', '?')} (converged: {data.get('converged', '?')}, "
            f"iterations: {data.get('iterations', '?')})",
            "written by: spherical-calib export-geometry",
        ]
        + (["rig: the camera rides the platform (give --camera-on platform with --geometry)"]
           if five_bar and model.rig == "platform" else [])
    )  # fmt: skip
    calibrated = model.mechanism.with_parameters(model.parameters)
    table = device_of(calibrated).geometry.to_toml_dict() if five_bar else calibrated.to_toml_dict()
    write_text_atomic(out, toml_text(table, comment), "the geometry")
    if not args.quiet:
        print(f"wrote {out}")
    return 0


# ---- compensate -------------------------------------------------------------------------------
def parse_direction(text: str) -> np.ndarray:
    """'x,y,z' -> (3,) array; InputError for anything else."""
    parts = [p.strip() for p in text.split(",")]
    try:
        v = np.array([float(p) for p in parts])
    except ValueError:
        raise InputError(f"--direction {text!r} is not three numbers x,y,z") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-12:
        raise InputError(f"--direction {text!r} must be three finite numbers, not all zero")
    return v


def read_directions(path: str | os.PathLike) -> np.ndarray:
    """The x,y,z columns of a CSV with a header. Shape (N, 3). InputError naming the row."""
    table = read_csv_table(path, DIRECTION_COLUMNS, "with columns x,y,z", "directions")
    out = table.floats(DIRECTION_COLUMNS)
    zero = np.flatnonzero(np.linalg.norm(out, axis=-1) < 1e-12)
    if zero.size:
        raise InputError("direction must not be zero", table.path, int(zero[0]) + 1)
    return out


def _kinematics_input_error(exc: KinematicsError, source: str | None) -> InputError:
    """A compensation failure as bad input naming the first offending direction (1-based)."""
    row = exc.indices[0] + 1 if exc.indices and source is not None else None
    what = {
        "unreachable": "unreachable",
        "singular": "at a singularity",
        "out_of_limits": "outside the joint limits",
        "no_convergence": "not solved",
    }.get(exc.kind, exc.kind)
    return InputError(f"direction {what} ({exc})", source, row)


def run_compensate(args: argparse.Namespace) -> int:
    from spherical_calib.compensation import RAD_TO_ARCMIN, compensate, pointing_sigma
    from spherical_calib.io.result_json import read_result
    from spherical_calib.outputs import check_outputs

    if args.direction is not None and args.output:
        raise InputError("-o/--output goes with --directions (a CSV of directions)")
    inputs = [args.model] + ([args.directions] if args.directions else [])
    check_outputs([(args.output, "the joint commands")], inputs)
    model = read_result(args.model)
    model.five_bar("compensate")
    axis_M = pointed_axis_M(model.mechanism, model.T_cam_base)
    T_cam_M = None if axis_M is None else model.T_cam_base
    if args.direction is not None:
        directions, source = parse_direction(args.direction)[None], None
    else:
        directions, source = read_directions(args.directions), str(args.directions)
    try:
        result = compensate(directions, model.calibrated_geometry, model.geometry,
                            check_limits=not args.no_limits, axis_M=axis_M)  # fmt: skip
    except KinematicsError as exc:
        raise _kinematics_input_error(exc, source) from None
    sigma = None
    if model.covariance is not None:
        sigma = pointing_sigma(result.q, model.calibrated_geometry, model.covariance, T_cam_M)
    table = {
        "frame": "base {0}",
        "axis": "platform axis z_M" if axis_M is None else "the camera's optical axis",
        "directions": result.directions.tolist(),
        "q_rad": result.q.tolist(),
        "q_deg": np.degrees(result.q).tolist(),
        "q_nominal_rad": result.q_nominal.tolist(),
        "predicted_error_rad": result.residual_rad.tolist(),
        "uncompensated_error_arcmin": (result.nominal_error_rad * RAD_TO_ARCMIN).tolist(),
        "iterations": result.iterations.tolist(),
    }
    if sigma is not None:
        table["pointing_sigma_arcmin"] = (sigma * RAD_TO_ARCMIN).tolist()
    if args.direction is not None:
        return _print_one(args, result, sigma, table)
    if args.output or not args.json:  # --json alone prints only the JSON
        _write_commands(args.output, result, sigma, directions)
    if args.json:
        print(json.dumps(table, indent=2))
    elif args.output and not args.quiet:
        e = result.nominal_error_rad * RAD_TO_ARCMIN
        print(
            f"{len(directions)} direction(s) compensated in at most {result.max_iterations} "
            f"iteration(s); the nominal commands would be off by {np.sqrt(np.mean(e**2)):.3f} "
            f"arcmin RMS (max {np.max(e):.3f}) on the calibrated model"
        )
        print(f"wrote {args.output}")
    return 0


def _print_one(args, result, sigma, table) -> int:
    from spherical_calib.compensation import RAD_TO_ARCMIN

    if args.json:
        one = {k: v[0] if isinstance(v, list) else v for k, v in table.items()}
        print(json.dumps(one, indent=2))
        return 0
    if args.quiet:
        return 0
    q, qn = result.q[0], result.q_nominal[0]
    print(f"direction (base frame {{0}}): {np.round(result.directions[0], 9).tolist()}")
    print(f"  q1 = {math.degrees(q[0]):+12.6f} deg  ({q[0]:+.12f} rad)")
    print(f"  q5 = {math.degrees(q[1]):+12.6f} deg  ({q[1]:+.12f} rad)")
    print(
        f"  nominal IK: q1 = {math.degrees(qn[0]):+.6f} deg, q5 = {math.degrees(qn[1]):+.6f} deg"
        f" (off by {result.nominal_error_rad[0] * RAD_TO_ARCMIN:.3f} arcmin on the calibrated "
        f"model)"
    )
    line = f"  predicted pointing error after compensation: {result.residual_rad[0]:.2e} rad"
    if sigma is not None:
        line += f" (calibration uncertainty {sigma[0] * RAD_TO_ARCMIN:.3f} arcmin RMS)"
    print(line)
    return 0


def _write_commands(output, result, sigma, directions) -> None:
    """CSV: x,y,z (as given), q1,q5 [rad], predicted_error_rad, uncompensated_error_rad,
    [pointing_sigma_rad]; to ``output`` atomically, or to stdout."""
    header = ["x", "y", "z", "q1", "q5", "predicted_error_rad", "uncompensated_error_rad"]
    if sigma is not None:
        header.append("pointing_sigma_rad")
    cols = [directions, result.q, result.residual_rad[:, None], result.nominal_error_rad[:, None]]
    if sigma is not None:
        cols.append(sigma[:, None])
    data = np.concatenate(cols, axis=1)

    def write(f) -> None:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows([[repr(float(v)) for v in row] for row in data])

    if output is None:
        write(sys.stdout)
        return
    from spherical_calib.outputs import atomic_open

    with atomic_open(output, "the joint commands", newline="") as f:
        write(f)


# ---- validate ---------------------------------------------------------------------------------
def run_validate(args: argparse.Namespace) -> int:
    from spherical_calib.cli.calibrate_commands import _verb, check_noise_options
    from spherical_calib.io.result_json import read_result, write_json
    from spherical_calib.outputs import check_outputs
    from spherical_calib.validation import validate
    from spherical_calib.validation.sources import read_validation_input

    source = Path(args.input)
    check_outputs([(args.output, "the validation")], [args.model, source])
    if source.is_dir():
        given = [f for f, v in (("--sigma-t", args.sigma_t), ("--sigma-r", args.sigma_r))
                 if v is not None]  # fmt: skip
        if given:
            raise InputError(
                f"{' and '.join(given)} {_verb(given)} to an observations.csv only; a DATASET's "
                f"detections carry their own pose covariances",
                str(source),
            )
    model = read_result(args.model)
    if args.mechanism:
        from spherical_calib.kinematics.mechanism import load_mechanism

        given = load_mechanism(args.mechanism)
        if given.to_toml_dict() != model.mechanism.to_toml_dict():
            raise InputError(
                f"--mechanism is a {given.kind} mechanism ({given.name}, camera {given.rig}) "
                f"but the result is of a {model.mechanism.kind} mechanism "
                f"({model.mechanism.name}, camera {model.rig}); the result records its own, "
                f"leave --mechanism out",
                args.mechanism,
            )
    data_in = read_validation_input(model, source)
    if data_in.note and not args.quiet:
        print(data_in.note, file=sys.stderr)
    check_noise_options(data_in.observations, args.sigma_t, args.sigma_r)
    result = validate(
        model, data_in.observations, sigma_t=args.sigma_t, sigma_r=args.sigma_r,
        in_sample=args.in_sample, corner_variance=data_in.corner_variance,
        intrinsics_jacobian=data_in.intrinsics_jacobian,
    )  # fmt: skip
    data = result.to_json_dict()
    data["model"] = os.fspath(args.model)
    if args.output:
        write_json(data, args.output, "the validation")
    if args.json:
        print(json.dumps(data, indent=2))
    elif not args.quiet:
        print(result.table())
        if args.output:
            print(f"\nwrote {args.output}")
    return 0
