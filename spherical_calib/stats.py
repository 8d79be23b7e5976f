"""Distribution functions the tests of the package need (numpy only; scipy is not a run-time
dependency).

- chi-square for integer degrees of freedom (:func:`chi2_sf`, :func:`chi2_quantile`): the
  outlier tests and the robust kernels' thresholds need the quantile for the dimension of each
  residual (6 for a pose, 1 for a joint reading, 2 M for a picture of M corners); for integer
  dof the survival function has closed forms;
- Fisher's F with real degrees of freedom (:func:`f_sf`, :func:`f_quantile`), through the
  regularized incomplete beta function (a finite sum for even d1, else :func:`betainc`,
  Lentz's continued fraction): the test of a picture's corner noise against the other
  pictures' (an empirical-Bayes prior with real prior dof,
  :mod:`spherical_calib.calibration.variance`), and every test and prediction whose scale
  is estimated (d2 Satterthwaite's nu);
- the digamma and trigamma functions and the trigamma's inverse, for that prior's moments.
"""

from __future__ import annotations

import functools
import math
from statistics import NormalDist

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
    """The chi-square quantile for integer dof >= 1: dof times F(dof, inf)'s
    (:func:`f_quantile`, Newton's method on :func:`chi2_sf`)."""
    k = np.atleast_1d(np.asarray(dof, dtype=int))
    q = k * f_quantile(probability, k, np.inf)
    return q if np.ndim(dof) else q[0]


def digamma(x) -> np.ndarray:
    """psi(x) = d log Gamma(x) / dx for x > 0: recurrence up to x >= 8, then the asymptotic
    series (error below 1e-12)."""
    x = np.array(x, dtype=float)
    out = np.zeros_like(x)
    while np.any(small := x < 8.0):
        out = out - np.where(small, 1.0 / np.where(small, x, 1.0), 0.0)
        x = np.where(small, x + 1.0, x)
    f = 1.0 / (x * x)
    series = f * (1 / 12 - f * (1 / 120 - f * (1 / 252 - f * (1 / 240 - f / 132))))
    return out + np.log(x) - 0.5 / x - series


def trigamma(x) -> np.ndarray:
    """psi'(x) for x > 0: recurrence up to x >= 8, then the asymptotic series."""
    x = np.array(x, dtype=float)
    out = np.zeros_like(x)
    while np.any(small := x < 8.0):
        out = out + np.where(small, 1.0 / np.where(small, x, 1.0) ** 2, 0.0)
        x = np.where(small, x + 1.0, x)
    f = 1.0 / (x * x)
    series = (1.0 + f * (1 / 6 - f * (1 / 30 - f * (1 / 42 - f / 30)))) / x
    return out + 0.5 * f + series


def trigamma_inverse(y: float) -> float:
    """x > 0 with trigamma(x) = y > 0: Newton on 1 / trigamma from x0 = 0.5 + 1 / y, which
    converges monotonically (Smyth 2004)."""
    if not y > 0:
        raise ValueError("trigamma_inverse needs y > 0")
    if y > 1e7:
        return 1.0 / math.sqrt(y)
    if y < 1e-6:
        return 1.0 / y
    x = 0.5 + 1.0 / y
    for _ in range(50):
        t = float(trigamma(x))
        step = t * (1.0 - t / y) / _tetragamma(x)
        x += step
        if -step / x < 1e-10:
            break
    return x


def _tetragamma(x: float) -> float:
    """psi''(x) for x > 0 (the trigamma's derivative)."""
    out = 0.0
    while x < 8.0:
        out -= 2.0 / x**3
        x += 1.0
    f = 1.0 / (x * x)
    return out - f * (1.0 + 1.0 / x + f * (0.5 - f * (1 / 6 - f * (1 / 6 - f * 3 / 10))))


def betainc(a, b, x) -> np.ndarray:
    """The regularized incomplete beta function I_x(a, b) for a, b > 0, x in [0, 1].

    Lentz's continued fraction for I_x(a, b) where x < (a + 1) / (a + b + 2), else
    1 - I_{1-x}(b, a); relative accuracy about 1e-13."""
    a, b, x = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a, b, x)))
    flip = x > (a + 1.0) / (a + b + 2.0)
    aa, bb, xx = np.where(flip, b, a), np.where(flip, a, b), np.where(flip, 1.0 - x, x)
    lbeta = _lgamma(aa + bb) - _lgamma(aa) - _lgamma(bb)
    with np.errstate(divide="ignore"):
        front = np.exp(lbeta + aa * np.log(xx) + bb * np.log1p(-xx)) / aa
    tiny = 1e-300
    d = 1.0 - (aa + bb) * xx / (aa + 1.0)
    d = 1.0 / np.where(np.abs(d) < tiny, tiny, d)
    h = d.ravel().copy()
    # each element stops at its own convergence (its last factor within 1e-15 of 1): checked
    # together, one element's factor wobbling about 1e-15 would keep every one iterating
    i = np.arange(h.size)
    A, B, X, c, d, hi = aa.ravel(), bb.ravel(), xx.ravel(), np.ones(h.size), d.ravel(), h.copy()
    for m in range(1, 400):
        for num in (
            m * (B - m) * X / ((A + 2 * m - 1) * (A + 2 * m)),
            -(A + m) * (A + B + m) * X / ((A + 2 * m) * (A + 2 * m + 1)),
        ):
            d = 1.0 + num * d
            d = 1.0 / np.where(np.abs(d) < tiny, tiny, d)
            c = 1.0 + num / c
            c = np.where(np.abs(c) < tiny, tiny, c)
            hi = hi * d * c
        h[i] = hi
        going = np.abs(d * c - 1.0) >= 1e-15
        if not np.any(going):
            break
        i, A, B, X, c, d, hi = (v[going] for v in (i, A, B, X, c, d, hi))
    h = h.reshape(xx.shape)
    value = np.where(xx <= 0.0, 0.0, front * h)
    return np.clip(np.where(flip, 1.0 - value, value), 0.0, 1.0)


def _lgamma(v: np.ndarray) -> np.ndarray:
    return np.vectorize(math.lgamma, otypes=[float])(v)


#: Beyond this d2, F(d1, d2) is taken as chi2(d1) / d1: their quantiles differ by O(1 / d2)
#: (below 1e-4 of the value there), and the continued fraction slows and loses accuracy for
#: d2 far above it.
F_AS_CHI2_DOF = 1e6


def f_sf(x, d1, d2) -> np.ndarray:
    """Survival function P(F > x) of Fisher's F(d1, d2); d2 may be inf (then chi2(d1) / d1,
    d1 an integer there; so too beyond :data:`F_AS_CHI2_DOF`). An even d1 up to
    :data:`F_FINITE_SUM_DOF` takes the finite sum (:func:`_f_sf_even`), any other the
    continued fraction (:func:`betainc`)."""
    x, d1, d2 = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, d1, d2)))
    out = np.empty(x.shape)
    inf = ~(d2 <= F_AS_CHI2_DOF)
    if np.any(inf):
        out[inf] = chi2_sf(d1[inf] * np.maximum(x[inf], 0.0), np.rint(d1[inf]).astype(int))
    even = ~inf & (d1 % 2 == 0) & (d1 <= F_FINITE_SUM_DOF)
    if np.any(even):
        out[even] = _f_sf_even(np.maximum(x[even], 0.0), d1[even], d2[even])
    fin = ~inf & ~even
    if np.any(fin):
        xf = np.maximum(x[fin], 0.0)
        out[fin] = betainc(d2[fin] / 2, d1[fin] / 2, d2[fin] / (d2[fin] + d1[fin] * xf))
    return out


#: Up to this even d1, :func:`f_sf` sums d1 / 2 terms (exact, and its cost does not grow with
#: d2, where the continued fraction's does).
F_FINITE_SUM_DOF = 2000


def _f_sf_even(x, d1, d2) -> np.ndarray:
    """P(F > x) for F(d1, d2) with d1 = 2 n even: the finite sum of the negative binomial,

        I_y(a, n) = y^a sum_{i < n} (a)_i / i! (1 - y)^i,   a = d2 / 2, y = d2 / (d2 + d1 x)

    (the chance of fewer than n successes before the a-th failure), its terms all positive,
    summed in log space; log y and log(1 - y) are taken from x directly, so that a tail far
    out and a huge d2 keep their relative accuracy."""
    a = 0.5 * d2
    n = np.rint(0.5 * d1).astype(int)
    dx = d1 * x
    with np.errstate(divide="ignore", invalid="ignore"):
        log_y = -np.log1p(dx / d2)
        log_1my = np.where(np.isinf(dx), 0.0, np.log(dx) - np.log(d2 + dx))
    i = np.arange(int(n.max()))[:, None]  # (n_max, 1)
    # log of (a)_i / i! = sum_{j < i} log((a + j) / (j + 1)), cumulated over i
    steps = np.log((a[None] + i) / (i + 1.0))
    log_coef = np.vstack([np.zeros((1, a.size)), np.cumsum(steps, axis=0)[:-1]])
    with np.errstate(invalid="ignore"):
        logs = a * log_y + log_coef + np.where(i > 0, i * log_1my, 0.0)
    logs = np.where(i < n[None], logs, -np.inf)
    m = np.max(logs, axis=0)
    with np.errstate(invalid="ignore"):
        total = np.exp(m) * np.sum(np.exp(logs - m[None]), axis=0)
    return np.where(x > 0, np.where(np.isinf(x), 0.0, np.minimum(total, 1.0)), 1.0)


def _f_log_pdf(x, d1, d2) -> np.ndarray:
    """log of the F(d1, d2) density at x > 0 (chi2(d1) / d1 beyond :data:`F_AS_CHI2_DOF`)."""
    h = 0.5 * d1
    chi = ~(d2 <= F_AS_CHI2_DOF)
    d2f = np.where(chi, 1.0, d2)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (h * np.log(d1 / d2f) + (h - 1.0) * np.log(x)
             - (h + 0.5 * d2f) * np.log1p(d1 * x / d2f)
             - (_lgamma(h) + _lgamma(0.5 * d2f) - _lgamma(h + 0.5 * d2f)))  # fmt: skip
        y = d1 * x
        c = np.log(d1) + (h - 1.0) * np.log(y) - 0.5 * y - h * math.log(2.0) - _lgamma(h)
    return np.where(chi, c, f)


def f_quantile(probability: float, d1, d2) -> np.ndarray:
    """The F(d1, d2) quantile (d2 may be inf): Newton's method on log P(F > x) in log x, kept
    inside the bracket the iterates establish (bisection where a step would leave it); inf
    where it exceeds 1e300 (d2 far below 1: a scale known so poorly that no statistic
    rejects)."""
    return _f_quantile_log(math.log(1.0 - probability), d1, d2)


def f_as_chi2(x, d1, d2) -> np.ndarray:
    """The chi2(d1) / d1 value with the upper tail probability that x has under F(d1, d2): a
    statistic referred to F(d1, d2) put on the chi-square scale (its mean is 1 when x is
    F(d1, d2)); x itself where d2 is inf. Far tails (P below 1e-300) stay x."""
    x, d1, d2 = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, float)) for v in (x, d1, d2)))
    out = x.copy()
    fin = d2 <= F_AS_CHI2_DOF
    with np.errstate(divide="ignore"):
        log_sf = np.log(f_sf(x[fin], d1[fin], d2[fin]))
    ok = np.isfinite(log_sf) & (log_sf < 0)
    idx = np.flatnonzero(fin)
    out[idx[ok]] = _f_quantile_log(log_sf[ok], d1[fin][ok], np.inf)
    out[idx[~ok & (log_sf >= 0)]] = 0.0
    return out


def dof_range_text(nu) -> str:
    """Degrees of freedom as text: "a–b" over their range (3 significant digits; "inf" for
    infinite ones), one number where all agree."""
    nu = np.asarray(nu, dtype=float)
    a, b = ("inf" if not math.isfinite(v) else f"{v:.3g}" for v in (np.min(nu), np.max(nu)))
    return a if a == b else f"{a}–{b}"


def _normal_upper_quantile(log_p) -> np.ndarray:
    """z with log P(Z > z) = log_p (the standard library's inverse normal; beyond its range,
    the tail's leading asymptotic term)."""
    log_p = np.atleast_1d(np.asarray(log_p, float))
    out = np.empty(log_p.shape)
    ok = log_p > -700.0
    inv = NormalDist().inv_cdf
    out[ok] = [-inv(min(max(math.exp(v), 1e-300), 1.0 - 1e-16)) for v in log_p[ok]]
    t = -2.0 * log_p[~ok]
    out[~ok] = np.sqrt(t - np.log(t) - math.log(2.0 * math.pi))
    return out


def _t_expansion(z, nu):
    """Student's t(nu) quantile from the normal quantile z, to O(1 / nu^5) (A&S 26.7.5)."""
    z2 = z * z
    g1 = z * (z2 + 1.0) / 4.0
    g2 = z * ((5.0 * z2 + 16.0) * z2 + 3.0) / 96.0
    g3 = z * (((3.0 * z2 + 19.0) * z2 + 17.0) * z2 - 15.0) / 384.0
    g4 = z * ((((79.0 * z2 + 776.0) * z2 + 1482.0) * z2 - 1920.0) * z2 - 945.0) / 92160.0
    return z + (g1 + (g2 + (g3 + g4 / nu) / nu) / nu) / nu


def _f_quantile_log(log_target, d1, d2) -> np.ndarray:
    """:func:`f_quantile` at a target log P(F > x) (array or scalar), computed once for each
    distinct (target, d1, d2): the tests ask for one chi2 quantile per row, mostly the same
    one, and a lone triple is remembered (:func:`_one_quantile`)."""
    d1, d2 = np.broadcast_arrays(np.atleast_1d(np.asarray(d1, float)), np.asarray(d2, float))
    log_target = np.broadcast_to(np.asarray(log_target, float), d1.shape)
    triples = np.stack([log_target.ravel(), d1.ravel(), d2.ravel()], axis=1)
    if not np.all(np.isfinite(triples[:, :2])):
        return _quantiles(log_target, d1, d2)
    unique, inverse = np.unique(triples, axis=0, return_inverse=True)
    if len(unique) == 1:
        return np.full(d1.shape, _one_quantile(*map(float, unique[0])))
    if len(unique) < len(triples):
        return _quantiles(*unique.T)[inverse.ravel()].reshape(d1.shape)
    return _quantiles(log_target, d1, d2)


@functools.lru_cache(maxsize=256)
def _one_quantile(log_target: float, d1: float, d2: float) -> float:
    return float(_quantiles(np.array([log_target]), np.array([d1]), np.array([d2]))[0])


#: From this d2 up Newton starts from the large-d2 expansions (below), and from Paulson's
#: approximation under it.
LARGE_D2_START = 30.0


def _quantiles(log_target, d1, d2) -> np.ndarray:
    """:func:`_f_quantile_log` on arrays of one shape (Newton's method, below)."""
    x = np.ones(d1.shape)
    chi = ~(d2 <= F_AS_CHI2_DOF)
    if np.any(chi):
        # chi2(d1) / d1: start from Wilson and Hilferty's cube-root normal approximation
        # (within 1e-3 of the quantile for d1 of a few, 1e-5 for a picture's hundreds)
        z = _normal_upper_quantile(log_target[chi])
        h = 2.0 / (9.0 * d1[chi])
        x[chi] = np.maximum(1.0 - h + z * np.sqrt(h), 0.1) ** 3
    small = d2 <= LARGE_D2_START
    if np.any(small):
        # Paulson's cube-root normal approximation of F (Abramowitz & Stegun 26.6.15): with
        # b_i = 2 / (9 d_i) and u = x^(1/3), z = ((1 - b2) u - (1 - b1)) / sqrt(b2 u^2 + b1),
        # a quadratic in u whose larger root is within a few per cent of the quantile down to
        # d2 of a few; where it has none (d2 too small for the tail) x stays 1
        z = _normal_upper_quantile(log_target[small])
        b1, b2 = 2.0 / (9.0 * d1[small]), 2.0 / (9.0 * d2[small])
        qa = (1.0 - b2) ** 2 - z * z * b2
        qb = (1.0 - b2) * (1.0 - b1)
        disc = qb * qb - qa * ((1.0 - b1) ** 2 - z * z * b1)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = (qb + np.sqrt(disc)) / qa
        ok = (qa > 0) & (disc >= 0) & (u > 0) & np.isfinite(u)
        x[small] = np.where(ok, np.where(ok, u, 1.0) ** 3, 1.0)
    large = (d2 > LARGE_D2_START) & (d2 <= F_AS_CHI2_DOF)
    if np.any(large):
        # Start from the leading term of the large-d2 expansion of the incomplete beta
        # function (DiDonato & Morris's, for a = d2 / 2 large against b = d1 / 2):
        # P(F > x) ~ P(chi2(d1) > -2 T log y), T = d2 / 2 + (d1 - 2) / 4, y = d2 / (d2 + d1 x),
        # whose quantile is closed given the chi2 one (cheap closed forms); it is within
        # O(1 / d2^2) of the answer (1e-6 at d1 = 6, d2 = 1000), where the chi2 limit is
        # O(1 / d2) off: one or two Newton steps then, each an F evaluation that can cost
        # O(sqrt(d2)).
        a, b = d1[large], d2[large]
        c = a * _f_quantile_log(log_target[large], a, np.inf)
        start = b * np.expm1(c / (b + 0.5 * (a - 2.0))) / a
        # d1 = 1 is Student's t squared, whose quantile has the Cornish-Fisher expansion in
        # 1 / d2 from the normal one, sqrt(c) (Abramowitz & Stegun 26.7.5): 2e-6 off at
        # d2 = 30 and the 99.9% point, 1e-13 at d2 = 1000, so that Newton has nothing to do.
        x[large] = np.where(a == 1.0, _t_expansion(np.sqrt(c), b) ** 2, start)
    lo, hi = np.zeros(d1.shape), np.full(d1.shape, np.inf)
    with np.errstate(under="ignore", over="ignore"):
        with np.errstate(divide="ignore"):
            beyond = np.log(f_sf(np.full(d1.shape, 1e300), d1, d2)) > log_target
        active = ~beyond
        for _ in range(200):
            i = np.flatnonzero(active)
            if not i.size:
                break
            xi, a, b = x[i], d1[i], d2[i]
            with np.errstate(divide="ignore"):
                log_sf = np.log(f_sf(xi, a, b))
            small = log_sf > log_target[i]  # x below the quantile
            lo[i] = np.where(small, xi, lo[i])
            hi[i] = np.where(small, hi[i], xi)
            # d log sf / d log x = -x pdf / sf
            slope = -np.exp(np.log(xi) + _f_log_pdf(xi, a, b) - log_sf)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.clip((log_target[i] - log_sf) / slope, -3.0, 3.0)
            step = np.where(np.isfinite(step), step, np.where(small, 3.0, -3.0))
            new = xi * np.exp(step)
            lo_i, hi_i = lo[i], hi[i]
            # Newton converges quadratically: after a step below 1e-7 the new iterate is
            # within about its square (1e-14) of the quantile.
            settled = np.abs(step) < 1e-7
            # strictly inside: a step clipped at 3 can land back on a bracket end and cycle
            outside = ~settled & ~((new > lo_i) & (new < hi_i))
            bisect = np.where(np.isinf(hi_i), 8.0 * lo_i,
                              np.where(lo_i > 0, np.sqrt(lo_i * hi_i), hi_i / 8.0))  # fmt: skip
            x[i] = np.where(outside, bisect, new)
            settled |= hi_i <= lo_i * (1 + 1e-13)
            active[i] = ~settled
    return np.where(beyond, np.inf, x)


__all__ = [
    "betainc",
    "chi2_quantile",
    "chi2_sf",
    "digamma",
    "dof_range_text",
    "f_as_chi2",
    "f_quantile",
    "f_sf",
    "trigamma",
    "trigamma_inverse",
]
