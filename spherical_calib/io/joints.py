"""Reading lists of joint values (``q1,q5`` columns, rad) from CSV files."""

from __future__ import annotations

import os

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.csvtable import read_csv_table


def read_joint_columns(
    path: str | os.PathLike, min_rows: int = 1, columns: tuple[str, ...] = ("q1", "q5")
) -> np.ndarray:
    """The joint columns (default the five-bar's q1, q5) of a CSV file with a header (e.g. a
    DATASET's joints.csv).

    Returns:
        The joint readings. Shape (N, len(columns)).

    Raises:
        InputError: missing file, missing columns, short rows, non-numbers, too few rows.
    """
    columns = tuple(columns)
    table = read_csv_table(path, columns, "with columns " + ",".join(columns))
    if len(table.rows) < min_rows:
        raise InputError(f"has {len(table.rows)} rows, at least {min_rows} needed", table.path)
    return table.floats(columns)
