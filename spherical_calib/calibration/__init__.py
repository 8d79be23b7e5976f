"""Calibration: the factor graph, the first-order method beside it, and one entry point."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence

import numpy as np

from spherical_calib.calibration.first_order import solve_first_order
from spherical_calib.calibration.graph import solve_factor_graph
from spherical_calib.calibration.problem import Problem, prepare
from spherical_calib.calibration.result import CalibrationResult, Residuals
from spherical_calib.calibration.solve import solve
from spherical_calib.io.observations import Observations, read_observations
from spherical_calib.kinematics.geometry import Geometry

METHODS = ("factor-graph", "first-order")


def calibrate(
    observations: Observations | str | os.PathLike,
    method: str = "factor-graph",
    *,
    geometry: Geometry | None = None,
    sigma_t: float | None = None,
    sigma_r: float | None = None,
    robust: str = "none",
    prior_sigma: Mapping[str, float] | None = None,
    fix: Sequence[str] = (),
    max_iterations: int = 100,
    check_identifiability: bool = True,
    refit_inliers: bool = True,
) -> CalibrationResult:
    """Estimate the 14 errors, T_cam_base and T_M_target from pose observations.

    Args:
        observations: An :class:`Observations` or the path of an ``observations.csv``.
        method: ``"factor-graph"`` (GTSAM LM with marginals) or ``"first-order"``.
        geometry: Nominal geometry (default: the built-in device).
        sigma_t: Translation noise std (m) where the rows give none (default 20 µm).
        sigma_r: Rotation noise std (rad) where the rows give none (default 1e-4 rad).
        robust: ``"none"``, ``"huber"`` or ``"cauchy"``.
        prior_sigma: Gaussian priors (mean 0) on errors: name -> std (m or rad).
        fix: Names of errors held at zero.
        max_iterations: Iteration cap of either method.
        check_identifiability: Refuse data that cannot determine the unknowns.
        refit_inliers: With a robust kernel, refit the rows not named outliers (see
            :mod:`.solve`).

    Returns:
        A :class:`CalibrationResult`.

    Raises:
        InputError: bad data (see :func:`~spherical_calib.calibration.problem.prepare`).
    """
    from spherical_calib.exceptions import InputError

    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if not isinstance(observations, Observations):
        observations = read_observations(observations)
    problem = prepare(
        observations, geometry, sigma_t, sigma_r, fix=fix, prior_sigma=prior_sigma,
        check_identifiability=check_identifiability,
    )  # fmt: skip
    return solve(problem, method, robust_kernel=robust, max_iterations=max_iterations,
                 refit_inliers=refit_inliers)  # fmt: skip


LEVELS = ("corner", "pose")


def calibrate_dataset(
    dataset: str | os.PathLike,
    method: str = "factor-graph",
    *,
    level: str = "corner",
    geometry: Geometry | None = None,
    sigma_px: float | None = None,
    refine_intrinsics: bool = False,
    robust: str = "none",
    prior_sigma: Mapping[str, float] | None = None,
    fix: Sequence[str] = (),
    max_iterations: int = 100,
) -> CalibrationResult:
    """Calibrate from a detected DATASET (``observations.csv`` and ``detections.json``).

    ``level="corner"`` (default, factor graph only) fits the detected corners with the fixed
    camera of the data set (see :mod:`.corners`); ``level="pose"`` fits the PnP poses with their
    full covariances. The first-order method works on poses. The pose-level solve always runs
    first, as the corner level's start.
    """
    from pathlib import Path

    from spherical_calib.calibration.corners import read_corner_data, solve_corner_level
    from spherical_calib.exceptions import InputError

    if level not in LEVELS:
        raise InputError(f"unknown level {level!r}; choose from {', '.join(LEVELS)}")
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    root = Path(dataset)
    obs = read_observations(root / "observations.csv")
    problem = prepare(obs, geometry, fix=fix, prior_sigma=prior_sigma)
    pose_only = level == "pose" or method == "first-order"
    pose = solve(problem, method if pose_only else "factor-graph", robust_kernel=robust,
                 max_iterations=max_iterations)  # fmt: skip
    if pose_only:
        return pose
    corners = read_corner_data(root, obs)
    result = solve_corner_level(problem, corners, pose, sigma_px, robust, max_iterations,
                                refine_intrinsics)  # fmt: skip
    if robust != "none" and result.outliers:
        keep = np.setdiff1d(np.arange(len(obs)), result.outliers)
        refit = solve_corner_level(problem.subset(keep), corners.subset(keep), result, sigma_px,
                                   "none", max_iterations, refine_intrinsics)  # fmt: skip
        after = problem.residuals(refit.errors.vector, refit.T_cam_base, refit.T_M_target)
        result = dataclasses.replace(
            refit,
            outliers=result.outliers,
            residuals_after=after,
            robust=robust,
            residuals_before=result.residuals_before,
        )
    return result


__all__ = [
    "METHODS",
    "CalibrationResult",
    "Problem",
    "Residuals",
    "calibrate",
    "calibrate_dataset",
    "prepare",
    "solve_factor_graph",
    "solve",
    "solve_first_order",
]
