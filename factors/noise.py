"""Noise models for the pose factors: isotropic, full covariance, optionally robust.

The pose residual is r = [t_pred - t_meas; Log(R_pred R_meas^T)] (camera frame, see
:mod:`spherical_calib.kinematics.observation`), so sigma_t / sigma_r and a 6x6 covariance over
[t; r] apply to it directly.

Robust kernels act on the Mahalanobis norm of the whole 6-D whitened residual. For inliers
that norm follows a chi distribution with 6 degrees of freedom (mean 2.35); the default
threshold ``ROBUST_K`` = 4.10 is its 99% quantile, so Huber leaves 99% of inliers untouched.
"""

from __future__ import annotations

import gtsam
import numpy as np

#: sqrt(chi2_6 0.99): the robust kernels' default threshold on the whitened residual norm.
ROBUST_K = 4.10
#: chi2_6 0.999: a row whose squared whitened residual exceeds this is named an outlier.
OUTLIER_CHI2 = 22.458
ROBUST_KERNELS = ("none", "huber", "cauchy")


def gaussian(
    sigma_t: float | None = None, sigma_r: float | None = None, covariance=None
) -> gtsam.noiseModel.Base:
    """Gaussian noise over [t (3, m); r (3, rad)]: isotropic sigmas or a full 6x6 covariance."""
    if covariance is not None:
        return gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float))
    if sigma_t is None or sigma_r is None or not (sigma_t > 0 and sigma_r > 0):
        raise ValueError("need positive sigma_t and sigma_r, or a covariance")
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_t] * 3 + [sigma_r] * 3, dtype=float))


def robust(base: gtsam.noiseModel.Base, kernel: str = "none", k: float = ROBUST_K):
    """Wrap a noise model in a Huber or Cauchy kernel (``"none"`` returns it unchanged)."""
    if kernel == "none":
        return base
    if kernel == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(k)
    elif kernel == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    else:
        raise ValueError(f"unknown robust kernel {kernel!r}; choose from {ROBUST_KERNELS}")
    return gtsam.noiseModel.Robust.Create(est, base)


def robust_weight(squared_norm: np.ndarray, kernel: str, k: float = ROBUST_K) -> np.ndarray:
    """IRLS weight of a residual with the given squared whitened norm (same kernels as GTSAM)."""
    s = np.sqrt(np.asarray(squared_norm, dtype=float))
    if kernel == "none":
        return np.ones_like(s)
    if kernel == "huber":
        return np.where(s <= k, 1.0, k / np.maximum(s, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + (s / k) ** 2)
    raise ValueError(f"unknown robust kernel {kernel!r}; choose from {ROBUST_KERNELS}")
