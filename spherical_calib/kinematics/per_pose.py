"""The device's own error at each pose: what the kinematic model cannot predict (numpy only).

A real device does not reach exactly the pose its model predicts from its readings, even when
every parameter is right: encoders have noise and backlash, a robot's reported flange pose has
its repeatability and its own model's errors, links bend. These errors differ from pose to pose
and are coherent over everything seen at one pose (every corner of a picture moves together).
They are modelled as independent zero-mean Gaussian errors of each pose, in the mechanism's own
terms:

- **joint readings** (five-bar, serial chains): reading j is off by n_j ~ N(0, sigma_j^2),
  which moves the platform as the parameter the reading is added to
  (``Mechanism.joint_parameter_index``): de = J[:, idx_j] n_j;
- **the platform pose** (any mechanism; for known poses the only term): de = [dp; dphi] with
  dp ~ N(0, sigma_t^2 I) the platform origin's displacement and dphi ~ N(0, sigma_r^2 I) its
  small rotation (SPEC §1.4's de, base frame; isotropic, so the frame does not matter).

So at a pose with parameter Jacobian J (6, P) the platform error de has covariance

    Sigma_de = sum_j sigma_j^2 J[:, idx_j] J[:, idx_j]^T + diag(sigma_t^2 I3, sigma_r^2 I3).

The calibration estimates the sigmas from the data (variance components,
:mod:`spherical_calib.calibration.variance`) and tests each term: its likelihood-ratio
statistic against the fit without it, referred to 1/2 chi2(0) + 1/2 chi2(1) (a variance at its
boundary), the solve's terms one family at 1%. A term the test does not support is reported as
such, with its statistic and p-value, and held at 0 (its sigma 0); the prediction of a new
pose carries Sigma_de beside the estimate's own uncertainty and the measurement's noise.

Each estimated sigma is stated with its relative precision p (its standard deviation over
itself, from the information) and its 95% interval, Satterthwaite's for a variance component
(SAS PROC MIXED's ``COVTEST CL``): the variance estimate taken as theta chi2(nu) / nu with
nu = 2 theta_hat^2 / Var(theta_hat) = 1 / (2 p^2), so sigma lies in
sigma_hat sqrt(nu / chi2_nu(0.975)) .. sigma_hat sqrt(nu / chi2_nu(0.025)), the quantiles by
Wilson and Hilferty's cube-root approximation (the interval's ends within 0.2% of the exact
ones for nu >= 12, p <= 0.2; the upper end 2% wide at nu = 5 and 9% at nu = 3).
A symmetric sigma_hat (1 -+ 1.96 p) misses low estimates (an estimate below the truth has
the smaller stated spread); the log-normal sigma_hat exp(-+1.96 p) (nlme's) still leaves out
the estimate's own downward bias, E log(theta_hat / theta) = -1 / nu: over 900 pose-level
sets of independent devices (1800 terms) it held the truth in 93.2%, this one in 94.1%.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

PLATFORM_COMPONENTS = ("platform translation", "platform rotation")


@dataclass(frozen=True)
class PerPoseError:
    """Standard deviations of the per-pose error terms (module docstring).

    Attributes:
        joint_names: Names of the joint readings (the mechanism's joint columns). Shape (J,).
        joint_sigma: Std of each joint reading's error, rad or m (0: none). Shape (J,).
        platform_sigma_t: Std of the platform origin's position error per axis, m.
        platform_sigma_r: Std of the platform's rotation error per axis, rad.
        precision: Relative standard deviation of each estimated sigma (name -> value), from
            the variance components' information; absent for terms not estimated.
        estimated: Names of the terms estimated above 0 (the others are 0): the supported
            ones, and terms kept whatever their test says (a known pose's).
        tests: Each tested term's (likelihood-ratio statistic, p-value) (name -> pair);
            absent for terms not tested (not in the model).
        test_size: The size of each term's test (``family_size`` / the number tested); NaN
            when none was tested.
        family_size: The size of the solve's terms' tests together (1%).
    """

    joint_names: tuple[str, ...] = ()
    joint_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    platform_sigma_t: float = 0.0
    platform_sigma_r: float = 0.0
    precision: dict[str, float] = field(default_factory=dict)
    estimated: tuple[str, ...] = ()
    tests: dict[str, tuple[float, float]] = field(default_factory=dict)
    test_size: float = math.nan
    family_size: float = math.nan

    def __post_init__(self) -> None:
        sigma = np.array(self.joint_sigma, dtype=float).reshape(len(self.joint_names))
        sigma.setflags(write=False)
        object.__setattr__(self, "joint_sigma", sigma)
        object.__setattr__(self, "joint_names", tuple(self.joint_names))

    @staticmethod
    def none(joint_names: Sequence[str] = ()) -> PerPoseError:
        """No per-pose error (every sigma 0)."""
        return PerPoseError(tuple(joint_names), np.zeros(len(joint_names)))

    @property
    def names(self) -> tuple[str, ...]:
        """Names of all the terms: the joints, then the platform's two."""
        return self.joint_names + PLATFORM_COMPONENTS

    @property
    def sigmas(self) -> np.ndarray:
        """Every term's sigma in :attr:`names` order (rad or m). Shape (J + 2,)."""
        return np.concatenate([self.joint_sigma, [self.platform_sigma_t, self.platform_sigma_r]])

    @property
    def is_zero(self) -> bool:
        return not np.any(self.sigmas > 0)

    def covariance_de(self, J: np.ndarray, joint_parameter_index: Sequence[int]) -> np.ndarray:
        """Sigma_de (module docstring) at poses with full parameter Jacobians J (..., 6, P).

        Returns:
            Covariance of de = [dp; dphi] (base frame, m and rad). Shape (..., 6, 6).
        """
        J = np.asarray(J, dtype=float)
        out = np.zeros(J.shape[:-2] + (6, 6))
        for s, idx in zip(self.joint_sigma, joint_parameter_index, strict=True):
            if s > 0:
                a = J[..., :, idx]
                out += s * s * a[..., :, None] * a[..., None, :]
        out[..., [0, 1, 2], [0, 1, 2]] += self.platform_sigma_t**2
        out[..., [3, 4, 5], [3, 4, 5]] += self.platform_sigma_r**2
        return out

    def supported(self, name: str) -> bool:
        """Whether the data support term ``name``: its test rejects at :attr:`test_size` (a
        term not tested: its sigma was estimated above 0)."""
        if name in self.tests:
            return bool(self.tests[name][1] < self.test_size)
        return name in self.estimated

    def test_rule(self) -> str:
        """The terms' test in words, with its level."""
        if not self.tests:
            return "no per-pose term tested"
        k = len(self.tests)
        each = _pct(self.test_size)
        if k > 1:
            each += f" ({_pct(self.family_size)} over the {k} terms, Bonferroni)"
        return (f"each per-pose term's likelihood-ratio statistic against the fit without it, "
                f"referred to 1/2 chi2(0) + 1/2 chi2(1) (a variance tested at its boundary); "
                f"supported when its p-value is below {each}; a term not supported is held at "
                f"0, its uncertainty counted in the predictions (a known pose's 6-DoF error is "
                f"kept, its test reported)")  # fmt: skip

    def _verdict(self) -> str:
        """'supported at 1%' / 'not supported at 1%' (the family's level)."""
        return f"at {_pct(self.family_size if math.isfinite(self.family_size) else self.test_size)}"

    def describe(self, joint_is_angle: Sequence[bool] | None = None) -> str:
        """In words, each term with its test, e.g. "per-pose error q1 reading 10.8 arcsec ±
        12% (95% 8.75–14.1 arcsec; LR 48.2, p 3.1e-12); not supported at 1%: q5 reading (LR
        1.21, p 0.14), ..."."""
        supported, rejected = [], []
        angle = [True] * len(self.joint_names) if joint_is_angle is None else list(joint_is_angle)
        kinds = [(f"{n} reading", n, s, a) for n, s, a in
                 zip(self.joint_names, self.joint_sigma, angle, strict=True)]  # fmt: skip
        kinds += [(n, n, s, a) for n, s, a in zip(
            PLATFORM_COMPONENTS, (self.platform_sigma_t, self.platform_sigma_r), (False, True),
            strict=True)]  # fmt: skip
        for label, name, s, is_angle in kinds:
            test = self.tests.get(name)
            stat = "" if test is None else f"LR {test[0]:.3g}, p {test[1]:.2g}"
            if s > 0:
                if test is not None and not self.supported(name):
                    stat += f": not supported {self._verdict()}, kept"
                bounds = self.interval(name)
                ci = f"95% {format_interval(*bounds, is_angle)}" if bounds else ""
                stat = "; ".join(x for x in (ci, stat) if x)
                stat = f" ({stat})" if stat else ""
                supported.append(f"{label} {format_sigma(s, is_angle)}{self._pm(name)}{stat}")
            elif test is not None:
                rejected.append(f"{label} ({stat})")
        text = "per-pose error " + ("; ".join(supported) if supported else
                                    "none found (no term the data support)")  # fmt: skip
        if rejected:
            text += f"; not supported {self._verdict()}: " + ", ".join(rejected)
        return text

    def interval(self, name: str, level: float = 0.95) -> tuple[float, float] | None:
        """Term ``name``'s ``level`` interval for its sigma (:func:`sigma_interval`, rad or m);
        None for a term without an estimate or precision."""
        s = dict(zip(self.names, self.sigmas, strict=True)).get(name, 0.0)
        p = self.precision.get(name)
        if not (s > 0 and p is not None and math.isfinite(p)):
            return None
        low, high = sigma_interval(s, p, level)
        return float(low), float(high)

    def _pm(self, name: str) -> str:
        p = self.precision.get(name)
        return f" ± {100 * p:.0f}%" if p is not None and math.isfinite(p) else ""

    def to_json_dict(self, joint_is_angle: Sequence[bool] | None = None) -> dict:
        """The result.json form (SPEC §11; SI units, with each term's test and relative
        precision; ``lr_statistic`` and ``p_value`` null for a term not tested)."""
        angle = [True] * len(self.joint_names) if joint_is_angle is None else list(joint_is_angle)
        terms = []
        for name, s, is_angle in zip(self.joint_names, self.joint_sigma, angle, strict=True):
            terms.append({"name": name, "kind": "joint reading", "sigma": float(s),
                          "unit": "rad" if is_angle else "m"})  # fmt: skip
        terms.append({"name": PLATFORM_COMPONENTS[0], "kind": "platform", "sigma":
                      float(self.platform_sigma_t), "unit": "m"})  # fmt: skip
        terms.append({"name": PLATFORM_COMPONENTS[1], "kind": "platform", "sigma":
                      float(self.platform_sigma_r), "unit": "rad"})  # fmt: skip
        for t in terms:
            test = self.tests.get(t["name"])
            t["supported"] = self.supported(t["name"])
            t["lr_statistic"] = None if test is None else float(test[0])
            t["p_value"] = None if test is None else float(test[1])
            if t["name"] in self.precision:
                t["relative_precision"] = float(self.precision[t["name"]])
                bounds = self.interval(t["name"])
                if bounds is not None:
                    t["interval_95"] = list(bounds)
        out = {
            "description": self.describe(joint_is_angle),
            "model": "independent per pose: joint reading errors through the parameter each "
            "reading adds to, and an isotropic platform error de = [dp; dphi] (base frame)",
            "test": self.test_rule(),
            "terms": terms,
        }
        if self.tests:
            out["test_size"] = {"each": self.test_size, "family": self.family_size}
        return out

    @staticmethod
    def from_json_dict(data: Mapping, joint_names: Sequence[str]) -> PerPoseError:
        """Read the result.json form (raises KeyError / ValueError / TypeError if malformed;
        a result written before the terms were tested has no tests)."""
        by_name = {t["name"]: t for t in data["terms"]}
        joints = np.array([float(by_name[n]["sigma"]) if n in by_name else 0.0
                           for n in joint_names])  # fmt: skip
        st = float(by_name[PLATFORM_COMPONENTS[0]]["sigma"])
        sr = float(by_name[PLATFORM_COMPONENTS[1]]["sigma"])
        values = np.concatenate([joints, [st, sr]])
        if not (np.all(np.isfinite(values)) and np.all(values >= 0)):
            raise ValueError("per-pose error sigmas must be finite and >= 0")
        precision = {n: float(t["relative_precision"]) for n, t in by_name.items()
                     if "relative_precision" in t}  # fmt: skip
        estimated = tuple(n for n, t in by_name.items() if float(t["sigma"]) > 0)
        tests = {n: (float(t["lr_statistic"]), float(t["p_value"])) for n, t in by_name.items()
                 if t.get("lr_statistic") is not None and t.get("p_value") is not None}  # fmt: skip
        size = data.get("test_size") or {}
        return PerPoseError(tuple(joint_names), joints, st, sr, precision, estimated, tests,
                            float(size.get("each", math.nan)),
                            float(size.get("family", math.nan)))  # fmt: skip


def _pct(size: float) -> str:
    return f"{100 * size:.3g}%" if math.isfinite(size) else "?"


def sigma_interval(sigma, precision, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """The ``level`` interval of a sigma estimate of relative precision p (module docstring):
    Satterthwaite's, the variance as chi2(nu) / nu with nu = 1 / (2 p^2); the upper end inf
    where nu is too small for the cube-root approximation's lower quantile (p above ~0.6).
    Arrays broadcast."""
    sigma, p = np.asarray(sigma, float), np.asarray(precision, float)
    z = NormalDist().inv_cdf(0.5 + level / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        nu = 1.0 / (2.0 * p**2)
        a, b = 1.0 - 2.0 / (9.0 * nu), np.sqrt(2.0 / (9.0 * nu))
        upper_q = nu * (a + z * b) ** 3  # chi2_nu's (1 + level) / 2 quantile
        lower_q = nu * np.maximum(a - z * b, 0.0) ** 3  # 0 where the approximation gives none
        return sigma * np.sqrt(nu / upper_q), sigma * np.sqrt(nu / lower_q)


def _unit(value: float, is_angle: bool) -> tuple[float, str]:
    """(scale from rad or m, suffix) of the unit a sigma of this size reads best in."""
    if is_angle:
        deg = math.degrees(1.0)
        return (deg, "°") if value * deg >= 0.01 else (deg * 3600, " arcsec")
    return (1e3, " mm") if value >= 1e-4 else (1e6, " µm")


def format_interval(low: float, high: float, is_angle: bool) -> str:
    """An interval of sigmas in the unit :func:`format_sigma` gives its upper end:
    "8.7–13.4 arcsec", "0.0105–0.0131°", "0.41–0.62 mm" (rad or m in)."""
    scale, suffix = _unit(high, is_angle)
    return f"{low * scale:.3g}–{high * scale:.3g}{suffix}"


def format_sigma(value: float, is_angle: bool) -> str:
    """A sigma in the unit its size reads best in: "0.0224°", "10.8 arcsec", "0.6 mm", "20 µm"
    (rad or m in; "0" for none)."""
    if value == 0:
        return "0"
    scale, suffix = _unit(value, is_angle)
    return f"{value * scale:.3g}{suffix}"


__all__ = [
    "PLATFORM_COMPONENTS",
    "PerPoseError",
    "format_interval",
    "format_sigma",
    "sigma_interval",
]
