"""Pointing compensation at full size: issue 5's target, its spread over devices, and speed.

Set-up (issue 5): a device with realistic errors (random_device: 0.3 mm / 0.3 deg), calibrated
with the factor graph from noisy poses (sigma_t = 20 µm, sigma_r = 1e-4 rad) on an n x n grid
over +-40 deg; 50 held-out wanted directions (the nominal axis at uniform random joints in
+-40 deg). "before": the nominal closed-form command; "after": ``compensate`` with the
calibrated model; both measured as the angle between the TRUE platform axis and the wanted
direction, in arcmin. Target: after <= before / 10.

Then the same over many devices and noise draws (the ratio depends on the draw: "after" is
bounded by how well the calibration identifies the platform axis, ``pointing_sigma``), and the
time of ``compensate`` on 10,000 directions.

Run: ``python benchmarks/compensation.py [--draws 100] [--grids 8 12]``. Prints tables.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from spherical_calib.api import calibrate
from spherical_calib.compensation import (
    RAD_TO_ARCMIN,
    compensate,
    pointing_sigma,
    pointing_study,
    workspace_directions,
)
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.simulation import random_device, simulate_observations


def one_draw(seed: int, grid: int, n_directions: int = 50):
    """(PointingStudy, predicted RMS pointing sigma in arcmin) for one device and noise draw."""
    rng = np.random.default_rng(seed)
    device = random_device(rng)
    obs, _ = simulate_observations(device, workspace_grid(grid, 40.0), 20e-6, 1e-4, rng)
    result = calibrate(obs, "factor-graph")
    d = workspace_directions(rng, n_directions)
    study = pointing_study(
        d, result.calibrated_geometry, device.geometry.with_errors(device.errors)
    )
    q = compensate(d, result.calibrated_geometry).q
    sigma = pointing_sigma(q, result.calibrated_geometry, result.covariance)
    return study, float(np.sqrt(np.mean(sigma**2)) * RAD_TO_ARCMIN)


def main(draws: int = 100, grids: tuple[int, ...] = (8, 12), seed: int = 1) -> dict:
    out: dict = {}
    study, predicted = one_draw(seed, 8)
    print(f"Issue 5 set-up (seed {seed}, 64 poses):")
    print(study.table())
    print(f"calibration's predicted RMS pointing uncertainty: {predicted:.4f} arcmin")
    out["issue5"] = study.summary()

    for grid in grids:
        t0 = time.perf_counter()
        rows = [one_draw(seed + 1000 + k, grid) for k in range(draws)]
        s = [r[0].summary() for r in rows]
        before = np.array([x["before_arcmin"]["rms"] for x in s])
        after = np.array([x["after_arcmin"]["rms"] for x in s])
        pred = np.array([r[1] for r in rows])
        ratio = before / after
        elapsed = time.perf_counter() - t0
        print(f"\n{draws} devices x noise draws, {grid * grid} poses ({elapsed:.1f} s)")
        print(f"{'':<34}{'median':>10}{'5%':>10}{'95%':>10}")
        figures = {
            "before RMS (arcmin)": before,
            "after RMS (arcmin)": after,
            "predicted after RMS (arcmin)": pred,
            "ratio before/after": ratio,
        }
        for name, v in figures.items():
            p5, p50, p95 = np.percentile(v, [5, 50, 95])
            print(f"{name:<34}{p50:10.3f}{p5:10.3f}{p95:10.3f}")
        met = float(np.mean(ratio >= 10))
        print(f"target after <= before / 10 met in {100 * met:.0f}% of the draws")
        out[f"grid{grid}"] = {"ratio_median": float(np.median(ratio)), "fraction_met": met}

    rng = np.random.default_rng(seed)
    device = random_device(rng)
    obs, _ = simulate_observations(device, workspace_grid(8, 40.0), 20e-6, 1e-4, rng)
    geometry = calibrate(obs, "factor-graph").calibrated_geometry
    d = workspace_directions(rng, 10_000)
    compensate(d[:100], geometry)  # warm-up
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        res = compensate(d, geometry)
        times.append(time.perf_counter() - t0)
    best = min(times)
    print(f"\ncompensate on 10,000 directions: {best * 1e3:.1f} ms (best of 5), "
          f"{best / 1e4 * 1e6:.1f} µs/direction, at most {res.max_iterations} iterations, "
          f"worst residual {res.residual_rad.max():.1e} rad")  # fmt: skip
    out["time_10k_s"] = best
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--grids", type=int, nargs="+", default=[8, 12])
    a = ap.parse_args()
    main(a.draws, tuple(a.grids))
