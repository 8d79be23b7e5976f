"""Reading lists of joint values (``q1,q5`` columns, rad) from CSV files."""

from __future__ import annotations

import os

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.csvtable import read_csv_table


def read_joint_columns(path: str | os.PathLike, min_rows: int = 1) -> np.ndarray:
    """The (q1, q5) columns of a CSV file with a header (e.g. a DATASET's joints.csv).

    Returns:
        q, rad. Shape (N, 2).

    Raises:
        InputError: missing file, no q1/q5 columns, short rows, non-numbers, too few rows.
    """
    table = read_csv_table(path, ("q1", "q5"), "with columns q1,q5")
    if len(table.rows) < min_rows:
        raise InputError(f"has {len(table.rows)} rows, at least {min_rows} needed", table.path)
    return table.floats(("q1", "q5"))
