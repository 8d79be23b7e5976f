"""Monte Carlo over pose-level noise draws on one simulated device: errors against the CRB.

It lives at the workflow level (it needs the simulator), above the calibration layer.

For each draw the noise-free poses get fresh noise (and optional gross outliers), every method
calibrates, and the 14-error estimation error e = x_hat - x is scored:

- NSE (normalised squared error against the bound): e^T CRB^-1 e / 14; its mean is 1 for an
  efficient estimator (the issue's target: <= 1.2);
- NEES (against the covariance the method itself reports): e^T P_hat^-1 e / 14; its mean is 1
  when the reported uncertainty is honest;
- the ratio of the reported sigmas to the bound's.

Draws run in parallel through joblib: ``n_jobs`` local workers, or any joblib backend (e.g.
``backend="dask"`` inside ``joblib.parallel_config`` with a ``dask.distributed`` client) for
studies bigger than one machine. The work function is module-level and pure, so it pickles.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from joblib import Parallel, delayed

from spherical_calib.calibration.problem import prepare
from spherical_calib.calibration.solve import solve
from spherical_calib.kinematics.identifiability import identifiability
from spherical_calib.kinematics.mechanism import FiveBar
from spherical_calib.measurements import Observations
from spherical_calib.simulation import Device, add_outliers, add_pose_noise


@dataclass(frozen=True)
class MonteCarloResult:
    """Per-draw scores of each method.

    Attributes:
        methods: Method names.
        estimates: method -> (D, 14) estimated errors. sigmas: method -> (D, 14) reported.
        nse: method -> (D,) NSE per draw. nees: method -> (D,) NEES per draw.
        iterations: method -> (D,). seconds: method -> (D,) solve time.
        outliers_found: method -> (D,) fraction of the planted outliers named.
        false_outliers: method -> (D,) inlier rows wrongly named.
        crb: Cramér–Rao bound on the 14 errors (14, 14). truth: true errors (14,).
    """

    methods: tuple[str, ...]
    estimates: dict
    sigmas: dict
    nse: dict
    nees: dict
    iterations: dict
    seconds: dict
    outliers_found: dict
    false_outliers: dict
    crb: np.ndarray
    truth: np.ndarray

    def summary(self) -> dict[str, dict[str, float]]:
        """method -> mean NSE, mean NEES, sigma ratio to the bound (mean), iterations, time."""
        crb_sigma = np.sqrt(np.diag(self.crb))
        out = {}
        for m in self.methods:
            out[m] = {
                "mean_nse": float(np.mean(self.nse[m])),
                "mean_nees": float(np.mean(self.nees[m])),
                "sigma_over_crb_mean": float(np.mean(self.sigmas[m] / crb_sigma)),
                "sigma_over_crb_max_dev": float(
                    np.max(np.abs(np.mean(self.sigmas[m], 0) / crb_sigma - 1))
                ),
                "mean_iterations": float(np.mean(self.iterations[m])),
                "mean_seconds": float(np.mean(self.seconds[m])),
                "outliers_found": float(np.mean(self.outliers_found[m])),
                "false_outliers": float(np.mean(self.false_outliers[m])),
            }
        return out

    def table(self) -> str:
        s = self.summary()
        lines = [f"{'method':<14} {'mean NSE':>9} {'mean NEES':>10} {'sigma/CRB':>10} "
                 f"{'iters':>6} {'time ms':>8} {'outl. found':>11} {'false':>6}"]  # fmt: skip
        for m, v in s.items():
            lines.append(
                f"{m:<14} {v['mean_nse']:9.3f} {v['mean_nees']:10.3f} "
                f"{v['sigma_over_crb_mean']:10.3f} {v['mean_iterations']:6.1f} "
                f"{v['mean_seconds'] * 1e3:8.1f} {v['outliers_found']:11.2f} "
                f"{v['false_outliers']:6.2f}"
            )
        return "\n".join(lines)


def _one_draw(q, T_true, sigma_t, sigma_r, seed, methods, robust, n_outliers, geometry,
              refit_inliers, per_pose_error="estimate"):  # fmt: skip
    rng = np.random.default_rng(seed)
    T = add_pose_noise(T_true, sigma_t, sigma_r, rng)
    rows = (
        np.sort(rng.choice(len(q), n_outliers, replace=False)) if n_outliers else np.zeros(0, int)
    )
    T = add_outliers(T, rows, rng)
    problem = prepare(Observations.from_arrays(q, T, sigma_t, sigma_r), FiveBar(geometry))
    out = {}
    for m in methods:
        t0 = time.perf_counter()
        res = solve(problem, m, robust_kernel=robust, refit_inliers=refit_inliers,
                    per_pose_error=per_pose_error)  # fmt: skip
        found = set(res.outliers)
        out[m] = (
            res.errors.vector, res.covariance[:14, :14], res.iterations,
            time.perf_counter() - t0,
            len(found & set(rows.tolist())) / max(len(rows), 1) if len(rows) else 1.0,
            len(found - set(rows.tolist())),
        )  # fmt: skip
    return out


def monte_carlo(
    device: Device,
    q: np.ndarray,
    sigma_t: float = 20e-6,
    sigma_r: float = 1e-4,
    n_draws: int = 50,
    methods=("factor-graph", "first-order"),
    robust: str = "none",
    n_outliers: int = 0,
    seed: int = 0,
    n_jobs: int = 1,
    T_cam_target_true: np.ndarray | None = None,
    progress: bool = False,
    refit_inliers: bool = True,
    per_pose_error: str = "estimate",
) -> MonteCarloResult:
    """Run the study (see the module docstring).

    Args:
        device: The truth. q: joints (N, 2), rad.
        sigma_t, sigma_r: Noise std (m, rad).
        n_draws: Number of noise draws. methods: which estimators.
        robust: Robust kernel for every method. n_outliers: gross outliers planted per draw.
        seed: Draw d uses seed (seed, d). n_jobs: joblib workers (-1: all cores).
        T_cam_target_true: Noise-free poses from elsewhere (e.g. an independent simulator);
            default: from the device.
        progress: Show a progress bar.
        per_pose_error: The device's per-pose error, ``"estimate"`` (default) or ``"none"``
            (the simulated devices have none).
        refit_inliers: With a robust kernel, refit the inliers (see
            :mod:`spherical_calib.calibration.solve`).
    """
    q = np.asarray(q, dtype=float)
    T_true = device.T_cam_target(q) if T_cam_target_true is None else T_cam_target_true
    crb = identifiability(q, device.T_cam_base, device.T_M_target, device.errors,
                          device.geometry, sigma_t, sigma_r).crb_covariance[:14, :14]  # fmt: skip
    seeds = [np.random.SeedSequence([seed, d]) for d in range(n_draws)]
    jobs = (delayed(_one_draw)(q, T_true, sigma_t, sigma_r, s, tuple(methods), robust, n_outliers,
                               device.geometry, refit_inliers, per_pose_error)
            for s in seeds)  # fmt: skip
    parallel = Parallel(n_jobs=n_jobs, return_as="generator")
    results = parallel(jobs)
    if progress:
        from tqdm.auto import tqdm

        results = tqdm(results, total=n_draws, desc="Monte Carlo", unit="draw")
    draws = list(results)
    truth = device.errors.vector
    crb_inv = np.linalg.inv(crb)
    fields = {k: {} for k in ("est", "sig", "nse", "nees", "it", "sec", "found", "false")}
    for m in methods:
        est = np.array([d[m][0] for d in draws])
        covs = np.array([d[m][1] for d in draws])
        err = est - truth
        fields["est"][m] = est
        fields["sig"][m] = np.sqrt(np.diagonal(covs, axis1=1, axis2=2))
        fields["nse"][m] = np.einsum("di,ij,dj->d", err, crb_inv, err) / 14
        fields["nees"][m] = (
            np.array([e @ np.linalg.solve(c, e) for e, c in zip(err, covs, strict=True)]) / 14
        )
        fields["it"][m] = np.array([d[m][2] for d in draws])
        fields["sec"][m] = np.array([d[m][3] for d in draws])
        fields["found"][m] = np.array([d[m][4] for d in draws])
        fields["false"][m] = np.array([d[m][5] for d in draws])
    return MonteCarloResult(
        methods=tuple(methods), estimates=fields["est"], sigmas=fields["sig"], nse=fields["nse"],
        nees=fields["nees"], iterations=fields["it"], seconds=fields["sec"],
        outliers_found=fields["found"], false_outliers=fields["false"], crb=crb, truth=truth,
    )  # fmt: skip
