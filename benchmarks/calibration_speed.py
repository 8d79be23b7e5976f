"""Calibration speed: both methods against N, the whole CLI process, and a scipy baseline.

Issue 3's targets on this 2-core machine: the whole ``calibrate`` process (start-up included)
at most 1 s on 64 poses and 3 s on 1024; cost linear in N; at least 40x faster than a
straightforward ``scipy.optimize.least_squares`` with finite-difference Jacobians. Everything
is measured side by side in one run. Prints tables; asserts nothing.

Run: ``python benchmarks/calibration_speed.py [--sizes 64 128 256 512 1024]``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from spherical_calib.calibration import prepare, solve
from spherical_calib.io.observations import write_observations
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.kinematics.observation import pose_residual, predict
from spherical_calib.kinematics.sensitivity import pose_and_sensitivity
from spherical_calib.simulation import random_device, simulate_observations


def scipy_baseline(problem, loop: bool = False) -> tuple[float, float]:
    """least_squares over [errors (14), X (t, rotvec), Y (t, rotvec)], 2-point Jacobians.

    ``loop=True`` evaluates the model pose by pose, as a hand-written script would.
    Returns (seconds, max |errors - factor-graph errors| is computed by the caller).
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    obs = problem.observations
    X0, Y0 = problem.T_cam_base0, problem.T_M_target0

    def unpack(x):
        X = make_pose(so3_exp(x[17:20]), x[14:17])
        Y = make_pose(so3_exp(x[23:26]), x[20:23])
        return x[:14], X, Y

    def fun(x):
        e, X, Y = unpack(x)
        if loop:
            T0M = np.array([pose_and_sensitivity(qk, e)[0] for qk in obs.q])
        else:
            T0M = pose_and_sensitivity(obs.q, e)[0]
        r = pose_residual(obs.T_cam_target, predict(X, T0M, Y))
        return np.einsum("nij,nj->ni", problem.whiten, r).ravel()

    x0 = np.concatenate([
        np.zeros(14),
        X0[:3, 3], Rotation.from_matrix(X0[:3, :3]).as_rotvec(),
        Y0[:3, 3], Rotation.from_matrix(Y0[:3, :3]).as_rotvec(),
    ])  # fmt: skip
    t0 = time.perf_counter()
    sol = least_squares(fun, x0, jac="2-point", x_scale="jac", xtol=1e-12, ftol=1e-12)
    return time.perf_counter() - t0, sol.x[:14]


def main(sizes=(64, 128, 256, 512, 1024), seed: int = 0, scipy_loop_max: int = 256) -> dict:
    rng = np.random.default_rng(seed)
    device = random_device(rng)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            q = rng.uniform(-np.radians(40), np.radians(40), (n, 2))
            obs, _ = simulate_observations(device, q, 20e-6, 1e-4, rng)
            csv = Path(tmp) / f"obs{n}.csv"
            write_observations(obs, csv)
            row = {"n": n}
            for method in ("factor-graph", "first-order"):
                t0 = time.perf_counter()
                res = solve(prepare(obs), method)
                row[method] = time.perf_counter() - t0
                row[method + "_errors"] = res.errors.vector
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", "spherical_calib.cli.main", "calibrate",
                                str(csv), "-o", str(Path(tmp) / "r.json"), "-q", "--method",
                                method], check=True)  # fmt: skip
                row[method + "_cli"] = time.perf_counter() - t0
            problem = prepare(obs)
            row["scipy"], e_sp = scipy_baseline(problem)
            row["scipy_dev"] = np.max(np.abs(e_sp - row["factor-graph_errors"]))
            if n <= scipy_loop_max:
                row["scipy_loop"], _ = scipy_baseline(problem, loop=True)
            rows.append(row)
    print("Whole CLI process (start-up included) and in-process solve, seconds")
    print(f"{'N':>6} {'CLI fg':>8} {'CLI fo':>8} {'solve fg':>9} {'solve fo':>9} "
          f"{'scipy FD':>9} {'fg x':>6} {'scipy loop':>11} {'fg x':>7} {'|d|max':>9}")  # fmt: skip
    for r in rows:
        loop = r.get("scipy_loop")
        print(f"{r['n']:6d} {r['factor-graph_cli']:8.3f} {r['first-order_cli']:8.3f} "
              f"{r['factor-graph']:9.3f} {r['first-order']:9.3f} {r['scipy']:9.3f} "
              f"{r['scipy'] / r['factor-graph']:6.1f} "
              + (f"{loop:11.2f} {loop / r['factor-graph']:7.0f}" if loop else f"{'-':>11} {'-':>7}")
              + f" {r['scipy_dev']:9.1e}")  # fmt: skip
    print("targets: CLI <= 1 s at N=64 and <= 3 s at N=1024; >= 40x faster than scipy FD.")
    print("'scipy FD' uses the package's batched kinematics (the most favourable baseline);")
    print("'scipy loop' evaluates pose by pose as a hand-written script would. |d|max: largest")
    print("difference of scipy's errors from the factor graph's (rad or m).")
    per_pose = [(r["factor-graph"] / r["n"]) * 1e3 for r in rows]
    print("factor-graph solve per pose (ms): " + " ".join(f"{p:.3f}" for p in per_pose))
    return {"rows": rows}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256, 512, 1024])
    main(tuple(ap.parse_args().sizes))
