"""result.json (SPEC §2.3): writing atomically, and reading back what later commands need."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.geometry import PARAMETER_NAMES, ErrorParameters, Geometry


def _clean(obj):
    """JSON-safe: numpy to lists, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        return _clean(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(data: dict, path: str | os.PathLike) -> None:
    """Write a dict as pretty JSON, atomically (no partial file on failure)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(_clean(data), f, indent=2, allow_nan=False)
            f.write("\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@dataclass(frozen=True)
class CalibratedModel:
    """What a saved calibration gives later commands (validate, compensate, report).

    Attributes:
        errors: Estimated errors. geometry: nominal geometry they are relative to.
        T_cam_base, T_M_target: estimated poses (4, 4).
        covariance: 26x26 joint covariance (see result.json), or None.
        data: The whole parsed JSON.
    """

    errors: ErrorParameters
    geometry: Geometry
    T_cam_base: np.ndarray
    T_M_target: np.ndarray
    covariance: np.ndarray | None
    data: dict

    @property
    def calibrated_geometry(self) -> Geometry:
        return self.geometry.with_errors(self.errors)


def read_json_file(path: str | os.PathLike) -> dict:
    """A JSON object from a file (InputError naming the file when missing or malformed)."""
    path = str(path)
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not a readable JSON file ({exc})", path) from None
    if not isinstance(data, dict):
        raise InputError("expected a JSON object", path)
    return data


def read_result(path: str | os.PathLike) -> CalibratedModel:
    """Read a result.json written by ``calibrate`` (raises InputError naming the problem)."""
    path = str(path)
    data = read_json_file(path)
    try:
        params = data["error_parameters"]
        missing = [n for n in PARAMETER_NAMES if n not in params]
        if missing:
            raise InputError(f"error_parameters lacks {', '.join(missing)}", path)
        errors = ErrorParameters(np.array([float(params[n]["value"]) for n in PARAMETER_NAMES]))
        geometry = (
            Geometry.from_toml_dict(data["nominal_geometry"], path)
            if "nominal_geometry" in data
            else Geometry.nominal()
        )
        X = np.array(data["T_cam_base"]["matrix"], dtype=float).reshape(4, 4)
        Y = np.array(data["T_M_target"]["matrix"], dtype=float).reshape(4, 4)
        cov = data.get("covariance", {}).get("matrix")
        cov = None if cov is None else np.array(cov, dtype=float)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"not a calibration result ({type(exc).__name__}: {exc})", path) from None
    return CalibratedModel(errors, geometry, X, Y, cov, data)
