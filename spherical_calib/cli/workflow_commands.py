"""``spherical-calib simulate`` and ``spherical-calib demo``: whole jobs on simulated devices."""

from __future__ import annotations

import argparse
import sys
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="render a synthetic device's pictures: a DATASET plus truth.json",
        description="Draw a device with random errors (or seed it), render pictures of the target "
        "(the built-in ChArUco board, or --target) over a grid of the workspace and write a "
        "DATASET (joints.csv, camera.json, target.json, "
        "images/) with truth.json.",
    )
    p.add_argument("outdir", metavar="OUTDIR")
    p.add_argument("--seed", type=int, default=0, help="seeds the errors and the noise")
    p.add_argument("--grid", type=int, default=8, metavar="N", help="N x N poses (default 8)")
    p.add_argument("--range-deg", type=float, default=40.0, help="grid half range (default 40)")
    p.add_argument("--error-mm", type=float, default=0.3, help="std of the length errors, mm")
    p.add_argument("--error-deg", type=float, default=0.3, help="std of the angle errors, deg")
    p.add_argument("--workers", type=int, default=2, help="rendering processes (default 2)")
    p.add_argument("--target", metavar="JSON",
                   help="target.json of the board to render (SPEC §9.2; default an 8 x 6 ChArUco "
                   "board of 4 mm squares, the size the default scene is made for)")  # fmt: skip
    p.add_argument("--mechanism", metavar="FILE",
                   help="simulate this mechanism (SPEC §5; a serial chain: N per joint over "
                   "+-range-deg around zero, within the joint limits)")  # fmt: skip
    p.set_defaults(func=run_simulate)

    p = sub.add_parser(
        "demo",
        help="the whole job on a built-in simulated device",
        description="Simulate a device, render and detect its pictures, calibrate with the factor "
        "graph (corner level) and the first-order method, validate on held-out poses, and write "
        "result.json and report.html.",
    )
    p.add_argument("outdir", metavar="OUTDIR", nargs="?", default="demo_output",
                   help="output folder (default ./demo_output)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grid", type=int, default=8, metavar="N", help="N x N poses (default 8)")
    p.add_argument("--holdout", type=int, default=16, help="held-out poses (default 16)")
    p.add_argument("--workers", type=int, default=2)
    p.set_defaults(func=run_demo)


def _progress(args) -> bool:
    return not getattr(args, "quiet", False) and sys.stderr.isatty()


def run_simulate(args: argparse.Namespace) -> int:
    from spherical_calib.exceptions import InputError
    from spherical_calib.workflow import check_simulate_outputs, default_device, simulate_dataset

    if args.grid < 2:
        raise InputError("--grid must be at least 2")
    check_simulate_outputs(args.outdir)
    q = target = None
    if args.target:
        from spherical_calib.vision.target import load_target

        target = load_target(args.target)
    if args.mechanism:
        from spherical_calib.kinematics.mechanism import load_mechanism
        from spherical_calib.kinematics.scene import joint_grid
        from spherical_calib.workflow import mechanism_device

        mechanism = load_mechanism(args.mechanism)
        if mechanism.joint_limits is None:
            raise InputError(f"a {mechanism.kind} mechanism has no joints to simulate; simulate "
                             f"a five-bar or a serial chain")  # fmt: skip
        q = joint_grid(mechanism, args.grid, args.range_deg)
        device, target = mechanism_device(mechanism, q, args.seed, args.error_mm * 1e-3,
                                          args.error_deg, target=target)  # fmt: skip
    else:
        device = default_device(args.seed, args.error_mm * 1e-3, args.error_deg, target)
    sim = simulate_dataset(
        args.outdir, device=device, q=q, grid=args.grid, range_deg=args.range_deg,
        seed=args.seed, progress=_progress(args), workers=args.workers, target=target,
    )  # fmt: skip
    if not args.quiet:
        print(f"wrote {len(sim.images)} pictures, joints.csv, camera.json, target.json and "
              f"truth.json to {sim.root}")  # fmt: skip
        mech = f" --mechanism {args.mechanism}" if args.mechanism else ""
        print(f"next: spherical-calib detect {sim.root}{mech} && spherical-calib calibrate "
              f"{sim.root}{mech}")  # fmt: skip
    return 0


def run_demo(args: argparse.Namespace) -> int:
    from spherical_calib.exceptions import InputError
    from spherical_calib.workflow import check_demo_outputs, demo_table, run_demo

    if args.grid < 2:
        raise InputError("--grid must be at least 2")
    if args.holdout < 1:
        raise InputError("--holdout must be at least 1")
    check_demo_outputs(args.outdir)
    t0 = time.perf_counter()
    log = (lambda *a: None) if args.quiet else print
    demo = run_demo(args.outdir, seed=args.seed, grid=args.grid, n_holdout=args.holdout,
                    progress=_progress(args), workers=args.workers, log=log)  # fmt: skip
    if not args.quiet:
        print()
        print(demo_table(demo))
        print(
            f"\nwrote {demo.result_path}" + (f" and {demo.report_path}" if demo.report_path else "")
        )
        print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0
