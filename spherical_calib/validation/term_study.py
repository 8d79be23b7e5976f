"""The per-pose error terms' tests over independent pose-level data sets (issue 29).

Each draw is an independent five-bar (its errors, its placement jittered) seen at an 8 x 8
grid of the workspace, its poses measured with the noise given (``sigma_t``, ``sigma_r``),
and its joint readings off the true joints by ``sigma_q`` per joint (0: a clean device). The
study records, per draw:

- which per-pose terms the solve reports as supported (their tests, the solve's terms one
  family at 1%: on clean devices a set with a supported term is a false one);
- the reported sigmas of the 14 errors against the Cramér–Rao bound at the truth (the bound of
  the noise alone, without a per-pose error: on a clean device the honest answer);
- each joint reading's estimated sigma and stated precision (with ``sigma_q`` > 0: the power,
  and whether the truth lies in its stated 95% interval, Satterthwaite's);
- NEES / 14 of the errors under the reported covariance;
- the held-out predictive chi2 / 6 of ``n_holdout`` new poses of the device (readings as
  noisy as the calibration's), raw and referred to F(6, nu) (its chi2(6) equivalent): 1 when
  the uncertainty the calibration predicts for a new pose is honest, whichever terms it kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The pose noise the study gives the solve (and draws): 20 µm and 0.1 mrad.
SIGMA_T, SIGMA_R = 2e-5, 1e-4


@dataclass(frozen=True)
class TermStudy:
    """What :func:`pose_level_terms` gives, one entry per draw.

    Attributes:
        supported: The terms reported as supported, per draw (list of tuples of names).
        sigma_ratio: Reported sigma over the bound's, per draw and error (n, 14).
        joint_sigma: Each joint reading's estimated sigma, rad (n, J) (0: not supported).
        joint_precision: Its stated relative precision (n, J) (NaN: not supported).
        lr: Each term's likelihood-ratio statistic (n, J + 2) (NaN: not tested).
        nees: NEES / 14 per draw (n,).
        holdout_chi2: Each held-out pose's chi2 / 6, per draw (n, n_holdout).
        holdout_equivalent: Its chi2(6) equivalent / 6 (F(6, nu) referred) (n, n_holdout).
        sigma_q: The joint readings' true noise, rad.
        names: The terms' names (J + 2,).
    """

    supported: list
    sigma_ratio: np.ndarray
    joint_sigma: np.ndarray
    joint_precision: np.ndarray
    lr: np.ndarray
    nees: np.ndarray
    holdout_chi2: np.ndarray
    holdout_equivalent: np.ndarray
    sigma_q: float
    names: tuple[str, ...]

    @property
    def n(self) -> int:
        return len(self.supported)

    @property
    def any_supported(self) -> np.ndarray:
        """Whether the draw reports some term as supported (n,)."""
        return np.array([bool(s) for s in self.supported])

    def found_within_precision(self, level: float = 0.95) -> np.ndarray:
        """(n, J) whether each joint term is supported and the truth lies in its stated
        ``level`` interval (:func:`~spherical_calib.kinematics.per_pose.sigma_interval`, as
        :meth:`~spherical_calib.kinematics.per_pose.PerPoseError.interval` states it)."""
        from spherical_calib.kinematics.per_pose import sigma_interval

        s = self.joint_sigma
        low, high = sigma_interval(s, self.joint_precision, level)
        with np.errstate(invalid="ignore"):
            return (s > 0) & (low <= self.sigma_q) & (self.sigma_q <= high)

    def summary(self) -> dict:
        ratio = self.sigma_ratio
        per_draw = np.max(ratio, axis=1)
        out = {
            "draws": self.n,
            "sigma_q_deg": math.degrees(self.sigma_q),
            "sets_with_a_supported_term": int(np.sum(self.any_supported)),
            "sigma_over_bound_median": float(np.median(ratio)),
            "sigma_over_bound_max": float(np.max(per_draw)),
            "nees_per_14_mean": float(np.mean(self.nees)),
            "holdout_chi2_per_6_mean": float(np.mean(self.holdout_chi2)),
            "holdout_equivalent_per_6_mean": float(np.mean(self.holdout_equivalent)),
            "holdout_rows": int(self.holdout_chi2.size),
        }
        if self.sigma_q > 0:
            out["joint_found_within_precision"] = float(np.mean(self.found_within_precision()))
            out["joint_supported"] = float(np.mean(self.joint_sigma > 0))
            p = self.joint_precision[np.isfinite(self.joint_precision)]
            out["joint_precision_median"] = float(np.median(p)) if p.size else math.nan
        return out


def pose_level_terms(
    n_draws: int = 50,
    sigma_q: float = 0.0,
    *,
    grid: int = 8,
    range_deg: float = 40.0,
    seed: int = 0,
    scene_jitter: float = 0.03,
    sigma_t: float = SIGMA_T,
    sigma_r: float = SIGMA_R,
    n_holdout: int = 16,
    progress: bool = False,
) -> TermStudy:
    """Run the study (module docstring): ``n_draws`` independent devices, their readings off
    by ``sigma_q`` rad per joint."""
    from spherical_calib.calibration import prepare
    from spherical_calib.calibration.solve import solve
    from spherical_calib.kinematics.identifiability import identifiability
    from spherical_calib.kinematics.scene import workspace_grid
    from spherical_calib.measurements import Observations
    from spherical_calib.simulation import add_pose_noise, random_device
    from spherical_calib.validation.holdout import validate

    q = workspace_grid(grid, range_deg)
    lim = math.radians(range_deg)
    supported, ratio, js, jp, lrs, nees, chi, eq = [], [], [], [], [], [], [], []
    names: tuple[str, ...] = ()
    draws = range(n_draws)
    if progress:
        from tqdm.auto import tqdm

        draws = tqdm(draws, desc="pose-level sets")
    for d in draws:
        rng = np.random.default_rng([seed, d, 29])
        device = random_device(rng, scene_jitter=scene_jitter)
        q_true = q + rng.normal(0.0, sigma_q, q.shape) if sigma_q > 0 else q
        T = add_pose_noise(device.T_cam_target(q_true), sigma_t, sigma_r, rng)
        problem = prepare(Observations.from_arrays(q, T, sigma_t, sigma_r), device.model)
        res = solve(problem, "factor-graph")
        report = identifiability(q, device.T_cam_base, device.T_M_target, device.errors,
                                 device.geometry, sigma_t, sigma_r)  # fmt: skip
        crb = report.crb_covariance[:14, :14]
        ppe = res.per_pose_error
        names = ppe.names
        keys = tuple(ppe.joint_names) + tuple(ppe.names[len(ppe.joint_names) :])
        supported.append(tuple(k for k in keys if ppe.supported(k)))
        ratio.append(res.sigma[:14] / np.sqrt(np.diag(crb)))
        js.append(ppe.joint_sigma.copy())
        jp.append([ppe.precision.get(n, math.nan) for n in ppe.joint_names])
        lrs.append([ppe.tests.get(k, (math.nan, math.nan))[0] for k in keys])
        e = res.errors.vector[:14] - device.errors.vector
        nees.append(float(e @ np.linalg.solve(res.covariance[:14, :14], e)) / 14)
        qh = rng.uniform(-lim, lim, (n_holdout, 2))
        qh_true = qh + rng.normal(0.0, sigma_q, qh.shape) if sigma_q > 0 else qh
        Th = add_pose_noise(device.T_cam_target(qh_true), sigma_t, sigma_r, rng)
        val = validate(res, Observations.from_arrays(qh, Th, sigma_t, sigma_r))
        chi.append(np.asarray(val.chi2, float) / 6.0)
        eq.append(np.asarray(val.chi2_equivalent, float))
    return TermStudy(supported, np.array(ratio), np.array(js), np.array(jp, float),
                     np.array(lrs, float), np.array(nees), np.array(chi), np.array(eq),
                     float(sigma_q), names)  # fmt: skip


__all__ = ["SIGMA_R", "SIGMA_T", "TermStudy", "pose_level_terms"]
