"""Real data: hand-eye calibration of a fixed camera from four photographs of a ChArUco board
carried by an industrial robot, with the robot's flange poses (SPEC §5.2, known poses).

The published intrinsics have no distortion and the lens has some, so the intrinsics are
refined inside the known-poses solve (``refine_intrinsics=True``; the published values are its
prior). The robot's reported poses carry their own error (its repeatability and what its model
lacks), which the noise model estimates as the per-pose error.

Prints the calibration of all four pictures (its corner misfit is a fit residual, in sample)
and the leave-one-out cross-validation: each picture predicted from a calibration of the
other three (its pose from its robot pose, against its own PnP pose at that calibration's
camera), with the predictive chi2 against the covariance the calibration predicts. Three
pictures are the fewest a hand-eye calibration can use, so these predictions extrapolate; the
data set's own project asks for a mean error below 7 mm and 1.5 deg.

Run: ``python examples/real_charuco_hand_eye.py [--data tests/data/real_charuco]``.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np

from spherical_calib.api import calibrate_dataset
from spherical_calib.kinematics.mechanism import KnownPoses
from spherical_calib.pipeline import detect_dataset
from spherical_calib.validation.crossval import cross_validate

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "real_charuco"


def make_dataset(data: Path, out: Path) -> Path:
    """A DATASET (SPEC §2.2 with the known-poses columns) from the photos and robot poses."""
    (out / "images").mkdir(parents=True, exist_ok=True)
    for name in ("camera.json", "target.json"):
        shutil.copy(data / name, out / name)
    rows = ["image,bx,by,bz,bqw,bqx,bqy,bqz"]
    for pose in sorted((data / "robot_poses").glob("*.yaml"), key=lambda p: int(p.stem)):
        image = next((data / "images").glob(pose.stem + ".*"))
        shutil.copy(image, out / "images" / image.name)
        v = {}
        for line in pose.read_text().splitlines():
            key, _, value = line.partition(":")
            v[key.strip()] = float(value)
        quat = np.array([v["qw"], v["qx"], v["qy"], v["qz"]])
        quat /= np.linalg.norm(quat)
        values = [v["x"], v["y"], v["z"], *quat]
        rows.append(",".join([f"images/{image.name}"] + [repr(float(x)) for x in values]))
    (out / "joints.csv").write_text("\n".join(rows) + "\n")
    return out


def main(data: Path = DATA, workdir: Path | None = None) -> dict:
    """Calibrate, cross-validate and print the figures; returns them (for the test)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(data), Path(workdir or tmp) / "real_charuco")
        mechanism = KnownPoses("industrial robot flange")
        detect_dataset(root, progress=False, joint_names=mechanism.joint_names)
        result = calibrate_dataset(root, mechanism=mechanism, level="corner",
                                   refine_intrinsics=True)  # fmt: skip
        cv = cross_validate(root, mechanism=mechanism, refine_intrinsics=True)
    # sqrt(0.5 sum r^2 / (2 C)) over the 2C pixel coordinates: the RMS corner distance / 2.
    cost_per_residual = result.info["pixel_rms_after"] / np.sqrt(2.0)
    k = result.info["intrinsics"]
    ks = result.info["intrinsics_sigma"]
    print(f"{result.convergence}; noise: {result.info['noise']}")
    print("refined intrinsics: " + ", ".join(f"{n} = {k[n]:.4g} ± {ks[n]:.2g}" for n in k))
    print(f"outliers: {list(result.outliers)}")
    print(f"fit residual (in sample, all four pictures): sqrt(cost per residual) = "
          f"{cost_per_residual:.3f} px")  # fmt: skip
    print(cv.table())
    pos, rot = cv.figure("position_mean_m"), cv.figure("rotation_mean_rad")
    return {
        "fit_cost_per_residual_px": cost_per_residual,
        "mean_position_mm": pos["mean"] * 1e3,
        "position_sd_mm": pos["sd"] * 1e3,
        "mean_rotation_deg": float(np.degrees(rot["mean"])),
        "chi2_per_dof": cv.figure("mean_chi2_per_dof")["mean"],
        "chi2_equivalent_per_dof": cv.figure("mean_chi2_equivalent_per_dof")["mean"],
        "n_folds": len(cv.folds),
        "per_pose_error": result.per_pose_error.describe(),
        "k1": k["k1"],
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    main(ap.parse_args().data)
