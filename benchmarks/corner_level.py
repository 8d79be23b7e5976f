"""Corner-level against pose-level calibration on rendered pictures (issue 4).

Renders one device's 64 poses (grid over +-40 deg) ``--draws`` times with fresh picture noise
(about 0.05 px corner noise), detects, and calibrates each draw three ways. Prints mean NSE
against the corner-level Cramér–Rao bound (target for the corner level: <= 1.3) and NEES.

Run: ``python benchmarks/corner_level.py [--draws 12] [--grid 8]``. Asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from spherical_calib.vision.render import RenderOptions
from spherical_calib.workflow import level_study


def main(draws: int = 12, grid: int = 8, seed: int = 1) -> None:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        s = level_study(tmp, n_draws=draws, grid=grid, seed=seed,
                        render=RenderOptions(noise_std=14.0))  # fmt: skip
    print(f"{draws} draws of {grid * grid} rendered pictures, {time.perf_counter() - t0:.0f} s")
    print(s.table())
    print("target: corner level mean NSE <= 1.3 with NEES ~ 1; pose level with full PnP")
    print("covariances close to it; isotropic pose weights many times the bound.")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--draws", type=int, default=12)
    ap.add_argument("--grid", type=int, default=8)
    a = ap.parse_args()
    main(a.draws, a.grid)
