"""Reading a result.json dict for people: the mechanism, its parameters, noise and outliers.

The HTML report (:mod:`.html`) and the terminal summary (:mod:`.text`) both read a result
through these functions, so that neither knows a particular mechanism: parameter names come in
the order of ``error_parameters``, their units from each entry's ``"unit"``, the held ones from
``"fixed": true`` (with the reasons of ``result["fixed"]``), and the joints from
``result["mechanism"]`` (SPEC §5; absent means the five-bar).

Display units: lengths in micrometres (µm), angles in millidegrees (mdeg) for the parameters;
residual rotations in arcsec (as result.json stores them).

Everything here raises ``ValueError`` on data that are present but malformed (an unknown unit,
an unknown mechanism type): the report then fails, rather than printing something wrong.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from spherical_calib.kinematics.geometry import IS_LENGTH, PARAMETER_NAMES
from spherical_calib.kinematics.mechanism import KNOWN_POSE_COLUMNS, FiveBar
from spherical_calib.kinematics.rig import ALL_POSE_KEYS, POSE_KEYS

_FIVE_BAR_IS_LENGTH = dict(zip(PARAMETER_NAMES, (bool(v) for v in IS_LENGTH), strict=True))
#: Prefixes of the pose tangent names in covariance.order.
POSE_PREFIXES = tuple(f"{k}." for k in ALL_POSE_KEYS)


def pose_names_of(result) -> tuple[str, str]:
    """The two estimated poses' names of a result.json dict, by its rig (SPEC §9.1)."""
    rig = (result.get("rig") or {}).get("camera", "fixed")
    return POSE_KEYS.get(rig, POSE_KEYS["fixed"])


# --------------------------------------------------------------------------- numbers


def to_float(x: object) -> float:
    """A JSON number as float; None (a NaN written as null) becomes NaN.

    Raises:
        ValueError: ``x`` is neither a number nor None.
    """
    if x is None:
        return math.nan
    if isinstance(x, bool) or not isinstance(x, int | float | np.integer | np.floating):
        raise ValueError(f"expected a number, got {x!r}")
    return float(x)


def to_array(x: object) -> np.ndarray:
    """A JSON list of numbers (None -> NaN) as a float array. Shape (n,)."""
    return np.array([to_float(v) for v in (x or [])], dtype=float)


def rms(x: np.ndarray) -> float:
    """Root mean square of the finite entries (NaN when there are none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def fmt(x: object, spec: str = ".3g", missing: str = "—") -> str:
    """``format(x, spec)``, or ``missing`` for None / NaN / inf."""
    v = to_float(x)
    return missing if not math.isfinite(v) else format(v, spec)


def display(value_si: float, is_length: bool) -> float:
    """SI (m, rad) to the display units (µm, mdeg)."""
    return value_si * 1e6 if is_length else math.degrees(value_si) * 1e3


def unit(is_length: bool) -> str:
    """The display unit: ``"µm"`` or ``"mdeg"``."""
    return "µm" if is_length else "mdeg"


def dfmt(value_si: float, is_length: bool, signed: bool = True) -> str:
    """A value in display units, 2 decimals in µm, 3 in mdeg ("—" when not finite)."""
    v = display(value_si, is_length)
    if not math.isfinite(v):
        return "—"
    return format(v, ("+" if signed else "") + (".2f" if is_length else ".3f"))


# --------------------------------------------------------------------------- the mechanism


@dataclass(frozen=True)
class MechanismView:
    """What the report shows of a mechanism.

    Attributes:
        kind: ``"five-bar"``, ``"serial"`` or ``"known-poses"``.
        name: Human-readable name.
        joint_names: The joint columns (``q1, q5``; ``q1..qn``; ``bx..bqz``).
        joint_is_angle: True where a joint reading is an angle (rad; shown in degrees), False
            for a length (m; shown in mm) or a quaternion component. Length J.
        is_pointing: A pointing device (its platform axis is what it aims).
        has_parameters: The mechanism has error parameters (not known poses).
    """

    kind: str
    name: str
    joint_names: tuple[str, ...]
    joint_is_angle: tuple[bool, ...]
    is_pointing: bool
    has_parameters: bool

    def joint_columns(self) -> list[tuple[str, bool]]:
        """(name, is_angle) of the joints worth showing per row (no quaternion parts)."""
        return [
            (n, a)
            for n, a in zip(self.joint_names, self.joint_is_angle, strict=True)
            if self.kind != "known-poses" or n in ("bx", "by", "bz")
        ]


def joint_display(values_si: np.ndarray, is_angle: bool) -> tuple[np.ndarray, str]:
    """Joint readings in display units: degrees for angles, millimetres for lengths."""
    v = np.asarray(values_si, dtype=float)
    return (np.degrees(v), "deg") if is_angle else (v * 1e3, "mm")


def _mechanism_table(result: Mapping) -> Mapping | None:
    m = result.get("mechanism")
    if m is None:
        return None
    if not isinstance(m, Mapping):
        raise ValueError(f"result 'mechanism' must be an object, got {type(m).__name__}")
    if "type" not in m and isinstance(m.get("mechanism"), Mapping):
        m = m["mechanism"]  # the TOML's content as written by Mechanism.to_toml_dict()
    return m


def mechanism_view(result: Mapping) -> MechanismView:
    """The mechanism of a result (SPEC §5): ``result["mechanism"]``, absent = the five-bar.

    Raises:
        ValueError: an unknown mechanism type, or a serial chain without joints.
    """
    m = _mechanism_table(result)
    kind = "five-bar" if m is None else m.get("type", "five-bar")
    name = None if m is None else m.get("name")
    if kind == "five-bar":
        names = tuple(FiveBar.joint_names)
        return MechanismView(kind, name or FiveBar.name, names, (True,) * len(names), True, True)
    if kind == "known-poses":
        return MechanismView(
            kind,
            name or "known platform poses",
            KNOWN_POSE_COLUMNS,
            (False,) * len(KNOWN_POSE_COLUMNS),
            False,
            False,
        )
    if kind == "serial":
        joints = m.get("joint") or m.get("joints")
        if not joints:
            raise ValueError("serial mechanism without joints in result 'mechanism'")
        kinds = [
            str(j.get("type", "revolute")) if isinstance(j, Mapping) else "revolute" for j in joints
        ]
        names = tuple(f"q{i + 1}" for i in range(len(joints)))
        default = f"serial chain of {len(joints)} joints"
        return MechanismView(
            kind, name or default, names, tuple(k != "prismatic" for k in kinds), False, True
        )
    raise ValueError(f"unknown mechanism type {kind!r} in result 'mechanism'")


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class Parameter:
    """One error parameter of a result.

    Attributes:
        name: As in ``error_parameters``.
        is_length: A length (m) rather than an angle (rad).
        value: Estimate, or the value it is held at (m or rad).
        sigma: Marginal standard deviation (m or rad); 0 or NaN for a held one.
        fixed: Held (not estimated).
        reason: Why it is held, where the result says.
        prior_sigma: Sigma of its Gaussian prior, if any (m or rad).
    """

    name: str
    is_length: bool
    value: float
    sigma: float
    fixed: bool
    reason: str | None = None
    prior_sigma: float | None = None

    @property
    def unit(self) -> str:
        """Display unit."""
        return unit(self.is_length)


def parameter_is_length(name: str, unit: str | None = None) -> bool:
    """Whether a parameter is a length (m) rather than an angle (rad).

    Args:
        name: The parameter's name.
        unit: Its ``"unit"`` entry in result.json (``"m"`` or ``"rad"``), if any; without it
            the five-bar's table, then the D-H prefixes (``dd``, ``da`` lengths; ``dtheta``,
            ``dalpha`` angles) decide.

    Raises:
        ValueError: an unknown unit, or no unit and a name that tells nothing.
    """
    if unit is not None:
        if unit not in ("m", "rad"):
            raise ValueError(f"error parameter {name!r} has unit {unit!r}; expected 'm' or 'rad'")
        return unit == "m"
    if name in _FIVE_BAR_IS_LENGTH:
        return _FIVE_BAR_IS_LENGTH[name]
    if name.startswith(("dalpha", "dtheta")):
        return False
    if name.startswith(("dd", "da")):
        return True
    raise ValueError(f"error parameter {name!r} has no unit")


def fixed_reasons(result: Mapping) -> dict[str, str | None]:
    """Name -> reason (or None) of the held parameters listed in ``result["fixed"]``.

    Entries may be names or ``{"name": ..., "reason": ...}`` objects.
    """
    out: dict[str, str | None] = {}
    for item in result.get("fixed") or []:
        if isinstance(item, str):
            out[item] = None
        elif isinstance(item, Mapping) and "name" in item:
            reason = item.get("reason")
            out[str(item["name"])] = None if reason is None else str(reason)
        else:
            raise ValueError(
                f"result 'fixed' entry {item!r} is neither a name nor an object with a name"
            )
    return out


def parameters(result: Mapping) -> list[Parameter]:
    """The error parameters of a result, in the order of ``error_parameters``."""
    reasons = fixed_reasons(result)
    out = []
    for name, entry in (result.get("error_parameters") or {}).items():
        e = entry if isinstance(entry, Mapping) else {"value": entry}
        fixed = bool(e.get("fixed")) or name in reasons
        reason = reasons.get(name) or e.get("reason")
        prior = e.get("prior_sigma")
        out.append(
            Parameter(
                name=str(name),
                is_length=parameter_is_length(name, e.get("unit")),
                value=to_float(e.get("value")),
                sigma=to_float(e.get("sigma")),
                fixed=fixed,
                reason=None if reason is None else str(reason),
                prior_sigma=None if prior is None else to_float(prior),
            )
        )
    return out


def truth_parameters(result: Mapping) -> dict[str, float]:
    """Name -> true value (m, rad) from ``result["truth"]["error_parameters"]`` (may be empty)."""
    t = (result.get("truth") or {}).get("error_parameters") or {}
    return {k: to_float(v["value"] if isinstance(v, Mapping) else v) for k, v in t.items()}


# --------------------------------------------------------------------------- the fit


def method(result: Mapping) -> str:
    """The method's name."""
    return str(result.get("method", "?"))


def convergence_reason(result: Mapping) -> str | None:
    """Why the solver stopped, where the result says (``convergence`` or ``info``)."""
    info = result.get("info") or {}
    for c in (
        result.get("convergence"),
        info.get("convergence"),
        info.get("convergence_reason"),
        info.get("stop_reason"),
    ):
        if c is None:
            continue
        if isinstance(c, Mapping):
            text = c.get("reason") or c.get("criterion") or c.get("message")
            if text is None:
                text = ", ".join(f"{k} = {v}" for k, v in c.items() if not isinstance(v, dict))
            return str(text)
        return str(c)
    return None


_NOISE_SI = {  # key -> (label, factor, unit)
    "sigma_t": ("σ_t", 1e6, "µm"),
    "sigma_t_m": ("σ_t", 1e6, "µm"),
    "sigma_r": ("σ_r", 180 / math.pi * 3600, "arcsec"),
    "sigma_r_rad": ("σ_r", 180 / math.pi * 3600, "arcsec"),
    "sigma_px": ("σ_px", 1.0, "px"),
}
_NOISE_TEXT = ("model", "description", "kind", "type")
_NOISE_SOURCE = ("source", "from", "how", "origin")


def noise_description(result: Mapping) -> tuple[str | None, str | None]:
    """(noise model, where it came from) from ``info["noise"]`` (a text or an object).

    An object may hold ``sigma_t`` (m), ``sigma_r`` (rad), ``sigma_px``, a ``model`` text and a
    ``source`` (e.g. "estimated from the residuals"); other plain entries are listed as they
    are. Returns (None, None) when the result says nothing about its noise.
    """
    info = result.get("info") or {}
    noise = info.get("noise")
    source = None
    if noise is None:
        return None, None
    if not isinstance(noise, Mapping):
        return str(noise), info.get("noise_source")
    parts = [str(noise[k]) for k in _NOISE_TEXT if isinstance(noise.get(k), str)]
    for key, (label, factor, u) in _NOISE_SI.items():
        if key in noise and not isinstance(noise[key], Mapping | list):
            parts.append(f"{label} = {fmt(to_float(noise[key]) * factor, '.4g')} {u}")
    for k in _NOISE_SOURCE:
        if k in noise:
            source = str(noise[k])
            break
    if isinstance(noise.get("estimated"), bool) and source is None:
        source = "estimated from the data" if noise["estimated"] else "given"
    known = set(_NOISE_SI) | set(_NOISE_TEXT) | set(_NOISE_SOURCE) | {"estimated"}
    for k, v in noise.items():
        if k not in known and isinstance(v, str | int | float) and not isinstance(v, bool):
            parts.append(f"{k} = {fmt(v, '.4g') if not isinstance(v, str) else v}")
    return ("; ".join(parts) or None), source


def outlier_rule(result: Mapping) -> str:
    """The rule that named the outliers, in words."""
    info = result.get("info") or {}
    rule = info.get("outlier_rule")
    if isinstance(rule, Mapping):
        rule = (
            rule.get("description")
            or rule.get("rule")
            or ", ".join(f"{k} = {v}" for k, v in rule.items())
        )
    if rule:
        return str(rule)
    thr = info.get("outlier_threshold_chi2_6")
    if thr is not None:
        return (
            f"a row whose squared whitened pose residual exceeds {fmt(thr, '.4g')} (the 99.9% "
            "point of χ² with 6 degrees of freedom)"
        )
    return "a row whose squared whitened residual exceeds the threshold"


def outliers(result: Mapping) -> list[int]:
    """0-based outlier rows."""
    return [int(i) for i in (result.get("outliers") or [])]


def n_rows(result: Mapping) -> int | None:
    """Number of observation rows, where the result says."""
    info = result.get("info") or {}
    if "n_observations" in info:
        return int(info["n_observations"])
    per_row = ((result.get("residuals") or {}).get("after") or {}).get("per_row") or {}
    if "position_um" in per_row:
        return len(per_row["position_um"])
    return None


def per_row(result: Mapping, which: str, key: str) -> np.ndarray | None:
    """``residuals[which].per_row[key]`` as an array, or None."""
    rows = ((result.get("residuals") or {}).get(which) or {}).get("per_row") or {}
    return to_array(rows[key]) if key in rows else None


def time_s(result: Mapping) -> float:
    """Solve (+ marginals) time, s, or NaN."""
    info = result.get("info") or {}
    if "time_s" in result:
        return to_float(result["time_s"])
    parts = [to_float(info[k]) for k in ("time_solve_s", "time_marginals_s") if k in info]
    return float(sum(parts)) if parts else math.nan


def images(result: Mapping) -> Sequence[str] | None:
    """The picture of each row (``info.rows.image``), or None."""
    return ((result.get("info") or {}).get("rows") or {}).get("image")
