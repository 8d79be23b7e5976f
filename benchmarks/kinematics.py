"""Speed of platform_pose and sensitivity: batched numpy against a per-pose Python loop.

Target (issue 2): at most 5 µs per pose for each on 10,000 poses (50 ms), on a 2-core machine.
Run: ``python benchmarks/kinematics.py [--poses N] [--repeat R]``. Prints a table (best of R
batched calls, so that a noisy machine shows its quiet-time speed); asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import spherical_calib as sc
from spherical_calib.kinematics.geometry import IS_LENGTH


def best_of(fn, repeat: int) -> float:
    """Best wall time of ``repeat`` calls, s."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(n_poses: int = 10_000, n_loop: int = 500, repeat: int = 5) -> dict[str, float]:
    """Time both functions batched and looped; return µs per pose for each."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.radians(45), np.radians(45), (n_poses, 2))
    e = rng.uniform(-1, 1, 14) * np.where(IS_LENGTH, 1e-3, np.radians(1.0))
    out = {}
    for name, fn in (("platform_pose", sc.platform_pose), ("sensitivity", sc.sensitivity)):
        batched = best_of(lambda fn=fn: fn(q, e), repeat) / n_poses
        looped = best_of(lambda fn=fn: [fn(qk, e) for qk in q[:n_loop]], 1) / n_loop
        out[name] = batched * 1e6
        out[name + "_loop"] = looped * 1e6
    print(f"{'function':<15} {'batched µs/pose':>16} {'loop µs/pose':>14} {'speed-up':>9}"
          f"   ({n_poses} poses; target <= 5 µs/pose)")  # fmt: skip
    for name in ("platform_pose", "sensitivity"):
        b, lo = out[name], out[name + "_loop"]
        print(f"{name:<15} {b:16.2f} {lo:14.1f} {lo / b:8.0f}x   total {b * n_poses / 1e3:.1f} ms")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--poses", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=5, help="batched calls to time (best is kept)")
    args = ap.parse_args()
    main(args.poses, repeat=args.repeat)
