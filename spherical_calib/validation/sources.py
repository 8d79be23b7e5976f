"""Validation inputs from files: an observations.csv, or a DATASET's pictures.

A DATASET is read as its ``observations.csv`` with each picture's own corner residual variance
from ``detections.json`` (so the result's corner noise model applies to the pictures' PnP
covariances). When the result refined the camera's intrinsics, the pictures' poses are solved
again with its camera: the data set's PnP poses, made with ``camera.json``, would blame the
calibration for the intrinsics' change.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.observations import read_observations
from spherical_calib.measurements import Observations


@dataclass(frozen=True)
class ValidationInput:
    """Observations to validate on, and what the file gave besides.

    Attributes:
        observations: The rows.
        corner_variance: (each picture's own corner residual variance px^2 (N,), its dof
            (N,)), or None for an observations.csv.
        note: What was done to read them (e.g. poses re-solved with the refined camera).
        intrinsics_jacobian: Poses re-solved with the result's refined camera: each pose's
            derivative by those intrinsics (N, 6, 9), which the prediction needs to count
            their error once (``validate``'s argument); else None.
    """

    observations: Observations
    corner_variance: tuple[np.ndarray, np.ndarray] | None
    note: str = ""
    intrinsics_jacobian: np.ndarray | None = None


def _refined_camera(model, dataset: Path):
    from spherical_calib.vision.camera import Camera, load_camera

    k = (model.data.get("info") or {}).get("intrinsics") if hasattr(model, "data") else \
        model.info.get("intrinsics")  # fmt: skip
    if not k:
        return None
    cam = load_camera(dataset / "camera.json")
    return Camera(image_size=cam.image_size,
                  K=np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1.0]]),
                  dist=np.array([k["k1"], k["k2"], k["p1"], k["p2"], k["k3"]]))  # fmt: skip


def read_validation_input(model, source: str | os.PathLike) -> ValidationInput:
    """The rows of an observations.csv or a detected DATASET (module docstring).

    Raises:
        InputError: a DATASET without detections, or an unreadable file.
    """
    joints = model.mechanism.joint_names
    path = Path(source)
    if not path.is_dir():
        return ValidationInput(read_observations(path, joints), None)
    camera = _refined_camera(model, path)
    if camera is not None:
        from spherical_calib.pipeline import detect_dataset

        det = detect_dataset(path, progress=False, write=False, joint_names=joints, camera=camera)
        d_k = None
        if getattr(model, "intrinsics_covariance", None) is not None:
            d_k = _pose_intrinsics_jacobian(det, camera)
        return ValidationInput(det.observations, det.corner_variance(),
                               "the result refined the intrinsics: the pictures' poses are "
                               "re-solved with its camera", d_k)  # fmt: skip
    csv_path = path / "observations.csv"
    if not csv_path.exists():
        raise InputError("DATASET has no observations.csv; run 'spherical-calib detect' first",
                         str(path))  # fmt: skip
    from spherical_calib.io.detections import read_corner_data

    obs = read_observations(csv_path, joints)
    if not (path / "detections.json").exists() or obs.image is None:
        return ValidationInput(obs, None)
    corners = read_corner_data(path, obs)
    with np.errstate(invalid="ignore", divide="ignore"):
        s2 = corners.pnp_ssr_px2 / corners.pnp_dof
    ok = np.all(np.isfinite(s2) & (s2 > 0))
    return ValidationInput(obs, (s2, corners.pnp_dof.astype(float)) if ok else None)


def _pose_intrinsics_jacobian(det, camera) -> np.ndarray:
    """Each usable picture's pose derivative by the camera's intrinsics (N, 6, 9), at its
    detected pose (:attr:`~spherical_calib.calibration.corners.FreePoses.d_intrinsics`)."""
    from factors.camera import intrinsics_vector
    from spherical_calib.calibration.corners import free_pose_fit
    from spherical_calib.measurements import CornerData

    ok = [d for d, use in zip(det.detections, det.usable(), strict=True) if use]
    target = det.dataset.target
    corners = CornerData(
        picture=np.concatenate([np.full(len(d.corner_ids), k) for k, d in enumerate(ok)]),
        points_target=np.concatenate([target.points_of(d.corner_ids) for d in ok]),
        pixels=np.concatenate([np.asarray(d.corners_px, float).reshape(-1, 2) for d in ok]),
        intrinsics=intrinsics_vector(camera.K, camera.dist),
        image_size=(int(camera.width), int(camera.height)),
        pnp_ssr_px2=np.full(len(ok), np.nan),
        n_rows=len(ok),
    )
    return free_pose_fit(corners, det.observations.T_cam_target).d_intrinsics
