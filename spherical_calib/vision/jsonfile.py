"""JSON file helpers for the target and camera files: errors as InputError, atomic writes."""

from __future__ import annotations

import json
import os
from typing import Any

from spherical_calib.exceptions import InputError
from spherical_calib.outputs import atomic_open


def _refuse_constant(name: str):
    raise ValueError(f"non-finite number {name} (not valid JSON)")


def read_json(path: str | os.PathLike, *, finite: bool = False) -> Any:
    """Decode a JSON file, mapping every failure to :class:`InputError` naming the file.

    ``finite`` refuses the ``NaN``, ``Infinity`` and ``-Infinity`` literals Python's json
    accepts. The one JSON reader of the package (io's readers use it too)."""
    path = str(path)
    hook = {"parse_constant": _refuse_constant} if finite else {}
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f, **hook)
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except IsADirectoryError:
        raise InputError("is a folder, expected a JSON file", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"not a valid JSON file ({exc.msg} at line {exc.lineno})", path) from None
    except ValueError as exc:  # _refuse_constant
        raise InputError(str(exc), path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"not a readable JSON file ({exc})", path) from None


def write_json(data: Any, path: str | os.PathLike, what: str = "the JSON file") -> None:
    """Write ``data`` as indented JSON atomically (see :mod:`spherical_calib.outputs`)."""
    text = json.dumps(data, indent=2) + "\n"
    with atomic_open(path, what) as f:
        f.write(text)
