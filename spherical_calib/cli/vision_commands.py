"""Vision subcommands: ``board``, ``camera`` and ``detect`` (parsers only; logic in vision/).

spherical-calib board TARGET.json -o board.png|board.pdf [--dpi N] [--margin-mm M]
spherical-calib camera IMAGES_DIR --target TARGET.json -o camera.json [--fix-k3] [--json]
spherical-calib detect DATASET [--workers N] [--max-rms-px PX] [--min-corners N]
                       [--corner-sigma-px PX] [--min-pictures N] [--json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``board``, ``camera`` and ``detect`` subcommands."""
    board = subparsers.add_parser(
        "board",
        help="write a printable target (any type) at true scale",
        description="Write the board of TARGET.json as a PNG (raster, resolution recorded) or a "
        "vector PDF whose page has the physical size and states the square size.",
    )
    board.add_argument("target", metavar="TARGET.json", help="target description (SPEC 2.2)")
    board.add_argument(
        "-o", "--output", required=True, metavar="FILE", help="output file, .png or .pdf"
    )
    board.add_argument("--dpi", type=float, default=600.0, help="PNG resolution (default 600)")
    board.add_argument(
        "--margin-mm", type=float, default=5.0, help="white margin around the board, mm (default 5)"
    )
    board.set_defaults(func=run_board)

    camera = subparsers.add_parser(
        "camera",
        help="calibrate the camera intrinsics from pictures of the target",
        description="OpenCV calibration (radial-tangential model k1 k2 p1 p2 k3) of the "
        "pictures in IMAGES_DIR; reports the RMS, each picture's error and the sigmas.",
    )
    camera.add_argument("images", metavar="IMAGES_DIR", help="folder of pictures of the board")
    camera.add_argument(
        "--target", required=True, metavar="TARGET.json", help="target description (SPEC 2.2)"
    )
    camera.add_argument(
        "-o", "--output", required=True, metavar="camera.json", help="where to write the intrinsics"
    )
    group = camera.add_argument_group("calibration")
    group.add_argument(
        "--min-corners",
        type=int,
        default=8,
        help="fewest corners for a picture to be used (default 8)",
    )
    group.add_argument("--fix-k3", action="store_true", help="hold k3 at zero")
    group.add_argument("--workers", type=int, default=2, help="parallel workers (default 2)")
    camera.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    camera.set_defaults(func=run_camera)

    detect = subparsers.add_parser(
        "detect",
        help="detect the target in every picture of a DATASET",
        description="Detect the target's points and the board pose (IPPE + LM, with the pose "
        "covariance) in every picture of DATASET/joints.csv; write DATASET/observations.csv and "
        "DATASET/detections.json. Pictures without a usable pose are skipped with their reason.",
    )
    detect.add_argument("dataset", metavar="DATASET", help="data set folder (SPEC 2.2)")
    group = detect.add_argument_group("detection")
    group.add_argument("--workers", type=int, default=2, help="parallel workers (default 2)")
    group.add_argument(
        "--max-rms-px",
        type=float,
        default=2.0,
        help="reject pictures whose reprojection RMS is above this (default 2)",
    )
    group.add_argument(
        "--min-corners", type=int, default=6, help="fewest target points for a pose (default 6)"
    )
    group.add_argument(
        "--corner-sigma-px",
        type=float,
        default=None,
        help="fixed corner noise for the pose covariance (default: from the residuals)",
    )
    group.add_argument(
        "--min-pictures",
        type=int,
        default=None,
        help="fewest usable pictures (default 3, or every picture of a smaller data set, e.g. "
        "one held out for validation)",
    )
    detect.add_argument("--mechanism", metavar="FILE",
                        help="mechanism TOML whose joint columns joints.csv has (SPEC §5; "
                        "default the five-bar's q1,q5)")  # fmt: skip
    detect.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    detect.set_defaults(func=run_detect)


def _quiet(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "quiet", False))


def run_board(args: argparse.Namespace) -> int:
    """``spherical-calib board``."""
    from spherical_calib.exceptions import InputError
    from spherical_calib.outputs import check_outputs
    from spherical_calib.vision.board import write_board
    from spherical_calib.vision.target import load_target

    if args.margin_mm < 0:
        raise InputError(f"--margin-mm must not be negative, got {args.margin_mm}")
    check_outputs([(args.output, "the board")], [args.target])
    target = load_target(args.target)
    result = write_board(target, Path(args.output), dpi=args.dpi, margin=args.margin_mm / 1e3)
    if not _quiet(args):
        w, h = result.page_size_m
        size = (
            f"{result.pixels[0]}x{result.pixels[1]} px at {result.dpi:g} dpi, "
            if (result.pixels)
            else ""
        )
        print(
            f"wrote {result.path}: {size}{w * 1e3:.2f} x {h * 1e3:.2f} mm, "
            f"{result.pitch_name} {result.pitch_m * 1e3:.3f} mm"
        )
    return 0


def run_camera(args: argparse.Namespace) -> int:
    """``spherical-calib camera``."""
    from spherical_calib.outputs import check_outputs
    from spherical_calib.vision.camera import save_camera
    from spherical_calib.vision.intrinsics import calibrate_intrinsics
    from spherical_calib.vision.target import load_target

    check_outputs([(args.output, "the camera intrinsics")], [args.target])
    target = load_target(args.target)
    result = calibrate_intrinsics(
        args.images,
        target,
        min_corners=args.min_corners,
        fix_k3=args.fix_k3,
        workers=args.workers,
        progress=not _quiet(args),
    )
    save_camera(
        result.camera,
        args.output,
        calibration={"rms_px": result.rms_px, "std": result.std, "n_pictures": result.n_used},
    )
    if args.json:
        print(json.dumps(result.as_json(), indent=2))
    elif not _quiet(args):
        print(result.summary())
        print(f"wrote {args.output}")
    return 0


def run_detect(args: argparse.Namespace) -> int:
    """``spherical-calib detect``."""
    from spherical_calib.exceptions import InputError
    from spherical_calib.io.dataset import read_dataset
    from spherical_calib.outputs import check_outputs
    from spherical_calib.pipeline import DETECTIONS_FILE, OBSERVATIONS_FILE, detect_dataset
    from spherical_calib.vision.detect import DetectionOptions

    try:
        options = DetectionOptions(
            min_corners=args.min_corners,
            max_rms_px=args.max_rms_px,
            corner_sigma_px=args.corner_sigma_px,
        )
    except ValueError as exc:
        raise InputError(str(exc)) from None
    joint_names = ("q1", "q5")
    if args.mechanism:
        from spherical_calib.kinematics.mechanism import load_mechanism

        joint_names = load_mechanism(args.mechanism).joint_names
    dataset = read_dataset(args.dataset, joint_names)
    check_outputs(
        [(dataset.root / OBSERVATIONS_FILE, "the observations"),
         (dataset.root / DETECTIONS_FILE, "the detections")],
        [dataset.joints_path],
    )  # fmt: skip
    result = detect_dataset(
        dataset,
        workers=args.workers,
        progress=not _quiet(args),
        options=options,
        min_pictures=args.min_pictures,
    )
    if args.json:
        print(
            json.dumps(
                {
                    "n_pictures": len(result.detections),
                    "n_ok": result.n_ok,
                    "observations": str(result.observations_path),
                    "detections": str(result.detections_path),
                    "rejected": [{"image": i, "reason": r} for i, r in result.rejected],
                },
                indent=2,
            )
        )
    elif not _quiet(args):
        print(result.summary())
    return 0
