"""The noise model on rendered pictures: NEES, efficiency, the per-pose error, false outliers
and held-out predictions, over independent devices (issue 13).

Runs :func:`spherical_calib.validation.corner_study.corner_study` for each case (``clean``:
the five-bar with exact readings; ``joint-noise``: its readings carry 0.003° of noise per
joint, coherent per picture; ``lens``: a strongly distorting lens; ``robot``: a robot reporting
its flange poses with 2 mm / 0.2° of per-pose error; ``platform`` and ``platform-pan-tilt``:
the camera rides a five-bar or a pan-tilt head and sees a fixed board, issue 26):
``--draws`` independent devices and
placements (a new device, camera/board placement and so new sub-pixel corner positions per
draw), 49 clean pictures each (the robot: 16) and 10 held out, rendered, detected and
calibrated at the corner level. Prints each case's table. Targets: NEES in 0.9–1.1, the
estimated per-pose error within its stated precision of the truth (z RMS about 1), <= 0.2
false outliers per set, predictive chi2/6 of the held-out pictures in 0.8–1.25; clean: a
per-pose term supported (its test, the solve's terms one family at 1%) in <= 5% of sets;
joint-noise: each reading's term supported and the truth in its stated 95% interval in >=
95%; with the camera on the platform also NSE <= 1.2 (efficiency against the corner-level
bound), the mount within its stated sigmas (chi2/6 ~1), the pose level's NEES in 0.8–1.25, and
compensation of the camera axis >= 100x better than the nominal model.

Run: ``python benchmarks/corner_level.py [--draws 30] [--cases clean,joint-noise,lens,robot]
[--seed 1] [--noise-grey 8] [--ideal-corners] [--refine-intrinsics] [--no-perspective]``
(the last: the detector without its perspective pass, the former refinement). Asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from spherical_calib.validation.corner_study import CASES, corner_study
from spherical_calib.vision.detect import DetectionOptions
from spherical_calib.vision.render import RenderOptions


def main(draws: int = 30, cases=CASES, seed: int = 1, workers: int = 2,
         noise_grey: float | None = None, ideal_corners: bool = False,
         refine_intrinsics: bool = False, perspective: bool = True) -> None:  # fmt: skip
    render = None if noise_grey is None else RenderOptions(noise_std=noise_grey)
    detection = DetectionOptions(perspective=perspective)
    for case in cases:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            s = corner_study(tmp, case=case, n_draws=draws, seed=seed, progress=True,
                             workers=workers, render=render,
                             ideal_corners=ideal_corners,
                             refine_intrinsics=refine_intrinsics,
                             detection=detection)  # fmt: skip
        if not perspective:
            print("(the detector without its perspective pass: the former refinement)")
        if refine_intrinsics:
            print("(the camera's 9 intrinsics estimated in the solve, with their prior)")
        if ideal_corners:
            print("(ideal corners: each detected corner replaced by its true projection plus "
                  "Gaussian noise of its picture's detector RMS)")  # fmt: skip
        print(s.table())
        print(f"  ({time.perf_counter() - t0:.0f} s)\n", flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--draws", type=int, default=30)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--noise-grey", type=float, default=None,
                    help="picture noise std in grey levels (default the renderer's 2)")  # fmt: skip
    ap.add_argument(
        "--ideal-corners",
        action="store_true",
        help="the detections replaced by the true projections plus Gaussian noise of "
        "each picture's detector RMS (the model without the detector's own error)",
    )
    ap.add_argument("--refine-intrinsics", action="store_true",
                    help="estimate the camera's intrinsics in the solve (calibrate "
                    "--refine-intrinsics)")  # fmt: skip
    ap.add_argument(
        "--no-perspective",
        action="store_true",
        help="the detector without its perspective pass (the former refinement)",
    )
    a = ap.parse_args()
    main(a.draws, [c for c in a.cases.split(",") if c], a.seed, noise_grey=a.noise_grey,
         ideal_corners=a.ideal_corners, refine_intrinsics=a.refine_intrinsics,
         perspective=not a.no_perspective)  # fmt: skip
