"""Real data: a camera on a robot's wrist sees a modified circle grid lying on the floor
(SPEC §9.1 camera on the platform, §9.2 ``modified-circle-grid``, §5.2 known poses).

Five photographs (640 x 480) of ros-industrial industrial_calibration's "camera on wrist"
set, with the robot's flange pose for each. The unknowns are T_M_cam (the camera on the
flange) and T_base_target (the grid on the floor); the robot's poses are taken as reported,
with the per-pose error the noise model finds in them.

Two calibrations, as the source project does and beyond it:

1. with the published nominal intrinsics (fx = fy = 550 px, centred, no distortion), as the
   source's own test does, against its limits: sqrt(final cost per residual) < 1.5 px
   (cost = 1/2 sum of squared pixel residuals, one residual per coordinate) and the
   calibrated camera-to-target pose T_M_cam⁻¹ T_0_M⁻¹ T_base_target within 20 mm and 3 deg
   of each picture's own PnP pose, on average;
2. with the intrinsics refined inside the solve (the nominal values their prior), with the
   same figures and the leave-one-out cross-validation: each picture predicted from the other
   four, its mean error and spread over the folds.

The fit figures are in sample (what the source's test measures); the cross-validated ones
are on pictures the fit never saw.

Run: ``python examples/real_circlegrid_on_wrist.py [--data tests/data/real_circlegrid]``.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np

from spherical_calib.api import calibrate_dataset
from spherical_calib.kinematics.lie import so3_log
from spherical_calib.kinematics.mechanism import KnownPoses
from spherical_calib.kinematics.observation import predict
from spherical_calib.kinematics.rig import with_rig
from spherical_calib.pipeline import detect_dataset
from spherical_calib.validation.crossval import cross_validate

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "real_circlegrid"


def make_dataset(data: Path, out: Path) -> Path:
    """A DATASET (SPEC §2.2 with the known-poses columns) from the photos and robot poses:
    the layout of the ChArUco hand-eye example's (its ``make_dataset``)."""
    import importlib.util

    path = Path(__file__).resolve().parent / "real_charuco_hand_eye.py"
    spec = importlib.util.spec_from_file_location("real_charuco_hand_eye", path)
    sibling = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sibling)
    return sibling.make_dataset(data, out)


def pose_agreement(result, root: Path) -> tuple[float, float]:
    """Mean distance (m) and angle (rad) between each picture's calibrated camera-to-target
    pose T_M_cam⁻¹ T_0_M⁻¹ T_base_target and its own PnP pose at the calibration's camera
    (each picture's free-pose fit of its dots at the calibration's intrinsics)."""
    import dataclasses

    from spherical_calib.calibration.corners import free_pose_fit, intrinsics_of
    from spherical_calib.io.detections import read_corner_data
    from spherical_calib.io.observations import read_observations

    obs = read_observations(root / "observations.csv", result.mechanism.joint_names)
    corners = read_corner_data(root, obs)
    own = dataclasses.replace(corners, intrinsics=intrinsics_of(result, corners))
    pnp = free_pose_fit(own, obs.T_cam_target).T_cam_target
    T_base_M = result.mechanism.pose_and_jacobian(np.zeros(0), obs.joints)[0]
    T_pred = predict(result.T_cam_base, T_base_M, result.T_M_target)
    dist = np.linalg.norm(T_pred[:, :3, 3] - pnp[:, :3, 3], axis=-1)
    ang = np.linalg.norm(so3_log(T_pred[:, :3, :3] @ np.swapaxes(pnp[:, :3, :3], -1, -2)), axis=-1)
    return float(np.mean(dist)), float(np.mean(ang))


def _figures(result, root: Path, label: str) -> dict:
    cost = result.info["pixel_rms_after"] / math.sqrt(2.0)
    pos, rot = pose_agreement(result, root)
    print(f"{label}: {result.convergence}")
    print(f"  noise: {result.info['noise']}")
    print(f"  sqrt(final cost per residual) {cost:.3f} px (source's limit 1.5 px)")
    print(f"  calibrated T_C_T against each picture's PnP, mean: {pos * 1e3:.2f} mm, "
          f"{math.degrees(rot):.3f} deg (limits 20 mm, 3 deg)")  # fmt: skip
    return {"cost_px": cost, "pose_mm": pos * 1e3, "pose_deg": math.degrees(rot)}


def main(data: Path = DATA, workdir: Path | None = None, crossval: bool = True) -> dict:
    """Calibrate with nominal and with refined intrinsics, each with the robot's poses as
    given (the source's model: ``per_pose_error="none"``) and with the per-pose error the
    package's noise model finds; returns the figures (for the test)."""
    mechanism = with_rig(KnownPoses("industrial robot flange"), "platform")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(data), Path(workdir or tmp) / "real_circlegrid")
        detect_dataset(root, progress=False, joint_names=mechanism.joint_names)
        for refine in (False, True):
            for ppe in ("none", "estimate"):
                r = calibrate_dataset(root, mechanism=mechanism, level="corner",
                                      refine_intrinsics=refine, per_pose_error=ppe)  # fmt: skip
                label = (("refined" if refine else "nominal") + " intrinsics, "
                         + ("robot poses as given" if ppe == "none"
                            else "the robot's per-pose error estimated"))  # fmt: skip
                out[(refine, ppe)] = _figures(r, root, label)
                if refine and ppe == "estimate":
                    k, ks = r.info["intrinsics"], r.info["intrinsics_sigma"]
                    print("  refined intrinsics: "
                          + ", ".join(f"{n} = {k[n]:.4g} ± {ks[n]:.2g}" for n in k))  # fmt: skip
                    print(f"  T_M_cam: t = {np.round(r.T_M_cam[:3, 3] * 1e3, 1).tolist()} mm")
        if crossval:
            cv = cross_validate(root, mechanism=mechanism, refine_intrinsics=True)
            print(cv.table())
            pos, rot = cv.figure("position_mean_m"), cv.figure("rotation_mean_rad")
            out["crossval"] = {
                "position_mm": (pos["mean"] * 1e3, pos["sd"] * 1e3),
                "rotation_deg": (math.degrees(rot["mean"]), math.degrees(rot["sd"])),
                "chi2_per_dof": cv.figure("mean_chi2_per_dof")["mean"],
            }
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    main(ap.parse_args().data)
