"""``spherical-calib crossval``: how well a calibration predicts rows it never saw (SPEC §7).

A thin parser over :func:`spherical_calib.validation.crossval.cross_validate`: K folds spread
over joint space (leave-one-out for small sets), each calibrated through the same path as
``calibrate`` and predicting its held-out rows. Prints the figures over folds (``--json``: the
JSON of SPEC §7), ``--report`` writes the HTML page, ``-o`` the JSON file.
"""

from __future__ import annotations

import argparse
import json
import sys

from spherical_calib.cli.common import add_mechanism_options, mechanism_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "crossval",
        help="cross-validate: held-out errors and predictive chi-square over every fold",
        description="K-fold cross-validation of a calibration (folds spread over joint space; "
        "leave-one-out for small data sets): each fold is calibrated on the other rows and "
        "predicts its own, with each held-out row's error and its chi-square against the "
        "covariance the calibration predicts for it. Figures are mean ± sd over folds and "
        "repeats, beside the nominal model's.",
    )
    p.add_argument("input", metavar="DATASET|OBSERVATIONS.csv")
    g = p.add_argument_group("folds")
    g.add_argument("--folds", type=int, metavar="K",
                   help="folds (default 10; leave-one-out up to 20 rows)")  # fmt: skip
    g.add_argument("--repeat", type=int, default=1, metavar="R",
                   help="deal the folds R times (default 1)")  # fmt: skip
    g.add_argument("--seed", type=int, default=0, help="seeds the folds' dealing (default 0)")
    g.add_argument("--workers", type=int, default=2, help="folds in parallel (default 2)")
    g.add_argument("--no-nominal", action="store_true",
                   help="skip the nominal model's fit per fold")  # fmt: skip
    g = p.add_argument_group("calibration (as for calibrate)")
    g.add_argument("--level", choices=("corner", "pose"),
                   help="DATASET: corner (default) or pose level")  # fmt: skip
    g.add_argument("--method", choices=("factor-graph", "first-order"), default="factor-graph")
    g.add_argument("--robust", choices=("none", "huber", "cauchy"), default="none")
    g.add_argument("--per-pose-error", choices=("estimate", "none"), default="estimate")
    g.add_argument("--refine-intrinsics", action="store_true",
                   help="DATASET, corner level: also estimate the intrinsics")  # fmt: skip
    g.add_argument("--sigma-t", type=float, metavar="M",
                   help="observations.csv: translation noise where rows give none")  # fmt: skip
    g.add_argument("--sigma-r", type=float, metavar="RAD",
                   help="observations.csv: rotation noise where rows give none")  # fmt: skip
    add_mechanism_options(g)
    p.add_argument("-o", "--output", metavar="cv.json", help="also write the JSON here")
    p.add_argument("--report", metavar="cv.html", help="write the HTML report here")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON (SPEC §7)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from spherical_calib.exceptions import InputError
    from spherical_calib.io.result_json import dumps_json
    from spherical_calib.outputs import StagedOutputs, check_outputs
    from spherical_calib.validation.crossval import cross_validate

    source = Path(args.input)
    check_outputs([(args.output, "the cross-validation"), (args.report, "the report")],
                  [source])  # fmt: skip
    if source.is_dir() and (args.sigma_t is not None or args.sigma_r is not None):
        raise InputError("--sigma-t / --sigma-r apply to an observations.csv only; a DATASET's "
                         "detections carry their own noise", str(source))  # fmt: skip
    if not source.is_dir() and args.refine_intrinsics:
        raise InputError("--refine-intrinsics needs a DATASET folder", str(source))
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    cv = cross_validate(
        source, mechanism=mechanism_from_args(args), level=args.level, method=args.method,
        folds=args.folds, repeat=args.repeat, seed=args.seed, workers=args.workers,
        progress=sys.stderr.isatty() and not args.quiet, baseline=not args.no_nominal,
        robust=args.robust, per_pose_error=args.per_pose_error,
        **({"refine_intrinsics": True} if args.refine_intrinsics else {}),
        **({"sigma_t": args.sigma_t} if args.sigma_t is not None else {}),
        **({"sigma_r": args.sigma_r} if args.sigma_r is not None else {}),
    )  # fmt: skip
    data = cv.to_json_dict()
    report = None
    if args.report:
        from spherical_calib.report.crossval import build_crossval_report

        report = build_crossval_report(cv)
    with StagedOutputs() as out:
        if args.output:
            out.write_text(args.output, dumps_json(data), "the cross-validation")
        if report is not None:
            out.write_text(args.report, report, "the report")
    if args.json:
        print(json.dumps(data, indent=2))
    elif not args.quiet:
        print(cv.table())
        written = [p for p in (args.output, args.report) if p]
        if written:
            print(f"\nwrote {' and '.join(written)}")
    return 0
