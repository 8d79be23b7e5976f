"""Coherent corner bias of boards aligned with the pixel rows: before and after the fix.

Renders the default board (8 x 6 squares of 4 mm, 1280 x 1024 camera, f = 2700 px, mild
distortion) with the package's renderer at fronto-parallel and near-fronto-parallel poses (small
tilts and in-plane rotations, so the board's rows line up or nearly line up with the pixel
rows) and at tilted ones, each at several sub-pixel shifts, and compares the detected corners
with the true projections (``cv2.projectPoints`` of the known pose: independent of the
detector). At 0.27 m the squares are 40 px apart, so every corner of a fronto-parallel board has
nearly the same sub-pixel phase and any phase-dependent error is coherent: the worst case.

Two causes, each switchable, so both behaviours appear side by side in one run:

- renderer ``blur_stage``: ``sampled`` (before) blurred the already sampled pixels, so the
  pictures kept the aliasing of the bare pixel box and were not samples of a point-symmetric
  image about the corner; ``optical`` (after) blurs the scene before the pixels sample it.
- detector ``interpolation``: ``bilinear`` (before) has an odd third-order error that does not
  cancel in the symmetry criterion when every pixel along an edge has the same phase;
  ``spline`` (after, the cardinal cubic spline) has none.

and the renderer's implementation of the optical model: ``method="lattice"`` (the former
renderer: lattice samples per fine cell) against ``"exact"`` (the default: exact area
coverage, no sampling error). The blur of 0.7 px lets 6 % of the contrast through at the
Nyquist frequency, and that physical aliasing alone moves a pixel-aligned corner by a few
thousandths of a pixel; the lattice's own sampling error happens to offset part of it at the
default 6 x 6 samples (it converges to the exact method's figure as its samples grow, see
tests/test_vision_render.py).

Tables (no pixel noise): per orientation, the coherent error (the mean corner error vector of
a picture; its largest norm over the shifts, px), the RMS error, for the five combinations.
Then a diagnosis for the worst head-on picture (start from the truth instead of OpenCV's
marker-interpolated corners; halve the window), and the RMS at the issue's noise level, head-on
against tilted, with a new shift, distance and noise per draw: ``--noise-std 5`` grey levels
reproduces the issue's figures with the former code (~0.024 px head-on, ~0.015 px tilted,
~0.0185 px overall). Not a timed test.

    python benchmarks/detector_bias.py [--shifts 8] [--draws 8] [--noise-std 5] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.corners import refine_corners_symmetric, symmetric_radius
from spherical_calib.vision.detect import (
    DetectionOptions,
    Detector,
    _symmetric_zone,
    detect_charuco_corners,
    make_charuco_detector,
)
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import CharucoTarget

TARGET = CharucoTarget(8, 6, 0.004, 0.003, "DICT_5X5_100")
#: (label, tilt about x, tilt about y, in-plane roll), degrees.
ORIENTATIONS = (
    ("head-on", 0.0, 0.0, 0.0),
    ("roll 0.5", 0.0, 0.0, 0.5),
    ("roll 2", 0.0, 0.0, 2.0),
    ("tilt 3/-2", 3.0, -2.0, 0.0),
    ("tilt 13", 0.0, -13.0, 0.0),
    ("roll 10", 0.0, 0.0, 10.0),
    ("tilt 25", 25.0, 0.0, 0.0),
    ("tilt 25 roll 10", 25.0, 0.0, 10.0),
)
#: (label, render method, render blur_stage, detector interpolation).
COMBINATIONS = (
    ("before", "lattice", "sampled", "bilinear"),
    ("old render, spline", "lattice", "sampled", "spline"),
    ("new render, bilinear", "exact", "optical", "bilinear"),
    ("lattice optical, spline", "lattice", "optical", "spline"),
    ("after", "exact", "optical", "spline"),
)
BEFORE, LATTICE, AFTER = COMBINATIONS[0], COMBINATIONS[3], COMBINATIONS[4]


def board_pose(
    tilt_x_deg: float,
    tilt_y_deg: float,
    roll_deg: float,
    shift_px: tuple[float, float],
    camera: Camera,
    distance: float = 0.27,
) -> np.ndarray:
    """T_cam_target: board centre on the optical axis at ``distance`` (m), moved sideways by
    ``shift_px`` (px at the centre), tilted and rolled. Shape (4, 4)."""
    R = so3_exp(np.radians([tilt_x_deg, tilt_y_deg, 0.0])) @ so3_exp(
        np.array([0.0, 0.0, math.radians(roll_deg)])
    )
    centre = np.array([TARGET.size[0] / 2, TARGET.size[1] / 2, 0.0])
    f = camera.K[0, 0]
    t = np.array([shift_px[0] * distance / f, shift_px[1] * distance / f, distance])
    return make_pose(R, t - R @ centre)


def true_corners(T: np.ndarray, ids: np.ndarray, camera: Camera) -> np.ndarray:
    """True projections of the corners ``ids`` by OpenCV (independent of the detector)."""
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(TARGET.chessboard_corners[ids], rvec, T[:3, 3], camera.K,
                              camera.dist)  # fmt: skip
    return uv.reshape(-1, 2)


def shifts(n: int) -> list[tuple[float, float]]:
    """n sub-pixel shifts sweeping both axes: (k / n, (3k mod n) / n + 1 / (2n))."""
    return [(k / n, ((3 * k) % n) / n + 0.5 / n) for k in range(n)]


def corner_errors(detector: Detector, image: np.ndarray, T: np.ndarray, camera: Camera):
    d = detector.detect(image)
    if not d.ok:
        raise RuntimeError(f"detection failed: {d.reason}")
    return d.corners_px - true_corners(T, d.corner_ids, camera)


def noise_free_sweep(n_shifts: int, camera: Camera) -> dict:
    """{(orientation, combination): (max |mean| px, mean |mean| px, RMS px, worst mean)}."""
    detectors = {i: Detector(TARGET, camera, DetectionOptions(interpolation=i))
                 for i in ("bilinear", "spline")}  # fmt: skip
    out = {}
    for label, tx, ty, roll in ORIENTATIONS:
        per = {c[0]: [] for c in COMBINATIONS}
        for shift in shifts(n_shifts):
            T = board_pose(tx, ty, roll, shift, camera)
            images = {(method, stage): render_target(T, TARGET, camera, noise_std=0,
                                                     illumination=0, blur_stage=stage,
                                                     method=method)
                      for method, stage in {c[1:3] for c in COMBINATIONS}}  # fmt: skip
            for name, method, stage, interp in COMBINATIONS:
                image = images[method, stage]
                per[name].append(corner_errors(detectors[interp], image, T, camera))
        for name, errs in per.items():
            means = np.array([e.mean(axis=0) for e in errs])
            norms = np.linalg.norm(means, axis=1)
            rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
            out[label, name] = (norms.max(), norms.mean(), rms, means[np.argmax(norms)])
    return out


def lattice_convergence(n_shifts: int, camera: Camera, samples=(6, 12, 24)) -> dict:
    """The head-on board's coherent error (max over the shifts, px) of the lattice renderer at
    S x S samples per pixel, and of the exact renderer: the lattice's figure goes to the exact
    one as its samples grow (its 6 x 6 default's sampling error offsets part of the physical
    aliasing)."""
    detector = Detector(TARGET, camera)
    out = {}
    for label, method, s in [*((f"lattice {s} x {s}", "lattice", s) for s in samples),
                             ("exact", "exact", 6)]:  # fmt: skip
        worst = 0.0
        for shift in shifts(n_shifts):
            T = board_pose(0.0, 0.0, 0.0, shift, camera)
            image = render_target(T, TARGET, camera, noise_std=0, illumination=0,
                                  method=method, supersample=s)  # fmt: skip
            e = corner_errors(detector, image, T, camera).mean(axis=0)
            worst = max(worst, float(np.linalg.norm(e)))
        out[label] = worst
    return out


def diagnosis(n_shifts: int, camera: Camera) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """For the head-on board at its worst shift (old renderer): the coherent error with OpenCV's
    start or the truth + 0.3 px as start, and with the window halved, bilinear vs spline."""
    opts = DetectionOptions()
    finder = make_charuco_detector(TARGET, opts)
    worst, worst_T, worst_img = -1.0, None, None
    bilinear = Detector(TARGET, camera, DetectionOptions(interpolation="bilinear"))
    for shift in shifts(n_shifts):
        T = board_pose(0.0, 0.0, 0.0, shift, camera)
        img = render_target(T, TARGET, camera, noise_std=0, illumination=0, blur_stage="sampled",
                            method="lattice")  # fmt: skip
        m = np.linalg.norm(corner_errors(bilinear, img, T, camera).mean(axis=0))
        if m > worst:
            worst, worst_T, worst_img = m, T, img
    corners, ids, marker_xy, _ = detect_charuco_corners(finder, worst_img)
    truth = true_corners(worst_T, ids, camera)
    radius = symmetric_radius(corners, marker_xy.reshape(-1, 2), _symmetric_zone(TARGET))
    rng = np.random.default_rng(3)
    starts = {
        "OpenCV's corners": corners,
        "truth + 0.3 px": truth + rng.uniform(-0.3, 0.3, truth.shape),
    }
    rows = []
    for start_label, start in starts.items():
        for scale in (1.0, 0.5):
            means = []
            for interp in ("bilinear", "spline"):
                q, _ = refine_corners_symmetric(worst_img, start, np.maximum(radius * scale, 3.0),
                                                interpolation=interp)  # fmt: skip
                means.append((q - truth).mean(axis=0))
            rows.append((f"start {start_label}, window x{scale:g}", means[0], means[1]))
    return rows


def noisy_rms(draws: int, noise_std: float, camera: Camera, rng: np.random.Generator) -> dict:
    """{(group, combination): (RMS px, |mean| px over all corners)} with a new shift, roll
    sign and noise per draw."""
    groups = {
        "head-on (0, 0, 0)": (0.0, 0.0, 0.0),
        "near head-on (0, -13, 0)": (0.0, -13.0, 0.0),
        "tilted (25, 0, 10)": (25.0, 0.0, 10.0),
        "tilted (20, 15, -25)": (20.0, 15.0, -25.0),
    }
    detectors = {i: Detector(TARGET, camera, DetectionOptions(interpolation=i))
                 for i in ("bilinear", "spline")}  # fmt: skip
    out = {}
    for group, (tx, ty, roll) in groups.items():
        errs = {c[0]: [] for c in (BEFORE, LATTICE, AFTER)}
        for _ in range(draws):
            T = board_pose(tx, ty, roll, tuple(rng.uniform(0, 1, 2)), camera,
                           distance=rng.uniform(0.24, 0.28))  # fmt: skip
            seed = int(rng.integers(2**32))
            for name, method, stage, interp in (BEFORE, LATTICE, AFTER):
                img = render_target(T, TARGET, camera, noise_std=noise_std, blur_stage=stage,
                                    method=method, rng=np.random.default_rng(seed))  # fmt: skip
                errs[name].append(corner_errors(detectors[interp], img, T, camera))
        for name, e in errs.items():
            e = np.concatenate(e)
            out[group, name] = (float(np.sqrt(np.mean(e**2))), float(np.linalg.norm(e.mean(0))))
    return out


def render_speed(camera: Camera) -> dict[str, float]:
    """Seconds per picture of the default scene's board (optical), per method (the full
    comparison: benchmarks/render.py)."""
    T = board_pose(20.0, 0.0, 10.0, (0.3, 0.6), camera, distance=0.25)
    out = {}
    for method in ("lattice", "exact"):
        render_target(T, TARGET, camera, method=method, rng=np.random.default_rng(0))
        t0 = time.perf_counter()
        for _ in range(3):
            render_target(T, TARGET, camera, method=method, rng=np.random.default_rng(0))
        out[method] = (time.perf_counter() - t0) / 3
    return out


def main(n_shifts: int = 8, draws: int = 8, noise_std: float = 5.0, seed: int = 0) -> None:
    """Run the sweeps and print the tables."""
    camera = default_camera()
    t0 = time.perf_counter()
    sweep = noise_free_sweep(n_shifts, camera)
    print(f"No pixel noise, no uneven light; {n_shifts} sub-pixel shifts per orientation, board "
          f"at 0.27 m (40 px squares). coherent = norm of a picture's mean corner error "
          f"(max over shifts / mean over shifts), px; RMS over all corners, px.")  # fmt: skip
    head = f"{'orientation':<17}" + "".join(f" | {c[0]:^26}" for c in COMBINATIONS)
    print(" " * 17 + "".join(f" | {c[1] + ' ' + c[2] + ', ' + c[3]:^26}" for c in COMBINATIONS))
    print(head)
    print(f"{'':<17}" + " | coherent max  mean    RMS" * len(COMBINATIONS))
    print("-" * len(head))
    for label, *_ in ORIENTATIONS:
        row = f"{label:<17}"
        for name, *_ in COMBINATIONS:
            mx, mean, rms, _ = sweep[label, name]
            row += f" |   {mx:8.4f} {mean:7.4f} {rms:7.4f}"
        print(row)
    mean_b = sweep["head-on", "before"][3]
    mean_a = sweep["head-on", "after"][3]
    print(f"head-on worst mean error vector: before ({mean_b[0]:+.4f}, {mean_b[1]:+.4f}) px, "
          f"after ({mean_a[0]:+.4f}, {mean_a[1]:+.4f}) px")  # fmt: skip

    conv = lattice_convergence(n_shifts, camera)
    print(
        "\nHead-on coherent error (max over the shifts, px) against the lattice's samples per "
        "pixel, optical blur, spline: " + ", ".join(f"{k} {v:.4f}" for k, v in conv.items())
    )

    print("\nDiagnosis, head-on board at its worst shift, old renderer (mean error vector, px):")
    print(f"{'refinement':<44} {'bilinear':>20} {'spline':>20}")
    for label, mb, ms in diagnosis(n_shifts, camera):
        print(f"{label:<44} ({mb[0]:+.4f}, {mb[1]:+.4f})   ({ms[0]:+.4f}, {ms[1]:+.4f})")

    rng = np.random.default_rng(seed)
    noisy = noisy_rms(draws, noise_std, camera, rng)
    print(f"\nWith noise {noise_std:g} grey levels and uneven light (the default 0.2), {draws} "
          f"draws per group (new shift, distance 0.24-0.28 m and noise per draw): RMS and "
          f"|mean| over all corners, px")  # fmt: skip
    print(f"{'group':<26} {'before RMS':>11} {'|mean|':>8} {'lattice RMS':>12} {'|mean|':>8}"
          f" {'after RMS':>10} {'|mean|':>8}")  # fmt: skip
    for group in dict.fromkeys(g for g, _ in noisy):
        rb, mb = noisy[group, BEFORE[0]]
        rl, ml = noisy[group, LATTICE[0]]
        ra, ma = noisy[group, AFTER[0]]
        print(f"{group:<26} {rb:>11.4f} {mb:>8.4f} {rl:>12.4f} {ml:>8.4f} {ra:>10.4f} {ma:>8.4f}")
    speed = render_speed(camera)
    print(
        f"\nrender time per 1280x1024 picture (default scene): lattice {speed['lattice']:.3f} s,"
        f" exact {speed['exact']:.3f} s; total run {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shifts", type=int, default=8)
    parser.add_argument("--draws", type=int, default=8)
    parser.add_argument("--noise-std", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.shifts, args.draws, args.noise_std, args.seed)
