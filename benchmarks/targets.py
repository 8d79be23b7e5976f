"""Every target type on rendered pictures: point accuracy against a plain OpenCV loop, and the
honesty (NEES) of a corner-level calibration from its pictures.

Points (:mod:`spherical_calib.vision.point_study`): N independent placements per type (pose,
turn, sub-pixel position, noise, light) in the default scene's camera (1280 x 1024, f = 2700
px, mild distortion, blur 0.7 px, noise 2 grey levels); each picture's points by the package
and by a plain OpenCV loop, against the renderer's truth. Boards of the default board's size
(~32 x 26 mm): ChArUco 8 x 6 of 4 mm (the reference), chessboard 7 x 6 inner corners of 4 mm,
AprilGrid 4 x 3 tags of 6 mm, spacing 0.3.

NEES (:func:`spherical_calib.validation.corner_study.corner_study`, the five-bar "clean"
case): D independent devices and placements per type (chessboard and AprilGrid; ChArUco's
are benchmarks/corner_level.py's), each rendered (grid x grid poses), detected and calibrated
at the corner level; NEES/14 per draw (1 when the sigmas are honest, standard error of the
mean sqrt(2 / (14 D))). ``--nees-draws 12 --grid 4 --seed 5`` is the slow test's run
(tests/test_target_calibration.py).

    python benchmarks/targets.py [--draws 30] [--nees-draws 0] [--grid 4] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import tempfile

import numpy as np

from spherical_calib.vision.camera import default_camera
from spherical_calib.vision.point_study import point_study
from spherical_calib.vision.target import target_from_dict

TARGETS = {
    "charuco": {"type": "charuco", "squares_x": 8, "squares_y": 6, "square_length": 0.004,
                "marker_length": 0.003, "dictionary": "DICT_5X5_100", "legacy_pattern": False},
    "chessboard": {"type": "chessboard", "inner_x": 7, "inner_y": 6, "square_length": 0.004},
    "aprilgrid": {"type": "aprilgrid", "tags_x": 4, "tags_y": 3, "tag_size": 0.006,
                  "tag_spacing": 0.3, "dictionary": "DICT_APRILTAG_36h11"},
}  # fmt: skip
BASELINES = (("charuco", "charuco"), ("chessboard", "chessboard"), ("aprilgrid", "aprilgrid"),
             ("aprilgrid", "aprilgrid-subpix"), ("aprilgrid", "aprilgrid-kalibr"))  # fmt: skip


def points_table(draws: int, seed: int) -> str:
    camera = default_camera()
    head = (f"{'target':<11} {'plain OpenCV loop':<18} {'found':>9} {'gross':>5} {'points':>7} "
            f"{'ours px':>8} {'plain px':>9} {'ratio':>6} {'sigma/axis':>10} "
            f"{'s/pic':>11}")  # fmt: skip
    lines = [f"point error (RMS of |found - truth|) over {draws} independent placements", head]
    for name, baseline in BASELINES:
        s = point_study(target_from_dict(TARGETS[name]), camera, draws, seed, baseline)
        lines.append(
            f"{name:<11} {baseline:<18} {s.found_ours.sum():>4}/{s.found_plain.sum():<4} "
            f"{s.gross_ours:>2}/{s.gross_plain:<2} "
            f"{len(s.ours):>7} {s.rms_ours_px:>8.4f} {s.rms_plain_px:>9.4f} {s.ratio:>6.3f} "
            f"{s.sigma_px:>10.4f} {s.seconds_ours:>5.2f}/{s.seconds_plain:<5.2f}"
        )
    lines.append(
        "found, gross: ours/plain pictures; gross (median error > 10 px, a wrong grid or "
        "order) are left out of the RMS"
    )
    lines.append("target: ratio <= 0.5 (issue 27); sigma/axis is each type's nominal_sigma_px")
    return "\n".join(lines)


def nees_table(draws: int, grid: int, seed: int) -> str:
    from spherical_calib.validation.corner_study import corner_study

    lines = [f"corner-level NEES/n over {draws} independent devices ({grid}x{grid} pictures)",
             f"{'target':<11} {'NEES/n':>7} {'+-se':>6} {'NSE/n':>6} {'held-out chi2/6':>15} "
             f"{'outliers':>8} {'sigma px':>8}"]  # fmt: skip
    for name in ("chessboard", "aprilgrid"):
        with tempfile.TemporaryDirectory() as tmp:
            s = corner_study(tmp, case="clean", n_draws=draws, grid=grid, n_holdout=2,
                             seed=seed, target=target_from_dict(TARGETS[name]))  # fmt: skip
        se = math.sqrt(2 / (s.n_params * draws))
        lines.append(f"{name:<11} {np.mean(s.nees):>7.3f} {se:>6.3f} {np.mean(s.nse):>6.3f} "
                     f"{np.mean(s.predictive):>15.3f} {int(np.sum(s.false_outliers)):>8} "
                     f"{np.mean(s.detector_sigma_px):>8.4f}")  # fmt: skip
    lines.append("target: NEES/n in 0.8-1.25 (issue 27)")
    return "\n".join(lines)


def main(draws: int = 30, nees_draws: int = 0, grid: int = 4, seed: int = 0) -> None:
    if draws:
        print(points_table(draws, seed))
    if nees_draws:
        print()
        print(nees_table(nees_draws, grid, seed))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--draws", type=int, default=30)
    parser.add_argument("--nees-draws", type=int, default=0)
    parser.add_argument("--grid", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    a = parser.parse_args()
    main(a.draws, a.nees_draws, a.grid, a.seed)
