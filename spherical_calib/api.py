"""The entry points that take files: calibrate an ``observations.csv`` or a DATASET folder,
compare result.json files.

Thin: each reads its inputs with :mod:`spherical_calib.io` into arrays, hands them to
:mod:`spherical_calib.calibration` (or :mod:`spherical_calib.comparison`), and returns the
result object.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from spherical_calib.calibration import (
    LEVELS,
    CalibrationResult,
    calibrate_rows,
    pose_level_only,
)
from spherical_calib.calibration import calibrate as calibrate_observations
from spherical_calib.calibration.problem import as_mechanism
from spherical_calib.calibration.result import require_usable
from spherical_calib.io.detections import read_corner_data
from spherical_calib.io.observations import read_observations
from spherical_calib.kinematics.geometry import Geometry
from spherical_calib.kinematics.mechanism import Mechanism
from spherical_calib.measurements import Observations


def calibrate(
    observations: Observations | str | os.PathLike,
    method: str = "factor-graph",
    *,
    mechanism: Mechanism | None = None,
    geometry: Geometry | None = None,
    **options,
) -> CalibrationResult:
    """:func:`spherical_calib.calibration.calibrate` on Observations or an observations.csv.

    ``options`` are those of :func:`spherical_calib.calibration.calibrate` (sigma_t, sigma_r,
    robust, prior_sigma, fix, max_iterations, check_identifiability, refit_inliers).
    """
    mech = as_mechanism(mechanism if mechanism is not None else geometry)
    if not isinstance(observations, Observations):
        observations = read_observations(observations, mech.joint_names)
    return require_usable(
        calibrate_observations(observations, method, mechanism=mech, **options),
        observations.source,
    )


def calibrate_dataset(
    dataset: str | os.PathLike,
    method: str = "factor-graph",
    *,
    level: str = "corner",
    mechanism: Mechanism | None = None,
    geometry: Geometry | None = None,
    sigma_px: float | None = None,
    refine_intrinsics: bool = False,
    robust: str = "none",
    prior_sigma: Mapping[str, float] | None = None,
    fix: Sequence[str] = (),
    max_iterations: int = 100,
    noise_model: str = "per-picture",
    per_pose_error: str = "estimate",
) -> CalibrationResult:
    """Calibrate from a detected DATASET (``observations.csv`` and ``detections.json``).

    ``level="corner"`` (default, factor graph only) fits the detected corners with the camera
    of the data set (see :mod:`spherical_calib.calibration.corners`), starting from the
    nominal model and the closed-form hand-eye poses; whether the pictures determine the
    unknowns is judged from their corners. ``level="pose"`` fits the PnP poses with their
    full covariances. The first-order method works on poses. ``per_pose_error`` is
    ``"estimate"`` (the device's per-pose error, :mod:`spherical_calib.calibration
    .noise_model`) or ``"none"``.
    """
    pose_only = pose_level_only(level, method)
    mech = as_mechanism(mechanism if mechanism is not None else geometry)
    root = Path(dataset)
    obs = read_observations(root / "observations.csv", mech.joint_names)
    corners = None if pose_only else read_corner_data(root, obs)
    result = calibrate_rows(
        obs, corners, method, level=level, mechanism=mech, sigma_px=sigma_px,
        refine_intrinsics=refine_intrinsics, robust=robust, prior_sigma=prior_sigma, fix=fix,
        max_iterations=max_iterations, noise_model=noise_model, per_pose_error=per_pose_error,
    )  # fmt: skip
    return require_usable(result, str(root))


def compare(
    results: Sequence[str | os.PathLike],
    *,
    order: str = "given",
    tolerance_arcmin: float | None = None,
    tolerance_mm: float | None = None,
):
    """Compare result.json files of one device (SPEC §7): two give a
    :class:`~spherical_calib.comparison.Comparison`, more a
    :class:`~spherical_calib.comparison.Series` (see
    :func:`spherical_calib.comparison.compare_files`)."""
    from spherical_calib.comparison import compare_files

    return compare_files(results, order=order, tolerance_arcmin=tolerance_arcmin,
                         tolerance_mm=tolerance_mm)  # fmt: skip


__all__ = ["LEVELS", "calibrate", "calibrate_dataset", "compare"]
