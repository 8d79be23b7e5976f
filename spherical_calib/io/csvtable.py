"""Reading CSV tables with a header, with bad input reported as InputError (file, row, column).

The one place the package's CSV readers (observations, joints, directions) share: opening and
decoding the file, skipping blank lines, checking the header and the row lengths, and parsing
finite numbers.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from spherical_calib.exceptions import InputError


@dataclass(frozen=True)
class CsvTable:
    """A parsed CSV file.

    Attributes:
        path: The file, for messages. header: column names (stripped).
        rows: Data rows (header excluded, blank lines dropped), each as long as the header.
    """

    path: str
    header: list[str]
    rows: list[list[str]]

    def index(self, name: str) -> int:
        return self.header.index(name)

    def column(self, name: str) -> list[str]:
        """The stripped text of one column, one entry per row."""
        i = self.index(name)
        return [cells[i].strip() for cells in self.rows]

    def floats(self, names: Sequence[str], allow_empty: Sequence[str] = ()) -> np.ndarray:
        """Finite numbers of the given columns, shape (N, len(names)); empty cells of the
        ``allow_empty`` columns become NaN. InputError names the 1-based row and the column."""
        out = np.empty((len(self.rows), len(names)))
        cols = [self.index(n) for n in names]
        for r, cells in enumerate(self.rows, start=1):
            for k, (name, i) in enumerate(zip(names, cols, strict=True)):
                text = cells[i].strip()
                if text == "" and name in allow_empty:
                    out[r - 1, k] = math.nan
                    continue
                out[r - 1, k] = parse_float(text, self.path, r, name)
        return out


def parse_float(text: str, path: str, row: int, column: str) -> float:
    """A finite float, or InputError naming the file, row and column."""
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"column {column!r} is not a number: {text!r}", path, row) from None
    if not math.isfinite(value):
        raise InputError(f"column {column!r} is not finite: {text!r}", path, row)
    return value


def read_csv_table(
    path: str | os.PathLike, required: Sequence[str], expected: str, what: str = "rows"
) -> CsvTable:
    """Read a CSV with a header and at least one data row.

    Args:
        path: The file. required: columns that must be in the header.
        expected: The header to suggest in messages (e.g. ``"q1,q5,tx,..."``).
        what: What the rows are, for the "no rows" message (e.g. ``"observations"``).

    Raises:
        InputError: missing or unreadable file, empty file, missing or repeated columns, no data
            rows, or a row whose length differs from the header's.
    """
    path = str(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.reader(f) if any(cell.strip() for cell in r)]
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"cannot read file ({exc})", path) from None
    if not rows:
        raise InputError(f"file is empty (expected a header {expected})", path)
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"header lacks column(s) {', '.join(missing)}; expected {expected}", path)
    if len(set(header)) != len(header):
        raise InputError("header repeats a column name", path)
    data = rows[1:]
    if not data:
        raise InputError(f"file has a header but no {what}", path)
    for r, cells in enumerate(data, start=1):
        if len(cells) != len(header):
            raise InputError(f"has {len(cells)} fields, the header has {len(header)}", path, r)
    return CsvTable(path, header, data)
