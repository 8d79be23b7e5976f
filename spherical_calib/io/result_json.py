"""result.json (SPEC §2.3, §5.3): writing atomically, and reading it back fully validated.

Every command that reads a calibration result (``report``, ``validate``, ``compensate``,
``export-geometry``, ``plan --model``) goes through :func:`read_result`, which refuses, with an
:class:`~spherical_calib.exceptions.InputError` naming the file and the key, anything that is
not a complete, consistent result:

- the keys of SPEC §2.3 (``method``, ``converged``, ``iterations``, ``error_parameters``,
  ``covariance``, ``residuals``, ``outliers``), of their types, and the rig's two poses
  (SPEC §9.1: ``T_cam_base`` and ``T_M_target`` for the fixed camera, the default; ``T_M_cam``
  and ``T_base_target`` with ``"rig": {"camera": "platform"}``);
- finite numbers only (``NaN`` / ``Infinity`` literals are refused anywhere in the file);
- the mechanism: the ``"mechanism"`` entry (SPEC §5: the mechanism TOML's content as JSON,
  either ``{"mechanism": {"type": ...}}`` or the bare ``{"type": ...}`` table), or, without
  it, the five-bar of SPEC §1 on ``nominal_geometry`` (the built-in one when absent);
- ``error_parameters``: exactly the mechanism's ``parameter_names``, each with a finite
  ``value`` and a finite ``sigma >= 0``; held ones (``"fixed": true``) with ``"sigma": 0.0``;
- the two poses: 4x4 SE(3) matrices, rotation orthonormal to
  :data:`ROTATION_TOLERANCE` with determinant +1, last row ``0 0 0 1``;
- ``covariance``: ``order`` lists distinct names, every estimated parameter and the twelve
  pose tangent names (:data:`POSE_TANGENT_NAMES`), held parameters optionally (SPEC §5.3
  leaves them out; older results list all parameters first, with zero rows for held ones);
  ``matrix`` is square, of ``len(order)``, symmetric and positive semi-definite. Both tests
  are made on the correlation scale ``C_ij / (s_i s_j)``, ``s = sqrt(diag C)``, so that
  variances of m^2 (1e-12) and rad^2 (1e-8) are judged alike: asymmetry at most
  :data:`SYMMETRY_TOLERANCE`, eigenvalues at least ``-PSD_TOLERANCE * max eigenvalue``, and a
  zero variance only with zero covariances.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.geometry import ErrorParameters, Geometry
from spherical_calib.kinematics.mechanism import FiveBar, Mechanism, mechanism_from_dict
from spherical_calib.kinematics.observation import POSE_TANGENT
from spherical_calib.kinematics.per_pose import PerPoseError
from spherical_calib.kinematics.rig import (
    ALL_POSE_KEYS,
    chain_poses,
    covariance_to_user,
    device_of,
    parse_rig_table,
    pose_keys,
    pose_tangent_names,
    rig_of,
    rows_to_user,
    user_poses,
    with_rig,
)
from spherical_calib.measurements import MeasurementNoise
from spherical_calib.outputs import atomic_open
from spherical_calib.vision.jsonfile import read_json

#: Names of the pose tangent coordinates in ``covariance.order``, after the parameters.
POSE_TANGENT_NAMES: tuple[str, ...] = tuple(f"T_cam_base.{c}" for c in POSE_TANGENT) + tuple(
    f"T_M_target.{c}" for c in POSE_TANGENT
)
#: The keys every result.json has (SPEC §2.3).
REQUIRED_KEYS: tuple[str, ...] = (
    "method",
    "converged",
    "iterations",
    "error_parameters",
    "covariance",
    "residuals",
    "outliers",
)
#: Largest |R^T R - I| entry accepted in a pose's rotation.
ROTATION_TOLERANCE = 1e-6
#: Largest deviation of a pose's last row from 0 0 0 1.
LAST_ROW_TOLERANCE = 1e-9
#: Largest |C_ij - C_ji| / (s_i s_j) accepted in the covariance.
SYMMETRY_TOLERANCE = 1e-8
#: Smallest eigenvalue of the correlation matrix accepted, relative to the largest.
PSD_TOLERANCE = 1e-8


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


def dumps_json(data: dict) -> str:
    """``data`` as the pretty JSON text :func:`write_json` writes (NaN/inf become null)."""
    return json.dumps(_clean(data), indent=2, allow_nan=False) + "\n"


def write_json(data: dict, path: str | os.PathLike, what: str = "the JSON file") -> None:
    """Write a dict as pretty JSON, atomically (an existing file is untouched on failure)."""
    text = dumps_json(data)
    with atomic_open(path, what) as f:
        f.write(text)


def read_json_file(path: str | os.PathLike, *, finite: bool = False) -> dict:
    """A JSON object from a file (InputError naming the file when missing or malformed).

    Args:
        path: The file.
        finite: Refuse the ``NaN``, ``Infinity`` and ``-Infinity`` literals Python's json
            accepts.
    """
    path = str(path)
    data = read_json(path, finite=finite)
    if not isinstance(data, dict):
        raise InputError("expected a JSON object", path)
    return data


# ---- the model ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibratedModel:
    """What a saved, validated calibration gives later commands (validate, compensate, ...).

    Attributes:
        mechanism: The nominal mechanism the parameters are relative to.
        parameters: Estimated (and held) parameter values, in ``mechanism.parameter_names``
            order; rad and m. Shape (P,).
        sigma: Their standard deviations (0 for held ones), rad and m. Shape (P,).
        fixed: Names of the held parameters.
        T_cam_base, T_M_target: The observation chain's camera-side and target-side poses
            X and Y (T_C_T = X · P(q) · Y, :mod:`~spherical_calib.kinematics.rig`): T_C_0 and
            T_M_T for the fixed camera; T_C_M (T_M_cam's inverse) and T_0_T for the camera on
            the platform. m. Shape (4, 4) each.
        covariance: Joint covariance over :attr:`covariance_names` (the P parameters in
            mechanism order, then the tangents of X and Y), whatever the file's layout; zero
            rows and columns for held parameters. Shape (P + 12, P + 12).
        data: The whole parsed JSON.
        source: The file, for messages.
        per_pose_error: The device's per-pose error the calibration estimated (none for a
            result written before the package modelled it).
        measurement_noise: The measurement noise as it applies to a new row.
        fitted_rows: The rows it was fitted to (SPEC §7: image and joint values each), or
            None when the result does not record them.
        intrinsics_covariance: With refined intrinsics, their covariance and cross-covariance
            with the unknowns over :attr:`covariance_names` (the chain's tangents), as
            :attr:`~spherical_calib.calibration.result.CalibrationResult.intrinsics_covariance`;
            None otherwise.
    """

    mechanism: Mechanism
    parameters: np.ndarray
    sigma: np.ndarray
    fixed: tuple[str, ...]
    T_cam_base: np.ndarray
    T_M_target: np.ndarray
    covariance: np.ndarray
    data: dict
    source: str = "<memory>"
    per_pose_error: PerPoseError = field(default_factory=PerPoseError)
    measurement_noise: MeasurementNoise = field(default_factory=lambda: MeasurementNoise("rows"))
    fitted_rows: tuple[dict, ...] | None = None
    intrinsics_covariance: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(self.mechanism.parameter_names)

    @property
    def covariance_names(self) -> tuple[str, ...]:
        """The parameters, then the chain's pose tangents (X as ``T_cam_base.*``, Y as
        ``T_M_target.*``, whatever the rig)."""
        return self.parameter_names + POSE_TANGENT_NAMES

    @property
    def rig(self) -> str:
        return rig_of(self.mechanism)

    @property
    def user_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """The two poses as the rig names them (result.json's keys, SPEC §9.1)."""
        return user_poses(self.mechanism, self.T_cam_base, self.T_M_target)

    def fixed_camera(self, what: str = "this command") -> None:
        """InputError unless the result is of the fixed-camera rig (for a command that
        cannot use a camera-on-platform result)."""
        if self.rig != "fixed":
            raise InputError(
                f"{what} cannot use a camera-on-platform result (rig {self.rig!r}); it needs "
                "a fixed-camera one",
                self.source,
            )

    def five_bar(self, what: str = "this command") -> FiveBar:
        """The mechanism as a :class:`FiveBar`, or InputError when the result is of another."""
        if not isinstance(device_of(self.mechanism), FiveBar):
            raise InputError(
                f"{what} needs a five-bar result; this one is of a {self.mechanism.kind} "
                f"mechanism ({self.mechanism.name})",
                self.source,
            )
        return device_of(self.mechanism)

    @property
    def errors(self) -> ErrorParameters:
        """The five-bar's 14 errors (InputError for another mechanism)."""
        self.five_bar()
        return ErrorParameters(self.parameters)

    @property
    def geometry(self) -> Geometry:
        """The five-bar's nominal geometry (InputError for another mechanism)."""
        return self.five_bar().geometry

    @property
    def calibrated_geometry(self) -> Geometry:
        return self.geometry.with_errors(self.errors)


# ---- validation ---------------------------------------------------------------------------------
def _show(value) -> str:
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _number(value, where: str, source: str, *, nonnegative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{where} must be a number, got {_show(value)}", source)
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{where} is not finite ({value})", source)
    if nonnegative and v < 0:
        raise InputError(f"{where} must not be negative, got {v:g}", source)
    return v


def _matrix(value, where: str, source: str) -> np.ndarray:
    """A finite 2-D matrix from a list of rows of numbers."""
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise InputError(f"{where} must be a non-empty list of rows, got {_show(value)}", source)
    n_cols = len(value[0])
    for i, row in enumerate(value):
        if len(row) != n_cols:
            raise InputError(f"{where} row {i} has {len(row)} entries, row 0 has {n_cols}", source)
        for j, v in enumerate(row):
            _number(v, f"{where}[{i}][{j}]", source)
    if n_cols == 0:
        raise InputError(f"{where} has empty rows", source)
    return np.array(value, dtype=float)


def _mapping(data: Mapping, key: str, source: str, where: str | None = None) -> Mapping:
    value = data.get(key)
    if not isinstance(value, Mapping):
        what = "null" if value is None else f"a {type(value).__name__}"
        raise InputError(f"{where or key} must be a JSON object, got {what}", source)
    return value


def validate_pose(value, key: str, source: str) -> np.ndarray:
    """A ``{"matrix": [[4x4]]}`` entry as an SE(3) matrix (4, 4); InputError otherwise."""
    if not isinstance(value, Mapping):
        raise InputError(f'{key} must be {{"matrix": [[4x4]]}}, got {_show(value)}', source)
    if "matrix" not in value:
        raise InputError(f"{key} lacks 'matrix'", source)
    T = _matrix(value["matrix"], f"{key}.matrix", source)
    if T.shape != (4, 4):
        raise InputError(f"{key}.matrix is {T.shape[0]}x{T.shape[1]}, expected 4x4", source)
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > LAST_ROW_TOLERANCE:
        raise InputError(f"{key}.matrix: last row must be 0 0 0 1, got {T[3].tolist()}", source)
    R = T[:3, :3]
    off = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if off > ROTATION_TOLERANCE or det <= 0:
        raise InputError(
            f"{key}.matrix: rotation part is not a rotation (max |R^T R - I| = {off:.3g}, "
            f"det R = {det:.6g}; expected orthonormal with det +1)",
            source,
        )
    return T


def result_mechanism(data: Mapping, source: str) -> Mechanism:
    """The mechanism of a result: its ``"mechanism"`` entry, else the five-bar of §1."""
    if "mechanism" not in data:
        if "nominal_geometry" in data:
            return FiveBar(Geometry.from_toml_dict(data["nominal_geometry"], source))
        return FiveBar(Geometry.nominal())
    entry = data["mechanism"]
    if not isinstance(entry, Mapping):
        raise InputError(f"mechanism must be a JSON object, got {_show(entry)}", source)
    holder = entry if isinstance(entry.get("mechanism"), Mapping) else {"mechanism": entry}
    return mechanism_from_dict(holder, f"{source} (key 'mechanism')")


def _parameters(data: Mapping, names: tuple[str, ...], mechanism: Mechanism, source: str):
    params = _mapping(data, "error_parameters", source)
    missing = [n for n in names if n not in params]
    if missing:
        raise InputError(
            f"error_parameters lacks {', '.join(missing)} (the {mechanism.name} has "
            f"{len(names)} parameters)",
            source,
        )
    extra = [str(n) for n in params if n not in names]
    if extra:
        raise InputError(
            f"error_parameters has {', '.join(extra)}, not a parameter of the "
            f"{mechanism.name}" + (f" ({', '.join(names)})" if names else " (it has none)"),
            source,
        )
    values, sigma, fixed = np.zeros(len(names)), np.zeros(len(names)), []
    for k, n in enumerate(names):
        entry = params[n]
        where = f"error_parameters.{n}"
        if not isinstance(entry, Mapping):
            raise InputError(f'{where} must be {{"value": ..., "sigma": ...}}', source)
        for key in ("value", "sigma"):
            if key not in entry:
                raise InputError(f"{where} lacks '{key}'", source)
        values[k] = _number(entry["value"], f"{where}.value", source)
        sigma[k] = _number(entry["sigma"], f"{where}.sigma", source, nonnegative=True)
        held = entry.get("fixed", False)
        if not isinstance(held, bool):
            raise InputError(f"{where}.fixed must be true or false, got {_show(held)}", source)
        if held:
            if sigma[k] != 0.0:
                raise InputError(f"{where} is held (fixed) but its sigma is {sigma[k]:g}", source)
            fixed.append(n)
    return values, sigma, tuple(fixed)


def validate_covariance(
    C: np.ndarray, order: list[str], source: str, where: str = "covariance.matrix"
) -> None:
    """Square, symmetric and PSD on the correlation scale (see the module docstring)."""
    n = len(order)
    if C.shape != (n, n):
        raise InputError(
            f"{where} is {C.shape[0]}x{C.shape[1]}, expected {n}x{n} (the length of "
            f"covariance.order)",
            source,
        )
    d = np.diag(C)
    neg = np.flatnonzero(d < 0)
    if neg.size:
        raise InputError(
            f"{where} is not positive semi-definite: the variance of {order[neg[0]]} is "
            f"{d[neg[0]]:.3g}",
            source,
        )
    s = np.sqrt(d)
    scale = np.outer(s, s)
    asym = np.abs(C - C.T)
    bad = np.argwhere(asym > SYMMETRY_TOLERANCE * scale)
    if bad.size:
        i, j = (int(v) for v in bad[0])
        raise InputError(
            f"{where} is not symmetric: entry ({order[i]}, {order[j]}) is {C[i, j]:.6g}, "
            f"({order[j]}, {order[i]}) is {C[j, i]:.6g}",
            source,
        )
    zero = s == 0
    loose = np.argwhere(zero[:, None] & (np.abs(C) > 0))
    if loose.size:
        i, j = (int(v) for v in loose[0])
        raise InputError(
            f"{where} is not positive semi-definite: {order[i]} has zero variance but a "
            f"non-zero covariance with {order[j]}",
            source,
        )
    keep = ~zero
    if np.any(keep):
        corr = C[np.ix_(keep, keep)] / scale[np.ix_(keep, keep)]
        eig = np.linalg.eigvalsh(0.5 * (corr + corr.T))
        if eig[0] < -PSD_TOLERANCE * max(eig[-1], 1.0):
            raise InputError(
                f"{where} is not positive semi-definite (smallest eigenvalue of the "
                f"correlation matrix {eig[0]:.3g}, largest {eig[-1]:.3g})",
                source,
            )


def result_rig(data: Mapping, source: str) -> str:
    """The rig of a result (``"rig": {"camera": ...}``, SPEC §9.1; ``"fixed"`` without it)."""
    if "rig" not in data:
        return "fixed"
    try:
        return parse_rig_table(data["rig"], source)
    except ValueError as exc:
        raise InputError(str(exc).replace("[rig]", "rig"), source) from None


def _covariance(data: Mapping, names: tuple[str, ...], fixed: tuple[str, ...], source: str,
                pose_names: tuple[str, ...] = POSE_TANGENT_NAMES):  # fmt: skip
    cov = _mapping(data, "covariance", source)
    for key in ("order", "matrix"):
        if key not in cov:
            raise InputError(f"covariance lacks '{key}'", source)
    order = cov["order"]
    if not isinstance(order, list) or not all(isinstance(n, str) for n in order):
        raise InputError(f"covariance.order must be a list of names, got {_show(order)}", source)
    seen = set()
    for n in order:
        if n in seen:
            raise InputError(f"covariance.order lists {n} twice", source)
        seen.add(n)
    known = set(names) | set(pose_names)
    unknown = [n for n in order if n not in known]
    if unknown:
        raise InputError(
            f"covariance.order has {', '.join(unknown)}: neither a parameter nor a pose "
            f"tangent name",
            source,
        )
    needed = [n for n in names if n not in fixed] + list(pose_names)
    missing = [n for n in needed if n not in seen]
    if missing:
        raise InputError(f"covariance.order lacks {', '.join(missing)}", source)
    C = _matrix(cov["matrix"], "covariance.matrix", source)
    validate_covariance(C, order, source)
    for k, n in enumerate(order):
        if n in fixed and C[k, k] != 0.0:
            raise InputError(
                f"covariance.matrix: {n} is held (fixed) but has variance {C[k, k]:.3g}", source
            )
    canonical = names + tuple(pose_names)
    pos = [canonical.index(n) for n in order]
    full = np.zeros((len(canonical), len(canonical)))
    full[np.ix_(pos, pos)] = C
    return full


def _intrinsics_covariance(data: Mapping, names: tuple[str, ...], source: str,
                           pose_names: tuple[str, ...]):  # fmt: skip
    """(C_kk (9, 9), C_uk (P+12, 9) over the user's tangents) of a result that refined the
    intrinsics, None for one that did not (:attr:`~spherical_calib.calibration.result.\
CalibrationResult.intrinsics_covariance`)."""
    if data.get("intrinsics_covariance") is None:
        return None
    block = _mapping(data, "intrinsics_covariance", source)
    for key in ("names", "matrix", "cross_order", "cross"):
        if key not in block:
            raise InputError(f"intrinsics_covariance lacks '{key}'", source)
    k_names = block["names"]
    if not isinstance(k_names, list) or len(k_names) != 9:
        raise InputError(f"intrinsics_covariance.names must list the 9 intrinsics, got "
                         f"{_show(k_names)}", source)  # fmt: skip
    C_kk = _matrix(block["matrix"], "intrinsics_covariance.matrix", source)
    validate_covariance(C_kk, [str(n) for n in k_names], source, "intrinsics_covariance.matrix")
    order = block["cross_order"]
    if order != data["covariance"]["order"]:
        raise InputError("intrinsics_covariance.cross_order must be covariance.order", source)
    cross = _matrix(block["cross"], "intrinsics_covariance.cross", source)
    if cross.shape != (len(order), 9):
        raise InputError(f"intrinsics_covariance.cross must be {len(order)} x 9 (covariance."
                         f"order by the intrinsics), got {cross.shape[0]} x {cross.shape[1]}",
                         source)  # fmt: skip
    canonical = names + tuple(pose_names)
    full = np.zeros((len(canonical), 9))
    full[[canonical.index(n) for n in order]] = cross
    return C_kk, full


def validate_result(data: Mapping, source: str = "<result>") -> CalibratedModel:
    """Check a parsed result.json fully (see the module docstring) and return its model.

    Raises:
        InputError: naming ``source`` and the first key that is missing or wrong.
    """
    if not isinstance(data, Mapping):
        raise InputError("expected a JSON object", source)
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise InputError(
            f"not a calibration result: lacks {', '.join(missing)} (SPEC §2.3)", source
        )
    method = data["method"]
    if not isinstance(method, str) or not method:
        raise InputError(f"method must be a name, got {_show(method)}", source)
    if not isinstance(data["converged"], bool):
        raise InputError(f"converged must be true or false, got {_show(data['converged'])}", source)
    it = data["iterations"]
    if isinstance(it, bool) or not isinstance(it, int) or it < 0:
        raise InputError(f"iterations must be a non-negative integer, got {_show(it)}", source)
    _mapping(data, "residuals", source)
    outliers = data["outliers"]
    if not isinstance(outliers, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in outliers
    ):
        raise InputError(f"outliers must be a list of row indices, got {_show(outliers)}", source)
    mechanism = with_rig(result_mechanism(data, source), result_rig(data, source))
    names = tuple(mechanism.parameter_names)
    values, sigma, fixed = _parameters(data, names, mechanism, source)
    key_a, key_b = pose_keys(mechanism)
    lacking = [k for k in (key_a, key_b) if k not in data]
    if lacking:
        raise InputError(f"not a calibration result of the {rig_of(mechanism)} rig: lacks "
                         f"{', '.join(lacking)} (SPEC §9.1)", source)  # fmt: skip
    A = validate_pose(data[key_a], key_a, source)
    B = validate_pose(data[key_b], key_b, source)
    X, Y = chain_poses(mechanism, A, B)
    user = _covariance(data, names, fixed, source, pose_tangent_names(mechanism))
    covariance = covariance_to_user(mechanism, user, A)  # the user's tangents back to the chain's
    shared = _intrinsics_covariance(data, names, source, pose_tangent_names(mechanism))
    if shared is not None:
        shared = (shared[0], rows_to_user(mechanism, shared[1], A))
    per_pose, measurement, fitted = _noise_and_rows(data, mechanism, source)
    return CalibratedModel(
        mechanism=mechanism,
        parameters=values,
        sigma=sigma,
        fixed=fixed,
        T_cam_base=X,
        T_M_target=Y,
        covariance=covariance,
        data=dict(data),
        source=source,
        per_pose_error=per_pose,
        measurement_noise=measurement,
        fitted_rows=fitted,
        intrinsics_covariance=shared,
    )


def _noise_and_rows(data: Mapping, mechanism: Mechanism, source: str):
    """(per-pose error, measurement noise, fitted rows) of a result; the defaults of a result
    written before they were recorded (no per-pose error, the rows' own noise, rows unknown)."""
    joints = tuple(mechanism.joint_names) if mechanism.joint_parameter_index else ()
    per_pose = PerPoseError.none(joints)
    if data.get("per_pose_error") is not None:
        try:
            per_pose = PerPoseError.from_json_dict(data["per_pose_error"], joints)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"per_pose_error is malformed ({exc})", source) from None
    measurement = MeasurementNoise("rows")
    if data.get("measurement_noise") is not None:
        try:
            measurement = MeasurementNoise.from_json_dict(data["measurement_noise"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"measurement_noise is malformed ({exc})", source) from None
    fitted = data.get("fitted_rows")
    if fitted is not None:
        ok = isinstance(fitted, list) and all(
            isinstance(r, dict) and all(isinstance(r.get(n), (int, float)) and not
                                        isinstance(r.get(n), bool) for n in mechanism.joint_names)
            for r in fitted
        )  # fmt: skip
        if not ok:
            raise InputError("fitted_rows must list rows with the mechanism's joint values "
                             f"({', '.join(mechanism.joint_names)})", source)  # fmt: skip
        fitted = tuple(dict(r) for r in fitted)
    return per_pose, measurement, fitted


def read_result(path: str | os.PathLike) -> CalibratedModel:
    """Read and fully validate a result.json (raises InputError naming the file and key)."""
    path = str(path)
    return validate_result(read_json_file(path, finite=True), path)


def read_pose_file(path: str | os.PathLike, mechanism=None) -> tuple[np.ndarray, np.ndarray]:
    """The chain's poses X, Y (4, 4) each from a scene.json or a result.json (SPEC §6): its
    ``T_cam_base`` and ``T_M_target``, or for a mechanism whose camera rides the platform
    (SPEC §9.1) its ``T_M_cam`` and ``T_base_target`` (returned as X = T_M_cam⁻¹, Y).

    Raises:
        InputError: a missing key or a matrix that is not SE(3), naming the file; a file of
            the other rig says so.
    """
    path = str(path)
    data = read_json_file(path, finite=True)
    keys = pose_keys(mechanism)
    for key in keys:
        if key not in data:
            other = [k for k in ALL_POSE_KEYS if k in data and k not in keys]
            hint = (f"; it has {', '.join(other)}: the other rig's poses (--camera-on)"
                    if other else "")  # fmt: skip
            raise InputError(
                f'lacks {key} (expected {{"{key}": {{"matrix": [[4x4]]}}}}){hint}', path
            )
    A, B = (validate_pose(data[k], k, path) for k in keys)
    return chain_poses(mechanism, A, B)


__all__ = [
    "POSE_TANGENT_NAMES",
    "REQUIRED_KEYS",
    "CalibratedModel",
    "dumps_json",
    "read_json_file",
    "read_pose_file",
    "read_result",
    "result_mechanism",
    "validate_covariance",
    "validate_pose",
    "validate_result",
    "write_json",
]
