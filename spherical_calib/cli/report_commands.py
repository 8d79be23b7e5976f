"""``spherical-calib report``: the HTML report of a saved calibration result."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``report`` subcommand to the command line's subparsers."""
    p = sub.add_parser(
        "report",
        help="write the HTML report of a result.json",
        description="Write one self-contained HTML file (plots embedded) from a result.json "
        "written by 'spherical-calib calibrate': the errors with their uncertainty, "
        "correlations, identifiability, residuals, outliers, and where present the comparison "
        "of methods, the measurement system and the validation on held-out poses.",
    )
    p.add_argument("result", metavar="result.json", help="a calibration result (SPEC §2.3)")
    p.add_argument("-o", "--output", metavar="report.html", default="report.html",
                   help="where to write the report (default ./report.html)")  # fmt: skip
    p.add_argument(
        "--compare",
        metavar="OTHER.json",
        help="a second result on the same data (e.g. the other method) to compare with",
    )
    p.add_argument(
        "--validation",
        metavar="validation.json",
        help="a held-out validation written by 'spherical-calib validate -o' to include",
    )
    p.add_argument("--title", help="page title (default from the method)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Read the result(s), write the report; bad input raises InputError (exit status 2)."""
    from spherical_calib.exceptions import InputError
    from spherical_calib.io.result_json import read_json_file, read_result
    from spherical_calib.outputs import check_outputs, write_text_atomic
    from spherical_calib.report.html import build_report

    inputs = [p for p in (args.result, args.compare, args.validation) if p]
    path = check_outputs([(args.output, "the report")], inputs)[0]
    result = read_result(args.result).data
    comparison = read_result(args.compare).data if args.compare else None
    if args.validation:
        result = dict(result, validation=read_json_file(args.validation))
    try:
        text = build_report(result, comparison=comparison, title=args.title)
    except (KeyError, ValueError) as exc:  # content the readers' checks do not cover
        where = args.validation if args.validation else args.result
        raise InputError(f"the report cannot be built from it ({type(exc).__name__}: {exc})",
                         where) from None  # fmt: skip
    write_text_atomic(path, text, "the report")
    if not getattr(args, "quiet", False):
        print(f"wrote {path}")
    return 0
