"""Is a calibration from circle grids as honest as from ChArUco boards? NEES on rendered pictures.

Runs the corner-level Monte Carlo study (:func:`spherical_calib.validation.corner_study.
corner_study`, case ``clean``: the five-bar, exact readings) with each circle target in place
of the ChArUco board: ``--draws`` independent draws, each a new device, a new placement (so new
sub-pixel positions of every dot), ``--grid`` x ``--grid`` pictures rendered by the package's
renderer, detected by the package's detector (the circle finder and its correction to the
image of each dot's centre) and calibrated at the corner level, whose noise model estimates
each picture's point noise from its own within-pose residual (the circle finder's noise enters
it as the ChArUco corners' does). Prints the study's table per target: NEES over the estimated
parameters (the issue's target: 0.8-1.25), the detector's point noise against the truth, the
false outliers and the held-out predictive chi2/6.

The targets have the size of the default ChArUco board (32 x 24 mm): a modified circle grid
7 x 5 of 4.5 mm spacing, an asymmetric OpenCV grid 4 x 7 of 3 mm, a symmetric one 7 x 5 of
4.5 mm.

    python benchmarks/circle_nees.py [--draws 10] [--grid 7] [--targets modified,asymmetric]

``--draws 10 --grid 6`` (seed 1): NEES/14 0.945 (modified), 0.926 (asymmetric), 0.898
(symmetric), standard error 0.120; point noise 0.0048, 0.0066, 0.0053 px RMS against the
truth; no false outliers; held-out chi2/6 0.950, 0.845, 0.912.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from spherical_calib.validation.corner_study import corner_study
from spherical_calib.vision.circles import CirclesTarget, ModifiedCircleGridTarget

TARGETS = {
    "modified": ModifiedCircleGridTarget(5, 7, 0.0045),
    "asymmetric": CirclesTarget(4, 7, 0.003, asymmetric=True),
    "symmetric": CirclesTarget(7, 5, 0.0045),
}


def main(draws: int = 10, grid: int = 7, targets=tuple(TARGETS), seed: int = 1) -> None:
    """Print the study's table for each target."""
    for name in targets:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            s = corner_study(tmp, case="clean", n_draws=draws, grid=grid, n_holdout=4, seed=seed,
                             target=TARGETS[name], progress=False)  # fmt: skip
        print(f"target {name}: {TARGETS[name].describe()[0]}")
        print(s.table())
        print(f"  ({time.perf_counter() - t0:.0f} s)\n", flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--grid", type=int, default=7)
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    main(a.draws, a.grid, [t for t in a.targets.split(",") if t], a.seed)
