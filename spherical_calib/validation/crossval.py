"""Cross-validation: how well a calibration predicts rows it never saw, over every split.

**Folds.** K-fold, with the folds spread over joint space: the rows are ordered along a Morton
(Z-order) curve of their joint values (each normalised to [0, 1]; more than three joints, or a
known pose's seven columns, are first reduced to their three principal directions), and each
run of K consecutive rows is dealt to the K folds in a random order. Every fold then has one
row of each neighbourhood, so it covers the workspace and its rows are predicted from
neighbours on all sides (alternate rows of a grid would leave whole lines of joint values out,
and "halves" would extrapolate). Small data sets (at most :data:`LEAVE_ONE_OUT_ROWS` rows, or
K >= N) are left out one row at a time. ``repeat`` deals the folds again at random.

**Each fold** calibrates on the other rows through the one calibration path
(:func:`~spherical_calib.calibration.calibrate_rows`: same level, method, noise model and
options as the whole data set) and predicts its own rows (:func:`~.holdout.validate`): the
residual of each held-out row, the covariance the calibration predicts for it (the estimate's
own uncertainty, the device's per-pose error and the measurement's noise), its chi2, the
position, rotation and (for a pointing device) pointing errors. At the corner level a held-out
picture's measured pose is its free-pose fit at the fold's camera (its refined intrinsics
where they are refined), so it is consistent with what the fold fitted.

**The nominal baseline** of a fold is the same calibration with every mechanism parameter held
at zero (the nominal model with its two poses fitted to the same training rows): what the
calibration gains on data it never saw.

**Figures** are over folds and repeats: the mean and the standard deviation of the folds'
figures (the spread is the folds', not a standard error).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import ConvergenceError, InputError
from spherical_calib.measurements import CornerData, Observations
from spherical_calib.stats import dof_range_text
from spherical_calib.validation.holdout import chi2_reference

#: Data sets of at most this many rows are left out one row at a time.
LEAVE_ONE_OUT_ROWS = 20
DEFAULT_FOLDS = 10
RAD_TO_ARCMIN = 180.0 / math.pi * 60.0


def spread_folds(joints: np.ndarray, k: int, rng: np.random.Generator) -> list[np.ndarray]:
    """K disjoint folds covering every row, spread over joint space (module docstring).

    Args:
        joints: The rows' joint values (N, J).
        k: Folds (k >= N: leave one out).

    Returns:
        k arrays of row indices (sorted), together every row once.
    """
    x = np.asarray(joints, float)
    n = len(x)
    if k >= n:
        return [np.array([i]) for i in range(n)]
    if x.shape[1] > 3:
        c = x - x.mean(axis=0)
        _, _, vt = np.linalg.svd(c / np.maximum(c.std(axis=0), 1e-300), full_matrices=False)
        x = c @ vt[:3].T
    span = np.ptp(x, axis=0)
    u = np.where(span > 0, (x - x.min(axis=0)) / np.where(span > 0, span, 1.0), 0.0)
    order = np.argsort(_morton(u), kind="stable")
    fold = np.empty(n, int)
    for start in range(0, n, k):
        run = order[start : start + k]
        fold[run] = rng.permutation(k)[: len(run)]
    return [np.flatnonzero(fold == f) for f in range(k)]


def _morton(u: np.ndarray, bits: int = 10) -> np.ndarray:
    """Z-order codes of points in [0, 1]^d (d <= 3)."""
    q = np.minimum((u * (1 << bits)).astype(np.int64), (1 << bits) - 1)
    code = np.zeros(len(u), np.int64)
    d = u.shape[1]
    for b in range(bits):
        for j in range(d):
            code |= ((q[:, j] >> b) & 1) << (b * d + j)
    return code


@dataclass(frozen=True)
class Fold:
    """One fold's predictions of its held-out rows.

    Attributes:
        repeat, index: Which repeat and fold.
        rows: The held-out rows (0-based, in the data set). images: their pictures (or None).
        residual: Each held-out row's residual [t; r] (n, 6). predicted_covariance: (n, 6, 6).
        chi2: r^T S^-1 r per row (n,).
        position_m, rotation_rad: Each row's position and rotation error (n,).
        pointing_rad: Each row's pointing error (n,) (empty for a device that does not point).
        baseline_position_m, baseline_rotation_rad, baseline_pointing_rad: The nominal model's
            (empty without parameters).
        per_pose_error: The fold's estimated per-pose error, in words.
        chi2_dof: Each row's reference dof nu (chi2 / 6 as F(6, nu); inf: chi2(6)), from what
            the fold's noise model estimated (:func:`~.holdout.prediction_dof`) (n,).
        converged: Whether the fold's calibration converged (its solve and its noise model).
        convergence: Its solver's account, in words.
    """

    repeat: int
    index: int
    rows: np.ndarray
    images: tuple[str, ...] | None
    residual: np.ndarray
    predicted_covariance: np.ndarray
    chi2: np.ndarray
    position_m: np.ndarray
    rotation_rad: np.ndarray
    pointing_rad: np.ndarray
    baseline_position_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    baseline_rotation_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    baseline_pointing_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    per_pose_error: str = ""
    chi2_dof: np.ndarray | None = None
    converged: bool = True
    convergence: str = ""

    @property
    def mean_chi2_per_dof(self) -> float:
        return float(np.mean(self.chi2) / 6.0)

    def reference_dof(self) -> np.ndarray:
        return chi2_reference(self.chi2, self.chi2_dof)[0]

    def chi2_equivalent(self) -> np.ndarray:
        """Each row's chi2 / 6 referred to F(6, nu), on the chi2(6) / 6 scale (mean 1 when
        honest; :func:`~spherical_calib.stats.f_as_chi2`)."""
        return chi2_reference(self.chi2, self.chi2_dof)[2]

    def figures(self) -> dict:
        """The fold's figures: "position_mean_m", "rotation_mean_rad", "mean_chi2_per_dof",
        "pointing_rms_arcmin" (a pointing device), and the nominal model's under "nominal"
        (a mechanism with parameters)."""
        out = {
            "position_mean_m": float(np.mean(self.position_m)),
            "rotation_mean_rad": float(np.mean(self.rotation_rad)),
            "mean_chi2_per_dof": self.mean_chi2_per_dof,
            "mean_chi2_equivalent_per_dof": float(np.mean(self.chi2_equivalent())),
        }
        if self.pointing_rad.size:
            out["pointing_rms_arcmin"] = _rms(self.pointing_rad) * RAD_TO_ARCMIN
        if self.baseline_position_m.size:
            out["nominal"] = {
                "position_mean_m": float(np.mean(self.baseline_position_m)),
                "rotation_mean_rad": float(np.mean(self.baseline_rotation_rad)),
            }
            if self.baseline_pointing_rad.size:
                out["nominal"]["pointing_rms_arcmin"] = (_rms(self.baseline_pointing_rad)
                                                         * RAD_TO_ARCMIN)  # fmt: skip
        return out

    def to_json_dict(self) -> dict:
        nu, p, eq = chi2_reference(self.chi2, self.chi2_dof)
        return {
            "repeat": self.repeat,
            "fold": self.index,
            "rows": [int(i) for i in self.rows],
            **self.figures(),
            "per_pose_error": self.per_pose_error,
            "converged": self.converged,
            "convergence": self.convergence,
            "held_out": [
                {"row": int(r), "image": None if self.images is None else self.images[i],
                 "residual": self.residual[i].tolist(),
                 "predicted_covariance": self.predicted_covariance[i].tolist(),
                 "chi2": float(self.chi2[i]),
                 "reference_dof": float(nu[i]) if math.isfinite(nu[i]) else "inf",
                 "p_value": float(p[i]),
                 "chi2_equivalent_per_dof": float(eq[i])}
                for i, r in enumerate(self.rows)
            ],
        }  # fmt: skip


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else math.nan


def _mean_sd(values) -> dict:
    v = np.asarray(values, float)
    return {"mean": float(np.mean(v)), "sd": float(np.std(v, ddof=1)) if v.size > 1 else 0.0}


@dataclass(frozen=True)
class CrossValidation:
    """Every fold's predictions and the figures over folds and repeats (module docstring).

    Attributes:
        folds: The folds, repeat by repeat. n_rows: rows in the data set. k: folds a repeat.
        leave_one_out: Whether each fold held out one row. is_pointing: the device points.
        source: The data set. settings: the calibration's options (for the record).
    """

    folds: tuple[Fold, ...]
    n_rows: int
    k: int
    leave_one_out: bool
    is_pointing: bool
    source: str = "<memory>"
    settings: dict = field(default_factory=dict)

    def figure(self, name: str) -> dict:
        """mean and sd over folds of one of "position_mean_m", "rotation_mean_rad",
        "mean_chi2_per_dof", "pointing_rms_arcmin"."""
        return _mean_sd([f.figures()[name] for f in self.folds])

    def nominal_figure(self, name: str) -> dict | None:
        folds = [f.figures() for f in self.folds]
        if not all("nominal" in f for f in folds):
            return None
        return _mean_sd([f["nominal"][name] for f in folds])

    def rows_chi2(self) -> np.ndarray:
        """Every held-out row's chi2 / 6 (over folds and repeats)."""
        return np.concatenate([f.chi2 for f in self.folds]) / 6.0

    def rows_chi2_equivalent(self) -> np.ndarray:
        """Every held-out row's chi2 / 6 referred to F(6, nu), on the chi2(6) / 6 scale."""
        return np.concatenate([f.chi2_equivalent() for f in self.folds])

    def rows_reference_dof(self) -> np.ndarray:
        return np.concatenate([f.reference_dof() for f in self.folds])

    def unconverged(self) -> tuple[Fold, ...]:
        """The folds whose calibration did not converge (their figures are still counted)."""
        return tuple(f for f in self.folds if not f.converged)

    def to_json_dict(self) -> dict:
        out = {
            "folds": [f.to_json_dict() for f in self.folds],
            "n_rows": self.n_rows,
            "k": self.k,
            "repeats": 1 + max(f.repeat for f in self.folds),
            "scheme": "leave-one-out" if self.leave_one_out else
            "k-fold, folds spread over joint space (Morton order, one row of each run of k)",
            "position_mean_m": self.figure("position_mean_m"),
            "rotation_mean_rad": self.figure("rotation_mean_rad"),
            "mean_chi2_per_dof": self.figure("mean_chi2_per_dof"),
            "rows_mean_chi2_per_dof": float(np.mean(self.rows_chi2())),
            "mean_chi2_equivalent_per_dof": self.figure("mean_chi2_equivalent_per_dof"),
            "rows_mean_chi2_equivalent_per_dof": float(np.mean(self.rows_chi2_equivalent())),
            "folds_not_converged": len(self.unconverged()),
            "source": self.source,
            "settings": self.settings,
            "conventions": {
                "residual": "r = [t_pred - t_meas; Log(R_pred R_meas^T)] in the camera frame",
                "predicted_covariance": "the fold's estimate's uncertainty + the device's "
                "per-pose error + the measurement's noise; chi2 = r^T S^-1 r (6 dof)",
                "reference": "chi2 / 6 against F(6, reference_dof), the dof of what the fold's "
                "noise model estimated in S (inf: chi2(6)); chi2_equivalent: the chi2(6) / 6 "
                "value of the same tail probability (mean 1 when honest)",
                "spread": "mean and sd over folds and repeats",
            },
        }  # fmt: skip
        if self.is_pointing:
            out["pointing_rms_arcmin"] = self.figure("pointing_rms_arcmin")
        nominal = {k: self.nominal_figure(k) for k in ("position_mean_m", "rotation_mean_rad")}
        if all(v is not None for v in nominal.values()):
            if self.is_pointing:
                nominal["pointing_rms_arcmin"] = self.nominal_figure("pointing_rms_arcmin")
            out["nominal"] = nominal
        return out

    def table(self) -> str:
        """A readable summary."""
        scheme = ("leave-one-out" if self.leave_one_out
                  else f"{self.k}-fold spread over joint space")  # fmt: skip
        reps = 1 + max(f.repeat for f in self.folds)
        lines = [f"Cross-validation, {scheme}, {reps} repeat(s): {len(self.folds)} fits of "
                 f"{self.n_rows} rows ({self.source})",  # fmt: skip
                 f"{'held-out figure (mean ± sd over folds)':<42}{'calibrated':>22}"
                 f"{'nominal':>22}"]  # fmt: skip

        def row(label, key, scale, spec):
            c = self.figure(key)
            n = self.nominal_figure(key)
            cal = f"{c['mean'] * scale:{spec}} ± {c['sd'] * scale:{spec}}"
            nom = f"{n['mean'] * scale:{spec}} ± {n['sd'] * scale:{spec}}" if n else "—"
            lines.append(f"{label:<42}{cal:>22}{nom:>22}")

        row("position mean (mm)", "position_mean_m", 1e3, ".3f")
        row("rotation mean (deg)", "rotation_mean_rad", 180 / math.pi, ".4f")
        if self.is_pointing:
            row("pointing RMS (arcmin)", "pointing_rms_arcmin", 1.0, ".3f")
        c = self.figure("mean_chi2_per_dof")
        every = self.rows_chi2()
        lines.append(f"{'predictive chi2 / 6':<42}{c['mean']:>13.3f} ± {c['sd']:.3f}"
                     f"   (1 when the predicted uncertainty is honest; over all held-out rows "
                     f"{np.mean(every):.3f}, median {np.median(every):.3f})")  # fmt: skip
        nu = self.rows_reference_dof()
        if np.any(np.isfinite(nu)):
            c = self.figure("mean_chi2_equivalent_per_dof")
            eq = self.rows_chi2_equivalent()
            label = "  referred to F(6, nu), chi2(6) equivalent"
            lines.append(f"{label:<42}{c['mean']:>13.3f} ± {c['sd']:.3f}   (nu "
                         f"{dof_range_text(nu)}: what the noise model estimated; over all "
                         f"held-out rows {np.mean(eq):.3f}, median "
                         f"{np.median(eq):.3f})")  # fmt: skip
        bad = self.unconverged()
        if bad:
            first = bad[0]
            lines.append(f"warning: {len(bad)} of {len(self.folds)} fold(s) did not converge "
                         f"(counted above), e.g. repeat {first.repeat + 1} fold "
                         f"{first.index + 1}: {first.convergence}")  # fmt: skip
        return "\n".join(lines)


# ---- running the folds ---------------------------------------------------------------------------
def _fold_job(obs: Observations, corners: CornerData | None, fit: np.ndarray, held: np.ndarray,
              options: Mapping, baseline: bool):  # fmt: skip
    """Calibrate on ``fit`` and predict ``held`` (module docstring); module level so it pickles."""
    from spherical_calib.calibration import calibrate_rows
    from spherical_calib.validation.holdout import validate

    mech = options["mechanism"]

    def fit_and_predict(opts):
        res = calibrate_rows(obs.subset(fit), None if corners is None else corners.subset(fit),
                             **opts)  # fmt: skip
        ho, variance, d_k = obs.subset(held), None, None
        if corners is not None and res.info.get("level") == "corner":
            ho, variance, d_k = free_pose_rows(res, ho, corners.subset(held))
        return res, validate(res, ho, corner_variance=variance, intrinsics_jacobian=d_k)

    try:
        res, v = fit_and_predict(options)
    except ConvergenceError as exc:
        held_rows = (", ".join(obs.image[i] for i in held[:3]) if obs.image is not None
                     else ", ".join(f"row {i + 1}" for i in held[:3]))  # fmt: skip
        more = f" and {held.size - 3} more" if held.size > 3 else ""
        raise ConvergenceError(f"the fold holding out {held_rows}{more} (fitted to "
                               f"{fit.size} rows): {exc}") from exc  # fmt: skip
    out = {"validation": v, "per_pose_error": res.info.get("noise", ""),
           "converged": bool(res.converged), "convergence": res.convergence}  # fmt: skip
    if baseline and mech.n_params:
        _, vb = fit_and_predict(dict(options, fix=tuple(mech.parameter_names)))
        out["baseline"] = vb
    return out


def free_pose_rows(res, obs: Observations, corners: CornerData):
    """Held-out pictures' poses fitted to their corners at the fold's camera, with their
    covariance and own residual variance (:func:`~spherical_calib.calibration.corners
    .free_pose_fit`), and, where that camera is the fold's refined intrinsics, each pose's
    derivative by them (N, 6, 9; else None): ``(rows, (variance, dof), d_intrinsics)``, the
    arguments of :func:`~spherical_calib.validation.holdout.validate`."""
    from spherical_calib.calibration.corners import free_pose_fit, intrinsics_of

    fit = free_pose_fit(replace(corners, intrinsics=intrinsics_of(res, corners)),
                        obs.T_cam_target)  # fmt: skip
    held = replace(obs, T_cam_target=fit.T_cam_target, covariance=fit.covariance)
    refined = getattr(res, "intrinsics_covariance", None) is not None
    return held, (fit.variance_px2, fit.dof), fit.d_intrinsics if refined else None


def cross_validate_rows(
    observations: Observations,
    corners: CornerData | None = None,
    *,
    folds: int | None = None,
    repeat: int = 1,
    seed: int = 0,
    workers: int = 1,
    progress: bool = False,
    baseline: bool = True,
    **options,
) -> CrossValidation:
    """Cross-validate a calibration on rows in memory (module docstring).

    Args:
        observations: The rows. corners: their pictures' corners (corner level), or None.
        folds: K (default :data:`DEFAULT_FOLDS`, leave-one-out for small sets).
        repeat: Times the folds are dealt again (ignored for leave-one-out).
        seed: Seeds the dealing. workers: folds run in parallel (joblib processes).
        progress: A progress bar. baseline: also fit the nominal model per fold.
        options: Those of :func:`~spherical_calib.calibration.calibrate_rows` (method,
            level, mechanism, sigma_px, refine_intrinsics, robust, per_pose_error, ...).

    Raises:
        InputError: bad options, or too few rows for the folds.
    """
    from joblib import Parallel, delayed

    from spherical_calib.kinematics.mechanism import FiveBar

    mech = options.get("mechanism") or FiveBar()  # resolved by the caller (cross_validate)
    options = dict(options, mechanism=mech)
    n = len(observations)
    if folds is not None and folds < 2:
        raise InputError(f"--folds must be at least 2, got {folds}")
    if repeat < 1:
        raise InputError(f"--repeat must be at least 1, got {repeat}")
    k = folds if folds is not None else (n if n <= LEAVE_ONE_OUT_ROWS else DEFAULT_FOLDS)
    loo = k >= n
    k = min(k, n)
    if n - math.ceil(n / k) < 3:
        raise InputError(f"{n} rows are too few to cross-validate ({k} folds)",
                         observations.source)  # fmt: skip
    rng = np.random.default_rng(seed)
    jobs = []
    for r in range(1 if loo else repeat):
        for f, held in enumerate(spread_folds(observations.joints, k, rng)):
            jobs.append((r, f, np.setdiff1d(np.arange(n), held), held))
    tasks = [delayed(_fold_job)(observations, corners, fit, held, options, baseline)
             for _, _, fit, held in jobs]  # fmt: skip
    if progress:
        from tqdm.auto import tqdm

        results = []
        with tqdm(total=len(tasks), desc="crossval", unit="fold") as bar:
            for out in Parallel(n_jobs=workers, return_as="generator")(tasks):
                results.append(out)
                bar.update()
    else:
        results = Parallel(n_jobs=workers)(tasks)
    out_folds = []
    for (r, f, _, held), res in zip(jobs, results, strict=True):
        v = res["validation"]
        b = res.get("baseline")
        a = v.residuals_after
        out_folds.append(Fold(
            r, f, held, v.images, a.r, v.predicted_covariance, v.chi2,
            np.linalg.norm(a.r[:, :3], axis=1), np.linalg.norm(a.r[:, 3:], axis=1),
            v.pointing_after_rad,
            np.zeros(0) if b is None else np.linalg.norm(b.residuals_after.r[:, :3], axis=1),
            np.zeros(0) if b is None else np.linalg.norm(b.residuals_after.r[:, 3:], axis=1),
            np.zeros(0) if b is None else b.pointing_after_rad,
            res["per_pose_error"], v.chi2_dof, res["converged"], res["convergence"],
        ))  # fmt: skip
    settings = {k2: v for k2, v in options.items() if k2 != "mechanism"}
    settings["mechanism"] = mech.to_toml_dict()["mechanism"]
    return CrossValidation(tuple(out_folds), n, k, loo, mech.is_pointing, observations.source,
                           _jsonable(settings))  # fmt: skip


def _jsonable(d: Mapping) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, tuple):
            v = list(v)
        out[k] = v
    return out


def cross_validate(
    source: str | os.PathLike,
    *,
    mechanism=None,
    level: str | None = None,
    method: str = "factor-graph",
    **options,
) -> CrossValidation:
    """Cross-validate a calibration of a DATASET folder (its ``observations.csv`` and, at the
    corner level, ``detections.json``) or of an ``observations.csv`` (module docstring).

    Options as for :func:`cross_validate_rows`; ``level`` defaults to the corner level for a
    DATASET (pose level with the first-order method) and the pose level for a file.

    Raises:
        InputError: a missing or malformed input, bad options, too few rows.
    """
    from spherical_calib.calibration.problem import as_mechanism
    from spherical_calib.io.detections import read_corner_data
    from spherical_calib.io.observations import read_observations

    mech = as_mechanism(mechanism)
    path = Path(source)
    if path.is_dir():
        csv_path = path / "observations.csv"
        if not csv_path.exists():
            raise InputError("DATASET has no observations.csv; run 'spherical-calib detect' "
                             "first", str(path))  # fmt: skip
        obs = read_observations(csv_path, mech.joint_names)
        level = level or ("pose" if method == "first-order" else "corner")
        corners = read_corner_data(path, obs) if level == "corner" else None
    else:
        if level == "corner":
            raise InputError("--level corner needs a DATASET folder (its pictures' corners)",
                             str(path))  # fmt: skip
        obs = read_observations(path, mech.joint_names)
        level, corners = "pose", None
    return cross_validate_rows(obs, corners, mechanism=mech, level=level, method=method,
                               **options)  # fmt: skip


__all__ = [
    "DEFAULT_FOLDS",
    "LEAVE_ONE_OUT_ROWS",
    "CrossValidation",
    "Fold",
    "cross_validate",
    "cross_validate_rows",
    "spread_folds",
]
