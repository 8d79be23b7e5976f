"""Levenberg–Marquardt damping: lambda * diag(information) against lambda * identity.

The unknowns are in mixed units (metres, radians, a pose's translation and rotation), so
identity damping favours some directions over others; diagonal (scale-invariant) damping does
not. For each start (the closed-form hand-eye start, and poor starts: the poses perturbed by
a few mm and degrees, the errors by a few tenths of a mm and degree) over independent devices,
both dampings run side by side on the same graph. Prints iterations, how often each converged
(GTSAM's criteria) and how often it reached the true minimum (cost within 1e-6 of the best of
both); a run that steps where the loop cannot close counts as neither. Asserts nothing.

Run: ``python benchmarks/lm_damping.py [--devices 20]``
"""

from __future__ import annotations

import argparse

import gtsam
import numpy as np

from factors.noise import gaussian
from factors.pose_factor import PoseBatch, pose_factor
from spherical_calib.calibration import prepare
from spherical_calib.calibration.graph import initial_values, run_lm
from spherical_calib.exceptions import KinematicsError
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.simulation import random_device, simulate_observations

STARTS = {
    "closed-form start": (0.0, 0.0, 0.0),
    "poses 2 mm / 2 deg off, errors 0.3 mm / 0.3 deg": (2e-3, 2.0, 0.3),
    "poses 10 mm / 10 deg off, errors 1 mm / 1 deg": (1e-2, 10.0, 1.0),
    "poses 50 mm / 30 deg off, errors 2 mm / 3 deg": (5e-2, 30.0, 2.0),
    "poses 100 mm / 60 deg off, errors 3 mm / 5 deg": (1e-1, 60.0, 3.0),
}


def main(devices: int = 20, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    q = workspace_grid(6, 40.0)
    rows = {(s, d): [] for s in STARTS for d in (True, False)}
    for _ in range(devices):
        device = random_device(rng, scene_jitter=0.02)
        obs, _ = simulate_observations(device, q, 20e-6, 1e-4, rng)
        problem = prepare(obs, sigma_t=20e-6, sigma_r=1e-4)
        batch = PoseBatch(problem.model, obs.joints, obs.T_cam_target)
        graph = gtsam.NonlinearFactorGraph()
        for k in range(len(obs)):
            graph.add(pose_factor(batch, k, gaussian(covariance=problem.covariances[k])))
        for name, (dt, dr_deg, de) in STARTS.items():
            perturb = [make_pose(so3_exp(rng.normal(0, np.radians(dr_deg) / 1.7, 3)),
                                 rng.normal(0, dt / 1.7, 3)) for _ in range(2)]  # fmt: skip
            scale = np.where(problem.mechanism.parameter_is_length, de * 1e-3, np.radians(de))
            e0 = rng.normal(0, 1, problem.n_params) * scale
            values = initial_values(
                problem, e0, (problem.T_cam_base0 @ perturb[0], problem.T_M_target0 @ perturb[1])
            )
            out = {}
            for d in (True, False):
                try:
                    out[d] = run_lm(graph, values, 200, diagonal_damping=d)
                except KinematicsError:  # a step (or the start) where the loop cannot close
                    out[d] = None
            best = min((o.cost_final for o in out.values() if o is not None), default=np.inf)
            for d, o in out.items():
                rows[(name, d)].append(
                    (np.nan, False, False)
                    if o is None
                    else (o.iterations, o.converged, o.cost_final <= best * (1 + 1e-6) + 1e-9)
                )
    print(f"LM damping over {devices} independent devices (36 poses each), side by side\n")
    print(f"{'start':<50} {'damping':<10} {'iters (median)':>15} {'converged':>10} "
          f"{'at minimum':>11}")  # fmt: skip
    for (name, d), v in rows.items():
        it = np.nanmedian([x[0] for x in v]) if any(np.isfinite(x[0]) for x in v) else np.nan
        conv = np.mean([x[1] for x in v])
        at_min = np.mean([x[2] for x in v])
        label = "diagonal" if d else "identity"
        print(f"{name:<50} {label:<10} {it:15.0f} {conv:10.0%} {at_min:11.0%}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    main(**vars(ap.parse_args()))
