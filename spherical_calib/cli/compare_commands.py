"""``spherical-calib compare``: has the device changed? (SPEC §7)

A thin parser over :func:`spherical_calib.comparison.compare_files`: two results give a
comparison, three or more a series. The summary is printed (``--json``: the JSON of SPEC §7),
``--report`` writes the HTML page. The exit status is 0 whatever the verdict; bad input is 2.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``compare`` subcommand."""
    p = sub.add_parser(
        "compare",
        help="has the device changed? compare calibrations against their uncertainty",
        description="Compare two or more calibration results (result.json) of the same device "
        "against the uncertainty each states: a chi-square test of the device's parameters "
        "(verdict at 99.9%), apart from the camera pose (a moved camera) and the target "
        "pose; z-scores per parameter, largest first; the pointing (or pose) difference over "
        "the workspace against its 2-sigma band. Three or more results are a series: trends "
        "and the test between consecutive results.",
    )
    p.add_argument(
        "results",
        nargs="+",
        metavar="RESULT.json",
        help="two or more results of one device (SPEC §2.3)",
    )
    p.add_argument("--report", metavar="compare.html", help="write the HTML report here")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON (SPEC §7)")
    p.add_argument(
        "--tolerance-arcmin",
        type=float,
        metavar="ARCMIN",
        help="pointing accuracy you need (a device that does not point: platform "
        "rotation): says whether the change matters",
    )
    p.add_argument(
        "--tolerance-mm", type=float, metavar="MM", help="platform position accuracy you need"
    )
    p.add_argument(
        "--order",
        choices=("given", "time"),
        default="given",
        help="series order: as given (default) or by each result's 'timestamp'",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Check the output, compare, print, write the report; bad input raises InputError."""
    from spherical_calib.comparison import compare_files
    from spherical_calib.exceptions import InputError
    from spherical_calib.io.result_json import dumps_json
    from spherical_calib.outputs import check_outputs, write_text_atomic

    if len(args.results) < 2:
        raise InputError("compare needs at least two results")
    out = check_outputs([(args.report, "the report")], args.results)
    obj = compare_files(
        args.results,
        order=args.order,
        tolerance_arcmin=args.tolerance_arcmin,
        tolerance_mm=args.tolerance_mm,
    )
    if out:
        from spherical_calib.report.compare import build_compare_report

        write_text_atomic(out[0], build_compare_report(obj), "the report")
    if args.json:
        print(dumps_json(obj.to_json_dict()), end="")
    elif not getattr(args, "quiet", False):
        print(obj.table())
        if out:
            print(f"wrote {out[0]}")
    return 0
