"""Noise models for the pose factors: isotropic, full covariance, optionally robust.

The pose residual is r = [t_pred - t_meas; Log(R_pred R_meas^T)] (camera frame, see
:mod:`spherical_calib.kinematics.observation`), so sigma_t / sigma_r and a 6x6 covariance over
[t; r] apply to it directly.

Robust kernels act on the Mahalanobis norm of a factor's whole whitened residual. For inliers
that norm follows a chi distribution with as many degrees of freedom as the residual has
dimensions (6 for a pose, 2 M for a picture of M corners), so the kernel's threshold scales
with the dimension: k(dim) = sqrt(chi2_dim 99% quantile) (:func:`robust_threshold`; 4.10 for
a pose, 9.4 for 48 dimensions). Huber then leaves 99% of inliers untouched whatever the
factor's size. The kernel only finds the outliers: the reported estimate and covariance
always come from a Gaussian solve on the inliers (see ``spherical_calib.calibration.solve``).
"""

from __future__ import annotations

import functools
import math

import gtsam
import numpy as np

from spherical_calib.stats import chi2_quantile

#: Probability of the chi-square quantile that sets the robust kernels' thresholds.
ROBUST_PROBABILITY = 0.99
#: sqrt(chi2_6 0.99): the robust threshold of a 6-D pose residual.
ROBUST_K = 4.10
ROBUST_KERNELS = ("none", "huber", "cauchy")


@functools.cache
def robust_threshold(dim: int) -> float:
    """k(dim) = sqrt of the 99% chi-square quantile with ``dim`` dof (4.10 for dim = 6)."""
    return math.sqrt(float(chi2_quantile(int(dim), ROBUST_PROBABILITY)))


def gaussian(
    sigma_t: float | None = None, sigma_r: float | None = None, covariance=None
) -> gtsam.noiseModel.Base:
    """Gaussian noise over [t (3, m); r (3, rad)]: isotropic sigmas or a full 6x6 covariance."""
    if covariance is not None:
        return full_covariance(covariance)
    if sigma_t is None or sigma_r is None or not (sigma_t > 0 and sigma_r > 0):
        raise ValueError("need positive sigma_t and sigma_r, or a covariance")
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_t] * 3 + [sigma_r] * 3, dtype=float))


def full_covariance(covariance) -> gtsam.noiseModel.Gaussian:
    """A Gaussian noise model of a full covariance, its correlations kept whatever its scale.

    ``Gaussian.Covariance``'s default ("smart") construction replaces a covariance it judges
    diagonal by a diagonal model, and it judges by an absolute tolerance: a PnP pose covariance
    (entries of 1e-14 m^2) loses its correlations, and its whitened norm can be off by 2x.
    ``smart=False`` keeps the matrix as given."""
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float), False)


def robust(
    base: gtsam.noiseModel.Base,
    kernel: str = "none",
    k: float | None = None,
    dim: int | None = None,
):
    """Wrap a noise model in a Huber or Cauchy kernel (``"none"`` returns it unchanged).

    Args:
        base: The Gaussian noise model.
        kernel: ``"none"``, ``"huber"`` or ``"cauchy"``.
        k: Threshold on the whitened norm (default :func:`robust_threshold` of ``dim``).
        dim: The residual's dimension (default the noise model's).
    """
    if kernel == "none":
        return base
    if k is None:
        k = robust_threshold(base.dim() if dim is None else dim)
    if kernel == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(k)
    elif kernel == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    else:
        raise ValueError(f"unknown robust kernel {kernel!r}; choose from {ROBUST_KERNELS}")
    return gtsam.noiseModel.Robust.Create(est, base)


def robust_weight(squared_norm: np.ndarray, kernel: str, k=ROBUST_K) -> np.ndarray:
    """IRLS weight of a residual with the given squared whitened norm (same kernels as GTSAM).

    ``k`` may be an array (one threshold per residual, e.g. :func:`robust_threshold` of each
    residual's dimension)."""
    s = np.sqrt(np.asarray(squared_norm, dtype=float))
    if kernel == "none":
        return np.ones_like(s)
    if kernel == "huber":
        return np.where(s <= k, 1.0, k / np.maximum(s, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + (s / k) ** 2)
    raise ValueError(f"unknown robust kernel {kernel!r}; choose from {ROBUST_KERNELS}")
