"""The noise model's statistics against closed forms and known truths (issue 13).

- REML against the balanced one-way random-effects model's closed form (ANOVA estimates);
- the projection of a row onto its components' span leaves the REML fit and the row tests
  unchanged;
- the row tests are chi2(d) under the null (their size) in a linear Gaussian model;
- the likelihood-ratio selection keeps a component about 1% of the time when it is absent;
- the corner noise prior recovers its hyper-parameters and its test has its size;
- the distribution functions against scipy;
- a new row's chi2 against F(m, nu), nu from the estimated components (closed form, and its
  size by Monte Carlo).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.special as sp
import scipy.stats as st

from spherical_calib import stats
from spherical_calib.calibration.variance import (
    LRT_THRESHOLD,
    SELECTION_THRESHOLD,
    Rows,
    moderated_variances,
    orthogonal_terms,
    project_rows,
    reml,
    row_statistics,
    select,
)


def _one_way(rng, n_groups, m, theta_a, theta_e, mean=3.0, scale=1.0):
    """Rows of the one-way model y_kj = mu + a_k + e_kj, with mu the one unknown (the rows in
    units ``scale`` times the model's; y is returned in the model's)."""
    y = mean + rng.normal(0, math.sqrt(theta_a), (n_groups, 1))
    y = y + rng.normal(0, math.sqrt(theta_e), (n_groups, m))
    C = np.stack([np.broadcast_to(np.ones((m, m)), (n_groups, m, m)),
                  np.broadcast_to(np.eye(m), (n_groups, m, m))])  # fmt: skip
    return y, Rows(scale * y, scale * np.ones((n_groups, m, 1)), np.zeros((n_groups, m, m)), C,
                   ("a", "e"), np.array([False, True]), np.zeros((1, 1)), np.zeros(1))  # fmt: skip


@pytest.mark.parametrize("scale", [1.0, 1e-4, 1e3])
def test_a_component_the_unknowns_absorb_carries_no_information(scale):
    # y_kj = mu_k + a_k + e_kj with each group's mean an unknown: the group effect a is
    # absorbed by them (P C_a P = 0), so REML holds it at 0 with no information, which rounding
    # can leave below 0; e keeps the closed-form REML variance 2 theta_e^2 / (g (m - 1)), and
    # nothing of a's rounding reaches it. In any units (rad or µrad, m or mm): the rounding is
    # judged against a's information before the unknowns take their share.
    rng = np.random.default_rng(8)
    g, m = 30, 4
    y = scale * (rng.normal(0, 1, (g, 1)) + rng.normal(0, 1, (g, m)))
    H = np.zeros((g, m, g))
    H[np.arange(g), :, np.arange(g)] = 1.0
    C = np.stack([np.broadcast_to(np.ones((m, m)), (g, m, m)),
                  np.broadcast_to(np.eye(m), (g, m, m))])  # fmt: skip
    rows = Rows(y, H, np.zeros((g, m, m)), C, ("a", "e"), np.array([False, True]),
                np.zeros((g, g)), np.zeros(g))  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = reml(rows, scale**2 * np.array([0.0, 1.0]))
    te = np.sum((y - y.mean(axis=1, keepdims=True)) ** 2) / (g * (m - 1))
    assert fit.theta[0] == 0.0 and not fit.active[0]  # held at 0, not estimated there
    assert fit.theta[1] == pytest.approx(te, rel=1e-8)
    assert np.all(np.isfinite(fit.covariance)) and np.all(fit.covariance[0] == 0.0)
    assert fit.covariance[1, 1] == pytest.approx(2.0 * te**2 / (g * (m - 1)), rel=1e-6)


def _predict_new_group(rng, rows, fit, theta_a):
    """A new group of the one-way model (true variances theta_a and 1) predicted from the
    fitted ones: chi2 / m of its residual y_new - mu_hat against S = theta_a 11^T + theta_e I
    + Var(mu_hat) 11^T at the estimates, and S."""
    g, m = rows.v.shape
    one = np.ones((m, m))
    ta, te = fit.theta
    V = ta * one + te * np.eye(m)
    Vi = np.linalg.inv(V)
    info = g * np.sum(Vi)
    mu = np.sum(Vi @ rows.v.T) / info  # GLS mean of the groups
    r = 3.0 + rng.normal(0, math.sqrt(theta_a)) + rng.normal(0, 1.0, m) - mu
    S = V + one / info
    return r @ np.linalg.solve(S, r) / m, S


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reml_is_the_anova_estimate_of_the_balanced_one_way_model(seed):
    rng = np.random.default_rng(seed)
    y, rows = _one_way(rng, 40, 6, 2.0, 0.5)
    fit = reml(rows, np.array([1.0, 1.0]))
    g, m = y.shape
    msw = np.sum((y - y.mean(1, keepdims=True)) ** 2) / (g * (m - 1))
    msb = m * np.sum((y.mean(1) - y.mean()) ** 2) / (g - 1)
    assert fit.converged
    np.testing.assert_allclose(fit.theta, [(msb - msw) / m, msw], rtol=1e-8)
    # The information's inverse is the textbook variance of the ANOVA estimators.
    var_e = 2 * msw**2 / (g * (m - 1))
    np.testing.assert_allclose(fit.covariance[1, 1], var_e, rtol=1e-6)


def test_reml_holds_a_component_at_zero_when_the_data_want_it_negative():
    rng = np.random.default_rng(3)
    y, rows = _one_way(rng, 30, 5, 0.0, 1.0)
    g, m = y.shape
    msw = np.sum((y - y.mean(1, keepdims=True)) ** 2) / (g * (m - 1))
    msb = m * np.sum((y.mean(1) - y.mean()) ** 2) / (g - 1)
    if msb >= msw:  # this seed's ANOVA estimate is negative: REML must stop at the boundary
        pytest.skip("seed gives a positive estimate")
    fit = reml(rows, np.array([0.5, 1.0]))
    assert fit.theta[0] == 0.0 and not fit.active[0]
    # with a at 0 the model is iid: the REML variance is the ordinary unbiased one
    np.testing.assert_allclose(fit.theta[1], np.var(y, ddof=1), rtol=1e-8)


def _one_way_lrt(y: np.ndarray) -> float:
    """The REML likelihood-ratio statistic for the group variance of a balanced one-way data
    set (g groups of m) in closed form: the restricted likelihood depends on the data through
    the ANOVA sums of squares only (SSW on g (m - 1) dof with mean theta_e, SSB on g - 1 with
    theta_e + m theta_a); 0 where the ANOVA estimate of theta_a is not positive."""
    g, m = y.shape
    ssw = float(np.sum((y - y.mean(1, keepdims=True)) ** 2))
    ssb = float(m * np.sum((y.mean(1) - y.mean()) ** 2))
    fw, fb = g * (m - 1), g - 1
    if ssb / fb <= ssw / fw:
        return 0.0
    # alternative: theta_e = MSW, theta_e + m theta_a = MSB; null: one variance on g m - 1 dof
    l1 = -0.5 * (fw * math.log(ssw / fw) + fb * math.log(ssb / fb) + fw + fb)
    l0 = -0.5 * (fw + fb) * (math.log((ssw + ssb) / (fw + fb)) + 1.0)
    return 2.0 * (l1 - l0)


def test_selection_keeps_an_absent_component_at_about_its_level():
    """select() keeps the group variance exactly when its likelihood-ratio statistic (closed
    form, :func:`_one_way_lrt`) exceeds 5.41, the 99% point of 1/2 chi2(0) + 1/2 chi2(1)
    (scipy): checked on 200 data sets without a group effect and 100 with a weak one (whose
    statistic falls about the threshold, so that one too high or too low shows). Under the null
    it is kept in ~1%: binomial(200, 0.01), at most 7 (P = 0.999)."""
    rng = np.random.default_rng(4)
    threshold = st.chi2.ppf(0.98, 1)
    assert SELECTION_THRESHOLD == pytest.approx(threshold, rel=1e-9)
    kept_null, near = 0, 0
    for k in range(300):
        y, rows = _one_way(rng, 25, 4, 0.0 if k < 200 else 0.15, 1.0)
        kept = bool(select(rows, np.array([0.1, 1.0])).active[0])
        lrt = _one_way_lrt(y)
        if abs(lrt - threshold) > 1e-6:
            assert kept == (lrt > threshold), (k, lrt)
        near += 1.0 < lrt < 20.0
        kept_null += kept and k < 200
    assert kept_null <= 7
    assert near > 30  # the check above saw statistics on both sides of the threshold


def test_selection_keeps_a_present_component():
    rng = np.random.default_rng(5)
    _, rows = _one_way(rng, 25, 4, 1.0, 1.0)
    fit = select(rows, np.array([0.1, 1.0]))
    assert fit.active[0] and fit.lrt[0] > LRT_THRESHOLD


def _pixel_like(rng, N=30, m=20, d=3, n=4):
    """Rows sigma^2 I + B S B^T with the components acting in the span of B."""
    B = rng.normal(size=(N, m, d))
    H = rng.normal(size=(N, m, n))
    sig2 = rng.uniform(0.5, 2.0, N)
    S = np.diag([0.3, 0.0, 1.2])
    e = np.stack([rng.multivariate_normal(np.zeros(m), sig2[k] * np.eye(m) + B[k] @ S @ B[k].T)
                  for k in range(N)])  # fmt: skip
    v = np.einsum("kma,a->km", H, rng.normal(size=n)) + e
    C = np.stack([B[:, :, [i]] @ np.swapaxes(B[:, :, [i]], -1, -2) for i in range(d)])
    return v, H, B, sig2, C


def test_projection_onto_the_components_span_is_exact():
    rng = np.random.default_rng(1)
    v, H, B, sig2, C = _pixel_like(rng)
    N, m, d = B.shape
    n = H.shape[-1]
    names = ("a", "b", "c")
    req = np.zeros(d, bool)
    full = Rows(v, H, sig2[:, None, None] * np.eye(m), C, names, req, np.zeros((n, n)),
                np.zeros(n))  # fmt: skip
    vr, Hr, R, ssr, HtH, Htv = project_rows(v, H, B)
    info, grad, const = orthogonal_terms(ssr, HtH, Htv, sig2)
    Cr = np.stack([R[:, :, [i]] @ np.swapaxes(R[:, :, [i]], -1, -2) for i in range(d)])
    red = Rows(vr, Hr, sig2[:, None, None] * np.eye(d), Cr, names, req, info, grad, const)
    f_full, f_red = reml(full, np.full(d, 0.5)), reml(red, np.full(d, 0.5))
    np.testing.assert_allclose(f_full.theta, f_red.theta, rtol=1e-9, atol=1e-12)
    t_full = row_statistics(_at_solution(full, f_full.theta), f_full.theta, [B]).statistic[0]
    t_red = row_statistics(_at_solution(red, f_red.theta), f_red.theta, [R]).statistic[0]
    np.testing.assert_allclose(t_full, t_red, rtol=1e-9)


def _at_solution(rows: Rows, theta) -> Rows:
    """The rows linearised at their GLS solution for these variances."""
    import dataclasses

    V = rows.V0 + np.einsum("i,ikab->kab", theta, rows.C)
    WH = np.linalg.inv(V) @ rows.H
    N = np.einsum("kma,kmb->ab", rows.H, WH) + rows.extra_information
    delta = -np.linalg.solve(N, np.einsum("kma,km->a", WH, rows.v) + rows.extra_gradient)
    return dataclasses.replace(rows, v=rows.v + np.einsum("kma,a->km", rows.H, delta))


def test_row_tests_are_chi2_of_their_dof_under_the_null():
    """A linear Gaussian model with the variances known: each row's statistic for a d = 3
    alternative, and for d = 1, is chi2(d). 3000 rows: the means within 4 SE of d and the
    0.99 tail rate within 4 SE of 1%."""
    rng = np.random.default_rng(7)
    N, m, n = 3000, 6, 5
    H = rng.normal(size=(N, m, n))
    L = rng.normal(size=(N, m, m)) * 0.3 + np.eye(m)
    V = L @ np.swapaxes(L, -1, -2)
    e = np.einsum("kab,kb->ka", L, rng.normal(size=(N, m)))
    v = np.einsum("kma,a->km", H, rng.normal(size=n)) + e
    # linearised at the GLS solution, as the solve's rows are
    W = np.linalg.inv(V)
    WH = W @ H
    x = np.linalg.solve(np.einsum("kma,kmb->ab", H, WH), np.einsum("kma,km->a", WH, v))
    v = v - np.einsum("kma,a->km", H, x)
    rows = Rows(v, H, V, np.zeros((0, N, m, m)), (), np.zeros(0, bool), np.zeros((n, n)),
                np.zeros(n))  # fmt: skip
    A3 = rng.normal(size=(N, m, 3))
    A1 = rng.normal(size=(N, m, 1))
    for A, d in ((A3, 3), (A1, 1)):
        T = row_statistics(rows, np.zeros(0), [A]).statistic[0]
        assert abs(np.mean(T) - d) < 4 * math.sqrt(2 * d / N)
        rate = np.mean(T > st.chi2.ppf(0.99, d))
        assert abs(rate - 0.01) < 4 * math.sqrt(0.01 * 0.99 / N)


def test_corner_noise_prior_recovers_its_hyper_parameters_and_its_test_has_its_size():
    """Pictures drawn from the model (1/sigma_k^2 ~ chi2(nu0)/(nu0 s0^2), s_k^2 ~ sigma_k^2
    chi2(nu_k)/nu_k): s0 within 5% and nu0 within a factor 1.5 of the truth over 2000
    pictures, and the F test's p-values uniform (KS at 1%)."""
    rng = np.random.default_rng(11)
    n, s0, nu0 = 2000, 0.01, 20.0
    dof = rng.integers(30, 90, n).astype(float)
    sigma2 = nu0 * s0**2 / rng.chisquare(nu0, n)
    s2 = sigma2 * rng.chisquare(dof) / dof
    prior = moderated_variances(s2, dof)
    assert abs(prior.s0_px / s0 - 1) < 0.05
    assert nu0 / 1.5 < prior.prior_dof < nu0 * 1.5
    assert st.kstest(prior.p_value, "uniform").pvalue > 0.01
    # one picture with three corners moved by 1 px (variance up by 3 px^2 / dof): rejected
    s2_bad = s2.copy()
    s2_bad[0] += 3.0 / dof[0]
    assert 0 in moderated_variances(s2_bad, dof).rejected


def _trend_pictures(rng, n: int, slopes=(-0.8, 0.5), s0: float = 0.01, nu0: float = 40.0):
    """Pictures drawn from the trend model: log s0_k^2 linear in (log cos tilt, log distance),
    1/sigma_k^2 ~ chi2(nu0) / (nu0 s0_k^2), s_k^2 ~ sigma_k^2 chi2(nu_k) / nu_k."""
    X = np.column_stack([np.log(rng.uniform(0.5, 1.0, n)), np.log(rng.uniform(0.3, 1.0, n))])
    dof = rng.integers(30, 90, n).astype(float)
    s0sq = s0**2 * np.exp((X - X.mean(axis=0)) @ np.asarray(slopes))
    sigma2 = nu0 * s0sq / rng.chisquare(nu0, n)
    return X, dof, sigma2 * rng.chisquare(dof) / dof


def test_corner_noise_prior_follows_its_trend_in_tilt_and_distance():
    """Pictures whose noise scales with the board's tilt and distance (as a detector's does):
    the prior recovers the slopes within 4 standard errors (least squares on log s_k^2, whose
    scatter is trigamma(nu0 / 2) + trigamma(nu_k / 2)), s0 within 5% and nu0 within 1.5x,
    and its test's p-values are uniform, also among the noisiest and the sharpest pictures;
    the prior without the trend reads the trend as spread (a smaller nu0), and its test
    rejects the noisiest pictures three times too often and the sharpest almost never: each
    rate within 4 SE of the chance the truth gives it at that prior's critical value."""
    rng = np.random.default_rng(12)
    n, slopes, nu0 = 2000, np.array([-0.8, 0.5]), 40.0
    X, dof, s2 = _trend_pictures(rng, n, slopes, nu0=nu0)
    prior = moderated_variances(s2, dof, covariates=X)
    scatter = sp.polygamma(1, nu0 / 2) + np.mean(sp.polygamma(1, dof / 2))
    Xc = X - X.mean(axis=0)
    se = np.sqrt(scatter * np.diag(np.linalg.inv(Xc.T @ Xc)))
    assert np.all(np.abs(prior.trend - slopes) < 4 * se), (prior.trend, se)
    assert abs(prior.s0_px / 0.01 - 1) < 0.05
    assert nu0 / 1.5 < prior.prior_dof < nu0 * 1.5
    assert st.kstest(prior.p_value, "uniform").pvalue > 0.01
    flat = moderated_variances(s2, dof)
    assert flat.prior_dof < prior.prior_dof / 1.5
    # the 5% test among the fifth of the pictures the trend makes noisiest, and the fifth it
    # makes sharpest (400 each: a rate's standard error about 0.011)
    g = (X - X.mean(axis=0)) @ slopes
    ends = (g >= np.quantile(g, 0.8), g <= np.quantile(g, 0.2))
    for sel in ends:
        assert abs(np.mean(prior.p_value[sel] < 0.05) - 0.05) < 4 * math.sqrt(0.05 * 0.95 / 400)
    # without the trend: each picture's chance of rejection under the truth, s_k^2 / s0_k^2
    # ~ F(nu_k, nu0), at the flat prior's critical value (scipy): about three times 5% among
    # the noisiest, under 1% among the sharpest, each rate within 4 SE of its own chance
    truth = 0.01**2 * np.exp((X - X.mean(axis=0)) @ slopes)
    crit = st.f.isf(0.05, dof, flat.prior_dof) * flat.s0_px**2
    chance = st.f.sf(crit / truth, dof, nu0)
    rates = []
    for sel in ends:
        want = float(np.mean(chance[sel]))
        rates.append(want)
        se = math.sqrt(want * (1 - want) / sel.sum())
        assert abs(np.mean(flat.p_value[sel] < 0.05) - want) < 4 * se + 1e-3, (sel.sum(), want)
    assert 2.0 < rates[0] / 0.05 < 4.0 and rates[1] < 0.01, rates
    # too few pictures to fit the trend: one scale for all
    few = moderated_variances(s2[:9], dof[:9], covariates=X[:9])
    assert few.trend.size == 0 and np.allclose(few.s0sq_px2, few.s0_px**2)
    with pytest.raises(ValueError, match="covariates"):
        moderated_variances(s2, dof, covariates=X[:-1])


def test_a_new_pictures_corner_noise_follows_the_trend(tmp_path):
    """A new picture's prior scale is s0^2 exp(slopes . (x - centre)) at its own tilt and
    distance (here a head-on board at 0.5 m, and one tilted by 60° at 1 m), and the
    measurement noise keeps the trend through result.json."""
    from spherical_calib.measurements import MeasurementNoise, corner_noise_covariates

    noise = MeasurementNoise("corners", s0_px=0.2, prior_dof=50.0, trend=(-0.8, 0.5),
                             centre=(-0.1, -0.5))  # fmt: skip
    T = np.tile(np.eye(4), (2, 1, 1))
    T[0, :3, 3] = [0, 0, 0.5]
    T[1, :3, :3] = [[1, 0, 0], [0, 0.5, -math.sqrt(0.75)], [0, math.sqrt(0.75), 0.5]]
    T[1, :3, 3] = [0, 0, 1.0]
    x = np.array([[0.0, math.log(0.5)], [math.log(0.5), 0.0]])
    np.testing.assert_allclose(corner_noise_covariates(T), x, atol=1e-12)
    expect = 0.04 * np.exp((x - [-0.1, -0.5]) @ [-0.8, 0.5])
    np.testing.assert_allclose(noise.prior_variance_px2(2, T), expect, rtol=1e-12)
    # a picture's PnP covariance rescaled from its own variance to the moderated one
    cov = np.tile(np.eye(6), (2, 1, 1))
    own, dof = np.array([0.01, 0.09]), np.array([60.0, 60.0])
    out = noise.pose_covariance(2, cov, own, dof, T)
    np.testing.assert_allclose(out[:, 0, 0], (50 * expect + 60 * own) / 110 / own, rtol=1e-12)
    with pytest.raises(ValueError, match="poses"):
        noise.pose_covariance(2, cov, own, dof)
    back = MeasurementNoise.from_json_dict(noise.to_json_dict())
    assert back == noise


def test_distribution_functions_match_scipy():
    x = np.array([0.3, 1.0, 2.5, 7.7, 30.0, 200.0])
    np.testing.assert_allclose(stats.digamma(x), sp.digamma(x), atol=1e-11)
    np.testing.assert_allclose(stats.trigamma(x), sp.polygamma(1, x), atol=1e-10)
    for y in (0.01, 0.5, 3.0, 50.0):
        assert sp.polygamma(1, stats.trigamma_inverse(y)) == pytest.approx(y, rel=1e-9)
    a = np.array([0.5, 2, 10, 80, 300])
    b = np.array([3, 0.7, 50, 5, 400])
    z = np.array([0.1, 0.9, 0.2, 0.95, 0.45])
    np.testing.assert_allclose(stats.betainc(a, b, z), sp.betainc(a, b, z), atol=1e-12)
    q, d1, d2 = np.array([1.5, 3.0, 0.5]), np.array([90, 40, 10]), np.array([8.3, np.inf, 200])
    expected = st.f.sf(q, d1, np.where(np.isinf(d2), 1e12, d2))
    np.testing.assert_allclose(stats.f_sf(q, d1, d2), expected, rtol=1e-7)
    np.testing.assert_allclose(stats.f_quantile(0.999, [90, 40], [8.3, np.inf]),
                               st.f.ppf(0.999, [90, 40], [8.3, 1e15]), rtol=1e-7)  # fmt: skip
    # Satterthwaite's nu can be anything: huge (the chi2 limit), small, or far below 1 (inf)
    nu = np.array([3e12, 1e9, 2e6, 0.7, 0.2, 1e-3])
    with np.errstate(all="raise"):
        got = stats.f_quantile(1 - 0.001 / 3, 6, nu)
    np.testing.assert_allclose(got[:5], st.f.ppf(1 - 0.001 / 3, 6, nu[:5]), rtol=1e-5)
    assert got[5] == np.inf
    # the quantiles over the range the tests meet
    nu = np.concatenate([np.logspace(-0.5, 5.9, 14), [np.inf]])
    for p in (0.9, 0.999, 1 - 1e-9):
        for d1 in (1, 2, 6, 40, 1000):
            np.testing.assert_allclose(stats.f_quantile(p, d1, nu),
                                       st.f.ppf(p, d1, np.where(np.isinf(nu), 1e15, nu)),
                                       rtol=1e-8)  # fmt: skip
        k = np.array([1, 2, 5, 6, 13, 80, 1001])
        np.testing.assert_allclose(stats.chi2_quantile(k, p), st.chi2.ppf(p, k), rtol=1e-9)
        # repeated (d1, d2), as the tests ask them row by row: each distinct one computed once
        k = np.array([6, 1, 6, 6, 1, 80, 6])
        np.testing.assert_allclose(stats.chi2_quantile(k, p), st.chi2.ppf(p, k), rtol=1e-9)
        np.testing.assert_allclose(stats.chi2_quantile(np.full(64, 6), p),
                                   np.full(64, st.chi2.ppf(p, 6)), rtol=1e-9)  # fmt: skip
        d1, d2 = np.array([1, 1, 6, 6, 1, 6]), np.array([30.0, 30.0, np.inf, np.inf, 500.0, 30.0])
        np.testing.assert_allclose(stats.f_quantile(p, d1, d2),
                                   st.f.ppf(p, d1, np.where(np.isinf(d2), 1e15, d2)),
                                   rtol=1e-8)  # fmt: skip
    # a statistic referred to F(d1, d2), put on the chi2(d1) / d1 scale
    x = np.array([0.05, 0.8, 2.0, 9.0, 60.0, 3.0])
    d2 = np.array([2.5, 6.0, 30.0, 400.0, 4.0, np.inf])
    want = st.chi2.isf(st.f.sf(x, 6, np.where(np.isinf(d2), 1e15, d2)), 6) / 6
    np.testing.assert_allclose(stats.f_as_chi2(x, 6, d2), want, rtol=1e-8)


def test_a_variance_held_at_zero_still_counts_in_a_predictions_dof():
    """Few groups (3 of 6, the group variance 0.3 against 1 within): REML puts the group
    variance at 0 in about 30% of 2000 draws, though it is not 0. A new group predicted from
    the others (as in the test above) is then predicted as if it were known to be absent, unless
    that estimate's uncertainty (the information at 0) enters nu. With it, the 5% test rejects
    4.4% of all draws and 6.3% of the 28% at the boundary (each within 4 SE of 5%); with the
    boundary component's row of Cov(theta) left 0 (REML refitted with that component held
    out), the boundary draws reject 11.2% (beyond 4 SE; 5.8% of all draws)."""
    from spherical_calib.calibration.variance import prediction_dof

    rng = np.random.default_rng(5)
    g, m, reps = 3, 6, 2000
    one = np.ones((m, m))
    stat, nu_new, nu_old, boundary = (np.zeros(reps) for _ in range(4))
    for i in range(reps):
        _, rows = _one_way(rng, g, m, 0.3, 1.0)
        fit = reml(rows, np.array([0.3, 1.0]))
        ta = fit.theta[0]
        stat[i], S = _predict_new_group(rng, rows, fit, 0.3)
        dS = np.stack([one, np.eye(m)])[:, None]
        nu_new[i] = prediction_dof(S[None], dS, fit.covariance)[0]
        boundary[i] = ta == 0.0
        held = reml(rows, fit.theta, active=fit.active) if ta == 0.0 else fit
        assert np.all(held.covariance[0] == 0.0) or ta > 0
        nu_old[i] = prediction_dof(S[None], dS, held.covariance)[0]
    b = boundary.astype(bool)
    assert 0.2 < b.mean() < 0.4, b.mean()
    p_new, p_old = stats.f_sf(stat, m, nu_new), stats.f_sf(stat, m, nu_old)
    se = math.sqrt(0.05 * 0.95 / reps)
    assert abs(np.mean(p_new < 0.05) - 0.05) < 4 * se, np.mean(p_new < 0.05)
    se_b = math.sqrt(0.05 * 0.95 / b.sum())
    assert abs(np.mean(p_new[b] < 0.05) - 0.05) < 4 * se_b, np.mean(p_new[b] < 0.05)
    assert np.mean(p_old[b] < 0.05) > 0.05 + 4 * se_b, np.mean(p_old[b] < 0.05)


def test_f_survival_keeps_its_relative_accuracy_in_far_tails_and_at_huge_dof():
    """P(F > x) against scipy where the tests need it: the tail out to 1e-14, the dof from
    far below 1 to near the chi2 limit, for the even d1 of the finite sum (the pose's 6, a
    picture's 2 M - 6 corner dof) and the odd d1 of the continued fraction (a reading's 1)."""
    worst = {}
    for d1 in (1, 2, 3, 6, 80, 994):
        for d2 in (0.3, 2.5, 8.3, 30.0, 1e3, 1e4, 1e5, 7.5e5):
            p = np.array([0.9, 0.5, 1e-3, 1e-5, 1e-9, 1e-14])
            x = st.f.isf(p, d1, d2)
            got, want = stats.f_sf(x, d1, d2), st.f.sf(x, d1, d2)
            worst[d1, d2] = float(np.max(np.abs(got / want - 1.0)))
            # near P = 1 (the continued fraction's 1 - I there) to 1e-7 absolute
            near_one = abs(stats.f_sf(1e-8, d1, d2)[()] - st.f.sf(1e-8, d1, d2))
            worst[d1, d2] = max(worst[d1, d2], near_one / 10.0)
    bad = {k: v for k, v in worst.items() if v > 1e-8}
    assert not bad, bad
    assert np.all(stats.f_sf(np.zeros(3), [6, 1, 80], [10.0, 10.0, 1e4]) == 1.0)
    # a held-out row far out (P = 1e-283) still gets its chi2 equivalent (the quantile's
    # search once cycled between a bracket end and a clipped step there)
    x, d2 = np.array([1.139e15, 236.0, 220.0]), np.array([40.0, 1e4, np.inf])
    log_p = st.f.logsf(x, 6, np.where(np.isinf(d2), 1e15, d2))
    assert np.all((log_p > -690) & (log_p < -640)), log_p
    want = st.chi2.isf(np.exp(log_p), 6) / 6
    want[2] = x[2]  # d2 = inf: already on the chi2 scale
    with np.errstate(all="raise"):
        got = stats.f_as_chi2(x, 6, d2)
    np.testing.assert_allclose(got, want, rtol=1e-9)
    # one call routes each element: even d1 (finite sum), odd (continued fraction), chi2
    x, d1, d2 = [2.0, 3.0, 1.4, 2.0, 0.7], [6, 1, 80, 6, 3], [10.0, 10.0, 1e4, np.inf, 5e3]
    want = st.f.sf(x, d1, np.where(np.isinf(d2), 1e15, d2))
    np.testing.assert_allclose(stats.f_sf(x, d1, d2), want, rtol=1e-9)


def test_a_rows_own_variance_estimate_enters_the_tests_dof():
    """Each group's mean tested against its known mean, with the group's variance estimated
    from its own 6 samples (5 dof, independent of its mean, as a picture's corner variance is
    of its pose): the statistic is then exactly Student's t^2 with 5 dof. Satterthwaite's nu
    with the own estimate's dof is 5, and the 1% test rejects 1% of 8000 groups (within
    4 SE); against chi2(1), as without it, about 4.7%. (With the mean fitted by weights from
    those same variances the statistic is no longer exactly t^2: a row's weight depends on
    its variance, and the rows that carry the fit are approximated.)"""
    rng = np.random.default_rng(12)
    g, n, reps = 40, 6, 200
    rejected = naive = 0
    for _ in range(reps):
        y = rng.normal(0, 1, (g, n))
        V0 = (y.var(1, ddof=1) / n)[:, None, None]
        # the mean known: an unknown the rows do not see, held by a prior
        rows = Rows(y.mean(1)[:, None], np.zeros((g, 1, 1)), V0, np.zeros((1, g, 1, 1)),
                    ("a",), np.array([False]), np.ones((1, 1)), np.zeros(1))  # fmt: skip
        theta = np.zeros(1)
        rs = row_statistics(rows, theta, [np.ones((g, 1, 1))], None, None, None,
                            (V0, np.full(g, 2.0 / (n - 1))))  # fmt: skip
        np.testing.assert_allclose(rs.dof[0], n - 1, rtol=1e-9)
        rejected += int(np.sum(rs.statistic[0] > st.f.ppf(0.99, 1, rs.dof[0])))
        naive += int(np.sum(rs.statistic[0] > st.chi2.ppf(0.99, 1)))
    total = g * reps
    se = math.sqrt(0.01 * 0.99 / total)
    assert abs(rejected / total - 0.01) < 4 * se, rejected / total
    assert naive / total > 0.035, naive / total


def test_own_scale_dof_matches_a_numerical_derivative():
    """nu_k = 2 / (r_k (d log M_k / d tau_k)^2) for d = 1, M_k = a^T W Q W a the statistic's
    information, tau_k the relative change of row k's own variance: with the mean fitted
    (so that the row's variance moves the fit's normal matrix as well) against central
    differences of M_k recomputed from scratch."""
    rng = np.random.default_rng(4)
    g, n = 15, 6
    y = rng.normal(0, 1, (g, n))
    V0 = (y.var(1, ddof=1) / n)[:, None, None]
    H = np.ones((g, 1, 1))
    rows = Rows(y.mean(1)[:, None], H, V0, np.zeros((1, g, 1, 1)), ("a",),
                np.array([False]), np.zeros((1, 1)), np.zeros(1))  # fmt: skip
    r = np.full(g, 2.0 / (n - 1))
    rs = row_statistics(rows, np.zeros(1), [np.ones((g, 1, 1))], None, None, None, (V0, r))

    def info(k, tau):
        v = V0[:, 0, 0].copy()
        v[k] *= 1.0 + tau
        w = 1.0 / v
        q = v[k] - 1.0 / w.sum()  # V - H N^-1 H^T
        return w[k] * q * w[k]

    eps = 1e-6
    for k in (int(np.argmin(V0[:, 0, 0])), int(np.argmax(V0[:, 0, 0])), 3):
        dlog = (math.log(info(k, eps)) - math.log(info(k, -eps))) / (2 * eps)
        assert rs.dof[0][k] == pytest.approx(2.0 / (r[k] * dlog**2), rel=1e-6)


def test_leave_one_out_variances_match_a_refit_without_the_row():
    """The one-step deletion update against REML refitted without each row, on the one-way
    model with one group made an outlier (its mean off by 6 sd of the group effect): within
    a few % of the group variance, and the outlier's own estimate drops back."""
    from spherical_calib.calibration.variance import leave_one_out

    rng = np.random.default_rng(8)
    y, rows = _one_way(rng, 30, 5, 1.0, 1.0)
    y[3] += 6.0
    rows = Rows(y, rows.H, rows.V0, rows.C, rows.names, rows.required, rows.extra_information,
                rows.extra_gradient)  # fmt: skip
    fit = reml(rows, np.array([1.0, 1.0]))
    approx = leave_one_out(rows, fit)
    for k in (0, 3, 17):
        keep = np.setdiff1d(np.arange(30), [k])
        sub = Rows(y[keep], rows.H[keep], rows.V0[keep], rows.C[:, keep], rows.names,
                   rows.required, rows.extra_information, rows.extra_gradient)  # fmt: skip
        exact = reml(sub, fit.theta).theta
        np.testing.assert_allclose(approx[k], exact, rtol=0.06, atol=0.02)
    assert approx[3, 0] < 0.7 * fit.theta[0]  # the outlier's own inflation is removed


def test_outlier_tests_under_deletion_estimates_have_their_size():
    """The one-way model with 12 groups of 4 and both variances estimated, each group tested
    for a shift of its mean (the direction of its own random effect, as a joint reading's test
    is): with the variances estimated without the group (externally studentised) against
    F(1, nu) with nu Satterthwaite's, the 1% test rejects 1% of 4800 groups (within 4 SE);
    against chi2(1) it would reject 2.4%, and with the variances fitted to the group too
    (internally studentised, chi2(1)) 0.3%."""
    from spherical_calib.calibration.variance import leave_one_out

    rng = np.random.default_rng(5)
    g, m, reps = 12, 4, 400
    rejected = 0
    for _ in range(reps):
        _, rows = _one_way(rng, g, m, 1.0, 1.0)
        fit = reml(rows, np.array([1.0, 1.0]))
        rows = _at_solution(rows, fit.theta)
        rs = row_statistics(rows, fit.theta, [np.ones((g, m, 1))], None,
                            leave_one_out(rows, fit), fit.covariance)  # fmt: skip
        assert np.all(rs.dof[0] > 1.0)
        rejected += int(np.sum(rs.statistic[0] > st.f.ppf(0.99, 1, rs.dof[0])))
    n = g * reps
    assert abs(rejected / n - 0.01) < 4 * math.sqrt(0.01 * 0.99 / n), rejected / n


def test_prediction_dof_of_a_variance_from_nu_dof_is_nu():
    """A new row's covariance is theta G with theta estimated from nu dof (Var(theta) =
    2 theta^2 / nu), or it scales with the row's own variance estimate of nu dof: either way
    chi2 / m is exactly F(m, nu), and Satterthwaite's nu is nu (closed form)."""
    from spherical_calib.calibration.variance import prediction_dof

    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 6, 6))
    G = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(6)
    theta, nu = 2.5, np.array([3.0, 7.5, 40.0, 1e3, 0.8])
    for k, n in enumerate(nu):
        got = prediction_dof(theta * G[k : k + 1], G[None, k : k + 1],
                             np.array([[2 * theta**2 / n]]))  # fmt: skip
        assert got[0] == pytest.approx(n, rel=1e-10)
    own = prediction_dof(theta * G, np.zeros((0, 5, 6, 6)), np.zeros((0, 0)),
                         (theta * G, 2.0 / nu))  # fmt: skip
    np.testing.assert_allclose(own, nu, rtol=1e-10)
    # nothing estimated: chi2(m), nu infinite
    assert np.all(np.isinf(prediction_dof(G, np.zeros((1, 5, 6, 6)), np.ones((1, 1)))))


def test_predictions_under_estimated_variances_have_their_size():
    """A new group of the one-way model (8 groups of 4, both variances estimated by REML)
    predicted from the others: residual y_new - mu_hat (4,), its covariance S = theta_a 11^T +
    theta_e I + Var(mu_hat) 11^T at the estimates. chi2 / 4 against F(4, nu), nu from the
    REML Cov(theta) (median 17), rejects 5% of 3000 draws (4.7%; within 4 SE), and its
    chi2-scale equivalent has mean 1 (0.99; within 4 SE); against chi2(4) the test rejects
    8.8%, and the mean chi2 / 4 is 1.11 (nu / (nu - 2) is 1.13 at nu = 17)."""
    from spherical_calib.calibration.variance import prediction_dof

    rng = np.random.default_rng(21)
    g, m, reps = 8, 4, 3000
    one = np.ones((m, m))
    stat, dof = np.zeros(reps), np.zeros(reps)
    for i in range(reps):
        _, rows = _one_way(rng, g, m, 1.0, 1.0)
        fit = reml(rows, np.array([1.0, 1.0]))
        stat[i], S = _predict_new_group(rng, rows, fit, 1.0)
        dof[i] = prediction_dof(S[None], np.stack([one, np.eye(m)])[:, None], fit.covariance)[0]
    assert np.median(dof) < 30  # the estimate's few dof matter here
    p = stats.f_sf(stat, m, dof)
    se = math.sqrt(0.05 * 0.95 / reps)
    assert abs(np.mean(p < 0.05) - 0.05) < 4 * se, np.mean(p < 0.05)
    naive = np.mean(stat > st.chi2.ppf(0.95, m) / m)
    assert naive > 0.05 + 6 * se, naive
    eq = stats.f_as_chi2(stat, m, dof)
    assert abs(np.mean(eq) - 1.0) < 4 * math.sqrt(2 / m / reps), np.mean(eq)
    assert np.mean(stat) > 1.05


class _Solve:
    """A fake solve for :func:`noise_model.settle`: it records the noise it ran at."""

    def __init__(self, theta, converged=True):
        self.theta, self.converged, self.iterations = np.array(theta), converged, 1


def _settle_with(estimate_of, first_converges=True, relax_from=None, monkeypatch=None):
    """settle() on a one-component closed form: the solve at noise theta 'lands' at theta,
    and the noise estimated there is estimate_of(theta) (sd 1, so the tolerance is 0.01)."""
    from spherical_calib.calibration import noise_model as nm
    from spherical_calib.calibration.variance import Reml

    if relax_from is not None:
        monkeypatch.setattr(nm, "RELAX_FROM_ROUND", relax_from)
    calls = []

    def fit(state, rows, kernel, start):
        calls.append(float(state.theta[0]))
        return _Solve(state.theta, first_converges or len(calls) > 1)

    def estimate(result, rows, prev):
        t = np.array([estimate_of(float(result.theta[0]))])
        reml = Reml(t, np.array([True]), np.eye(1), 0.0, 1, True, np.full(1, np.nan))
        return nm.NoiseState(t, reml, np.full((3, 6, 6), t[0]) + np.eye(6))

    def test(result, state, rows):
        z = np.zeros((3, 1))
        return nm.RowTests(("pose",), z, z + 1.0, ("chi2(6)",), np.array([0.001]))

    state0 = nm.NoiseState(np.array([0.0]), None, np.tile(np.eye(6), (3, 1, 1)))
    return nm.settle(fit, estimate, test, state0, 3), calls


def test_the_noise_loop_settles_a_two_cycle_at_its_fixed_point(monkeypatch):
    """A noise whose solve moves it back as far as it moved (theta -> 10 - theta, the
    2-cycle a nearly degenerate set gives) never settles by plain iteration; from round
    RELAX_FROM_ROUND the solve runs halfway, which for this map is the fixed point 5 itself,
    and that solve is the one reported."""
    plain, _ = _settle_with(lambda t: 10.0 - t, relax_from=10**6, monkeypatch=monkeypatch)
    assert not plain.converged and "did not settle" in plain.reason
    relaxed, calls = _settle_with(lambda t: 10.0 - t, relax_from=2, monkeypatch=monkeypatch)
    assert relaxed.converged, relaxed.reason
    assert relaxed.state.theta[0] == pytest.approx(5.0, abs=0.01)
    assert calls[-1] == pytest.approx(5.0, abs=0.01)  # the reported solve ran at it
    # a contraction settles as before, without relaxing (3 solves: 0 -> 4 -> 4.8 -> 4.96 ...)
    fast, calls = _settle_with(lambda t: 4.0 + 0.2 * t, monkeypatch=monkeypatch)
    assert fast.converged and fast.state.theta[0] == pytest.approx(5.0, abs=0.01)
    assert calls[:3] == pytest.approx([0.0, 4.0, 4.8])


def test_a_solve_that_stops_short_at_the_start_goes_on_at_the_noise_it_gives():
    """The first solve (at the start's noise, 0) hits its cap: its residuals still give the
    noise (here 4 + 0.2 theta), and the loop goes on from there to the settled solve, which
    converged; before, the stopped solve was reported with no noise estimated."""
    out, calls = _settle_with(lambda t: 4.0 + 0.2 * t, first_converges=False)
    assert out.converged and out.result.converged
    assert out.history[0]["solve_converged"] is False and calls[1] == pytest.approx(4.0)
    assert out.state.theta[0] == pytest.approx(5.0, abs=0.01)
