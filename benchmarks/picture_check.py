"""What each test of the live check guards against, measured (spherical_calib.vision.capture).

Four tables, on the real ChArUco set's camera and board (tests/data/real_charuco: 1600 x 1200,
f = 1352 px, a 5 x 7 board of 36 mm squares), with pictures rendered by the package's renderer
at a known pose (the truth is the projection of the known corners, independent of the
detector) and with the real photographs themselves:

1. **Clipping** moves a corner only when nearly every pixel around it is clipped. A corner's
   sub-pixel position is its centre of point symmetry, and a pixel-wise map of the grey levels
   (clipping at 0 and 255 is one) keeps a point-symmetric picture point-symmetric, so the
   corner stays put until the clipped plateaus squeeze the edges' transition to a pixel or
   less. Rendered with an uneven light (30%), no pixel noise (the error is then the bias
   alone), white levels above 255 and black levels below 0: the share of clipped pixels over
   the whole board (the former test, limit 1%) and around the corners (the test now), and the
   corners' error against the truth.
2. **Blur** spreads the edges: the corner noise grows about linearly with the blur's sigma
   (the refinement's window is fixed by the board, so the edge's slope, not its length,
   carries the information), and the markers stop being read. Rendered with 2 grey levels of
   pixel noise, ``--draws`` noise draws per blur: the corner noise (the spread over the draws),
   the information per corner relative to a sharp picture ((noise_0.7 / noise)^2), the corners
   found and the check's edge-blur measure.
3. **Too few points for a pose**: subsets of the corners of each real photograph. The check's
   measure is the largest standard deviation of the board's outline as the subset's pose
   predicts it, in corner-noise units (``outline_sigmas``: geometry only, the noise cancels);
   beside it the share of the whole board's pose information the subset gives (the trace of
   the pose covariance, translation scaled by the distance, whole board over subset) and the
   worst rotation sigma relative to the whole board's. Then each photograph with its board
   cut by the image border (blacked out beyond a column or a row), as a partial view is.
4. **Noise** is judged against the camera's own: the scatter of a picture's noise estimate
   (sigma^2 = SSR / (2M - 6)) when its corners have exactly the camera's noise, by Monte Carlo
   (PnP of ``--mc`` draws of Gaussian corners at a real photograph's pose) against the
   chi-square quantile the check uses; then the real photographs' noise against their median.

    python benchmarks/picture_check.py [--draws 8] [--mc 2000] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.camera import load_camera
from spherical_calib.vision.capture import (
    PictureChecker,
    board_outline_px,
    clipped_fraction,
    edge_blur_px,
    load_picture,
    noise_ratio_limit,
    outline_sigmas,
    point_windows_mask,
    region_mask,
)
from spherical_calib.vision.detect import Detector, pose_covariance
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import load_target

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "real_charuco"
CAMERA = load_camera(DATA / "camera.json")
TARGET = load_target(DATA / "target.json")
NAMES = ("0", "6", "8", "13")


def tilted_pose() -> np.ndarray:
    """The board's centre 0.55 m ahead, tilted 0.5 rad about a slanted axis."""
    w, h = TARGET.size
    R = so3_exp(np.array([0.4, -0.3, 0.2]))
    return make_pose(R, np.array([0.0, 0.0, 0.55]) - R @ np.array([w / 2, h / 2, 0.0]))


def corner_errors(detector: Detector, image: np.ndarray, T: np.ndarray):
    """(detection, errors (M, 2) of the detected corners against the truth, px)."""
    d = detector.detect(image, "rendered")
    if not d.ok:
        return d, None
    p = TARGET.chessboard_corners[d.corner_ids] @ T[:3, :3].T + T[:3, 3]
    return d, d.corners_px - CAMERA.pixel_from_camera_point(p)


def clipping_table(detector: Detector) -> None:
    T = tilted_pose()
    board = region_mask(CAMERA.image_size, board_outline_px(CAMERA, T, TARGET))
    print("1. Clipping: corner error against the truth (no pixel noise, uneven light 30%)")
    print(f"{'blur px':>7} {'white':>6} {'black':>6} {'clipped board':>13} {'near corners':>12} "
          f"{'bias px':>8} {'RMS px':>7} {'max px':>7}")  # fmt: skip
    levels = [(225, 25), (255, 25), (320, 25), (600, 25), (225, -40), (225, -120),
              (400, -120), (600, -250), (1000, -400)]  # fmt: skip
    for blur in (0.7, 1.5):
        for white, black in levels:
            image = render_target(T, TARGET, CAMERA, rng=np.random.default_rng(0), noise_std=0.0,
                                  illumination=0.3, white_level=white, black_level=black,
                                  blur_sigma_px=blur)  # fmt: skip
            d, e = corner_errors(detector, image, T)
            if e is None:
                print(f"{blur:7.1f} {white:6d} {black:6d}  not detected: {d.reason}")
                continue
            near = point_windows_mask(CAMERA.image_size, d.corners_px)
            print(f"{blur:7.1f} {white:6d} {black:6d} {clipped_fraction(image, board):13.3f} "
                  f"{clipped_fraction(image, near):12.3f} {np.linalg.norm(e.mean(0)):8.4f} "
                  f"{math.sqrt(np.mean(e**2)):7.4f} {np.abs(e).max():7.4f}")  # fmt: skip
    print()


def blur_table(detector: Detector, draws: int, seed: int) -> None:
    T = tilted_pose()
    board = region_mask(CAMERA.image_size, board_outline_px(CAMERA, T, TARGET))
    n = TARGET.n_corners
    print(f"2. Blur: corner noise over {draws} draws of 2 grey levels of pixel noise")
    print(f"{'blur px':>7} {'detected':>8} {'corners':>7} {'noise px':>8} "
          f"{'information':>11} {'edge blur px':>12}")  # fmt: skip
    sharp = None
    for blur in (0.7, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0):
        errors, found, measured = [], [], []
        for k in range(draws):
            image = render_target(T, TARGET, CAMERA, rng=np.random.default_rng([seed, k]),
                                  noise_std=2.0, illumination=0.2, blur_sigma_px=blur)  # fmt: skip
            measured.append(edge_blur_px(image, board))
            d, e = corner_errors(detector, image, T)
            found.append(len(d.corner_ids) if d.ok else 0)
            if e is not None:
                full = np.full((n, 2), np.nan)
                full[d.corner_ids] = e
                errors.append(full)
        noise = math.nan
        if len(errors) > 1:
            e = np.array(errors)
            seen = np.sum(np.isfinite(e[:, :, 0]), axis=0) > 1  # corners found twice or more
            noise = float(np.sqrt(np.nanmean(np.nanvar(e[:, seen], axis=0, ddof=1))))
        sharp = noise if sharp is None else sharp
        info = (sharp / noise) ** 2 if math.isfinite(noise) else 0.0
        print(f"{blur:7.1f} {len(errors):4d}/{draws:<3d} {np.mean(found):7.1f} {noise:8.4f} "
              f"{info:11.2f} {np.nanmean(measured):12.2f}")  # fmt: skip
    print()


SUBSETS = {
    "whole board": np.arange(24),
    "4 outer corners": np.array([0, 3, 20, 23]),
    "8 spread": np.array([0, 3, 8, 11, 12, 15, 20, 23]),
    "half (12)": np.arange(12),
    "2 rows (8)": np.arange(8),
    "quarter (6)": np.array([0, 1, 4, 5, 8, 9]),
}


def points_table(detections: dict) -> None:
    print("3. Points for a pose: subsets of each real photograph's corners (limit 3.0)")
    print(f"{'photo':>5} {'subset':<16} {'M':>3} {'outline sigmas':>14} {'information':>11} "
          f"{'rot sigma ratio':>15}")  # fmt: skip
    P = TARGET.chessboard_corners
    for name, d in detections.items():
        T = d.T_cam_target
        scale = np.diag([np.linalg.norm(T[:3, 3])] * 3 + [1.0] * 3)

        def cov(ids, T=T, scale=scale):
            C = pose_covariance(CAMERA, T, P[ids], 1.0)
            return np.linalg.inv(scale) @ C @ np.linalg.inv(scale)

        whole = cov(SUBSETS["whole board"])
        for label, ids in SUBSETS.items():
            C = cov(ids)
            sub = _detection_of(d, ids)
            rot = math.sqrt(
                np.linalg.eigvalsh(C[3:, 3:])[-1] / np.linalg.eigvalsh(whole[3:, 3:])[-1]
            )
            print(f"{name:>5} {label:<16} {len(ids):3d} "
                  f"{outline_sigmas(CAMERA, sub, TARGET.outline()):14.2f} "
                  f"{np.trace(whole) / np.trace(C):11.3f} {rot:15.2f}")  # fmt: skip
    print()


def border_table(photos: dict) -> None:
    """The board cut by the image border: each photograph blacked out beyond a column (or a
    row) chosen to leave about 20, 17, 12 or 8 of its corners, from either side."""
    checker = PictureChecker(TARGET, CAMERA)
    print("3b. The board cut by the image border: corners left, outline sigmas, verdict")
    for name, gray in photos.items():
        uv = checker.measure(gray, name).detection.corners_px
        for axis, side in ((0, 0), (0, 1), (1, 0), (1, 1)):
            values, cells = np.sort(uv[:, axis]), []
            for keep in (20, 17, 12, 8):
                k = keep if side == 0 else 24 - keep
                cut = int((values[k - 1] + values[k]) / 2)
                cutaway = gray.copy()
                region = np.s_[cut:] if side == 0 else np.s_[:cut]
                if axis == 0:
                    cutaway[:, region] = 0
                else:
                    cutaway[region, :] = 0
                r = checker.measure(cutaway, name)
                sig = f"{r.outline_sigmas:4.1f}" if r.detection.ok else "   -"
                cells.append(f"{r.n_corners:2d} {sig} {'kept' if r.ok else 'rejected':<8}")
            where = ("right", "left", "bottom", "top")[2 * axis + side]
            print(f"  {name:>3} cut at the {where:<6}  " + " | ".join(cells))
    print()


def _detection_of(d, ids):
    """The detection with only the corners ``ids`` (its pose kept; unit corner noise)."""
    C = pose_covariance(CAMERA, d.T_cam_target, TARGET.chessboard_corners[ids], 1.0)
    return replace(d, corner_ids=ids, covariance=C, sigma_px=1.0)


def noise_table(detections: dict, mc: int, seed: int) -> None:
    print(
        f"4. Noise: a picture's noise estimate over the camera's, {mc} draws at the camera's noise"
    )
    print(f"{'M':>3} {'dof':>4} {'99.9% MC':>9} {'99.9% chi2':>10} {'limit':>6} "
          f"{'false rejections':>16}")  # fmt: skip
    rng = np.random.default_rng(seed)
    T = detections["0"].T_cam_target
    K, dist = CAMERA.K, CAMERA.dist
    rvec0, _ = cv2.Rodrigues(T[:3, :3])
    for ids in (SUBSETS["4 outer corners"], SUBSETS["quarter (6)"], SUBSETS["2 rows (8)"],
                SUBSETS["half (12)"], SUBSETS["whole board"]):  # fmt: skip
        obj = TARGET.chessboard_corners[ids]
        uv = CAMERA.pixel_from_camera_point(obj @ T[:3, :3].T + T[:3, 3])
        dof = 2 * len(ids) - 6
        ratios = []
        for _ in range(mc):
            img = uv + 0.5 * rng.standard_normal(uv.shape)
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec0.copy(),
                                              T[:3, 3].reshape(3, 1).copy())  # fmt: skip
            proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
            ssr = float(np.sum((proj.reshape(-1, 2) - img) ** 2))
            ratios.append(math.sqrt(ssr / dof) / 0.5)
        ratios = np.array(ratios)
        limit = noise_ratio_limit(2.0, dof)
        chi2 = noise_ratio_limit(1.0, dof)
        print(f"{len(ids):3d} {dof:4d} {np.quantile(ratios, 0.999):9.3f} {chi2:10.3f} "
              f"{limit:6.2f} {np.mean(ratios > limit):16.4f}")  # fmt: skip
    sigmas = {n: d.sigma_px for n, d in detections.items()}
    median = float(np.median(list(sigmas.values())))
    print(
        f"real photographs: corner noise / their median {median:.3f} px: "
        + ", ".join(f"{n} {s / median:.2f}" for n, s in sigmas.items())
    )
    print()


def main(draws: int = 8, mc: int = 2000, seed: int = 0) -> None:
    detector = Detector(TARGET, CAMERA)
    clipping_table(detector)
    blur_table(detector, draws, seed)
    detections = {n: detector.detect(DATA / "images" / f"{n}.jpg", n) for n in NAMES}
    photos = {n: load_picture(DATA / "images" / f"{n}.jpg", CAMERA) for n in NAMES}
    points_table(detections)
    border_table(photos)
    noise_table(detections, mc, seed)
    originals = DATA.parents[2].parent / "shared" / "data" / "real_charuco" / "images"
    sets = [("JPEG copies", photos)]
    if originals.is_dir():  # the PNG originals, beside the repository
        sets.append(("PNG originals", {n: load_picture(originals / f"{n}.png", CAMERA)
                                       for n in NAMES}))  # fmt: skip
    for label, pictures in sets:
        checker = PictureChecker(TARGET, CAMERA)
        print(f"The check on the real photographs, {label} (in order, each judged against "
              "those kept before)")  # fmt: skip
        for n, gray in pictures.items():
            r = checker.check(gray, n)
            print(f"  {n:>3}: {'kept' if r.ok else 'rejected'}  {r.as_json()}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--draws", type=int, default=8, help="noise draws per blur (default 8)")
    parser.add_argument("--mc", type=int, default=2000, help="Monte Carlo draws (default 2000)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.draws, args.mc, args.seed)
