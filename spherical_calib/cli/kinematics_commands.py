"""``spherical-calib identifiability``: how well a set of poses determines the 26 unknowns.

The answer depends on the placement (T_cam_base, T_M_target) as much as on the poses, so the
placement is taken from one of (at most one may be given):

- ``--model result.json``: the calibrated placement (and the model's errors and nominal
  geometry, which the analysis is linearised at);
- ``--scene scene.json``: the expected placement (SPEC §6 keys ``T_cam_base``, ``T_M_target``);
- ``--dataset DATASET``: the placement found from the data set's detections
  (``observations.csv``) by the closed-form robot-world/hand-eye start of calibration;
- none of them: the built-in default scene, and the command says so.

The poses are ``--poses`` (a CSV with q1,q5), else the detected poses of ``--dataset``, else a
grid over the workspace (``--grid``, ``--range-deg``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from spherical_calib.cli.common import add_mechanism_options, mechanism_from_args
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics import identifiability
from spherical_calib.kinematics.mechanism import FiveBar
from spherical_calib.kinematics.rig import device_of, rig_of
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target, workspace_grid

DEFAULT_GRID = 8
DEFAULT_RANGE_DEG = 40.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identifiability",
        help="singular values, weakest combinations and correlations for a set of poses",
        description="Identifiability of the 14 errors, T_cam_base and T_M_target from camera "
        "pose observations at the given joint poses (default: a grid over the workspace), "
        "with the placement of --dataset, --scene or --model (default: the built-in scene, "
        "camera 0.25 m from the device).",
    )
    p.add_argument("--poses", metavar="CSV", help="CSV with q1,q5 columns (rad), e.g. joints.csv")
    p.add_argument("--grid", type=int, metavar="N", help=f"N x N grid (default {DEFAULT_GRID})")
    p.add_argument("--range-deg", type=float,
                   help=f"grid half range (default {DEFAULT_RANGE_DEG:g})")  # fmt: skip
    g = p.add_argument_group("placement (T_cam_base, T_M_target); at most one")
    place = g.add_mutually_exclusive_group()
    place.add_argument("--dataset", metavar="DATASET",
                       help="a detected DATASET: the placement from its observations.csv "
                       "(closed-form hand-eye start), and its poses unless --poses")  # fmt: skip
    place.add_argument("--scene", metavar="scene.json",
                       help='the expected placement: {"T_cam_base": {"matrix": ...}, '
                       '"T_M_target": {"matrix": ...}}')  # fmt: skip
    place.add_argument(
        "--model",
        metavar="result.json",
        help="a calibration result: its placement, errors and nominal geometry",
    )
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
    add_mechanism_options(p)
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run)


def placement(args: argparse.Namespace, mechanism):
    """(T_cam_base, T_M_target, parameters, mechanism, description, dataset observations)."""
    from spherical_calib.io.result_json import read_pose_file, read_result

    if args.model:
        if args.geometry or args.mechanism:
            raise InputError("--geometry / --mechanism do not apply with --model: the result's "
                             "mechanism is used")  # fmt: skip
        model = read_result(args.model)
        return (model.T_cam_base, model.T_M_target, model.parameters, model.mechanism,
                f"the calibration result {args.model}", None)  # fmt: skip
    if args.scene:
        X, Y = read_pose_file(args.scene, mechanism)
        return X, Y, None, mechanism, f"the scene {args.scene}", None
    if args.dataset:
        from spherical_calib.calibration import prepare
        from spherical_calib.io.observations import read_observations

        root = Path(args.dataset)
        if not root.is_dir():
            raise InputError("is not a DATASET folder", str(root))
        csv_path = root / "observations.csv"
        if not csv_path.exists():
            raise InputError("DATASET has no observations.csv; run 'spherical-calib detect' "
                             "first", str(root))  # fmt: skip
        obs = read_observations(csv_path, mechanism.joint_names)
        problem = prepare(obs, mechanism, check_identifiability=False)
        return (problem.T_cam_base0, problem.T_M_target0, None, mechanism,
                f"the detections of {root} (closed-form hand-eye start, nominal model)",
                obs)  # fmt: skip
    if rig_of(mechanism) == "platform" and mechanism.kind == "five-bar":
        from spherical_calib.kinematics.scene import default_platform_placement
        from spherical_calib.workflow import platform_target

        board = platform_target()
        X, Y = default_platform_placement(mechanism, board.size)
        Y = Y @ board.T_board_target
        return (X, Y, None, mechanism, "the built-in camera-on-platform scene (the board "
                "0.45 m ahead at home); give --dataset, --scene or --model for your own",
                None)  # fmt: skip
    if not isinstance(mechanism, FiveBar):
        raise InputError(f"a {mechanism.kind} mechanism has no built-in scene: give its placement "
                         f"with --dataset, --scene or --model")  # fmt: skip
    return (default_T_cam_base(), default_T_M_target(), None, mechanism,
            "the built-in default scene (camera 0.25 m from the device); give --dataset, "
            "--scene or --model for your own", None)  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from spherical_calib.io.joints import read_joint_columns

    mechanism = mechanism_from_args(args)
    X, Y, errors, mechanism, where, obs = placement(args, mechanism)
    grid_given = [f for f, v in (("--grid", args.grid), ("--range-deg", args.range_deg))
                  if v is not None]  # fmt: skip
    if args.poses:
        q = read_joint_columns(args.poses, columns=mechanism.joint_names)
        poses = f"{args.poses}"
    elif obs is not None:
        q, poses = obs.q, f"the {len(obs)} detected pictures of {args.dataset}"
    elif mechanism.joint_limits is None:
        raise InputError(f"a {mechanism.kind} mechanism has no joint space to grid: give --poses "
                         f"or --dataset")  # fmt: skip
    else:
        n = DEFAULT_GRID if args.grid is None else args.grid
        if n < 2:
            raise InputError(f"--grid must be at least 2, got {n}")
        if isinstance(device_of(mechanism), FiveBar):
            half = DEFAULT_RANGE_DEG if args.range_deg is None else args.range_deg
            q, poses = workspace_grid(n, half), f"a {n} x {n} grid over +-{half:g} deg"
        else:
            if args.range_deg is not None:
                raise InputError(
                    "--range-deg applies to the five-bar's grid; a "
                    f"{mechanism.kind} mechanism's grid spans its joint limits"
                )
            q = mechanism.workspace_grid(n)
            poses = f"a grid of {n} per joint over the joint limits ({len(q)} poses)"
        grid_given = []
    if grid_given:
        raise InputError(
            f"{' and '.join(grid_given)} "
            f"{'does' if len(grid_given) == 1 else 'do'} not apply: the poses are {poses}"
        )
    report = identifiability(
        q, X, Y, errors=errors, mechanism=mechanism, sigma_t=args.sigma_t, sigma_r=args.sigma_r,
    )  # fmt: skip
    from spherical_calib.kinematics.identifiable import identifiable_for

    base = identifiable_for(mechanism, q, X, Y, args.sigma_t, args.sigma_r, params=errors)
    if args.json:
        print(json.dumps({
            "base_parameters": list(base.kept),
            "dependent": base.fixed,
            "placement": {"source": where, "T_cam_base": {"matrix": np.asarray(X).tolist()},
                          "T_M_target": {"matrix": np.asarray(Y).tolist()}},
            "poses": {"source": poses, "n": int(len(q))},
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
        print(f"placement (T_cam_base, T_M_target): {where}")
        print(f"poses: {poses}")
        print(report.table())
        if base.fixed:
            print("parameters these poses cannot tell from the poses or each other (calibrate "
                  "holds them if no pose set could, else refuses the data):")  # fmt: skip
            for name, why in base.fixed.items():
                print(f"    {name:<8} {why}")
    return 0
