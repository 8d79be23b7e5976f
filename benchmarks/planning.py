"""Planning the pictures (issue 10): the plan against grids, detection, honesty, speed.

Two scenes: the package's default (1280 x 1024 camera, f = 2700 px, 0.25 m from O) and the
issue's (the same with f = 4000 px); both with the 8 x 6 board of 4 mm squares and a corner
noise of 0.0185 px per axis. For each:

- the predicted pointing RMS (over a 15 x 15 grid of the +-45 deg workspace) of 4 x 4 and
  8 x 8 grids over +-40 deg and of a 4 x 4 grid over +-45 deg, and of the 16-picture plan
  (targets: plan <= 0.6 x the 4 x 4 grid over +-40 deg, and <= the 8 x 8 grid);
- the time to plan 16 of the ~200 candidates (target <= 10 s);
- every planned picture rendered (a device with random errors, the placement off by ~1 mm and
  0.2 deg) and detected (target: all).

Then the honesty of the prediction: ``--draws`` independent devices and placements rendered at
the plan's joints, detected and calibrated at the corner level; the Monte-Carlo spread against
the prediction (target: within 15%), with the standard errors the number of draws allows.

The issue's reference figures for its scene: 0.42 (4 x 4, +-40), 0.31 (8 x 8, +-40),
0.27 (4 x 4, +-45) and 0.24 arcmin (exchange design of 16).

Run: ``python benchmarks/planning.py [--draws 40] [--mc-scene default|issue]``. Asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.planning import default_scene, grid_over, plan_pictures, predict
from spherical_calib.planning.montecarlo import honesty_check
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.workflow import default_target


def scenes() -> dict:
    cam = default_camera()
    K = np.array(cam.K)
    K[0, 0] = K[1, 1] = 4000.0
    issue = Camera(cam.image_size, K, cam.dist)
    return {
        "default": default_scene(cam, default_target()),
        "issue": default_scene(issue, default_target()),
    }


def detection_check(plan, seed: int = 0) -> tuple[int, int]:
    """Render the plan once on a random device with a placement error; (detected, min corners)."""
    from spherical_calib.kinematics.geometry import ErrorParameters
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.simulation import Device, random_errors
    from spherical_calib.workflow import simulate_dataset

    rng = np.random.default_rng(seed)
    s = plan.scene
    X = make_pose(so3_exp(rng.normal(0, np.radians(0.2), 3)), rng.normal(0, 1e-3, 3))
    device = Device(
        ErrorParameters(random_errors(rng).vector),
        X @ s.T_cam_base,
        s.T_M_target,
        s.mechanism.geometry,
    )
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        simulate_dataset(
            root,
            device=device,
            q=plan.joints,
            seed=seed,
            camera=s.camera,
            target=s.target,
            progress=False,
        )
        det = detect_dataset(root, progress=False)
        corners = [len(d.corner_ids) for d in det.detections if d.ok]
    return det.n_ok, min(corners) if corners else 0


def main(draws: int = 40, mc_scene: str = "default", detect: bool = True) -> None:
    plans = {}
    for name, scene in scenes().items():
        print(
            f"== {name} scene: f = {scene.camera.K[0, 0]:.0f} px, camera "
            f"{np.linalg.norm(scene.T_cam_base[:3, 3]) * 1e3:.0f} mm from O, sigma "
            f"{scene.sigma_px} px"
        )
        rows = []
        for n, r in ((4, 40.0), (8, 40.0), (4, 45.0)):
            p = predict(scene, grid_over(scene, n, r / 45.0))
            rows.append(
                (
                    f"{n}x{n} grid over +-{r:.0f} deg",
                    n * n,
                    p.pointing_rms_arcmin,
                    p.pointing_max_arcmin,
                )
            )
        t0 = time.perf_counter()
        plan = plan_pictures(scene, 16)
        dt = time.perf_counter() - t0
        plans[name] = plan
        rows.append(
            (
                "plan of 16 (greedy + exchange)",
                16,
                plan.prediction.pointing_rms_arcmin,
                plan.prediction.pointing_max_arcmin,
            )
        )
        print(f"{'pose set':<34}{'pictures':>9}{'RMS arcmin':>12}{'max':>8}")
        for label, k, rms, mx in rows:
            print(f"{label:<34}{k:>9}{rms:12.3f}{mx:8.3f}")
        g44, g88 = rows[0][2], rows[1][2]
        pr = plan.prediction.pointing_rms_arcmin
        print(
            f"plan / 4x4(+-40): {pr / g44:.3f} (target <= 0.6); plan / 8x8(+-40): "
            f"{pr / g88:.3f} (target <= 1)"
        )
        print(
            f"planning 16 of {len(plan.candidates)} candidates ({int(plan.visibility.ok.sum())}"
            f" usable): {dt:.2f} s (target <= 10 s); greedy start {plan.greedy_value:.4f} -> "
            f"plan {plan.value:.4f} arcmin (exchange, best of 4 starts)"
        )
        if detect:
            n_ok, m = detection_check(plan)
            print(
                f"rendered and detected: {n_ok} of 16 planned pictures (fewest corners {m} of "
                f"{scene.target.n_corners}) (target: all)"
            )
        print()
    if draws > 0:
        print(f"== honesty of the prediction ({mc_scene} scene, plan of 16)")
        h = honesty_check(plans[mc_scene], draws, seed=2026, progress=True)
        print(h.table())
        print(
            f"target: within 15%; the standard error of one parameter's ratio with {draws} "
            f"draws is {1 / np.sqrt(2 * draws):.3f}"
        )


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--draws", type=int, default=40, help="Monte Carlo draws (0: skip)")
    ap.add_argument("--mc-scene", choices=("default", "issue"), default="default")
    ap.add_argument("--no-detect", action="store_true", help="skip the rendering check")
    a = ap.parse_args()
    main(a.draws, a.mc_scene, not a.no_detect)
