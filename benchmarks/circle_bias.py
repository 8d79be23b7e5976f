"""Circle grids on rendered pictures: the perspective bias before and after, and the point error.

The package's renderer (exact area coverage of the dots, drawn as 256-gons of the circles'
areas; blur 0.7 px, noise 2 grey levels, uneven light) draws the circle targets at known poses;
the truth of each dot is the projection of its centre (``Camera.pixel_from_camera_point``, the
OpenCV model: independent of every detector). Three measurements of each dot:

- ``opencv``: a plain OpenCV loop, ``cv2.findCirclesGrid`` with its defaults (its own blob
  detector); its points are matched to the nearest true dot (OpenCV's order is not the
  modified grid's);
- ``centroid``: this package's dot centroids (the area centroid of each dot's image), before the
  correction;
- ``corrected``: the finder with the camera: PnP and the exact correction to the image of each
  dot's centre (:mod:`spherical_calib.vision.circles`).

Table 1, the issue's case (a dot of 4 mm radius at 0.3 m, f = 1400 px, no distortion; a
modified 6 x 7 grid of 16 mm spacing, tilted about its x axis; ``--draws`` placements per tilt,
each with a new sub-pixel position, roll and noise): the closed-form bias |centroid - centre|
of the dots (mean), and each method's mean |error| and the norm of its mean error vector over
the dots and draws (the coherent part: what no number of pictures averages away).

Table 2, each circle type at ``--placements`` independent random placements (tilt 0-50 degrees
about a random axis, distance 0.25-0.4 m, roll, sub-pixel position, noise, light; the default
camera's mild distortion): the RMS point error per axis of each method, and the ratio
corrected / opencv (the issue's target: <= 0.5).

    python benchmarks/circle_bias.py [--draws 6] [--placements 30] [--seed 0]

Seed 0: table 1, closed-form bias 0.046 / 0.086 / 0.117 / 0.134 / 0.136 / 0.122 px at 10-60
degrees, the centroids' and OpenCV's mean errors the same, the corrected 0.005-0.007 px with a
coherent part <= 0.0004 px; table 2, corrected / OpenCV RMS per axis 0.0046 / 0.0224 (0.20,
symmetric 6x5), 0.0052 / 0.0124 (0.42, asymmetric 4x11), 0.0044 / 0.0302 (0.14, modified 7x6),
30 of 30 found each.
"""

from __future__ import annotations

import argparse
import math

import cv2
import numpy as np

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.circle_finder import CircleGridFinder, CircleGridNotFound
from spherical_calib.vision.circles import CirclesTarget, ModifiedCircleGridTarget
from spherical_calib.vision.render import render_target


def placement(target, tilt: float, axis: float, roll: float, distance: float, shift: np.ndarray):
    """T_cam_target: the pattern's centre on the optical axis at ``distance`` (plus ``shift``,
    m), its board frame {B} turned by ``roll`` about its normal, then tilted by ``tilt`` about an
    in-plane axis at angle ``axis``."""
    R = so3_exp(np.array([math.cos(axis), math.sin(axis), 0.0]) * tilt) @ so3_exp(
        np.array([0.0, 0.0, roll])
    )
    x0, y0, x1, y1 = target.extent
    centre_target = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0, 1.0])
    T_board_target = target.T_board_target
    centre_board = (T_board_target @ centre_target)[:3]
    T_cam_board = make_pose(R, np.array([shift[0], shift[1], distance]) - R @ centre_board)
    return T_cam_board @ T_board_target


def truth_px(target, T, camera: Camera) -> np.ndarray:
    return camera.pixel_from_camera_point(target.points @ T[:3, :3].T + T[:3, 3])


def opencv_points(gray: np.ndarray, target, truth: np.ndarray) -> np.ndarray | None:
    """cv2.findCirclesGrid with its defaults; each point matched to the nearest true dot
    (N, 2; NaN where none), or None when OpenCV does not find the grid."""
    asym = getattr(target, "asymmetric", False)
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if asym else cv2.CALIB_CB_SYMMETRIC_GRID
    ok, centres = cv2.findCirclesGrid(gray, (target.cols, target.rows), flags=flags)
    if not ok:
        return None
    c = centres.reshape(-1, 2).astype(float)
    nearest = np.argmin(np.linalg.norm(c[:, None] - truth[None], axis=-1), axis=1)
    out = np.full_like(truth, np.nan)
    out[nearest] = c
    return out


def measure(target, T, camera: Camera, rng: np.random.Generator, noise_std: float = 2.0):
    """Render one picture and measure it: (truth, opencv, centroid, corrected), each (N, 2)
    (NaN rows where a method lost a dot); None when the package's finder fails."""
    gray = render_target(T, target, camera, rng=rng, noise_std=noise_std)
    truth = truth_px(target, T, camera)
    try:
        found = CircleGridFinder(target, camera).find_grid(gray)
    except CircleGridNotFound as exc:
        print(f"  (not found: {exc})")
        return None
    centroid = np.full_like(truth, np.nan)
    corrected = np.full_like(truth, np.nan)
    centroid[found.ids] = found.centroid_px
    corrected[found.ids] = found.points_px
    ocv = opencv_points(gray, target, truth)
    if ocv is None:
        ocv = np.full_like(truth, np.nan)
    return truth, ocv, centroid, corrected


def bias_table(draws: int, seed: int) -> None:
    camera = Camera((1280, 1024), np.array([[1400.0, 0, 639.5], [0, 1400.0, 511.5], [0, 0, 1]]),
                    np.zeros(5))  # fmt: skip
    target = ModifiedCircleGridTarget(6, 7, 0.016)
    from spherical_calib.vision.circles import circle_image_centroid

    print("Table 1: 4 mm dots at 0.3 m, f = 1400 px, tilted about x; "
          f"{draws} placements per tilt; px")  # fmt: skip
    print(f"{'tilt':>5} {'closed-form':>11} | {'opencv':>15} | {'centroid':>15} | "
          f"{'corrected':>15}")  # fmt: skip
    print(f"{'deg':>5} {'|bias| mean':>11} | {'mean|e|  |mean|':>15} | {'mean|e|  |mean|':>15} | "
          f"{'mean|e|  |mean|':>15}")  # fmt: skip
    for tilt in (0, 10, 20, 30, 40, 50, 60):
        rng = np.random.default_rng([seed, tilt])
        errs = {"opencv": [], "centroid": [], "corrected": []}
        predicted = []
        for _ in range(draws):
            T = placement(target, math.radians(tilt), 0.0, rng.uniform(-0.1, 0.1), 0.3,
                          rng.uniform(-1e-3, 1e-3, 2))  # fmt: skip
            mean, centre = circle_image_centroid(T, camera.K, camera.dist, target.points[:, :2],
                                                 target.radii)  # fmt: skip
            predicted.append(np.linalg.norm(mean - centre, axis=1))
            got = measure(target, T, camera, rng)
            if got is None:
                continue
            truth, *methods = got
            for name, m in zip(errs, methods, strict=True):
                errs[name].append(m - truth)
        cells = []
        for name in errs:
            e = np.concatenate(errs[name]) if errs[name] else np.full((1, 2), np.nan)
            e = e[np.all(np.isfinite(e), axis=1)]
            cells.append(f"{np.mean(np.linalg.norm(e, axis=1)):7.4f} "
                         f"{np.linalg.norm(e.mean(axis=0)):7.4f}")  # fmt: skip
        print(f"{tilt:5d} {np.mean(predicted):11.4f} | " + " | ".join(cells))


def type_table(placements: int, seed: int) -> None:
    camera = default_camera()
    targets = {
        "circles 6x5": CirclesTarget(6, 5, 0.008),
        "circles 4x11 asym": CirclesTarget(4, 11, 0.006, asymmetric=True),
        "modified 7x6": ModifiedCircleGridTarget(7, 6, 0.008),
    }
    print(f"\nTable 2: {placements} random placements per type, default camera (f = 2700 px, "
          "mild distortion); RMS per axis, px")  # fmt: skip
    print(f"{'target':>18} {'found':>6} {'opencv':>8} {'centroid':>9} {'corrected':>9} "
          f"{'ratio':>6}")  # fmt: skip
    for k, (name, target) in enumerate(targets.items()):
        rng = np.random.default_rng([seed, 100 + k])
        errs = {"opencv": [], "centroid": [], "corrected": []}
        n_found = 0
        for _ in range(placements):
            T = placement(target, rng.uniform(0, math.radians(50)), rng.uniform(-math.pi, math.pi),
                          rng.uniform(-0.4, 0.4), rng.uniform(0.25, 0.4),
                          rng.uniform(-0.01, 0.01, 2))  # fmt: skip
            got = measure(target, T, camera, rng)
            if got is None:
                continue
            n_found += 1
            truth, *methods = got
            for name_m, m in zip(errs, methods, strict=True):
                errs[name_m].append(m - truth)
        rms = {}
        for name_m, e in errs.items():
            e = np.concatenate(e)
            e = e[np.all(np.isfinite(e), axis=1)]
            rms[name_m] = math.sqrt(np.mean(e**2))
        print(f"{name:>18} {n_found:>6} {rms['opencv']:8.4f} {rms['centroid']:9.4f} "
              f"{rms['corrected']:9.4f} {rms['corrected'] / rms['opencv']:6.3f}")  # fmt: skip


def main(draws: int = 6, placements: int = 30, seed: int = 0) -> None:
    """Print both tables."""
    bias_table(draws, seed)
    type_table(placements, seed)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=6)
    parser.add_argument("--placements", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.draws, args.placements, args.seed)
