"""Calibration: the factor graph, the first-order method beside it, for any mechanism.

This layer takes arrays and types (:class:`~spherical_calib.measurements.Observations`,
:class:`~spherical_calib.measurements.CornerData`, a
:class:`~spherical_calib.kinematics.mechanism.Mechanism`) and never reads files: the entry
points that take paths are :func:`spherical_calib.api.calibrate` and
:func:`spherical_calib.api.calibrate_dataset`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from spherical_calib.calibration.first_order import solve_first_order
from spherical_calib.calibration.graph import solve_factor_graph
from spherical_calib.calibration.problem import Problem, as_mechanism, prepare
from spherical_calib.calibration.result import CalibrationResult, Residuals
from spherical_calib.calibration.solve import solve
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.geometry import Geometry
from spherical_calib.kinematics.mechanism import Mechanism
from spherical_calib.measurements import CornerData, Observations

METHODS = ("factor-graph", "first-order")
LEVELS = ("corner", "pose")


def calibrate(
    observations: Observations,
    method: str = "factor-graph",
    *,
    mechanism: Mechanism | None = None,
    geometry: Geometry | None = None,
    sigma_t: float | None = None,
    sigma_r: float | None = None,
    robust: str = "none",
    prior_sigma: Mapping[str, float] | None = None,
    fix: Sequence[str] = (),
    max_iterations: int = 100,
    check_identifiability: bool = True,
    refit_inliers: bool = True,
    per_pose_error: str = "estimate",
) -> CalibrationResult:
    """Estimate the mechanism's parameters, T_cam_base and T_M_target from pose observations.

    Args:
        observations: The observations (for a file, use :func:`spherical_calib.api.calibrate`).
        method: ``"factor-graph"`` (GTSAM LM with marginals) or ``"first-order"``.
        mechanism: The device (default: the five-bar of ``geometry``).
        geometry: Nominal five-bar geometry (default: the built-in device).
        sigma_t: Translation noise std (m) where the rows give none.
        sigma_r: Rotation noise std (rad) where the rows give none. With neither given nor
            in the rows, the noise is estimated from the data (see :mod:`.solve`).
        robust: ``"none"``, ``"huber"`` or ``"cauchy"``: finds outliers; the estimate is a
            Gaussian refit on the inliers.
        prior_sigma: Gaussian priors (mean 0) on parameters: name -> std (m or rad).
        fix: Names of parameters held at zero.
        max_iterations: Iteration cap of either method.
        check_identifiability: Refuse data that cannot determine the unknowns.
        refit_inliers: With a robust kernel, refit the inliers (see :mod:`.solve`).
        per_pose_error: ``"estimate"`` the device's per-pose error where the data support it
            (:mod:`.noise_model`), or ``"none"``.

    Returns:
        A :class:`CalibrationResult`.

    Raises:
        InputError: bad data (see :func:`~spherical_calib.calibration.problem.prepare`).
    """
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if not isinstance(observations, Observations):
        raise TypeError(
            "calibration.calibrate takes Observations; for a file use spherical_calib.api.calibrate"
        )
    problem = prepare(
        observations, as_mechanism(mechanism if mechanism is not None else geometry), sigma_t,
        sigma_r,
        fix=fix, prior_sigma=prior_sigma, check_identifiability=check_identifiability,
    )  # fmt: skip
    return solve(problem, method, robust_kernel=robust, max_iterations=max_iterations,
                 refit_inliers=refit_inliers, per_pose_error=per_pose_error)  # fmt: skip


def pose_level_only(level: str, method: str) -> bool:
    """Whether a calibration of these options fits poses only (the pose level, or the
    first-order method); InputError for an unknown level or method."""
    if level not in LEVELS:
        raise InputError(f"unknown level {level!r}; choose from {', '.join(LEVELS)}")
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    return level == "pose" or method == "first-order"


def calibrate_rows(
    observations: Observations,
    corners: CornerData | None = None,
    method: str = "factor-graph",
    *,
    level: str = "corner",
    mechanism: Mechanism | None = None,
    sigma_t: float | None = None,
    sigma_r: float | None = None,
    sigma_px: float | None = None,
    refine_intrinsics: bool = False,
    robust: str = "none",
    prior_sigma: Mapping[str, float] | None = None,
    fix: Sequence[str] = (),
    max_iterations: int = 100,
    noise_model: str = "per-picture",
    per_pose_error: str = "estimate",
) -> CalibrationResult:
    """The one calibration path for rows of a data set: the corner level when ``corners`` are
    given (and ``level="corner"``, factor graph), else the pose level. Whole data sets
    (:func:`spherical_calib.api.calibrate_dataset`) and every fold of a cross-validation
    (:mod:`spherical_calib.validation.crossval`) go through it.

    At the corner level whether the pictures determine the unknowns is judged from their
    corners (:func:`~.corners.solve_corner_level`); the pose level refuses data its poses
    cannot determine. Options as for :func:`calibrate` and
    :func:`~.corners.solve_corner_level`.
    """
    from spherical_calib.calibration.corners import solve_corner_level

    pose_only = pose_level_only(level, method) or corners is None
    problem = prepare(observations, mechanism, sigma_t, sigma_r, fix=fix,
                      prior_sigma=prior_sigma, check_identifiability=pose_only)  # fmt: skip
    if pose_only:
        return solve(problem, method, robust_kernel=robust, max_iterations=max_iterations,
                     per_pose_error=per_pose_error)  # fmt: skip
    return solve_corner_level(
        problem, corners, None, sigma_px, robust, max_iterations, refine_intrinsics,
        noise_model, per_pose_error=per_pose_error,
    )  # fmt: skip


__all__ = [
    "LEVELS",
    "METHODS",
    "CalibrationResult",
    "Problem",
    "Residuals",
    "calibrate",
    "calibrate_rows",
    "pose_level_only",
    "prepare",
    "solve_factor_graph",
    "solve",
    "solve_first_order",
]
