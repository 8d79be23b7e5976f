"""Detection speed and accuracy: ``detect`` against a plain single-process OpenCV loop.

Renders N pictures (1280 x 1024 PNG, the default scene: an 8 x 6 board of 4 mm squares at
about 0.25 m, f = 2700 px, mild distortion, blur 0.7 px, noise 2 grey levels, uneven light)
into a temporary DATASET, then times, on the same pictures:

- ``detect_dataset`` (reading, detection, symmetric refinement, IPPE + LM, covariance, and
  writing observations.csv + detections.json) with 2 workers (threads, then processes) and 1,
  and with 1 worker without the second, perspective pass of the refinement (its cost) and
  with the former bilinear interpolation in the refinement (the cost of the cardinal spline);
- a plain OpenCV loop in one process: ``imread`` (grayscale), ``CharucoDetector.detectBoard``,
  ``matchImagePoints``, ``solvePnPGeneric(SOLVEPNP_IPPE)``, ``solvePnPRefineLM``.

and reports pictures per second and the accuracy of both against the truth (corner error, px;
pose error: lateral and depth translation, um; rotation, arcsec). Not a timed test.

    python benchmarks/detect.py [--pictures 60] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import cv2
import numpy as np

from spherical_calib.kinematics.lie import make_pose, so3_exp, so3_log
from spherical_calib.pipeline import detect_dataset, write_dataset
from spherical_calib.vision.board import charuco_board
from spherical_calib.vision.camera import default_camera
from spherical_calib.vision.detect import DetectionOptions
from spherical_calib.vision.target import CharucoTarget


def scene_poses(n: int, rng: np.random.Generator, target: CharucoTarget) -> np.ndarray:
    """Poses like the device's: board near the optical axis at ~0.25 m, tilted up to ~40 deg."""
    R = so3_exp(np.c_[rng.uniform(-0.6, 0.6, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    centre = np.array([target.size[0] / 2, target.size[1] / 2, 0.0])
    t = np.c_[rng.normal(0, 0.01, (n, 2)), rng.uniform(0.22, 0.28, n)] - R @ centre
    return make_pose(R, t)


def plain_opencv(paths: list[str], target: CharucoTarget, K: np.ndarray, dist: np.ndarray):
    """The reference loop: per picture (corner ids, corners, T_cam_target or None)."""
    board = charuco_board(target)
    detector = cv2.aruco.CharucoDetector(board)
    out = []
    for path in paths:
        gray = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < 6:
            out.append((None, None, None))
            continue
        obj, img = board.matchImagePoints(corners, ids)
        _, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvecs[0], tvecs[0])
        T = make_pose(so3_exp(rvec.ravel()), tvec.ravel())
        out.append((np.asarray(ids).ravel(), np.asarray(corners).reshape(-1, 2), T))
    return out


def accuracy(results, T_true: np.ndarray, target: CharucoTarget, camera) -> dict[str, float]:
    """Corner and pose errors against the truth over the pictures with a pose."""
    corner_err, dt, dr = [], [], []
    for (ids, corners, T), Tt in zip(results, T_true, strict=True):
        if T is None:
            continue
        truth = camera.pixel_from_camera_point(target.chessboard_corners[ids] @ Tt[:3, :3].T
                                               + Tt[:3, 3])  # fmt: skip
        corner_err.append(corners - truth)
        dt.append((T[:3, 3] - Tt[:3, 3]) * 1e6)
        dr.append(so3_log(T[:3, :3] @ Tt[:3, :3].T) * 206264.806)
    e = np.concatenate(corner_err)
    dt, dr = np.array(dt), np.array(dr)
    return {
        "poses": len(dt),
        "corner_rms_px": float(np.sqrt(np.mean(e**2))),
        "corner_mean_px": float(np.max(np.abs(e.mean(axis=0)))),
        "lateral_um": float(np.sqrt(np.mean(dt[:, :2] ** 2))),
        "depth_um": float(np.sqrt(np.mean(dt[:, 2] ** 2))),
        "rotation_arcsec": float(np.sqrt(np.mean(np.sum(dr**2, axis=1)))),
    }


def main(pictures: int = 60, seed: int = 0) -> None:
    """Render, time both pipelines, print the table."""
    target = CharucoTarget(8, 6, 0.004, 0.003, "DICT_5X5_100")
    camera = default_camera()
    rng = np.random.default_rng(seed)
    T = scene_poses(pictures, rng, target)
    q = np.zeros((pictures, 2))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        written = write_dataset(tmp, q, T, camera, target, rng=rng, progress=False)
        t_render = time.perf_counter() - t0
        paths = [os.path.join(tmp, name) for name in written.images]
        rows = []
        plain_res = None
        for label, kwargs in (
            ("detect, 2 workers (threads)", {"workers": 2, "backend": "thread"}),
            ("detect, 2 workers (processes)", {"workers": 2, "backend": "process"}),
            ("detect, 1 worker", {"workers": 1}),
            (
                "detect, 1 worker, no perspective pass",
                {"workers": 1, "options": DetectionOptions(perspective=False)},
            ),
            (
                "detect, 1 worker, bilinear",
                {"workers": 1, "options": DetectionOptions(interpolation="bilinear")},
            ),
            ("plain OpenCV loop, 1 process", None),
        ):
            best = np.inf
            for _ in range(2):  # best of two: the file cache is warm for both
                t0 = time.perf_counter()
                if kwargs is None:
                    res = plain_opencv(paths, target, camera.K, camera.dist)
                else:
                    out = detect_dataset(tmp, progress=False, **kwargs)
                best = min(best, time.perf_counter() - t0)
            if kwargs is None:
                plain_res = res
                acc = accuracy(res, T, target, camera)
            else:
                res = [(d.corner_ids, d.corners_px, d.T_cam_target if d.ok else None)
                       for d in out.detections]  # fmt: skip
                acc = accuracy(res, T, target, camera)
            rows.append((label, pictures / best, acc))
        del plain_res
    print(f"{pictures} pictures 1280x1024 PNG rendered in {t_render:.1f} s "
          f"({pictures / t_render:.1f} pictures/s, 2 workers); load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")  # fmt: skip
    head = (f"{'pipeline':<32} {'pic/s':>7} {'poses':>6} {'corner RMS px':>14} "
            f"{'|mean| px':>10} {'lateral um':>11} {'depth um':>9} {'rot arcsec':>11}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for label, rate, a in rows:
        print(f"{label:<32} {rate:>7.1f} {a['poses']:>6} {a['corner_rms_px']:>14.4f} "
              f"{a['corner_mean_px']:>10.4f} {a['lateral_um']:>11.2f} {a['depth_um']:>9.2f} "
              f"{a['rotation_arcsec']:>11.1f}")  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pictures", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.pictures, args.seed)
