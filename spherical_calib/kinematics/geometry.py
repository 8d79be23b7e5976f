"""The device's nominal D-H geometry and its 14 error parameters (SPEC §1.1, §1.2).

D-H convention: ``H_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, i = 1..5, with the loop
closure ``H_1 H_2 H_3 H_4 H_5 = I``. Joints 1 and 5 are actuated (theta_i = q + theta_i^0),
joints 2, 3, 4 are cylindrical and passive (theta_j and d_j are solved from the loop).
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from spherical_calib.exceptions import InputError

#: The 14 error parameters, in the SPEC's order (§1.2). Units: rad and m.
PARAMETER_NAMES: tuple[str, ...] = (
    "dtheta1", "dd1", "dalpha1", "da1",
    "dalpha2", "da2", "dalpha3", "da3", "dalpha4", "da4",
    "dtheta5", "dd5", "dalpha5", "da5",
)  # fmt: skip
N_ERRORS = len(PARAMETER_NAMES)

#: For each error parameter: (D-H quantity, 0-based joint index) it is added to.
PARAMETER_TARGETS: tuple[tuple[str, int], ...] = (
    ("theta", 0), ("d", 0), ("alpha", 0), ("a", 0),
    ("alpha", 1), ("a", 1), ("alpha", 2), ("a", 2), ("alpha", 3), ("a", 3),
    ("theta", 4), ("d", 4), ("alpha", 4), ("a", 4),
)  # fmt: skip

#: True for the error parameters that are lengths (m); the others are angles (rad).
IS_LENGTH = np.array(
    [n.startswith(("dd", "da")) and not n.startswith("dalpha") for n in PARAMETER_NAMES]
)

PASSIVE_NAMES: tuple[str, ...] = ("theta2", "theta3", "theta4", "d2", "d3", "d4")


@dataclass(frozen=True)
class ErrorParameters:
    """The 14 kinematic error parameters (SPEC §1.2).

    Attributes:
        vector: [dtheta1, dd1, dalpha1, da1, dalpha2, da2, dalpha3, da3, dalpha4, da4,
            dtheta5, dd5, dalpha5, da5]; rad for the angles, m for the lengths. Shape (14,).
    """

    vector: np.ndarray = field(default_factory=lambda: np.zeros(N_ERRORS))

    def __post_init__(self) -> None:
        v = np.array(self.vector, dtype=float).reshape(-1)
        if v.shape != (N_ERRORS,):
            raise ValueError(f"error vector must have {N_ERRORS} entries, got {v.size}")
        if not np.all(np.isfinite(v)):
            raise ValueError("error vector has non-finite entries")
        v.setflags(write=False)
        object.__setattr__(self, "vector", v)

    @staticmethod
    def zero() -> ErrorParameters:
        """No errors: the nominal device."""
        return ErrorParameters(np.zeros(N_ERRORS))

    @staticmethod
    def from_vector(vector) -> ErrorParameters:
        """From a 14-vector in SPEC order (rad, m)."""
        return ErrorParameters(np.asarray(vector, dtype=float))

    @staticmethod
    def from_mapping(values: Mapping[str, float]) -> ErrorParameters:
        """From a name -> value mapping; every name must be one of the 14, missing ones are 0."""
        unknown = sorted(set(values) - set(PARAMETER_NAMES))
        if unknown:
            raise ValueError(f"unknown error parameter(s) {unknown}; known: {PARAMETER_NAMES}")
        return ErrorParameters(np.array([float(values.get(n, 0.0)) for n in PARAMETER_NAMES]))

    @staticmethod
    def coerce(errors) -> ErrorParameters:
        """Accept None (zero), an ErrorParameters, a 14-vector, a name -> value mapping, or
        any parameter object with a ``vector`` (e.g. a calibration result's ``errors``)."""
        if errors is None:
            return ErrorParameters.zero()
        if isinstance(errors, ErrorParameters):
            return errors
        if isinstance(errors, Mapping):
            return ErrorParameters.from_mapping(errors)
        return ErrorParameters.from_vector(getattr(errors, "vector", errors))

    def as_vector(self) -> np.ndarray:
        """The 14-vector (a copy), SPEC order."""
        return self.vector.copy()

    def as_dict(self) -> dict[str, float]:
        """Name -> value (rad, m), SPEC order."""
        return {n: float(v) for n, v in zip(PARAMETER_NAMES, self.vector, strict=True)}


@dataclass(frozen=True)
class Geometry:
    """Nominal D-H table of the five-bar (SPEC §1.1), plus joint limits and assembly mode.

    For joints 2, 3, 4 theta and d are passive variables: their entries in ``theta_offset`` and
    ``d`` must be zero. The default (:meth:`nominal`) is the SPEC's built-in device.

    Attributes:
        alpha: Twists alpha_1..alpha_5, rad. Shape (5,).
        a: Link lengths a_1..a_5, m. Shape (5,).
        d: Offsets d_1..d_5, m (entries 2-4 zero). Shape (5,).
        theta_offset: theta_i^0, rad (only entries 1 and 5 used, others zero). Shape (5,).
        q_limits: Joint limits [[q1_min, q1_max], [q5_min, q5_max]], rad. Shape (2, 2).
        home_passive: Passive angles (theta2, theta3, theta4) at q = (0, 0) that select the
            assembly branch, rad. Shape (3,).
    """

    alpha: np.ndarray
    a: np.ndarray
    d: np.ndarray
    theta_offset: np.ndarray
    q_limits: np.ndarray
    home_passive: np.ndarray

    def __post_init__(self) -> None:
        shapes = {"alpha": (5,), "a": (5,), "d": (5,), "theta_offset": (5,),
                  "q_limits": (2, 2), "home_passive": (3,)}  # fmt: skip
        for name, shape in shapes.items():
            v = np.array(getattr(self, name), dtype=float)
            if v.shape != shape:
                raise ValueError(f"geometry field {name} must have shape {shape}, got {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"geometry field {name} has non-finite entries")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        if np.any(self.d[1:4] != 0) or np.any(self.theta_offset[1:4] != 0):
            raise ValueError("d and theta_offset of the passive joints 2-4 must be zero")
        if np.any(self.q_limits[:, 0] >= self.q_limits[:, 1]):
            raise ValueError("joint limits must satisfy min < max")

    @staticmethod
    def nominal() -> Geometry:
        """The SPEC's default device: all twists 90 deg, a = d = 0, q in [-45, 45] deg."""
        lim = math.radians(45.0)
        return Geometry(
            alpha=np.full(5, math.pi / 2),
            a=np.zeros(5),
            d=np.zeros(5),
            theta_offset=np.zeros(5),
            q_limits=np.array([[-lim, lim], [-lim, lim]]),
            home_passive=np.radians([-90.0, 90.0, -90.0]),
        )

    def with_errors(self, errors) -> Geometry:
        """The actual D-H table: this nominal geometry plus the 14 errors (rad, m)."""
        e = ErrorParameters.coerce(errors).vector
        table = {k: np.array(getattr(self, k)) for k in ("alpha", "a", "d", "theta_offset")}
        for value, (quantity, joint) in zip(e, PARAMETER_TARGETS, strict=True):
            table["theta_offset" if quantity == "theta" else quantity][joint] += value
        return Geometry(q_limits=self.q_limits, home_passive=self.home_passive, **table)

    def errors_relative_to(self, nominal: Geometry) -> ErrorParameters:
        """The 14 errors that turn ``nominal`` into this geometry (the inverse of with_errors)."""
        out = np.empty(N_ERRORS)
        for k, (quantity, joint) in enumerate(PARAMETER_TARGETS):
            field_name = "theta_offset" if quantity == "theta" else quantity
            out[k] = getattr(self, field_name)[joint] - getattr(nominal, field_name)[joint]
        return ErrorParameters(out)

    def within_limits(self, q: np.ndarray, tolerance=1e-12) -> np.ndarray:
        """Boolean mask (...,) of joint values q (..., 2) inside the limits widened by
        ``tolerance`` (rad; one, or one per joint)."""
        q = np.asarray(q, dtype=float)
        lo, hi = self.q_limits[:, 0] - tolerance, self.q_limits[:, 1] + tolerance
        return np.all((q >= lo) & (q <= hi), axis=-1)

    # ---- TOML -------------------------------------------------------------------------------
    def to_toml_dict(self) -> dict:
        """A dict for the geometry TOML file (angles in degrees, lengths in metres)."""
        return {
            "format": "spherical_calib.geometry/1",
            "units": {"angles": "deg", "lengths": "m"},
            "joints": [
                {
                    "joint": i + 1,
                    "alpha_deg": float(np.degrees(self.alpha[i])),
                    "a_m": float(self.a[i]),
                    "d_m": float(self.d[i]),
                    "theta_offset_deg": float(np.degrees(self.theta_offset[i])),
                }
                for i in range(5)
            ],
            "limits": {
                "q1_deg": [float(x) for x in np.degrees(self.q_limits[0])],
                "q5_deg": [float(x) for x in np.degrees(self.q_limits[1])],
            },
            "assembly": {"home_passive_deg": [float(x) for x in np.degrees(self.home_passive)]},
        }

    @staticmethod
    def from_toml_dict(data: Mapping, source: str = "<geometry>") -> Geometry:
        """Parse the dict of a geometry TOML file (see :meth:`to_toml_dict`)."""
        try:
            joints = sorted(data["joints"], key=lambda j: int(j["joint"]))
            if [int(j["joint"]) for j in joints] != [1, 2, 3, 4, 5]:
                raise InputError("needs exactly joints 1..5", source)
            alpha = np.radians([float(j["alpha_deg"]) for j in joints])
            a = np.array([float(j.get("a_m", 0.0)) for j in joints])
            d = np.array([float(j.get("d_m", 0.0)) for j in joints])
            th = np.radians([float(j.get("theta_offset_deg", 0.0)) for j in joints])
            lim = data.get("limits", {})
            q_limits = np.radians(
                [lim.get("q1_deg", [-45.0, 45.0]), lim.get("q5_deg", [-45.0, 45.0])]
            )
            home = np.radians(
                data.get("assembly", {}).get("home_passive_deg", [-90.0, 90.0, -90.0])
            )
            return Geometry(
                alpha=alpha, a=a, d=d, theta_offset=th, q_limits=q_limits, home_passive=home
            )
        except InputError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed geometry ({type(exc).__name__}: {exc})", source) from None


def read_toml(path: str | os.PathLike) -> dict:
    """A TOML file's content (InputError naming the file when missing or malformed)."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read TOML ({exc})", path) from None


def toml_text(table: Mapping, comment: str = "") -> str:
    """TOML text of a table, with ``comment`` as leading ``#`` lines."""
    import tomli_w

    header = "".join(f"# {line}\n" for line in comment.splitlines()) if comment else ""
    return header + tomli_w.dumps(dict(table))


def load_geometry(path: str | os.PathLike) -> Geometry:
    """Read a geometry TOML file (raises InputError naming the file on any problem)."""
    return Geometry.from_toml_dict(read_toml(path), str(path))


def save_geometry(geometry: Geometry, path: str | os.PathLike, comment: str = "") -> None:
    """Write a geometry TOML file that :func:`load_geometry` (and ``--geometry``) accepts."""
    from spherical_calib.outputs import write_text_atomic

    write_text_atomic(path, toml_text(geometry.to_toml_dict(), comment), "the geometry")
