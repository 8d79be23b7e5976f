"""result.json (SPEC §2.3): writing atomically, and reading back what later commands need."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.geometry import Geometry
from spherical_calib.kinematics.mechanism import FiveBar, Mechanism, Parameters, mechanism_from_dict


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
        errors: Estimated parameters. mechanism: the nominal mechanism they are relative to.
        T_cam_base, T_M_target: estimated poses (4, 4).
        covariance: Joint covariance over ``covariance_order`` (see result.json), or None.
        data: The whole parsed JSON.
        covariance_order: The names of the covariance's rows.
    """

    errors: Parameters
    mechanism: Mechanism
    T_cam_base: np.ndarray
    T_M_target: np.ndarray
    covariance: np.ndarray | None
    data: dict
    covariance_order: tuple[str, ...] = ()

    @property
    def geometry(self) -> Geometry | None:
        """The five-bar's nominal geometry (None for other mechanisms)."""
        return getattr(self.mechanism, "geometry", None)

    @property
    def calibrated_mechanism(self) -> Mechanism:
        return self.mechanism.with_parameters(self.errors.vector)

    @property
    def calibrated_geometry(self) -> Geometry | None:
        return getattr(self.calibrated_mechanism, "geometry", None)

    def parameter_covariance(self) -> np.ndarray | None:
        """Covariance (P, P) of all parameters in mechanism order, zero for held ones."""
        if self.covariance is None:
            return None
        names = self.mechanism.parameter_names
        out = np.zeros((len(names), len(names)))
        idx = [self.covariance_order.index(n) if n in self.covariance_order else -1
               for n in names]  # fmt: skip
        for i, a in enumerate(idx):
            for j, b in enumerate(idx):
                if a >= 0 and b >= 0:
                    out[i, j] = self.covariance[a, b]
        return out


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
        if "mechanism" in data:
            mechanism = mechanism_from_dict(data, path)
        elif "nominal_geometry" in data:
            mechanism = FiveBar(Geometry.from_toml_dict(data["nominal_geometry"], path))
        else:
            mechanism = FiveBar()
        names = mechanism.parameter_names
        params = data["error_parameters"]
        missing = [n for n in names if n not in params]
        if missing:
            raise InputError(f"error_parameters lacks {', '.join(missing)}", path)
        errors = Parameters(names, np.array([float(params[n]["value"]) for n in names]))
        X = np.array(data["T_cam_base"]["matrix"], dtype=float).reshape(4, 4)
        Y = np.array(data["T_M_target"]["matrix"], dtype=float).reshape(4, 4)
        cov_entry = data.get("covariance") or {}
        cov = cov_entry.get("matrix")
        cov = None if cov is None else np.array(cov, dtype=float)
        order = tuple(cov_entry.get("order", ()))
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"not a calibration result ({type(exc).__name__}: {exc})", path) from None
    return CalibratedModel(errors, mechanism, X, Y, cov, data, order)
