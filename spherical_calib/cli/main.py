"""The ``spherical-calib`` command line: a thin parser over library functions.

Each subcommand lives in a module of this package that exposes ``register(subparsers)``; it adds
its parser and sets ``func`` to a callable taking the parsed ``argparse.Namespace`` and returning
an exit status. Bad input raises :class:`~spherical_calib.exceptions.InputError`, which is mapped
here to one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from spherical_calib.exceptions import ConvergenceError, InputError

#: Modules that register subcommands, in the order they appear in ``--help``.
COMMAND_MODULES: tuple[str, ...] = (
    "workflow_commands",
    "vision_commands",
    "calibrate_commands",
    "report_commands",
    "model_commands",
    "kinematics_commands",
    "plan_commands",
    "acquire_commands",
    "import_commands",
    "compare_commands",
    "crossval_commands",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="spherical-calib",
        description="Calibrate a 2-DoF spherical parallel pointing device (spherical five-bar) "
        "from camera pictures of a ChArUco target on its platform.",
    )
    verbosity = parser.add_mutually_exclusive_group()
    verbosity.add_argument("-v", "--verbose", action="store_true", help="print more detail")
    verbosity.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"spherical_calib.cli.{name}").register(sub)
    # -v / -q also after the subcommand; SUPPRESS keeps the top-level value when absent.
    for p in sub.choices.values():
        g = p.add_mutually_exclusive_group()
        g.add_argument(
            "-v",
            "--verbose",
            action="store_true",
            default=argparse.SUPPRESS,
            help="print more detail",
        )
        g.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                       help="print only errors")  # fmt: skip
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse, dispatch, and map bad input to exit status 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(message)s")
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"spherical-calib {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ConvergenceError as exc:
        print(f"spherical-calib {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("spherical-calib: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush is quiet
        return 141


if __name__ == "__main__":
    sys.exit(main())
