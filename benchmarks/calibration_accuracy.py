"""Calibration accuracy at full size: efficiency against the Cramér–Rao bound, honesty, outliers.

Issue 3's set-up: one simulated device, 64 poses on a grid over +-40 deg, sigma_t = 20 µm,
sigma_r = 1e-4 rad, many noise draws. Targets: mean NSE <= 1.2 (1 is the bound), reported
sigmas within 10% of the bound, NEES/14 ~ 1; with 4 gross outliers (mm and degree sized) the
robust solve stays within 2x the bound and names all four. The literal first-order update
("first-order-plain", 100 iterations at most) is reported beside the others.

Run: ``python benchmarks/calibration_accuracy.py [--draws 400] [--jobs 2]``. Prints tables.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.simulation import random_device
from spherical_calib.validation.montecarlo import monte_carlo


def main(draws: int = 400, jobs: int = 2, seed: int = 1) -> dict:
    device = random_device(np.random.default_rng(seed))
    q = workspace_grid(8, 40.0)
    out = {}
    both = ("factor-graph", "first-order")
    few, some = max(draws // 8, 10), max(draws // 4, 10)
    scenarios = (
        ("clean data", {"methods": both, "n_draws": draws}),
        ("clean data, Huber (sigma/CRB must stay 1.00: issue 8)",
         {"methods": both, "robust": "huber", "n_draws": some}),
        ("clean data, Cauchy (was 1.13 before the Gaussian refit always ran)",
         {"methods": both, "robust": "cauchy", "n_draws": some}),
        ("literal first-order update", {"methods": ("first-order-plain",), "n_draws": few}),
        ("4 gross outliers, Huber", {"methods": both, "robust": "huber", "n_outliers": 4,
                                     "n_draws": some}),
        ("4 gross outliers, Cauchy", {"methods": both, "robust": "cauchy", "n_outliers": 4,
                                      "n_draws": some}),
        ("4 gross outliers, no kernel", {"methods": ("factor-graph",), "n_outliers": 4,
                                         "n_draws": few}),
    )  # fmt: skip
    for title, kw in scenarios:
        t0 = time.perf_counter()
        r = monte_carlo(device, q, 20e-6, 1e-4, seed=seed, n_jobs=jobs, progress=False, **kw)
        print(f"\n{title}: {kw['n_draws']} draws, {time.perf_counter() - t0:.1f} s")
        print(r.table())
        out[title] = r.summary()
    print("\nNSE = e^T CRB^-1 e / 14 (1 = the bound); NEES uses the reported covariance;")
    print("sigma/CRB: reported sigma over the bound's, mean over parameters and draws.")
    print("Targets: NSE <= 1.2, |sigma/CRB - 1| <= 0.1, NEES ~ 1; outliers: NSE <= 2, all found.")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--draws", type=int, default=400)
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    main(a.draws, a.jobs)
