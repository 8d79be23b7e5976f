"""``compare`` over many independent pairs of simulated calibrations: false alarms and power.

Each draw is a new device, a new placement, new poses and new PnP-like noise at the demo's level
(:mod:`spherical_calib.validation.compare_study`). Three scenarios:

1. **same device** calibrated twice: the rate of "changed" verdicts of the device test (nominal
   0.1%) and of the T_cam_base test, each with its exact 95% (Clopper-Pearson) interval; the
   p-values' Kolmogorov-Smirnov distance to the uniform law; mean chi2 / dof of each block
   (1 when the covariances are right);
2. **one error parameter changed** (da2 by 5, 10, 20 µm; 20 µm is the issue's example): the
   detection rate, and how often the changed parameter comes first by |z| (SPEC §7's order)
   and by Baarda's |w| (the single-change statistic);
3. **the camera moved** (1 mm and 0.5 deg): how often ``camera_moved`` is said, and how often
   the device is wrongly called changed.

Run: ``python benchmarks/compare.py [--draws 400] [--seed 0]`` (about 0.3 s a draw). Prints
tables; scipy (a test dependency) gives the intervals.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from scipy import stats
from tqdm import tqdm

from spherical_calib.validation.compare_study import study


def interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a binomial rate k / n."""
    a = (1 - level) / 2
    lo = stats.beta.ppf(a, k, n - k + 1) if k > 0 else 0.0
    hi = stats.beta.ppf(1 - a, k + 1, n - k) if k < n else 1.0
    return float(lo), float(hi)


def rate(k: int, n: int) -> str:
    lo, hi = interval(k, n)
    return f"{k:>4}/{n:<4} = {100 * k / n:6.2f}%  [{100 * lo:5.2f}, {100 * hi:6.2f}]%"


def _run(scenario: str, n: int, seed: int, label: str, **options):
    bar = tqdm(total=n, desc=label, file=sys.stderr, disable=not sys.stderr.isatty())
    try:
        return study(scenario, n, seed, progress=lambda: bar.update(1), **options)
    finally:
        bar.close()


def main(draws: int = 400, seed: int = 0) -> dict:
    out = {}
    same = _run("same", draws, seed, "same device")
    ks_dev = stats.kstest(same.p_values, "uniform")
    ks_cam = stats.kstest(same.camera_p_values, "uniform")
    print(f"1. The same device calibrated twice ({draws} independent draws; nominal rate 0.10%)")
    print("   rate of 'changed' (95% interval):")
    print(f"   device test         {rate(same.device_changed, draws)}")
    print(f"   T_cam_base test     {rate(same.camera_moved, draws)}")
    print(
        f"   p-values against uniform (KS): device D = {ks_dev.statistic:.3f} "
        f"(p = {ks_dev.pvalue:.2f}), T_cam_base D = {ks_cam.statistic:.3f} "
        f"(p = {ks_cam.pvalue:.2f})"
    )
    # chi2 / dof from the p-values: chi2 = isf(p, dof).
    dev = stats.chi2.isf(same.p_values, 14) / 14
    cam = stats.chi2.isf(same.camera_p_values, 6) / 6
    print(
        f"   mean chi2/dof: device {dev.mean():.3f} ± {dev.std() / np.sqrt(draws):.3f}, "
        f"T_cam_base {cam.mean():.3f} ± {cam.std() / np.sqrt(draws):.3f}  (1 if honest)\n"
    )
    out["same"] = same

    n_change = max(draws // 4, 20)
    print(f"2. da2 changed ({n_change} draws each)")
    print(
        f"   {'change':>17}  {'device test says changed':<40}{'named first by |z|':<40}"
        f"{'named first by |w|'}"
    )
    for size_um in (5.0, 10.0, 20.0):
        s = _run("device", n_change, seed + 1, f"da2 +{size_um:g} um", size=size_um * 1e-6)
        z = size_um * 1e-6 / s.changed_sigma
        print(
            f"   {size_um:>5g} µm ({z:4.1f} σ)  {rate(s.device_changed, n_change):<40}"
            f"{rate(s.named_first, n_change):<40}{rate(s.named_by_w, n_change)}"
        )
        out[f"da2_{size_um:g}um"] = s
    print()

    n_cam = max(draws // 8, 20)
    cam_s = _run("camera", n_cam, seed + 2, "camera moved")
    print(f"3. The camera moved by 1 mm and 0.5 deg ({n_cam} draws)")
    print(f"   camera_moved        {rate(cam_s.camera_moved, n_cam)}")
    print(f"   device 'changed'    {rate(cam_s.device_changed, n_cam)}")
    out["camera"] = cam_s
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    main(args.draws, args.seed)
