"""The per-pose error terms' tests at the pose level, over independent five-bars (issue 29).

Runs :func:`spherical_calib.validation.term_study.pose_level_terms`: each set an independent
device and placement, 64 poses of an 8 x 8 grid, the noise given (20 µm, 1e-4 rad), 16 held-out
poses; clean devices (``--clean`` sets), and devices whose joint readings carry
``--power-deg`` per joint (``--power`` sets; 0.01° resolves with 64 poses; 0.003° is below
what they can resolve). Prints one table row per case: sets with a supported term, the sigmas
of the 14 errors against the Cramér–Rao bound (median, largest), NEES/14, the held-out
predictive chi2/6 raw and referred to F(6, nu), and for the joint noise the share of joint
terms supported and of those whose stated 95% interval (Satterthwaite's) holds the truth.

Targets: clean, a supported term in <= 2% of sets (1% nominal), sigma/bound median <= 1.03
and largest <= 1.10; 0.01° per joint, >= 95% estimated within their stated precision. The
corner level's figures: ``benchmarks/corner_level.py --cases clean,joint-noise``.

Run: ``python benchmarks/per_pose_terms.py [--clean 60] [--power 20] [--power-deg 0.01,0.003]
[--seed 0] [--sigma-t 2e-5] [--sigma-r 1e-4] [--grid 8]``; the intervals' coverage at small
pose noise: ``--clean 0 --power 300 --power-deg 0.003 --sigma-t 2e-6 --sigma-r 2e-6 --grid 7
--seed S``.
Asserts nothing.
"""

from __future__ import annotations

import argparse
import math
import time

from spherical_calib.validation.term_study import SIGMA_R, SIGMA_T, pose_level_terms


def main(clean: int = 60, power: int = 20, power_deg=(0.01, 0.003), seed: int = 0,
         sigma_t: float = SIGMA_T, sigma_r: float = SIGMA_R, grid: int = 8) -> None:  # fmt: skip
    head = (f"{'case':<16}{'sets':>5}{'supported':>10}{'sig/CRB med':>12}{'max':>7}"
            f"{'NEES/14':>9}{'chi2/6':>8}{'equiv':>7}{'joint found':>12}{'within':>8}"
            f"{'prec med':>9}{'s':>6}")  # fmt: skip
    print(head)
    for n, deg in [(clean, 0.0)] + [(power, d) for d in power_deg]:
        if n <= 0:
            continue
        t0 = time.perf_counter()
        s = pose_level_terms(n, math.radians(deg), seed=seed, sigma_t=sigma_t, sigma_r=sigma_r,
                             grid=grid)  # fmt: skip
        m = s.summary()
        name = "clean" if deg == 0 else f"{deg:g}° per joint"
        joint = f"{'—':>12}{'—':>8}{'—':>9}"
        if deg > 0:
            found, within = m["joint_supported"], m["joint_found_within_precision"]
            prec = m["joint_precision_median"]
            joint = f"{100 * found:>11.0f}%{100 * within:>7.0f}%{100 * prec:>8.0f}%"
        print(f"{name:<16}{m['draws']:>5}{m['sets_with_a_supported_term']:>10}"
              f"{m['sigma_over_bound_median']:>12.3f}{m['sigma_over_bound_max']:>7.3f}"
              f"{m['nees_per_14_mean']:>9.3f}{m['holdout_chi2_per_6_mean']:>8.3f}"
              f"{m['holdout_equivalent_per_6_mean']:>7.3f}{joint}"
              f"{time.perf_counter() - t0:>6.0f}", flush=True)  # fmt: skip
    print(
        "sig/CRB: the 14 errors' reported sigmas over the bound of the noise alone (the clean "
        "device's truth); chi2/6: the held-out poses' (1 when honest), equiv: referred to "
        "F(6, nu); within: supported, the truth in its stated 95% interval (Satterthwaite's)"
    )


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clean", type=int, default=60)
    ap.add_argument("--power", type=int, default=20)
    ap.add_argument("--power-deg", default="0.01,0.003")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sigma-t", type=float, default=SIGMA_T, help="pose noise, m")
    ap.add_argument("--sigma-r", type=float, default=SIGMA_R, help="pose noise, rad")
    ap.add_argument("--grid", type=int, default=8, help="grid x grid calibration poses")
    a = ap.parse_args()
    main(
        a.clean,
        a.power,
        tuple(float(x) for x in a.power_deg.split(",") if x),
        a.seed,
        a.sigma_t,
        a.sigma_r,
        a.grid,
    )
