"""The measurement-system study: how well does the camera measure the board's pose?

With the renderer, one parameter of a base scene is swept at a time (camera distance, target
tilt, target size, blur, noise); for each setting ``n_repeats`` pictures of the *same* pose are
rendered with fresh noise and detected. Two figures of merit, in the camera frame {C}:

- **accuracy**: RMS error against the true pose (bias and noise together);
- **repeatability**: spread of the repeated measurements around their mean (noise only), the
  measure :func:`repeatability_from_images` also gives for real pictures of a static target.

Translation is split into *lateral* (per-axis RMS over x and y, perpendicular to the line of
sight) and *depth* (z); rotation into *tilt* (per-axis RMS over rotations about x and y) and
*roll* (about the line of sight z). Units: micrometres and arcseconds. The detector's own
prediction (square root of the mean diagonal of its pose covariance) is listed next to them,
to check that the covariance is honest. A recommended set-up is derived from the sweeps.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, so3_exp, so3_log
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.detect import Detection, DetectionOptions, Detector
from spherical_calib.vision.intrinsics import list_images
from spherical_calib.vision.parallel import parallel_map
from spherical_calib.vision.render import RenderOptions, render_with_options
from spherical_calib.vision.target import CharucoTarget

ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
UM_PER_M = 1e6
METRICS = ("t_lateral_um", "t_depth_um", "r_tilt_arcsec", "r_roll_arcsec")

#: Parameters of :class:`StudyScene` the user chooses (the others describe the conditions).
CONTROLLABLE = ("distance", "tilt_deg", "square_length")

DEFAULT_SWEEPS: dict[str, tuple[float, ...]] = {
    "distance": (0.18, 0.25, 0.35),
    "tilt_deg": (0.0, 20.0, 40.0),
    "square_length": (0.003, 0.004, 0.006),
    "blur_sigma_px": (0.5, 1.0, 2.0),
    "noise_std": (1.0, 3.0, 6.0),
}


@dataclass(frozen=True)
class StudyScene:
    """A camera looking at a ChArUco board centred on its optical axis.

    Attributes:
        distance: Camera centre to board centre, along the optical axis, m.
        tilt_deg: Tilt of the board about its own x axis, degrees (0: facing the camera).
        roll_deg: In-plane rotation of the board, degrees (avoids pixel-aligned edges).
        square_length: Board square side, m (the target size; marker = marker_ratio x square).
        squares: (squares_x, squares_y).
        marker_ratio: marker_length / square_length.
        dictionary: ArUco dictionary.
        blur_sigma_px: Optics blur, px. noise_std: sensor noise, grey levels.
        illumination: Uneven-light strength (see :class:`RenderOptions`).
        camera: The camera.
    """

    distance: float = 0.25
    tilt_deg: float = 20.0
    roll_deg: float = 10.0
    square_length: float = 0.004
    squares: tuple[int, int] = (8, 6)
    marker_ratio: float = 0.75
    dictionary: str = "DICT_5X5_100"
    blur_sigma_px: float = 0.7
    noise_std: float = 2.0
    illumination: float = 0.2
    camera: Camera = field(default_factory=default_camera)

    def target(self) -> CharucoTarget:
        """The board."""
        return CharucoTarget(
            squares_x=self.squares[0],
            squares_y=self.squares[1],
            square_length=self.square_length,
            marker_length=self.square_length * self.marker_ratio,
            dictionary=self.dictionary,
        )

    def T_cam_target(self) -> np.ndarray:
        """True pose of {T} in {C}: board centre at (0, 0, distance), tilted then rolled.
        Shape (4, 4)."""
        R = so3_exp(np.array([math.radians(self.tilt_deg), 0.0, 0.0])) @ so3_exp(
            np.array([0.0, 0.0, math.radians(self.roll_deg)])
        )
        w, h = self.target().size
        centre = np.array([w / 2, h / 2, 0.0])
        return make_pose(R, np.array([0.0, 0.0, self.distance]) - R @ centre)

    def render_options(self) -> RenderOptions:
        """Rendering settings of the scene."""
        return RenderOptions(
            blur_sigma_px=self.blur_sigma_px,
            noise_std=self.noise_std,
            illumination=self.illumination,
        )


@dataclass(frozen=True)
class StudyRow:
    """One setting of a sweep.

    Attributes:
        parameter: The swept :class:`StudyScene` field. value: its value (SI, degrees for tilt).
        n_ok: Pictures with a usable pose, of n_pictures.
        accuracy: RMS error against truth per metric (see :data:`METRICS`; um, arcsec).
        repeatability: Spread around the mean per metric (sample std; um, arcsec).
        predicted: The detector's covariance prediction per metric (um, arcsec).
        corner_rms_px: Mean reprojection RMS, px.
    """

    parameter: str
    value: float
    n_ok: int
    n_pictures: int
    accuracy: dict[str, float]
    repeatability: dict[str, float]
    predicted: dict[str, float]
    corner_rms_px: float


@dataclass(frozen=True)
class StudyResult:
    """Outcome of :func:`measurement_study`.

    Attributes:
        base: The base scene.
        tables: Per swept parameter, its rows in sweep order.
        recommended: A recommended value for each controllable parameter swept (and the
            largest tolerable blur / noise).
        notes: The reasoning behind the recommendation, one line each.
    """

    base: StudyScene
    tables: dict[str, tuple[StudyRow, ...]]
    recommended: dict[str, float]
    notes: tuple[str, ...]

    def format_tables(self) -> str:
        """The tables as text (accuracy / repeatability / predicted per metric)."""
        lines = []
        head = (
            f"{'value':>9} {'ok':>5} | {'lateral um':>17} | {'depth um':>17} | "
            f"{'tilt arcsec':>17} | {'roll arcsec':>17} | {'px':>5}"
        )
        for parameter, rows in self.tables.items():
            lines += [f"{parameter}  (accuracy / repeatability / predicted)", head]
            for r in rows:
                cells = [
                    f"{r.accuracy[m]:5.1f}/{r.repeatability[m]:5.1f}/{r.predicted[m]:5.1f}"
                    for m in METRICS
                ]
                lines.append(
                    f"{r.value:>9.4g} {r.n_ok:>2}/{r.n_pictures:<2} | "
                    + " | ".join(cells)
                    + f" | {r.corner_rms_px:5.3f}"
                )
            lines.append("")
        lines.append("recommended: " + ", ".join(f"{k}={v:g}" for k, v in self.recommended.items()))
        lines += [f"  {n}" for n in self.notes]
        return "\n".join(lines)


def pose_errors(T_meas: np.ndarray, T_true: np.ndarray) -> dict[str, float]:
    """RMS pose errors against the truth, in {C}, per metric (um, arcsec).

    Args:
        T_meas: Measured poses T_cam_target. Shape (N, 4, 4).
        T_true: The true pose. Shape (4, 4).
    """
    dt = (T_meas[:, :3, 3] - T_true[:3, 3]) * UM_PER_M
    dr = so3_log(T_meas[:, :3, :3] @ T_true[:3, :3].T) * ARCSEC_PER_RAD
    return _group_rms(dt, dr)


def pose_spread(T_meas: np.ndarray) -> dict[str, float]:
    """Repeatability: sample standard deviation of poses around their mean, in {C}, per
    metric (um, arcsec). The mean rotation is the chordal mean (SVD projection).

    Args:
        T_meas: Measured poses T_cam_target (N >= 2). Shape (N, 4, 4).
    """
    n = len(T_meas)
    if n < 2:
        return dict.fromkeys(METRICS, math.nan)
    t = T_meas[:, :3, 3]
    U, _, Vt = np.linalg.svd(T_meas[:, :3, :3].mean(axis=0))
    R_mean = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    dt = (t - t.mean(axis=0)) * UM_PER_M
    dr = so3_log(T_meas[:, :3, :3] @ R_mean.T) * ARCSEC_PER_RAD
    dr -= dr.mean(axis=0)
    scale = math.sqrt(n / (n - 1))
    return {k: v * scale for k, v in _group_rms(dt, dr).items()}


def predicted_sigmas(covariances: np.ndarray) -> dict[str, float]:
    """The detector's predicted standard deviations per metric (um, arcsec) from pose
    covariances over [t, r] in {C}. Shape (N, 6, 6)."""
    var = np.mean(np.diagonal(covariances, axis1=-2, axis2=-1), axis=0)
    return {
        "t_lateral_um": math.sqrt((var[0] + var[1]) / 2) * UM_PER_M,
        "t_depth_um": math.sqrt(var[2]) * UM_PER_M,
        "r_tilt_arcsec": math.sqrt((var[3] + var[4]) / 2) * ARCSEC_PER_RAD,
        "r_roll_arcsec": math.sqrt(var[5]) * ARCSEC_PER_RAD,
    }


def _group_rms(dt: np.ndarray, dr: np.ndarray) -> dict[str, float]:
    return {
        "t_lateral_um": float(np.sqrt(np.mean(dt[:, :2] ** 2))),
        "t_depth_um": float(np.sqrt(np.mean(dt[:, 2] ** 2))),
        "r_tilt_arcsec": float(np.sqrt(np.mean(dr[:, :2] ** 2))),
        "r_roll_arcsec": float(np.sqrt(np.mean(dr[:, 2] ** 2))),
    }


def _study_setup(options: DetectionOptions) -> dict[str, Any]:
    return {"options": options, "detectors": {}}


def _study_one(context: dict[str, Any], task: tuple[StudyScene, int]) -> Detection:
    scene, seed = task
    target = scene.target()
    key = (target, scene.camera)
    detector = context["detectors"].get(key)
    if detector is None:
        detector = context["detectors"][key] = Detector(target, scene.camera, context["options"])
    image = render_with_options(
        scene.T_cam_target(), target, scene.camera, scene.render_options(),
        np.random.default_rng(seed),
    )  # fmt: skip
    return detector.detect_gray(image, f"seed {seed}")


def measurement_study(
    base: StudyScene | None = None,
    sweeps: Mapping[str, Sequence[float]] | None = None,
    *,
    n_repeats: int = 3,
    rng: np.random.Generator | None = None,
    options: DetectionOptions | None = None,
    workers: int = 2,
    progress: bool = False,
) -> StudyResult:
    """Sweep the scene one parameter at a time; measure accuracy and repeatability.

    Args:
        base: The base scene (default :class:`StudyScene`, the device's set-up).
        sweeps: Parameter -> values (fields of :class:`StudyScene`; default
            :data:`DEFAULT_SWEEPS`: distance, tilt, target size, blur and noise, 3 values each).
        n_repeats: Pictures per setting (same pose, fresh noise; >= 2).
        rng: Random generator for the noise (fresh unseeded if None).
        options: Detection settings.
        workers: Parallel workers for rendering and detection.
        progress: Progress bar on stderr (when a terminal).

    Returns:
        A :class:`StudyResult` with the tables and the recommendation.
    """
    if n_repeats < 2:
        raise ValueError("n_repeats must be at least 2 (repeatability)")
    base = base or StudyScene()
    sweeps = dict(DEFAULT_SWEEPS if sweeps is None else sweeps)
    rng = np.random.default_rng() if rng is None else rng
    settings = [(p, float(v)) for p, values in sweeps.items() for v in values]
    for p, _ in settings:
        if not hasattr(base, p) or p in ("camera", "squares", "dictionary"):
            raise ValueError(f"cannot sweep {p!r}")
    scenes = [replace(base, **{p: v}) for p, v in settings]
    seeds = rng.integers(0, 2**63 - 1, size=(len(scenes), n_repeats))
    tasks = [(s, int(seeds[i, k])) for i, s in enumerate(scenes) for k in range(n_repeats)]
    detections = parallel_map(
        _study_one, tasks, setup=_study_setup, setup_args=(options or DetectionOptions(),),
        workers=workers, progress=progress, desc="study",
    )  # fmt: skip
    tables: dict[str, list[StudyRow]] = {p: [] for p in sweeps}
    for i, ((p, v), scene) in enumerate(zip(settings, scenes, strict=True)):
        dets = [d for d in detections[i * n_repeats : (i + 1) * n_repeats] if d.ok]
        tables[p].append(_row(p, v, scene, dets, n_repeats))
    recommended, notes = _recommend(tables)
    return StudyResult(
        base=base,
        tables={p: tuple(rows) for p, rows in tables.items()},
        recommended=recommended,
        notes=tuple(notes),
    )


def _row(p: str, v: float, scene: StudyScene, dets: list[Detection], n: int) -> StudyRow:
    if not dets:
        nan = dict.fromkeys(METRICS, math.nan)
        return StudyRow(p, v, 0, n, nan, dict(nan), dict(nan), math.nan)
    T = np.stack([d.T_cam_target for d in dets])
    return StudyRow(
        parameter=p,
        value=v,
        n_ok=len(dets),
        n_pictures=n,
        accuracy=pose_errors(T, scene.T_cam_target()),
        repeatability=pose_spread(T),
        predicted=predicted_sigmas(np.stack([d.covariance for d in dets])),
        corner_rms_px=float(np.mean([d.rms_px for d in dets])),
    )


def _score(rows: Sequence[StudyRow]) -> np.ndarray:
    """Per row: mean over metrics of accuracy / best accuracy (inf where pictures failed)."""
    acc = np.array([[r.accuracy[m] for m in METRICS] for r in rows])
    complete = np.array([r.n_ok == r.n_pictures for r in rows])
    best = np.nanmin(np.where(complete[:, None], acc, np.nan), axis=0)
    score = np.mean(acc / np.maximum(best, 1e-12), axis=1)
    return np.where(complete, score, np.inf)


def _recommend(tables: Mapping[str, Sequence[StudyRow]]) -> tuple[dict[str, float], list[str]]:
    recommended: dict[str, float] = {}
    notes: list[str] = []
    for p, rows in tables.items():
        if not rows:
            continue
        score = _score(rows)
        if not np.any(np.isfinite(score)):
            notes.append(f"{p}: no setting detected in every picture")
            continue
        if p in CONTROLLABLE:
            k = int(np.argmin(score))
            recommended[p] = rows[k].value
            notes.append(
                f"{p}: best at {rows[k].value:g} (accuracy score "
                + ", ".join(f"{r.value:g}: {s:.2f}" for r, s in zip(rows, score, strict=True))
                + "; 1 = best in every metric)"
            )
        else:
            tolerable = [r.value for r, s in zip(rows, score, strict=True) if s <= 1.5]
            if tolerable:
                recommended[f"max_{p}"] = max(tolerable)
            a, b = rows[0], rows[-1]
            ratio = b.accuracy["t_depth_um"] / max(a.accuracy["t_depth_um"], 1e-12)
            notes.append(
                f"{p}: from {a.value:g} to {b.value:g} the depth error grows x{ratio:.1f}; keep "
                f"{p} <= {max(tolerable) if tolerable else a.value:g} (within 1.5x of the best)"
            )
    return recommended, notes


def plot_study(result: StudyResult) -> list[Any]:
    """One matplotlib figure per swept parameter: translation and rotation panels with
    accuracy (solid), repeatability (dashed) and the predicted sigma (dotted).

    Returns:
        ``matplotlib.figure.Figure`` objects (not shown; save or display them).
    """
    from matplotlib.figure import Figure

    figures = []
    for p, rows in result.tables.items():
        fig = Figure(figsize=(9, 3.5), layout="constrained")
        ax_t, ax_r = fig.subplots(1, 2)
        x = [r.value for r in rows]
        for ax, metrics, unit in (
            (ax_t, ("t_lateral_um", "t_depth_um"), "um"),
            (ax_r, ("r_tilt_arcsec", "r_roll_arcsec"), "arcsec"),
        ):
            for m, colour in zip(metrics, ("C0", "C1"), strict=True):
                label = m.split("_")[1]
                ax.plot(x, [r.accuracy[m] for r in rows], "-o", color=colour,
                        label=f"{label} accuracy")  # fmt: skip
                ax.plot(x, [r.repeatability[m] for r in rows], "--s", color=colour,
                        label=f"{label} repeatability")  # fmt: skip
                ax.plot(x, [r.predicted[m] for r in rows], ":", color=colour,
                        label=f"{label} predicted")  # fmt: skip
            ax.set_xlabel(p)
            ax.set_ylabel(unit)
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
        ax_t.set_title("translation")
        ax_r.set_title("rotation")
        fig.suptitle(f"pose measurement vs {p}")
        figures.append(fig)
    return figures


# -- real pictures of a static target ---------------------------------------------------------


@dataclass(frozen=True)
class RepeatabilityResult:
    """Repeatability of the pose measured in pictures of a static target.

    Attributes:
        images: The pictures used (file names), in order. Length N.
        T_cam_target: Their measured poses, m. Shape (N, 4, 4).
        spread: Sample std around the mean per metric (see :data:`METRICS`; um, arcsec).
        predicted: The detector's covariance prediction per metric (um, arcsec).
        corner_rms_px: Mean reprojection RMS, px.
        rejected: (image, reason) of the pictures without a usable pose.
    """

    images: tuple[str, ...]
    T_cam_target: np.ndarray
    spread: dict[str, float]
    predicted: dict[str, float]
    corner_rms_px: float
    rejected: tuple[tuple[str, str], ...]

    def summary(self) -> str:
        """One line per metric: spread and prediction."""
        lines = [f"{len(self.images)} pictures (rejected {len(self.rejected)}), corner RMS "
                 f"{self.corner_rms_px:.3f} px"]  # fmt: skip
        for m in METRICS:
            lines.append(f"  {m:<15} {self.spread[m]:10.2f}  (predicted {self.predicted[m]:.2f})")
        return "\n".join(lines)


def _repeat_one(detector: Detector, path: str) -> Detection:
    return detector.detect(path, os.path.basename(path))


def repeatability_from_images(
    folder: str | os.PathLike,
    target: CharucoTarget,
    camera: Camera,
    options: DetectionOptions | None = None,
    *,
    workers: int = 2,
    progress: bool = False,
) -> RepeatabilityResult:
    """Repeatability (pose spread) from a folder of pictures of a static target.

    Args:
        folder: Pictures (by extension, sorted by name) of the target, not moved in between.
        target: The board.
        camera: The camera's intrinsics.
        options: Detection settings.
        workers: Parallel workers.
        progress: Progress bar on stderr (when a terminal).

    Returns:
        A :class:`RepeatabilityResult` (the same measure as the study's repeatability).

    Raises:
        InputError: no pictures, or fewer than 2 usable ones.
    """
    files = [str(p) for p in list_images(folder)]
    dets = parallel_map(
        _repeat_one, files, setup=Detector, setup_args=(target, camera, options),
        workers=workers, progress=progress, desc="repeatability",
    )  # fmt: skip
    ok = [d for d in dets if d.ok]
    if len(ok) < 2:
        raise InputError(f"only {len(ok)} usable pictures, need at least 2", str(folder))
    T = np.stack([d.T_cam_target for d in ok])
    return RepeatabilityResult(
        images=tuple(d.image for d in ok),
        T_cam_target=T,
        spread=pose_spread(T),
        predicted=predicted_sigmas(np.stack([d.covariance for d in ok])),
        corner_rms_px=float(np.mean([d.rms_px for d in ok])),
        rejected=tuple((d.image, d.reason or "") for d in dets if not d.ok),
    )
