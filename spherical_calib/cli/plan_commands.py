"""``spherical-calib plan``: choose the pictures before taking them (SPEC §6)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace

from spherical_calib.exceptions import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plan",
        help="choose the poses to photograph and predict the accuracy they give",
        description="Plan N pictures from the corner-level information of candidate poses: "
        "the whole board inside the image under placement errors, facing the camera; chosen "
        "to minimise the predicted pointing RMS (D-optimality for a non-pointing mechanism); "
        "ordered for short joint travel. Two stages: a first batch from the rough placement "
        "(--scene), then, after detect and calibrate, --model result.json for the next N "
        "pictures, the placement margin taken from the first calibration's covariance. A plan "
        "too small to calibrate is refused.",
    )
    g = p.add_argument_group("set-up")
    g.add_argument("--camera", required=True, metavar="JSON", help="camera.json (SPEC §2.2)")
    g.add_argument("--target", required=True, metavar="JSON", help="target.json (SPEC §2.2)")
    m = g.add_mutually_exclusive_group()
    m.add_argument("--mechanism", metavar="FILE", help="mechanism TOML (SPEC §5)")
    m.add_argument("--geometry", metavar="FILE", help="nominal five-bar geometry TOML")
    s = g.add_mutually_exclusive_group()
    s.add_argument(
        "--scene",
        metavar="JSON",
        help="expected placement: {T_cam_base, T_M_target} (default: built-in, five-bar only)",
    )
    s.add_argument(
        "--model",
        metavar="JSON",
        help="a first result.json: its placement and information (plan the next N)",
    )
    g.add_argument(
        "--sigma-px",
        type=float,
        default=None,
        metavar="PX",
        help="corner noise std per image axis, px (default: the target type's measured noise, "
        "0.0185 for ChArUco; with --model, the noise the first calibration measured)",
    )
    d = p.add_argument_group("plan")
    d.add_argument("--pictures", type=int, default=16, metavar="N", help="pictures (default 16)")
    d.add_argument(
        "--criterion",
        choices=("pointing", "pose", "D", "A"),
        default=None,
        help="default: pointing for a pointing device, else D",
    )
    d.add_argument(
        "--candidates",
        type=int,
        default=200,
        metavar="K",
        help="candidate poses on the joint-limit grid (default 200)",
    )
    d.add_argument(
        "--margin-px",
        type=float,
        default=20.0,
        metavar="PX",
        help="free image border around the board (default 20)",
    )
    d.add_argument(
        "--max-obliqueness-deg",
        type=float,
        default=60.0,
        metavar="DEG",
        help="largest board tilt against the line of sight (default 60)",
    )
    d.add_argument(
        "--depth-of-field",
        type=float,
        nargs=2,
        default=None,
        metavar=("NEAR_M", "FAR_M"),
        help="depth range in focus, m (default: any)",
    )
    d.add_argument(
        "--placement-mm",
        type=float,
        default=None,
        metavar="MM",
        help="placement uncertainty per axis, mm (default: 3 for a placement measured by hand; "
        "with --model, 3 sigma of the board pose from its covariance, at least 0.05)",
    )
    d.add_argument(
        "--placement-deg",
        type=float,
        default=None,
        metavar="DEG",
        help="placement uncertainty per axis, deg (default: 0.5; with --model, 3 sigma, at "
        "least 0.01)",
    )
    o = p.add_argument_group("output")
    o.add_argument("-o", "--output", metavar="CSV", help="write plan.csv (joint columns)")
    o.add_argument("--json", action="store_true", help="print machine-readable JSON")
    o.add_argument("--report", metavar="HTML", help="write a self-contained plan.html")
    o.add_argument(
        "--compare",
        action="store_true",
        help="also compare grids and set-up alternatives with the plan",
    )
    o.add_argument(
        "--target-arcmin",
        type=float,
        default=None,
        metavar="X",
        help="print the number of pictures needed for a pointing RMS <= X",
    )
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> None:
    if args.pictures < 1:
        raise InputError(f"--pictures must be at least 1, got {args.pictures}")
    if args.sigma_px is not None and not (math.isfinite(args.sigma_px) and args.sigma_px > 0):
        raise InputError(f"--sigma-px must be a positive number, got {args.sigma_px}")
    if args.candidates < args.pictures:
        raise InputError(
            f"--candidates ({args.candidates}) must be at least --pictures ({args.pictures})"
        )
    for name in ("margin_px", "placement_mm", "placement_deg"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise InputError(f"--{name.replace('_', '-')} must be >= 0, got {v}")
    if not (0 < args.max_obliqueness_deg < 90):
        raise InputError("--max-obliqueness-deg must be between 0 and 90")
    if args.depth_of_field is not None:
        near, far = args.depth_of_field
        if not (0 <= near < far):
            raise InputError("--depth-of-field needs 0 <= NEAR_M < FAR_M")
    if args.target_arcmin is not None and not (args.target_arcmin > 0):
        raise InputError(f"--target-arcmin must be positive, got {args.target_arcmin}")


def run(args: argparse.Namespace) -> int:
    from spherical_calib.kinematics.geometry import load_geometry
    from spherical_calib.kinematics.mechanism import FiveBar, load_mechanism
    from spherical_calib.planning import (
        Constraints,
        compare_setups,
        default_scene,
        load_scene,
        pictures_needed,
        plan_pictures,
        scene_from_result,
    )
    from spherical_calib.planning.report import write_plan_csv, write_plan_report
    from spherical_calib.planning.scene import default_sigma_px
    from spherical_calib.vision.camera import load_camera
    from spherical_calib.vision.target import load_target

    _check(args)
    camera = load_camera(args.camera)
    target = load_target(args.target)
    mechanism = None
    if args.mechanism:
        mechanism = load_mechanism(args.mechanism)
    elif args.geometry:
        mechanism = FiveBar(load_geometry(args.geometry))
    if mechanism is not None and mechanism.joint_limits is None:
        raise InputError(
            "a mechanism without joint limits (known poses) cannot be planned", args.mechanism
        )
    sigma = default_sigma_px(target) if args.sigma_px is None else args.sigma_px
    if args.model:
        scene = scene_from_result(args.model, camera, target, mechanism, args.sigma_px)
    elif args.scene:
        scene = load_scene(args.scene, camera, target, mechanism, sigma)
    else:
        try:
            scene = default_scene(camera, target, mechanism, sigma)
        except InputError as e:  # a mechanism without a built-in placement
            raise InputError(e.message, args.mechanism) from None
    if args.sigma_px is not None:
        scene = replace(scene, sigma_source="given")
    if args.target_arcmin is not None and not scene.mechanism.is_pointing:
        raise InputError("--target-arcmin needs a pointing device")
    constraints = Constraints(
        margin_px=args.margin_px,
        max_obliqueness_deg=args.max_obliqueness_deg,
        depth_of_field_m=tuple(args.depth_of_field) if args.depth_of_field else None,
        placement_m=None if args.placement_mm is None else args.placement_mm * 1e-3,
        placement_deg=args.placement_deg,
    )
    progress = not args.json and sys.stderr.isatty()
    plan = plan_pictures(
        scene,
        args.pictures,
        criterion=args.criterion,
        constraints=constraints,
        n_candidates=args.candidates,
        progress=progress,
    )
    comparison = None
    needed = None
    if args.compare:
        comparison = compare_setups(
            scene,
            args.pictures,
            criterion=args.criterion,
            constraints=constraints,
            n_candidates=args.candidates,
            target_arcmin=args.target_arcmin,
            progress=progress,
        )
        needed = comparison.needed
    elif args.target_arcmin is not None:
        needed, _ = pictures_needed(
            scene, args.target_arcmin, constraints=constraints, n_candidates=args.candidates
        )
    if args.output:
        write_plan_csv(plan, args.output)
    if args.report:
        write_plan_report(plan, args.report, comparison)
    if args.json:
        data = plan.to_json_dict()
        if comparison is not None:
            data["compare"] = [
                vars(r) | {"criterion": _finite(r.criterion)} for r in comparison.rows
            ]
        if args.target_arcmin is not None:
            data["pictures_needed"] = {"target_arcmin": args.target_arcmin, "n": needed}
        print(json.dumps(data, indent=2))
        return 0
    print(_summary(plan))
    if comparison is not None:
        print()
        print(comparison.table())
    elif args.target_arcmin is not None:
        print(
            f"pictures needed for a pointing RMS <= {args.target_arcmin:g} arcmin: "
            + ("not reachable" if needed is None else str(needed))
        )
    for path in (args.output, args.report):
        if path:
            print(f"wrote {path}")
    return 0


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _summary(plan) -> str:
    import numpy as np

    mech = plan.scene.mechanism
    p = plan.prediction
    scale = np.where(np.asarray(mech.joint_is_angle), 180.0 / math.pi, 1e3)
    units = ["deg" if a else "mm" for a in mech.joint_is_angle]
    head = "  #  " + "".join(
        f"{n + ' (' + u + ')':>12}" for n, u in zip(mech.joint_names, units, strict=True)
    )
    lines = [
        f"{len(plan.joints)} pictures, in the order to take them "
        f"({int(plan.visibility.ok.sum())} of {len(plan.candidates)} candidates usable):",
        head,
    ]
    for k, row in enumerate(plan.joints * scale):
        lines.append(f"{k + 1:>3}  " + "".join(f"{v:12.2f}" for v in row))
    lines.append("")
    lines.append(f"{'parameter':<12}{'predicted sigma':>18}")
    for name, is_len in zip(mech.parameter_names, mech.parameter_is_length, strict=True):
        s = p.sigma[name]
        text = (
            "held"
            if name in p.fixed
            else (f"{s * 1e6:.3f} um" if is_len else f"{math.degrees(s) * 3600:.3f} arcsec")
        )
        lines.append(f"{name:<12}{text:>18}")
    lines.append("")
    if p.pointing_rms_arcmin is not None:
        lines.append(
            f"predicted pointing RMS {p.pointing_rms_arcmin:.3f} arcmin, max "
            f"{p.pointing_max_arcmin:.3f} arcmin (corner noise {plan.scene.sigma_px:.3g} "
            f"px, {plan.scene.sigma_source})"
        )
    lines.append(plan.placement.describe())
    lines.append(
        f"criterion {plan.criterion}: {plan.value:.4g} (greedy start "
        f"{plan.greedy_value:.4g}, {plan.swaps} exchanges); planned in "
        f"{plan.seconds:.2f} s"
    )
    return "\n".join(lines)
