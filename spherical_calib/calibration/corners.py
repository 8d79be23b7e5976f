"""Corner-level calibration from a detected DATASET: one pixel factor per picture.

PnP's pose from one picture is far better determined laterally than in depth and tilt, so an
isotropic pose-level fit is inefficient. Fitting the detected corners themselves (the actual
measurements) with a fixed, calibrated camera reaches the corner-level Cramér–Rao bound.

Steps: read the detections (``detections.json``) and the pose observations
(``observations.csv``) of a DATASET; solve the pose-level problem with the full PnP covariances
as a start; then Levenberg–Marquardt on the corner factors of :mod:`factors.corner_factor`.
The corner noise sigma_px is the pooled PnP estimate, sqrt(sum SSR_k / sum (2 M_k - 6)),
unless given. Pictures whose pixel chi-square exceeds its 99.9% quantile are named outliers.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from factors import keys
from factors.camera import intrinsics_vector
from factors.corner_factor import CornerBatch, corner_factor, corner_residuals
from factors.noise import robust
from spherical_calib.calibration.graph import (
    FROM_GTSAM,
    add_parameter_priors,
    embed_covariance,
    initial_values,
    joint_covariance,
    run_lm,
)
from spherical_calib.calibration.problem import Problem
from spherical_calib.calibration.result import CalibrationResult
from spherical_calib.exceptions import InputError
from spherical_calib.io.observations import Observations
from spherical_calib.kinematics.geometry import ErrorParameters
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.target import CharucoTarget

Z_999 = 3.090232  # standard normal 99.9% quantile
#: Prior std of refined intrinsics, relative to fx, fy for the focal lengths, px for the
#: principal point, absolute for the distortion coefficients.
INTRINSICS_PRIOR = np.array([0.01, 0.01, 5.0, 5.0, 0.05, 0.05, 0.005, 0.005, 0.05])


def chi2_quantile(dof: np.ndarray, z: float = Z_999) -> np.ndarray:
    """Wilson–Hilferty approximation of the chi-square quantile (accurate to ~1% for dof>=4)."""
    k = np.asarray(dof, dtype=float)
    return k * (1.0 - 2.0 / (9.0 * k) + z * np.sqrt(2.0 / (9.0 * k))) ** 3


@dataclass(frozen=True)
class CornerData:
    """Detected corners of the usable pictures, in observation-row order.

    Attributes:
        picture: Row (picture) index of each corner. Shape (C,).
        points_target: Corner positions in {T}, m. Shape (C, 3).
        pixels: Detected pixels (OpenCV convention). Shape (C, 2).
        camera: The fixed camera. target: the board.
        sigma_px: Pooled corner noise estimate from the PnP residuals, px.
        n_rows: Number of pictures.
        source: The detections file.
    """

    picture: np.ndarray
    points_target: np.ndarray
    pixels: np.ndarray
    camera: Camera
    target: CharucoTarget
    sigma_px: float
    n_rows: int
    source: str

    def corners_per_picture(self) -> np.ndarray:
        return np.bincount(self.picture, minlength=self.n_rows)

    def subset(self, rows) -> CornerData:
        rows = np.asarray(rows, dtype=int)
        remap = np.full(self.n_rows, -1)
        remap[rows] = np.arange(rows.size)
        keep = np.isin(self.picture, rows)
        order = np.argsort(remap[self.picture[keep]], kind="stable")
        return dataclasses.replace(
            self,
            picture=remap[self.picture[keep]][order],
            points_target=self.points_target[keep][order],
            pixels=self.pixels[keep][order],
            n_rows=rows.size,
        )


def read_corner_data(dataset: str | Path, observations: Observations) -> CornerData:
    """The corners of every observation row from ``DATASET/detections.json``.

    Raises:
        InputError: missing/malformed detections file, or a row whose picture it lacks.
    """
    path = Path(dataset) / "detections.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        camera = Camera.from_dict(data["camera"], str(path))
        target = CharucoTarget.from_dict(data["target"], str(path))
        by_image = {p["image"]: p for p in data["pictures"] if p["status"] == "ok"}
    except FileNotFoundError:
        raise InputError("not found; run 'spherical-calib detect' first", str(path)) from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"malformed detections ({type(exc).__name__}: {exc})", str(path)) from None
    if observations.image is None:
        raise InputError("observations have no image column to match the detections", str(path))
    corners = target.chessboard_corners
    pic, pts, px = [], [], []
    ssr, dof = 0.0, 0
    for k, image in enumerate(observations.image):
        entry = by_image.get(image)
        if entry is None:
            raise InputError("no usable detection for this picture", str(path), image=image)
        ids = np.asarray(entry["corner_ids"], dtype=int)
        pic.append(np.full(ids.size, k))
        pts.append(corners[ids])
        px.append(np.asarray(entry["corners_px"], dtype=float).reshape(-1, 2))
        if entry.get("rms_px") is not None:
            ssr += float(entry["rms_px"]) ** 2 * 2 * ids.size
            dof += 2 * ids.size - 6
    sigma_px = math.sqrt(ssr / dof) if dof > 0 else math.nan
    return CornerData(
        picture=np.concatenate(pic), points_target=np.concatenate(pts), pixels=np.concatenate(px),
        camera=camera, target=target, sigma_px=sigma_px, n_rows=len(observations.image),
        source=str(path),
    )  # fmt: skip


def _batch(problem: Problem, corners: CornerData, refine_intrinsics: bool) -> CornerBatch:
    k = intrinsics_vector(corners.camera.K, corners.camera.dist)
    return CornerBatch(problem.model, problem.q, corners.picture, corners.points_target,
                       corners.pixels, k, refine_intrinsics)  # fmt: skip


def corner_fisher(problem: Problem, corners: CornerData, errors, T_cam_base, T_M_target,
                  sigma_px: float) -> np.ndarray:  # fmt: skip
    """Fisher information of the 26 unknowns from the corners ([dt; dr] pose order)."""
    b = _batch(problem, corners, False)
    _, D_p, D_c, D_h, _ = corner_residuals(
        problem.model.model, np.asarray(errors, float), T_cam_base, T_M_target, b.intrinsics,
        b.joints, b.picture, b.points_target, b.pixels,
    )  # fmt: skip
    A = np.concatenate([D_p, D_c[..., FROM_GTSAM], D_h[..., FROM_GTSAM]], axis=-1).reshape(-1, 26)
    return A.T @ A / sigma_px**2


def solve_corner_level(
    problem: Problem,
    corners: CornerData,
    start: CalibrationResult,
    sigma_px: float | None = None,
    robust_kernel: str = "none",
    max_iterations: int = 100,
    refine_intrinsics: bool = False,
) -> CalibrationResult:
    """LM on the corner factors, from a pose-level start (see the module docstring).

    Args:
        problem: The pose-level problem of the same rows (for parameters, priors, residuals).
        corners: From :func:`read_corner_data`.
        start: A pose-level result to start from.
        sigma_px: Corner noise std, px (default: the pooled PnP estimate).
        robust_kernel: ``"none"``, ``"huber"`` or ``"cauchy"`` on each picture's residual.
        max_iterations: LM cap. refine_intrinsics: estimate the 9 intrinsics too (with the
            weak priors :data:`INTRINSICS_PRIOR` around camera.json).

    Returns:
        A :class:`CalibrationResult` (``method="factor-graph"``, ``info.level="corner"``).
    """
    t0 = time.perf_counter()
    sigma = corners.sigma_px if sigma_px is None else float(sigma_px)
    if not (sigma > 0):
        raise InputError("the corner noise sigma_px must be positive (pass --sigma-px)")
    batch = _batch(problem, corners, refine_intrinsics)
    graph = gtsam.NonlinearFactorGraph()
    m = corners.corners_per_picture()
    for k in range(corners.n_rows):
        noise = robust(gtsam.noiseModel.Isotropic.Sigma(int(2 * m[k]), sigma), robust_kernel)
        graph.add(corner_factor(batch, k, noise))
    add_parameter_priors(graph, problem)
    values = initial_values(problem, start.errors.vector, (start.T_cam_base, start.T_M_target))
    if refine_intrinsics:
        k0 = batch.intrinsics
        prior = INTRINSICS_PRIOR * np.r_[abs(k0[0]), abs(k0[1]), np.ones(7)]
        values.insert(keys.INTRINSICS, k0)
        graph.add(gtsam.PriorFactorVector(keys.INTRINSICS, k0,
                                          gtsam.noiseModel.Diagonal.Sigmas(prior)))  # fmt: skip
    est, iterations, cost_initial, cost_final, converged = run_lm(graph, values, max_iterations)
    t_solve = time.perf_counter()
    cov = joint_covariance(graph, est, problem.n_free)
    errors = problem.full_errors(est.atVector(keys.ERRORS))
    X, Y = est.atPose3(keys.CAM_BASE).matrix(), est.atPose3(keys.M_TARGET).matrix()
    kk = est.atVector(keys.INTRINSICS) if refine_intrinsics else batch.intrinsics
    r = batch.evaluate(est.atVector(keys.ERRORS), X, Y, kk)[0]
    chi2 = np.bincount(corners.picture, weights=np.sum((r / sigma) ** 2, axis=-1),
                       minlength=corners.n_rows)  # fmt: skip
    outliers = tuple(int(i) for i in np.flatnonzero(chi2 > chi2_quantile(2 * m)))
    info = dict(start.info)
    info.update(
        level="corner",
        noise=f"corner noise sigma_px = {sigma:.4f} px ("
        + ("given" if sigma_px is not None else "pooled PnP residuals")
        + ")",
        picture_chi2=chi2.tolist(),
        picture_chi2_threshold=chi2_quantile(2 * m).tolist(),
        sigma_px=sigma,
        sigma_px_source="given" if sigma_px is not None else "pooled PnP residuals",
        n_corners=int(m.sum()),
        pixel_rms_after=float(np.sqrt(np.mean(r**2))),
        chi2_per_dof=float(chi2.sum() / max(2 * m.sum() - problem.n_free - 12, 1)),
        outlier_rule="picture pixel chi2 above its 99.9% quantile (Wilson-Hilferty)",
        time_solve_s=t_solve - t0,
        time_marginals_s=time.perf_counter() - t_solve,
        pose_level_start={"iterations": start.iterations, "converged": start.converged},
    )
    if refine_intrinsics:
        info["intrinsics"] = dict(zip(("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"),
                                      kk.tolist(), strict=True))  # fmt: skip
    return dataclasses.replace(
        start,
        method="factor-graph",
        converged=converged,
        iterations=iterations,
        errors=ErrorParameters(errors),
        covariance=embed_covariance(problem, cov),
        T_cam_base=X,
        T_M_target=Y,
        residuals_after=problem.residuals(errors, X, Y),
        outliers=outliers,
        cost_initial=cost_initial,
        cost_final=cost_final,
        robust=robust_kernel,
        info=info,
    )
