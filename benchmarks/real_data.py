"""The real data sets, cross-validated, and a simulated robot like the real hand-eye set's.

- **the real positioner** (tests/data/real_positioner, 103 rows, pose level, the noise from
  the data): 10 folds spread over the joint grid, dealt ``--repeat`` times;
- **the real robot hand-eye set** (tests/data/real_charuco, 4 photographs, known poses, the
  intrinsics refined): each picture left out in turn;
- **a simulated robot** like it (workflow.robot_scene: 16 pictures, the reported flange poses
  2 mm and 0.2° off the true ones), each picture left out in turn, over ``--robots``
  independent robots and placements: what the real set would give with 16 photographs
  (``--robot-pictures 8``: a small set, where the held-out chi2 needs its F(6, nu) reference;
  ``--robots 12 --robot-pictures 4``: the real set's design, whose three-picture folds leave
  each robot's own mean chi2/6 anywhere from 0.7 to 29).

Each table is the mean ± sd over folds of the held-out position and rotation errors, the
nominal model's beside them, and the predictive chi2/6 (1 when the uncertainty the calibration
predicts for a new row is honest), raw and referred to F(6, nu) (the chi2(6) equivalent: 1
when honest, whatever the dof behind the estimated noise). Asserts nothing.

Run: ``python benchmarks/real_data.py [--repeat 5] [--robots 10] [--robot-pictures 16]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _example(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def simulated_robots(n_robots: int, n_pictures: int = 16, seed: int = 0, workers: int = 2) -> dict:
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.validation.crossval import cross_validate
    from spherical_calib.workflow import robot_scene, simulate_dataset

    pos, rot, chi, rows, eq = [], [], [], [], []
    for d in range(n_robots):
        scene = robot_scene(np.random.default_rng([seed, d]), n_pictures)
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp) / "robot"
            simulate_dataset(root, device=scene.device, q=scene.q_reported, q_true=scene.q_true,
                             camera=scene.camera, target=scene.target, seed=d,
                             progress=False)  # fmt: skip
            detect_dataset(root, progress=False, joint_names=scene.device.model.joint_names)
            cv = cross_validate(root, mechanism=scene.device.model, workers=workers)
        pos.append(cv.figure("position_mean_m")["mean"])
        rot.append(cv.figure("rotation_mean_rad")["mean"])
        chi.append(cv.figure("mean_chi2_per_dof")["mean"])
        rows.append(cv.rows_chi2())
        eq.append(cv.rows_chi2_equivalent())
    allrows, alleq = np.concatenate(rows), np.concatenate(eq)
    se = np.sqrt(2 / 6 / allrows.size)
    print(f"simulated robot, {n_pictures} pictures, per-pose error 2 mm / 0.2 deg, each left out "
          f"in turn, {n_robots} independent robots:")  # fmt: skip
    print(f"  held-out mean error {np.mean(pos) * 1e3:.3f} ± {np.std(pos, ddof=1) * 1e3:.3f} mm, "
          f"{math.degrees(np.mean(rot)):.4f} ± {math.degrees(np.std(rot, ddof=1)):.4f} deg "
          f"(mean ± sd over robots)")  # fmt: skip
    print(f"  predictive chi2/6 {np.mean(chi):.3f} ± {np.std(chi, ddof=1):.3f} over robots; "
          f"over all {allrows.size} held-out pictures {np.mean(allrows):.3f} (SE {se:.3f} when "
          f"honest), median {np.median(allrows):.3f}")  # fmt: skip
    print(f"  referred to F(6, nu), chi2(6) equivalent: over all held-out pictures "
          f"{np.mean(alleq):.3f}, median {np.median(alleq):.3f}")  # fmt: skip
    inside = int(np.sum((np.array(chi) >= 0.7) & (np.array(chi) <= 1.5)))
    print(
        f"  each robot's own mean chi2/6 (what one real set of {n_pictures} pictures would "
        f"show): {np.min(chi):.3g} to {np.max(chi):.3g}, {inside} of {n_robots} in 0.7–1.5"
    )
    return {
        "position_m": np.array(pos),
        "rotation_rad": np.array(rot),
        "chi2": allrows,
        "equivalent": alleq,
    }


def main(repeat: int = 5, robots: int = 10, robot_pictures: int = 16) -> None:
    t0 = time.perf_counter()
    print("== real positioner ==")
    _example("real_positioner").main(repeat=repeat)
    print(f"({time.perf_counter() - t0:.0f} s)\n")
    t0 = time.perf_counter()
    print("== real robot hand-eye set ==")
    _example("real_charuco_hand_eye").main()
    print(f"({time.perf_counter() - t0:.0f} s)\n")
    if robots:
        t0 = time.perf_counter()
        print("== simulated robot ==")
        simulated_robots(robots, robot_pictures)
        print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--robot-pictures", type=int, default=16,
                    help="pictures per simulated robot (few: the small-set reference)")  # fmt: skip
    a = ap.parse_args()
    main(a.repeat, a.robots, a.robot_pictures)
