"""The corner noise model on rendered pictures: NEES, efficiency and false outliers (issue 8).

Runs :func:`spherical_calib.validation.corner_study.corner_study`: ``--draws`` independent
devices and
placements (a new device, camera/board placement and so new sub-pixel corner positions per
draw), a 7x7 grid of 49 clean pictures each, rendered, detected and calibrated at the corner
level with each corner noise model, and at the pose level for reference. Prints mean NEES/14,
NSE/14 against the corner-level bound at the detector's own per-picture noise, and the false
outliers per set. Targets: NEES/14 within 0.9–1.1, NSE/14 <= 1.2, <= 0.2 false outliers.

Run: ``python benchmarks/corner_level.py [--draws 30] [--grid 7] [--noise-grey 8]``. Asserts
nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from spherical_calib.validation.corner_study import corner_study
from spherical_calib.vision.render import RenderOptions


def main(draws: int = 30, grid: int = 7, seed: int = 1, workers: int = 2,
         noise_grey: float | None = None) -> None:  # fmt: skip
    t0 = time.perf_counter()
    render = None if noise_grey is None else RenderOptions(noise_std=noise_grey)
    with tempfile.TemporaryDirectory() as tmp:
        s = corner_study(tmp, n_draws=draws, grid=grid, seed=seed, progress=True,
                         workers=workers, render=render)  # fmt: skip
    print(f"{time.perf_counter() - t0:.0f} s")
    print(s.table())


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--draws", type=int, default=30)
    ap.add_argument("--grid", type=int, default=7)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--noise-grey", type=float, default=None,
                    help="picture noise std in grey levels (default the renderer's 2; about 8 "
                    "gives the issue's 0.0185 px corner noise)")  # fmt: skip
    a = ap.parse_args()
    main(a.draws, a.grid, a.seed, noise_grey=a.noise_grey)
