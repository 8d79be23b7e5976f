"""JSON file helpers for the target and camera files: errors as InputError, atomic writes."""

from __future__ import annotations

import json
import os
from typing import Any

from spherical_calib.exceptions import InputError
from spherical_calib.outputs import atomic_open


def read_json(path: str | os.PathLike) -> Any:
    """Decode a JSON file, mapping every failure to :class:`InputError` naming the file."""
    path = str(path)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except IsADirectoryError:
        raise InputError("is a directory, expected a JSON file", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"invalid JSON ({exc.msg} at line {exc.lineno})", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read file ({exc})", path) from None


def write_json(data: Any, path: str | os.PathLike, what: str = "the JSON file") -> None:
    """Write ``data`` as indented JSON atomically (see :mod:`spherical_calib.outputs`)."""
    text = json.dumps(data, indent=2) + "\n"
    with atomic_open(path, what) as f:
        f.write(text)
