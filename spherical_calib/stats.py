"""Chi-square distribution functions for integer degrees of freedom (numpy only, exact).

The outlier tests and the robust kernels' thresholds need chi-square quantiles for the
dimension of each residual (6 for a pose, 2 M for a picture of M corners); scipy is not a
run-time dependency, and for integer dof the survival function has closed forms.
"""

from __future__ import annotations

import math

import numpy as np


def chi2_sf(x: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """Survival function P(X > x) of chi-square with integer dof (exact closed forms).

    Even k: exp(-h) sum_{i < k/2} h^i / i!; odd k: erfc(sqrt(h)) + exp(-h) sum_{i=1}^{(k-1)/2}
    h^(i - 1/2) / Gamma(i + 1/2), with h = x / 2; the sums are taken in log space so that
    large dof (a picture of a thousand corners) neither underflows nor overflows.
    """
    x, k = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(dof, dtype=int))
    out = np.empty(x.shape)
    for kk in np.unique(k):
        sel = k == kk
        h = np.maximum(x[sel], 1e-300) / 2.0
        if kk % 2 == 0:
            i = np.arange(kk // 2)
            logs = -h[:, None] + i * np.log(h)[:, None] - np.array([math.lgamma(v + 1) for v in i])
            base = 0.0
        else:
            i = np.arange(1, (kk - 1) // 2 + 1)
            logs = (
                -h[:, None]
                + (i - 0.5) * np.log(h)[:, None]
                - np.array([math.lgamma(v + 0.5) for v in i])
            )
            base = np.array([math.erfc(math.sqrt(v)) for v in h])
        if logs.shape[1]:
            m = logs.max(axis=1)
            total = np.exp(m) * np.exp(logs - m[:, None]).sum(axis=1)
        else:
            total = 0.0
        out[sel] = base + total
    return np.minimum(out, 1.0)


def chi2_quantile(dof, probability: float) -> np.ndarray:
    """The chi-square quantile for integer dof >= 1, by bisection on :func:`chi2_sf`."""
    k = np.atleast_1d(np.asarray(dof, dtype=int))
    lo, hi = np.zeros(k.shape), np.maximum(10.0 * k, 60.0)
    target = 1.0 - probability
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        above = chi2_sf(mid, k) > target
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    q = 0.5 * (lo + hi)
    return q if np.ndim(dof) else q[0]


__all__ = ["chi2_quantile", "chi2_sf"]
