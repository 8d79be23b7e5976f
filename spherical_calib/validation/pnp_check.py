"""A calibration's camera-to-target poses against per-picture PnP, with the calibrated camera.

For a DATASET calibrated at the corner level, the model's T_C_T(k) = T_cam_base · T_0_M(k) ·
T_M_target is compared with an independent per-picture PnP of the same detections, solved
with the camera the calibration ended with (its refined intrinsics where they were refined,
else the data set's camera.json). The figures are the distance between the two target origins
(mm) and the angle of R_model R_pnp^T (deg), over the pictures the result keeps (not named
outliers). This is the check the real hand-eye data set's own project uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.io.dataset import read_dataset
from spherical_calib.kinematics.observation import pose_residual, predict


@dataclass(frozen=True)
class PnpAgreement:
    """Per-picture agreement of the model's poses with PnP.

    Attributes:
        images: The pictures compared (kept by the calibration).
        position_mm: Target-origin distance per picture, mm. rotation_deg: angle, deg.
    """

    images: tuple[str, ...]
    position_mm: np.ndarray
    rotation_deg: np.ndarray

    def table(self) -> str:
        lines = [f"{'picture':<20} {'position (mm)':>14} {'rotation (deg)':>15}"]
        lines += [f"{im:<20} {p:14.2f} {r:15.3f}"
                  for im, p, r in zip(self.images, self.position_mm, self.rotation_deg,
                                      strict=True)]  # fmt: skip
        lines.append(f"{'mean':<20} {np.mean(self.position_mm):14.2f} "
                     f"{np.mean(self.rotation_deg):15.3f}")  # fmt: skip
        return "\n".join(lines)


def pnp_agreement(result, dataset: str | Path) -> PnpAgreement:
    """Compare ``result`` (a corner-level CalibrationResult of ``dataset``) with PnP."""
    from spherical_calib.vision.camera import Camera
    from spherical_calib.vision.detect import Detector

    mech = result.mechanism
    ds = read_dataset(dataset, mech.joint_names)
    camera = ds.camera
    k = result.info.get("intrinsics")
    if k:
        K = np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])
        dist = np.array([k["k1"], k["k2"], k["p1"], k["p2"], k["k3"]])
        camera = Camera(image_size=camera.image_size, K=K, dist=dist)
    detector = Detector(ds.target, camera)
    rows = result.info["rows"]
    images = rows["image"]
    joints = np.stack([np.asarray(rows[n], float) for n in mech.joint_names], axis=-1)
    T_base_M, _ = mech.pose_and_jacobian(result.errors.vector, joints)
    T_model = predict(result.T_cam_base, T_base_M, result.T_M_target)
    keep = [i for i in range(len(images)) if i not in set(result.outliers)]
    pos, rot, names = [], [], []
    for i in keep:
        det = detector.detect(ds.root / images[i], images[i])
        if not det.ok:
            continue
        r = pose_residual(det.T_cam_target, T_model[i])
        pos.append(np.linalg.norm(r[:3]) * 1e3)
        rot.append(np.degrees(np.linalg.norm(r[3:])))
        names.append(images[i])
    return PnpAgreement(tuple(names), np.array(pos), np.array(rot))
