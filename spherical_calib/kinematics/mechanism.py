"""The mechanism protocol: all that the layers above kinematics know of a device (SPEC §5).

Every layer above this one (factors, calibration, identifiability, validation, planning, the
report and the command line) talks to a device through :class:`Mechanism` and never imports a
particular mechanism. A mechanism maps its parameters (P,) and a batch of joint readings
(N, J) to the platform poses T_0_M (N, 4, 4) and their parameter Jacobian (N, 6, P), with the
first-order convention of SPEC §1.4: de = [dp; dphi] in the base frame, translation first.

Implementations:

- :class:`FiveBar` — the SPEC's spherical five-bar (section 1), 14 errors, joints ``q1, q5``;
- :class:`~spherical_calib.kinematics.serial.SerialChain` — a D-H chain (section 5.1), four
  errors per joint, joints ``q1..qn``;
- :class:`KnownPoses` — a device that reports T_0_M itself (section 5.2), no parameters,
  joints ``bx, by, bz, bqw, bqx, bqy, bqz``.

A mechanism is described by a TOML file (``--mechanism FILE``) whose ``[mechanism]`` table has a
``type``; :func:`load_mechanism` reads one, :meth:`Mechanism.to_toml_dict` writes it back (the
round trip is exact), and result.json stores that dict under ``"mechanism"``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.geometry import (
    IS_LENGTH,
    PARAMETER_NAMES,
    Geometry,
    read_toml,
    toml_text,
)
from spherical_calib.kinematics.lie import make_pose, quat_to_matrix

#: Tolerance on |q| - 1 for the quaternions of known platform poses (as for observations.csv).
QUATERNION_TOLERANCE = 1e-6
#: How far past a joint limit a *reading* may lie, as a fraction of the joint's span: a pose
#: planned at the limit comes back from the encoder a hair beyond it (its noise, a stop's
#: overshoot). Calibrate and acquire judge readings with it; planning keeps the limits exact.
READING_SLACK = 1e-3


@runtime_checkable
class Mechanism(Protocol):
    """A device: parameters (P,) and joints (N, J) -> T_0_M (N, 4, 4), de/dparams (N, 6, P).

    Attributes (read-only):
        kind: ``"five-bar"``, ``"serial"`` or ``"known-poses"`` (the TOML ``type``).
        rig: ``"fixed"`` (a fixed camera sees the platform's target, SPEC §1.3) or
            ``"platform"`` (the camera rides the platform: then ``pose_and_jacobian`` gives
            T_M_0, see :mod:`~spherical_calib.kinematics.rig`).
        name: Human-readable name for reports.
        parameter_names: The P parameter names, in vector order (SPEC §1.2 / §5.1).
        parameter_is_length: True where a parameter is a length (m), else an angle (rad).
            Shape (P,).
        joint_names: The J joint columns of observations.csv / joints.csv.
        joint_is_angle: True where a joint reading is an angle (rad), else a length (m) or,
            for known poses, a pose component. Shape (J,).
        joint_limits: [[min, max], ...] per joint, rad or m, or None where there are none
            (known poses). Shape (J, 2).
        is_pointing: Whether the device is a pointing device (its platform axis z_M is what
            it aims): then pointing accuracy, compensation and the pointing criterion apply.
        joint_parameter_index: For each joint reading, the index of the parameter it is added
            to (theta_i = q_i + theta_i^0 + dtheta_i), so that an error of the reading moves
            the platform as that parameter does: the reading's Jacobian is that column of
            de/dparams. Empty for known poses (no joint readings). Shape (J,).
    """

    @property
    def kind(self) -> str: ...

    @property
    def rig(self) -> str: ...

    @property
    def name(self) -> str: ...

    @property
    def parameter_names(self) -> tuple[str, ...]: ...

    @property
    def parameter_is_length(self) -> np.ndarray: ...

    @property
    def joint_names(self) -> tuple[str, ...]: ...

    @property
    def joint_is_angle(self) -> np.ndarray: ...

    @property
    def joint_limits(self) -> np.ndarray | None: ...

    @property
    def is_pointing(self) -> bool: ...

    @property
    def joint_parameter_index(self) -> tuple[int, ...]: ...

    @property
    def n_params(self) -> int: ...

    def pose_and_jacobian(
        self, params: np.ndarray, joints: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """T_0_M (N, 4, 4) and de/dparams (N, 6, P) at params (P,) and joints (N, J).

        Raises:
            KinematicsError: joints where the mechanism cannot be assembled (with indices).
        """
        ...

    def within_limits(self, joints: np.ndarray, slack: float = 0.0) -> np.ndarray:
        """Boolean mask (N,) of the joint rows (N, J) that are valid and inside the limits,
        widened on each side by ``slack`` times each joint's span (:data:`READING_SLACK` for
        readings)."""
        ...

    def workspace_grid(self, n: int) -> np.ndarray:
        """An n-per-joint uniform grid over the joint limits, (n**J, J); known poses: error."""
        ...

    def with_parameters(self, params: np.ndarray) -> Mechanism:
        """The nominal description with the parameters added (the calibrated mechanism)."""
        ...

    def to_toml_dict(self) -> dict:
        """``{"mechanism": {...}}``: the TOML content that :func:`mechanism_from_dict` reads."""
        ...


def _grid(limits: np.ndarray, n: int) -> np.ndarray:
    axes = [np.linspace(lo, hi, n) for lo, hi in limits]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(limits))


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FiveBar:
    """The spherical five-bar of SPEC §1: the 14 errors, joints (q1, q5).

    Attributes:
        geometry: Nominal D-H geometry, joint limits and assembly mode.
    """

    geometry: Geometry = field(default_factory=Geometry.nominal)

    kind = "five-bar"
    rig = "fixed"
    name = "spherical five-bar"
    parameter_names = PARAMETER_NAMES
    joint_names = ("q1", "q5")
    is_pointing = True
    #: q1 adds to theta_1 (dtheta1, index 0), q5 to theta_5 (dtheta5, index 10).
    joint_parameter_index = (0, 10)

    @property
    def parameter_is_length(self) -> np.ndarray:
        return IS_LENGTH.copy()

    @property
    def joint_is_angle(self) -> np.ndarray:
        return np.ones(2, dtype=bool)

    @property
    def joint_limits(self) -> np.ndarray:
        return np.array(self.geometry.q_limits)

    @property
    def n_params(self) -> int:
        return len(PARAMETER_NAMES)

    def pose_and_jacobian(self, params, joints):
        from spherical_calib.kinematics.sensitivity import pose_and_sensitivity

        return pose_and_sensitivity(np.asarray(joints, float), params, self.geometry)

    def within_limits(self, joints, slack: float = 0.0) -> np.ndarray:
        q = np.asarray(joints, dtype=float)
        lim = self.joint_limits
        tolerance = np.maximum(1e-12, slack * (lim[:, 1] - lim[:, 0]))
        return np.all(np.isfinite(q), axis=-1) & self.geometry.within_limits(q, tolerance)

    def workspace_grid(self, n: int) -> np.ndarray:
        return _grid(self.joint_limits, n)

    def with_parameters(self, params) -> FiveBar:
        return FiveBar(self.geometry.with_errors(params))

    def to_toml_dict(self) -> dict:
        return {"mechanism": {"type": self.kind, "geometry": self.geometry.to_toml_dict()}}

    @staticmethod
    def from_table(table: Mapping, source: str) -> FiveBar:
        geometry = table.get("geometry")
        return FiveBar(Geometry.nominal() if geometry is None
                       else Geometry.from_toml_dict(geometry, source))  # fmt: skip


# --------------------------------------------------------------------------------------------
KNOWN_POSE_COLUMNS: tuple[str, ...] = ("bx", "by", "bz", "bqw", "bqx", "bqy", "bqz")


@dataclass(frozen=True)
class KnownPoses:
    """A device that reports its platform pose T_0_M itself (SPEC §5.2): no parameters.

    The "joints" of a row are the reported pose, ``bx, by, bz`` (m) and the unit quaternion
    ``bqw, bqx, bqy, bqz`` (Hamilton, scalar first). Calibration is then hand-eye calibration
    with a fixed camera: only T_cam_base and T_M_target are estimated.

    Attributes:
        name: Shown in reports.
    """

    name: str = "known platform poses"

    kind = "known-poses"
    rig = "fixed"
    parameter_names = ()
    joint_names = KNOWN_POSE_COLUMNS
    joint_limits = None
    is_pointing = False
    joint_parameter_index = ()

    @property
    def parameter_is_length(self) -> np.ndarray:
        return np.zeros(0, dtype=bool)

    @property
    def joint_is_angle(self) -> np.ndarray:
        return np.zeros(7, dtype=bool)

    @property
    def n_params(self) -> int:
        return 0

    def pose_and_jacobian(self, params, joints):
        b = np.asarray(joints, dtype=float).reshape(-1, 7)
        quat = b[:, 3:] / np.linalg.norm(b[:, 3:], axis=-1, keepdims=True)
        T = make_pose(quat_to_matrix(quat), b[:, :3])
        return T, np.zeros((len(b), 6, 0))

    def within_limits(self, joints, slack: float = 0.0) -> np.ndarray:
        b = np.asarray(joints, dtype=float)
        finite = np.all(np.isfinite(b), axis=-1)
        with np.errstate(invalid="ignore"):
            unit = np.abs(np.linalg.norm(b[..., 3:], axis=-1) - 1.0) <= QUATERNION_TOLERANCE
        return finite & unit

    def workspace_grid(self, n: int) -> np.ndarray:
        raise ValueError("a known-poses device has no joint space to grid")

    def with_parameters(self, params) -> KnownPoses:
        if np.asarray(params).size:
            raise ValueError("a known-poses device has no parameters")
        return self

    def to_toml_dict(self) -> dict:
        return {"mechanism": {"type": self.kind, "name": self.name}}

    @staticmethod
    def from_table(table: Mapping, source: str) -> KnownPoses:
        return KnownPoses(str(table.get("name", KnownPoses.name)))


# --------------------------------------------------------------------------------------------
MECHANISM_TYPES = ("five-bar", "serial", "known-poses")


#: The keys a ``[mechanism]`` table of each type may have (anything else is a typo: an error).
_TABLE_KEYS = {
    "five-bar": {"type", "geometry"},
    "known-poses": {"type", "name"},
    "serial": {"type", "name", "joint"},
}
#: The top-level tables of a mechanism file.
FILE_TABLES = ("mechanism", "rig")


def mechanism_from_dict(data: Mapping, source: str = "<mechanism>") -> Mechanism:
    """Parse ``{"mechanism": {"type": ..., ...}[, "rig": {"camera": ...}]}`` (a mechanism
    TOML's content, or the ``"mechanism"`` entry of result.json). With ``[rig] camera =
    "platform"`` the device is returned as its camera sees it
    (:class:`~spherical_calib.kinematics.rig.CameraOnPlatform`, SPEC §9.1).

    Raises:
        InputError: no ``[mechanism]`` table, an unknown table or key (a misspelt ``[rigg]``),
            an unknown type or rig, or a malformed description.
    """
    from spherical_calib.kinematics.rig import parse_rig_table, with_rig

    table = data.get("mechanism") if isinstance(data, Mapping) else None
    if not isinstance(table, Mapping):
        raise InputError("no [mechanism] table", source)
    unknown = sorted(set(data) - set(FILE_TABLES))
    if unknown:
        raise InputError(
            f"unknown table(s) {', '.join(f'[{u}]' for u in unknown)}; a mechanism file has "
            f"{' and '.join(f'[{t}]' for t in FILE_TABLES)}",
            source,
        )
    try:
        rig = parse_rig_table(data["rig"], source) if "rig" in data else "fixed"
    except ValueError as exc:
        raise InputError(str(exc), source) from None
    return with_rig(_device_from_table(table, source), rig)


def _device_from_table(table: Mapping, source: str) -> Mechanism:
    kind = table.get("type")
    if kind in _TABLE_KEYS:
        unknown = sorted(set(table) - _TABLE_KEYS[kind])
        if unknown:
            raise InputError(
                f"unknown key(s) {', '.join(unknown)} in the [mechanism] table of a {kind} "
                f"mechanism; known: {', '.join(sorted(_TABLE_KEYS[kind]))}",
                source,
            )
    try:
        if kind == "five-bar":
            return FiveBar.from_table(table, source)
        if kind == "known-poses":
            return KnownPoses.from_table(table, source)
        if kind == "serial":
            from spherical_calib.kinematics.serial import SerialChain

            return SerialChain.from_table(table, source)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"malformed [mechanism] ({type(exc).__name__}: {exc})", source) from None
    raise InputError(
        f"unknown mechanism type {kind!r}; choose from {', '.join(MECHANISM_TYPES)}", source
    )


def load_mechanism(path: str | os.PathLike) -> Mechanism:
    """Read a mechanism TOML file (``--mechanism FILE``); InputError naming the file."""
    return mechanism_from_dict(read_toml(path), str(path))


def save_mechanism(mechanism: Mechanism, path: str | os.PathLike, comment: str = "") -> None:
    """Write a mechanism TOML file that :func:`load_mechanism` reads back exactly."""
    from spherical_calib.outputs import write_text_atomic

    write_text_atomic(path, toml_text(mechanism.to_toml_dict(), comment), "the mechanism")


__all__ = [
    "FiveBar",
    "KNOWN_POSE_COLUMNS",
    "KnownPoses",
    "MECHANISM_TYPES",
    "Mechanism",
    "Parameters",
    "load_mechanism",
    "mechanism_from_dict",
    "save_mechanism",
]


@dataclass(frozen=True)
class Parameters:
    """Values of a mechanism's parameters, by name (the generic form of ErrorParameters).

    Attributes:
        names: Parameter names, in vector order. Shape (P,).
        vector: Values, rad or m. Shape (P,).
    """

    names: tuple[str, ...]
    vector: np.ndarray

    def __post_init__(self) -> None:
        v = np.array(self.vector, dtype=float).reshape(-1)
        if v.shape != (len(self.names),):
            raise ValueError(f"{len(self.names)} parameter names but {v.size} values")
        if not np.all(np.isfinite(v)):
            raise ValueError("parameter vector has non-finite entries")
        v.setflags(write=False)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "vector", v)

    @staticmethod
    def zero(mechanism: Mechanism) -> Parameters:
        return Parameters(tuple(mechanism.parameter_names), np.zeros(mechanism.n_params))

    @staticmethod
    def from_mapping(mechanism: Mechanism, values: Mapping[str, float]) -> Parameters:
        """From name -> value; every name must be the mechanism's, missing ones are 0."""
        names = tuple(mechanism.parameter_names)
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}; known: {names}")
        return Parameters(names, np.array([float(values.get(n, 0.0)) for n in names]))

    def as_vector(self) -> np.ndarray:
        return self.vector.copy()

    def as_dict(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.vector, strict=True)}

    def __len__(self) -> int:
        return len(self.names)
