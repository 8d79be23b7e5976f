"""Reading lists of joint values (``q1,q5`` columns, rad) from CSV files."""

from __future__ import annotations

import csv
import math
import os

import numpy as np

from spherical_calib.exceptions import InputError


def read_joint_columns(path: str | os.PathLike, min_rows: int = 1) -> np.ndarray:
    """The (q1, q5) columns of a CSV file with a header (e.g. a DATASET's joints.csv).

    Returns:
        q, rad. Shape (N, 2).

    Raises:
        InputError: missing file, no q1/q5 columns, short rows, non-numbers, too few rows.
    """
    path = str(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.reader(f) if any(c.strip() for c in r)]
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read file ({exc})", path) from None
    if not rows:
        raise InputError("file is empty (expected a header with q1,q5)", path)
    header = [h.strip() for h in rows[0]]
    if "q1" not in header or "q5" not in header:
        raise InputError("header lacks the columns q1 and q5", path)
    i1, i5 = header.index("q1"), header.index("q5")
    out = []
    for r, cells in enumerate(rows[1:], start=1):
        if len(cells) != len(header):
            raise InputError(f"has {len(cells)} fields, the header has {len(header)}", path, r)
        vals = []
        for name, i in (("q1", i1), ("q5", i5)):
            try:
                v = float(cells[i])
            except ValueError:
                raise InputError(
                    f"column {name!r} is not a number: {cells[i]!r}", path, r
                ) from None
            if not math.isfinite(v):
                raise InputError(f"column {name!r} is not finite", path, r)
            vals.append(v)
        out.append(vals)
    if len(out) < min_rows:
        raise InputError(f"has {len(out)} rows, at least {min_rows} needed", path)
    return np.array(out, dtype=float).reshape(-1, 2)
