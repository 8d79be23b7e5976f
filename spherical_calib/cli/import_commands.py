"""``spherical-calib import-bag`` and ``import-video``: recordings to a DATASET (SPEC §10; logic
in recordings/).

spherical-calib import-bag BAG -o DATASET --camera camera.json --target target.json
    --image-topic TOPIC (--joints-topic TOPIC | --pose-topic TOPIC)
    [--mechanism FILE] [--joint-names a=q1,b=q5] [--still-s S] [--still-tol RAD]
    [--time-offset S]
spherical-calib import-video VIDEO --joints-log LOG.csv -o DATASET --camera camera.json
    --target target.json [--mechanism FILE] [--still-s S] [--still-tol RAD] [--time-offset S]
"""

from __future__ import annotations

import argparse
import json

from spherical_calib.exceptions import InputError


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="DATASET",
        help="the data set folder to create (new, or empty)",
    )
    p.add_argument("--camera", required=True, metavar="JSON", help="camera.json (SPEC §2.2)")
    p.add_argument("--target", required=True, metavar="JSON", help="target.json (SPEC §2.2)")
    p.add_argument(
        "--mechanism",
        metavar="FILE",
        help="mechanism TOML (SPEC §5; default the built-in five-bar)",
    )
    still = p.add_argument_group("still periods and time")
    still.add_argument(
        "--still-s",
        type=float,
        default=0.5,
        metavar="S",
        help="shortest still period, s (default 0.5)",
    )
    still.add_argument(
        "--still-tol",
        type=float,
        default=1e-4,
        metavar="RAD",
        help="largest spread of an angle's readings in a still period, rad (default 1e-4)",
    )
    still.add_argument(
        "--still-tol-m",
        type=float,
        default=1e-5,
        metavar="M",
        help="the same for lengths and positions, m (default 1e-5)",
    )
    still.add_argument(
        "--time-offset",
        type=float,
        default=None,
        metavar="S",
        help="added to the camera's times, s (default: estimated from the "
        "motions seen in both streams)",
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def register(sub: argparse._SubParsersAction) -> None:
    bag = sub.add_parser(
        "import-bag",
        help="a ROS bag (images + joint states or poses) to a DATASET",
        description="Find where the joints stood still (within --still-tol for at least "
        "--still-s), take the picture from the middle of each still period (checked as acquire "
        "checks it), and write a DATASET whose rows are the mean readings of the periods. ROS 1 "
        ".bag files and ROS 2 bag folders (sqlite3, MCAP); needs the optional rosbags library "
        "(pip install 'spherical_calib[bags]').",
    )
    bag.add_argument("bag", metavar="BAG", help="a ROS 1 .bag file or a ROS 2 bag folder")
    _common(bag)
    topics = bag.add_argument_group("topics")
    topics.add_argument(
        "--image-topic",
        required=True,
        metavar="TOPIC",
        help="sensor_msgs/Image (mono8, bgr8, rgb8) or CompressedImage",
    )
    which = topics.add_mutually_exclusive_group(required=True)
    which.add_argument("--joints-topic", metavar="TOPIC", help="sensor_msgs/JointState")
    which.add_argument(
        "--pose-topic",
        metavar="TOPIC",
        help="geometry_msgs/PoseStamped or TransformStamped, base to platform "
        "(known-poses mechanisms)",
    )
    topics.add_argument(
        "--joint-names",
        metavar="A=Q1,B=Q5",
        help="the bag's joint names for the mechanism's joints",
    )
    bag.set_defaults(func=run_import_bag)

    video = sub.add_parser(
        "import-video",
        help="a video and a joint log to a DATASET",
        description="As import-bag, for a video file (frame times from the video) and LOG.csv "
        "with columns t,<joint names> (t in seconds on the video's clock).",
    )
    video.add_argument("video", metavar="VIDEO", help="a video file OpenCV reads")
    video.add_argument(
        "--joints-log", required=True, metavar="LOG.csv", help="t,<joint names>, rad or m"
    )
    _common(video)
    video.set_defaults(func=run_import_video)


def _setup(args: argparse.Namespace):
    from spherical_calib.kinematics.mechanism import FiveBar, load_mechanism
    from spherical_calib.recordings.importer import ImportOptions, check_import_output
    from spherical_calib.vision.camera import load_camera
    from spherical_calib.vision.target import load_target

    try:
        options = ImportOptions(
            still_s=args.still_s,
            still_tol_rad=args.still_tol,
            still_tol_m=args.still_tol_m,
            time_offset_s=args.time_offset,
        )
    except ValueError as exc:
        name = str(exc).split(" ", 1)[0]
        flag = {
            "still_s": "--still-s",
            "still_tol_rad": "--still-tol",
            "still_tol_m": "--still-tol-m",
            "time_offset_s": "--time-offset",
        }.get(name, name)
        raise InputError(f"{flag}: {str(exc).split(' ', 1)[1]}") from None
    mechanism = load_mechanism(args.mechanism) if args.mechanism else FiveBar()
    camera = load_camera(args.camera)
    target = load_target(args.target)
    check_import_output(args.output)
    return mechanism, camera, target, options


def _report(args: argparse.Namespace, result) -> int:
    if args.json:
        print(json.dumps(result.as_json(), indent=2))
    elif not getattr(args, "quiet", False):
        print(result.summary())
        mech = f" --mechanism {args.mechanism}" if args.mechanism else ""
        print(
            f"next: spherical-calib detect {args.output}{mech} && "
            f"spherical-calib calibrate {args.output}{mech}"
        )
    return 0


def run_import_bag(args: argparse.Namespace) -> int:
    """``spherical-calib import-bag``."""
    from spherical_calib.recordings.bag import (
        EXTRA_HINT,
        import_bag,
        parse_joint_names,
        rosbags_available,
    )

    if not rosbags_available():
        raise InputError(EXTRA_HINT)
    mechanism, camera, target, options = _setup(args)
    if mechanism.kind == "known-poses" and args.joint_names:
        raise InputError("--joint-names applies with --joints-topic")
    names = parse_joint_names(args.joint_names, mechanism)
    result = import_bag(
        args.bag,
        args.output,
        camera=camera,
        target=target,
        mechanism=mechanism,
        image_topic=args.image_topic,
        joints_topic=args.joints_topic,
        pose_topic=args.pose_topic,
        joint_names=names,
        options=options,
        camera_file=args.camera,
        target_file=args.target,
        progress=not getattr(args, "quiet", False),
    )
    return _report(args, result)


def run_import_video(args: argparse.Namespace) -> int:
    """``spherical-calib import-video``."""
    from spherical_calib.recordings.video import import_video

    mechanism, camera, target, options = _setup(args)
    result = import_video(
        args.video,
        args.joints_log,
        args.output,
        camera=camera,
        target=target,
        mechanism=mechanism,
        options=options,
        camera_file=args.camera,
        target_file=args.target,
        progress=not getattr(args, "quiet", False),
    )
    return _report(args, result)
