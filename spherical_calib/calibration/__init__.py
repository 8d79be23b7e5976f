"""Calibration: the factor graph, the first-order method beside it, and one entry point."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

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


__all__ = [
    "METHODS",
    "CalibrationResult",
    "Problem",
    "Residuals",
    "calibrate",
    "prepare",
    "solve_factor_graph",
    "solve",
    "solve_first_order",
]
