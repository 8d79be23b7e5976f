"""``spherical-calib acquire``: from a plan to a DATASET (SPEC §8; logic in acquisition/).

spherical-calib acquire PLAN.csv -o DATASET --camera camera.json --target target.json
    (--capture-cmd CMD | --video INDEX|URL | --simulate)
    (--move-cmd CMD --read-cmd CMD | --device ENTRY_POINT | --manual | --simulate)
    [--mechanism FILE] [--settle-s S] [--retries N] [--resume] [...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from spherical_calib.cli.common import add_rig_option
from spherical_calib.exceptions import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "acquire",
        help="drive the device through a plan and take the pictures: a DATASET",
        description="For each row of PLAN.csv: move the device, settle, read the joints, take a "
        "picture and check it at once (corners, board inside the image, sharpness, exposure; "
        "retaken when it fails). Each picture and its joints.csv row (the reading, never the "
        "command) are written together, atomically: an interruption leaves a valid DATASET, "
        "and --resume continues it. Command templates run without a shell, with a timeout; "
        "their placeholders are the mechanism's joint names ({q1} {q5}, rad or m; {q1_deg} in "
        "degrees, {d2_mm} in mm) and {path} for the picture.",
    )
    p.add_argument("plan", metavar="PLAN.csv", help="joint commands, the mechanism's columns")
    p.add_argument("-o", "--output", required=True, metavar="DATASET", help="data set folder")
    p.add_argument("--camera", required=True, metavar="JSON", help="camera.json (SPEC §2.2)")
    p.add_argument("--target", required=True, metavar="JSON", help="target.json (SPEC §2.2)")
    p.add_argument(
        "--mechanism",
        metavar="FILE",
        help="mechanism TOML (SPEC §5; default the built-in five-bar)",
    )
    add_rig_option(p)

    cam = p.add_argument_group("camera (one of)")
    cam.add_argument(
        "--capture-cmd", metavar="CMD", help="command that writes one picture to {path}"
    )
    cam.add_argument(
        "--video", metavar="INDEX|URL", help="OpenCV VideoCapture source: a camera index or a URL"
    )
    cam.add_argument(
        "--video-size", metavar="WxH", help="resolution to ask of --video (default camera.json's)"
    )
    cam.add_argument(
        "--exposure",
        type=float,
        metavar="VALUE",
        help="--video exposure, the back end's units (automatic exposure off)",
    )
    cam.add_argument(
        "--discard-frames",
        type=int,
        default=5,
        metavar="N",
        help="--video frames thrown away after a move (default 5)",
    )

    dev = p.add_argument_group("device (one of)")
    dev.add_argument("--move-cmd", metavar="CMD", help="command that moves to {q1} {q5} ...")
    dev.add_argument(
        "--read-cmd", metavar="CMD", help="command that prints the joint readings on one line"
    )
    dev.add_argument(
        "--device",
        metavar="ENTRY_POINT",
        help="a device class of the entry-point group spherical_calib.devices "
        "(e.g. 'simulated'), or module:attribute",
    )
    dev.add_argument(
        "--device-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keyword argument for --device or --simulate (repeat)",
    )
    dev.add_argument(
        "--manual", action="store_true", help="you move the device and type or confirm the readings"
    )
    p.add_argument(
        "--simulate",
        action="store_true",
        help="a simulated device with manufacturing errors, a positioning error and encoder "
        "noise, and the package's renderer as the camera; writes truth.json. --device-arg "
        "sets seed=0, error_mm=0.3, error_deg=0.3, positioning_error_arcmin=3, "
        "encoder_noise_arcsec=0.5 (prismatic: positioning_error_um=20, encoder_noise_um=0.5), "
        "failure_rate=0",
    )
    p.add_argument(
        "--scene",
        metavar="JSON",
        help="with --simulate: the true placement {T_cam_base, T_M_target} (default the planner's)",
    )

    run = p.add_argument_group("session")
    run.add_argument(
        "--settle-s",
        type=float,
        default=None,
        metavar="S",
        help="wait after a move, s (default 0.5; 0 with --simulate)",
    )
    run.add_argument(
        "--retries",
        type=int,
        default=2,
        metavar="N",
        help="further tries of a failing device or camera operation before "
        "giving up with exit status 2 (default 2)",
    )
    run.add_argument(
        "--retakes",
        type=int,
        default=2,
        metavar="N",
        help="further pictures of a pose whose picture fails the check (default 2)",
    )
    run.add_argument(
        "--command-timeout-s",
        type=float,
        default=60.0,
        metavar="S",
        help="longest run of a command; a hung one is killed (default 60)",
    )
    run.add_argument(
        "--reading-tolerance-deg",
        type=float,
        default=1.0,
        metavar="DEG",
        help="report a revolute reading this far from the command (default 1)",
    )
    run.add_argument(
        "--reading-tolerance-mm",
        type=float,
        default=1.0,
        metavar="MM",
        help="report a prismatic reading (or position) this far (default 1)",
    )
    run.add_argument(
        "--resume",
        action="store_true",
        help="keep the rows already in DATASET and take the rest of the plan",
    )

    chk = p.add_argument_group("live check")
    chk.add_argument(
        "--min-corners",
        type=int,
        default=None,
        metavar="N",
        help="fewest points (default the detection's, 6)",
    )
    chk.add_argument(
        "--max-outline-sigmas",
        type=float,
        default=3.0,
        metavar="K",
        help="largest standard deviation of the target's outline as the pose predicts it, in "
        "corner-noise sigmas: too few points, or too close together, for a pose (default 3)",
    )
    chk.add_argument(
        "--margin-px",
        type=float,
        default=None,
        metavar="PX",
        help="require the target's edge this far inside the image (default: no such test, a "
        "partial view with enough points is kept)",
    )
    chk.add_argument(
        "--noise-sigma-px",
        type=float,
        default=None,
        metavar="PX",
        help="the camera's corner noise (PnP residual) to judge each picture's against "
        "(default: the median of the pictures kept so far, from the third on)",
    )
    chk.add_argument(
        "--max-noise-ratio",
        type=float,
        default=2.0,
        metavar="R",
        help="largest corner noise relative to the camera's (default 2)",
    )
    chk.add_argument(
        "--max-blur-px",
        type=float,
        default=2.5,
        metavar="PX",
        help="largest edge blur, Gaussian sigma (default 2.5)",
    )
    chk.add_argument(
        "--max-clipped",
        type=float,
        default=0.5,
        metavar="FRACTION",
        help="largest fraction of the pixels around the points at 0 or 255 (default 0.5)",
    )
    chk.add_argument(
        "--max-rms-px",
        type=float,
        default=2.0,
        metavar="PX",
        help="largest reprojection RMS, as for detect (default 2)",
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=run_acquire)


def _device_args(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--device-arg {item!r}: expected KEY=VALUE")
        out[key.strip()] = value
    return out


def _video_size(text: str | None, default: tuple[int, int]) -> tuple[int, int]:
    if text is None:
        return default
    w, sep, h = text.lower().partition("x")
    try:
        size = (int(w), int(h))
    except ValueError:
        size = (0, 0)
    if not sep or min(size) < 1:
        raise InputError(f"--video-size {text!r}: expected WIDTHxHEIGHT in pixels")
    return size


def _choose(args: argparse.Namespace) -> None:
    """Exactly one camera source and one device (--simulate is both)."""
    cams = [o for o, v in (("--capture-cmd", args.capture_cmd), ("--video", args.video)) if v]
    devs = [
        o
        for o, v in (
            ("--move-cmd/--read-cmd", args.move_cmd or args.read_cmd),
            ("--device", args.device),
            ("--manual", args.manual),
        )
        if v
    ]
    if args.simulate:
        if cams or devs:
            raise InputError(f"--simulate is the camera and the device: drop {(cams + devs)[0]}")
        return
    if args.scene:
        raise InputError("--scene applies with --simulate only")
    if len(cams) != 1:
        raise InputError(
            "give one camera: --capture-cmd, --video or --simulate"
            + (f" (not {' and '.join(cams)})" if cams else "")
        )
    if len(devs) != 1:
        raise InputError(
            "give one device: --move-cmd with --read-cmd, --device, --manual or "
            "--simulate" + (f" (not {' and '.join(devs)})" if devs else "")
        )
    if devs == ["--move-cmd/--read-cmd"] and not (args.move_cmd and args.read_cmd):
        raise InputError("--move-cmd and --read-cmd go together")
    if args.device_arg and not args.device:
        raise InputError("--device-arg applies with --device or --simulate")
    if args.video is None and (args.video_size or args.exposure is not None):
        raise InputError("--video-size and --exposure apply with --video")


def run_acquire(args: argparse.Namespace) -> int:
    """``spherical-calib acquire``."""
    from spherical_calib.acquisition import (
        AcquisitionInterrupted,
        AcquisitionOptions,
        acquire,
        read_plan,
    )
    from spherical_calib.acquisition.session import check_acquire_outputs
    from spherical_calib.cli.common import mechanism_from_args
    from spherical_calib.vision.camera import load_camera
    from spherical_calib.vision.capture import PictureCheckOptions
    from spherical_calib.vision.detect import DetectionOptions
    from spherical_calib.vision.target import load_target

    quiet = bool(getattr(args, "quiet", False))
    _choose(args)
    for name in ("command_timeout_s", "reading_tolerance_deg", "reading_tolerance_mm"):
        value = getattr(args, name)
        if not value > 0:
            raise InputError(f"--{name.replace('_', '-')} must be positive, got {value}")
    mechanism = mechanism_from_args(args)
    camera = load_camera(args.camera)
    target = load_target(args.target)
    plan = read_plan(args.plan, mechanism)
    check_acquire_outputs(args.output, args.resume)
    settle = args.settle_s if args.settle_s is not None else (0.0 if args.simulate else 0.5)
    try:
        check = PictureCheckOptions(
            min_corners=args.min_corners,
            max_outline_sigmas=args.max_outline_sigmas,
            margin_px=args.margin_px,
            noise_sigma_px=args.noise_sigma_px,
            max_noise_ratio=args.max_noise_ratio,
            max_blur_px=args.max_blur_px,
            max_clipped_fraction=args.max_clipped,
            detection=DetectionOptions(max_rms_px=args.max_rms_px),
        )
        options = AcquisitionOptions(
            settle_s=settle,
            retries=args.retries,
            retakes=args.retakes,
            reading_tolerance=(
                math.radians(args.reading_tolerance_deg),
                args.reading_tolerance_mm * 1e-3,
            ),
            check=check,
        )
        if args.discard_frames < 0:
            raise ValueError(f"--discard-frames must not be negative, got {args.discard_frames}")
    except ValueError as exc:
        raise InputError(str(exc)) from None
    device, source, hook = _hardware(args, mechanism, camera, target, plan)
    try:
        result = acquire(
            plan,
            args.output,
            camera=camera,
            target=target,
            device=device,
            source=source,
            mechanism=mechanism,
            options=options,
            resume=args.resume,
            camera_file=args.camera,
            target_file=args.target,
            hook=hook,
            progress=not quiet and not args.manual,
        )
    except AcquisitionInterrupted as exc:
        if not quiet:
            print(exc.result.summary())
        print(
            f"spherical-calib acquire: interrupted; the {exc.result.n_pictures} picture(s) "
            f"taken are in {args.output} (a valid DATASET; continue with --resume)",
            file=sys.stderr,
        )
        return 130
    except InputError as exc:
        partial = getattr(exc, "result", None)
        if partial is not None and not quiet:
            print(partial.summary())
        raise
    if result.n_pictures == 0:
        raise InputError("no picture passed the live check (see the reasons above)", args.output)
    if args.json:
        print(json.dumps(result.as_json(), indent=2))
    elif not quiet:
        print(result.summary())
        mech = f" --mechanism {args.mechanism}" if args.mechanism else ""
        rig = f" --camera-on {args.camera_on}" if args.camera_on else ""
        print(
            f"next: spherical-calib detect {args.output}{mech} && "
            f"spherical-calib calibrate {args.output}{mech}{rig}"
        )
    return 0


def _hardware(args, mechanism, camera, target, plan):
    """(device, camera source, hook) from the options."""
    from spherical_calib.acquisition.cameras import CommandCamera
    from spherical_calib.acquisition.commands import CommandTemplate, joint_placeholders
    from spherical_calib.acquisition.devices import CommandDevice, ManualDevice, load_device

    names = tuple(mechanism.joint_names)
    is_angle = [bool(a) for a in mechanism.joint_is_angle]
    timeout = args.command_timeout_s
    hook = None
    if args.simulate:
        device, source, hook = _simulation(args, mechanism, camera, target, plan)
        return device, source, hook
    placeholders = joint_placeholders(names, is_angle)
    if args.move_cmd:
        move = CommandTemplate.parse("--move-cmd", args.move_cmd, placeholders)
        read = CommandTemplate.parse("--read-cmd", args.read_cmd, placeholders)
        device = CommandDevice(move, read, names, is_angle, timeout)
    elif args.device:
        device = load_device(args.device, mechanism, _device_args(args.device_arg))
    else:
        device = ManualDevice(names, is_angle)
    if args.capture_cmd:
        source = CommandCamera(
            CommandTemplate.parse("--capture-cmd", args.capture_cmd, ("path",)), timeout
        )
    else:
        from spherical_calib.exceptions import DeviceError
        from spherical_calib.vision.capture import VideoCamera

        size = _video_size(args.video_size, camera.image_size)
        try:
            source = VideoCamera(args.video, size, args.exposure, args.discard_frames, timeout)
        except DeviceError as exc:
            raise InputError(f"--video: {exc}") from None
        if source.settings_refused:
            import logging

            logging.getLogger(__name__).warning(
                "--video %s refused to set: %s", args.video, ", ".join(source.settings_refused)
            )
    return device, source, hook


def _simulation(args, mechanism, camera, target, plan):
    from spherical_calib.acquisition.simulated import (
        SimulatedCamera,
        SimulationTruth,
        simulated,
        simulated_scene,
    )

    try:
        device = simulated(mechanism, **_device_args(args.device_arg))
    except (TypeError, ValueError) as exc:
        raise InputError(f"--simulate: {exc}") from None
    if args.scene:
        from spherical_calib.io.result_json import read_pose_file

        X, Y = read_pose_file(args.scene, mechanism)
    else:
        X, Y = simulated_scene(mechanism, camera, target, plan)
    source = SimulatedCamera(device, device.truth(X, Y), camera, target)
    return device, source, SimulationTruth(source)
