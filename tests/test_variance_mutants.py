"""The variance components' machinery against references independent of it (the mutants of
``scripts/mutation.py`` that survived the noise model's tests): the boundary test's p-value and
threshold against scipy, and the priors and within-pose residuals a fit carries as its
``extra`` terms against the same information written as pseudo-observations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats as st
from test_noise_model import _one_way

from spherical_calib.calibration.variance import (
    Rows,
    boundary_p_value,
    boundary_threshold,
    reml,
    select,
)


def test_boundary_p_value_and_threshold_against_scipy():
    """1/2 chi2(0) + 1/2 chi2(1): P(LR >= x) = 1/2 P(chi2(1) >= x) for x > 0, 1 at 0; its
    (1 - size) point is chi2(1)'s (1 - 2 size) point."""
    lr = np.array([1e-6, 0.01, 0.5, 2.7, 6.63, 30.0])
    np.testing.assert_allclose(boundary_p_value(lr), 0.5 * st.chi2.sf(lr, 1), rtol=1e-9)
    got = boundary_p_value(np.array([0.0, math.nan, 4.0]))
    assert got[0] == 1.0 and math.isnan(got[1])
    assert got[2] == pytest.approx(0.5 * st.chi2.sf(4.0, 1), rel=1e-9)
    for size in (0.05, 0.01, 0.0025, 1e-4):
        assert boundary_threshold(size) == pytest.approx(st.chi2.isf(2 * size, 1), rel=1e-9)


def _rows(rng, n_rows=16, m=3, n=2):
    """A small linearised model: two components (a per-row coherent term and white noise) and
    a known part, n unknowns."""
    H = rng.normal(size=(n_rows, m, n))
    a = rng.normal(size=(n_rows, 1, m))
    V0 = 0.05 * np.broadcast_to(np.eye(m), (n_rows, m, m)).copy()
    C = np.stack([np.swapaxes(a, -1, -2) @ a / m, np.broadcast_to(np.eye(m), (n_rows, m, m))])
    v = rng.normal(size=(n_rows, m)) * 1.3
    return v, H, V0, C


def test_priors_as_extra_terms_are_pseudo_observations():
    """What a fit carries as extra (information B^T B, gradient B^T a, constant a^T a of a
    prior's residual a + B delta) gives the same restricted likelihood, estimates and
    covariance, tests and statistics as that prior written as one more row of data with unit
    covariance that no component scales."""
    rng = np.random.default_rng(5)
    v, H, V0, C = _rows(rng)
    m, n = v.shape[1], H.shape[2]
    B, a = rng.normal(size=(m, n)), rng.normal(size=m)
    names, required = ("coherent", "white"), np.array([False, True])
    with_extra = Rows(v, H, V0, C, names, required, B.T @ B, B.T @ a, float(a @ a))
    pseudo = Rows(
        np.vstack([v, a]), np.concatenate([H, B[None]]), np.concatenate([V0, np.eye(m)[None]]),
        np.concatenate([C, np.zeros((2, 1, m, m))], axis=1), names, required,
        np.zeros((n, n)), np.zeros(n),
    )  # fmt: skip
    start = np.array([0.3, 0.8])
    f1, f2 = reml(with_extra, start), reml(pseudo, start)
    assert f1.loglik == pytest.approx(f2.loglik, rel=1e-10)
    np.testing.assert_allclose(f1.theta, f2.theta, rtol=1e-7)
    np.testing.assert_allclose(f1.covariance, f2.covariance, rtol=1e-6)
    # the likelihood itself away from the optimum, where a wrong sign of an extra term shows
    for theta in ([0.0, 0.5], [1.0, 2.0]):
        g1 = reml(with_extra, np.array(theta), np.zeros(2, bool) | required, max_iterations=1)
        g2 = reml(pseudo, np.array(theta), np.zeros(2, bool) | required, max_iterations=1)
        assert g1.loglik == pytest.approx(g2.loglik, rel=1e-10)
    s1, s2 = select(with_extra, start), select(pseudo, start)
    np.testing.assert_allclose(s1.lrt, s2.lrt, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(s1.active, s2.active)


def _anova(y):
    g, m = y.shape
    msw = np.sum((y - y.mean(1, keepdims=True)) ** 2) / (g * (m - 1))
    msb = m * np.sum((y.mean(1) - y.mean()) ** 2) / (g - 1)
    return msb, msw


def _one_way_information(g, m, theta_a, theta_e):
    """The REML Fisher information of (theta_a, theta_e) in the balanced one-way model (its
    two mean squares are independent, scaled chi-squares on g - 1 and g (m - 1) dof)."""
    lam = theta_e + m * theta_a
    fb, fw = g - 1, g * (m - 1)
    return 0.5 * np.array([[fb * m * m / lam**2, fb * m / lam**2],
                           [fb * m / lam**2, fb / lam**2 + fw / theta_e**2]])  # fmt: skip


@pytest.mark.parametrize("scale", [1.0, 1e-4, 1e3])
def test_reml_in_any_units_is_the_anova_estimate_with_its_information(scale):
    """The same data in other units (rad or µrad, m or mm): the estimates are the ANOVA ones
    in those units and the covariance the inverse of the closed-form information, whether
    the group component starts at 0 (woken by its score) or not."""
    rng = np.random.default_rng(11)
    y, rows = _one_way(rng, 30, 5, 1.5, 0.7, scale=scale)
    msb, msw = _anova(y)
    want = scale**2 * np.array([(msb - msw) / 5, msw])
    C_want = np.linalg.inv(_one_way_information(30, 5, *want))
    for start in ([0.0, 1.0], [1.0, 1.0], [10.0, 0.1], [1.0, 1e4]):  # the last overshoots
        fit = reml(rows, scale**2 * np.array(start))
        assert fit.converged
        np.testing.assert_allclose(fit.theta, want, rtol=1e-7)
        np.testing.assert_allclose(fit.covariance, C_want, rtol=1e-5)
        np.testing.assert_allclose(fit.sigma, np.sqrt(want), rtol=1e-7)
        # sd(sigma_hat) / sigma by the delta method: sd(theta_hat) / (2 theta)
        np.testing.assert_allclose(fit.relative_precision, np.sqrt(np.diag(C_want)) / (2 * want),
                                   rtol=1e-5)  # fmt: skip


def test_reml_counts_its_iterations_and_says_when_its_cap_stopped_it():
    """A fit stopped by max_iterations reports that many iterations, not converged, and has
    moved from its start; with nothing to estimate it has converged at once."""
    rng = np.random.default_rng(12)
    v, H, V0, C = _rows(rng)
    rows = Rows(v, H, V0, C, ("coherent", "white"), np.array([False, True]),
                np.zeros((2, 2)), np.zeros(2))  # fmt: skip
    start = np.array([1e-3, 10.0])
    full = reml(rows, start)
    assert full.converged and full.iterations >= 3
    for cap in (1, 2):
        fit = reml(rows, start, max_iterations=cap)
        assert fit.iterations == cap and not fit.converged
        assert not np.allclose(fit.theta, start)
    free = Rows(v, H, V0, C, rows.names, np.array([False, False]), np.zeros((2, 2)), np.zeros(2))
    none = reml(free, np.array([0.0, 0.0]), np.array([False, False]))
    assert none.converged and none.iterations == 1 and np.all(none.theta == 0)


def test_selection_statistics_and_sizes_against_the_closed_form():
    """select's likelihood-ratio statistic of the group variance is the closed form of the
    balanced one-way model, whether the component is tested or only reported; its p-value is
    1/2 P(chi2(1) > LR); the family's size is split over the tested and reported ones; a
    variance REML holds at 0 has statistic 0, one dropped keeps the closed-form information's
    uncertainty at the boundary."""
    g, m = 25, 4
    # a group variance kept, one too small to be, and one whose ANOVA estimate is negative
    for seed, theta_a in ((13, 0.6), (113, 0.05), (1, 0.0)):
        y, rows = _one_way(np.random.default_rng(seed), g, m, theta_a, 1.0)
        msb, msw = _anova(y)
        ssw, ssb = msw * g * (m - 1), msb * (g - 1)
        fw, fb = g * (m - 1), g - 1
        lr = 0.0
        if msb > msw:
            l1 = -0.5 * (fw * math.log(ssw / fw) + fb * math.log(ssb / fb) + fw + fb)
            l0 = -0.5 * (fw + fb) * (math.log((ssw + ssb) / (fw + fb)) + 1.0)
            lr = 2.0 * (l1 - l0)
        for fit in (select(rows, np.array([1.0, 1.0]), 0.01),
                    select(rows, np.array([1.0, 1.0]), 0.01, tested=np.array([False, False]),
                           reported=np.array([True, False]))):  # fmt: skip
            assert fit.lrt[0] == pytest.approx(lr, rel=1e-6, abs=1e-9)
            assert math.isnan(fit.lrt[1])  # the required noise is never tested
            assert fit.test_size == 0.01
            assert fit.p_value[0] == pytest.approx(0.5 * st.chi2.sf(lr, 1) if lr > 0 else 1.0,
                                                   rel=1e-6)  # fmt: skip
        kept = lr >= st.chi2.isf(0.02, 1)
        tested = select(rows, np.array([1.0, 1.0]), 0.01)
        assert bool(tested.active[0]) == kept
        if not kept:  # held at 0 by the test: its uncertainty from the information at 0
            assert tested.theta[0] == 0.0
            C = np.linalg.inv(_one_way_information(g, m, 0.0, tested.theta[1]))
            assert tested.covariance[0, 0] == pytest.approx(C[0, 0], rel=1e-5)
    # a required component is never tested or reported, whatever the caller asks, and a
    # component both tested and reported is tested: one test, at the family's whole size
    for kw in ({"tested": np.array([True, True])}, {"reported": np.array([True, True])},
               {"tested": np.array([True, True]), "reported": np.array([True, True])}):  # fmt: skip
        fit = select(rows, np.array([1.0, 1.0]), 0.01, **kw)
        assert math.isnan(fit.lrt[1]) and fit.test_size == 0.01
    # two optional components: each tested at 1% / 2
    _, rows = _one_way(np.random.default_rng(14), g, m, 0.5, 1.0)
    two = Rows(rows.v, rows.H, rows.V0, np.concatenate([rows.C, rows.C[1:] * 0.5]),
               ("a", "e", "e2"), np.array([False, True, False]), rows.extra_information,
               rows.extra_gradient)  # fmt: skip
    assert select(two, np.array([1.0, 1.0, 0.1]), 0.01).test_size == pytest.approx(0.005)


def _smyth(s2, dof, X=None):
    """Smyth's (2004) moment estimates of the scaled inverse-chi-square prior of variances
    s2 on dof (optionally with log s0^2 linear in covariates X, fitted with an intercept), with
    scipy's polygammas and a root finder: (s0^2 per picture, nu0, the posterior variances)."""
    import scipy.optimize as so
    import scipy.special as sp

    z = np.log(s2) - sp.digamma(dof / 2) + np.log(dof / 2)
    A = np.ones((len(z), 1)) if X is None else np.column_stack([np.ones(len(z)), X])
    coef, *_ = np.linalg.lstsq(A, z, rcond=None)
    resid = z - A @ coef
    excess = np.sum(resid**2) / (len(z) - A.shape[1]) - np.mean(sp.polygamma(1, dof / 2))
    if excess <= 0:  # no spread beyond the chi-squares': the variances differ by the trend only
        s0sq = np.exp(A @ coef)
        return s0sq, math.inf, s0sq
    nu0 = 2 * so.brentq(lambda x: sp.polygamma(1, x) - excess, 1e-8, 1e12, rtol=1e-14)
    s0sq = np.exp(A @ coef + sp.digamma(nu0 / 2) - np.log(nu0 / 2))
    return s0sq, nu0, (nu0 * s0sq + dof * s2) / (nu0 + dof)


def _pictures(rng, n, nu0=20.0, s0sq=4e-4, slope=None, X=None):
    """Each picture's variance drawn from the prior, then its own scaled chi-square."""
    scale = s0sq * (np.exp(X @ slope) if slope is not None else np.ones(n))
    dof = rng.choice([40.0, 90.0, 190.0], n)
    true = scale * nu0 / rng.chisquare(nu0, n)
    return true * rng.chisquare(dof) / dof, dof


def test_corner_noise_prior_is_smyths_moment_estimate():
    """No covariates, a trend in two covariates (from 10 pictures on, not from 9), three
    pictures (the fewest that estimate a spread) and the pooled case: the prior's scale, its
    dof, the posterior variances and each picture's F test against scipy."""
    from spherical_calib.calibration.variance import moderated_variances

    rng = np.random.default_rng(21)
    s2, dof = _pictures(rng, 40)
    prior = moderated_variances(s2, dof)
    s0sq, nu0, post = _smyth(s2, dof)
    assert prior.rejected.size == 0 and prior.trend.size == 0
    assert "trend" not in prior.to_json_dict()
    assert prior.prior_dof == pytest.approx(nu0, rel=1e-6)
    assert prior.s0_px**2 == pytest.approx(s0sq[0], rel=1e-6)
    np.testing.assert_allclose(prior.posterior_var_px2, post, rtol=1e-6)
    np.testing.assert_allclose(prior.p_value, st.f.sf(s2 / s0sq, dof, nu0), rtol=1e-6)

    n = 10  # the documented fewest pictures for a trend (two slopes, an intercept, a spread)
    X = rng.normal(size=(n, 2))
    s2, dof = _pictures(rng, n, nu0=6.0, slope=np.array([0.5, -0.3]), X=X)
    prior = moderated_variances(s2, dof, covariates=X)
    s0sq, nu0, post = _smyth(s2, dof, X)
    assert prior.trend.size == 2 and math.isfinite(nu0)
    assert prior.prior_dof == pytest.approx(nu0, rel=1e-6)
    np.testing.assert_allclose(prior.s0sq_px2, s0sq, rtol=1e-6)
    np.testing.assert_allclose(prior.posterior_var_px2, post, rtol=1e-6)
    fewer = moderated_variances(s2[:-1], dof[:-1], covariates=X[:-1])
    assert fewer.trend.size == 0  # below TREND_MIN_PICTURES: one scale
    np.testing.assert_allclose(fewer.posterior_var_px2, _smyth(s2[:-1], dof[:-1])[2], rtol=1e-6)

    s2, dof = np.array([3e-4, 5e-4, 9e-4]), np.array([40.0, 40.0, 90.0])
    np.testing.assert_allclose(moderated_variances(s2, dof).posterior_var_px2,
                               _smyth(s2, dof)[2], rtol=1e-6)  # fmt: skip
    pooled = moderated_variances(s2, dof, pooled=True)
    want = np.sum(dof * s2) / np.sum(dof)
    assert pooled.prior_dof == math.inf and pooled.s0_px**2 == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(pooled.posterior_var_px2, want, rtol=1e-12)
    np.testing.assert_allclose(pooled.p_value, st.chi2.sf(dof * s2 / want, dof), rtol=1e-6)


def test_corner_noise_prior_leaves_out_the_picture_its_test_rejects():
    """A picture 30 times noisier than the rest is rejected, and the prior is the others'."""
    from spherical_calib.calibration.variance import moderated_variances

    rng = np.random.default_rng(22)
    # four pictures pooled, one rejected: the level is the other three's (the fewest the
    # prior is made of)
    s2, dof = np.array([3e-4, 4e-4, 5e-4, 3e-2]), np.array([90.0, 90.0, 190.0, 90.0])
    few = moderated_variances(s2, dof, pooled=True)
    assert few.rejected.tolist() == [3]
    assert few.s0_px**2 == pytest.approx(np.sum(dof[:3] * s2[:3]) / np.sum(dof[:3]), rel=1e-12)
    s2, dof = _pictures(rng, 30)
    s2[7] *= 30.0
    prior = moderated_variances(s2, dof)
    assert prior.rejected.tolist() == [7]
    keep = np.arange(30) != 7
    s0sq, nu0, _ = _smyth(s2[keep], dof[keep])
    assert prior.prior_dof == pytest.approx(nu0, rel=1e-6)
    assert prior.s0_px**2 == pytest.approx(s0sq[0], rel=1e-6)
    np.testing.assert_allclose(prior.posterior_var_px2, (nu0 * s0sq[0] + dof * s2) / (nu0 + dof),
                               rtol=1e-6)  # fmt: skip
    for bad_s2, bad_dof in (([1e-4, 0.0, 2e-4], [40.0, 40.0, 40.0]),
                            ([1e-4, 2e-4, 3e-4], [40.0, 0.0, 40.0])):  # fmt: skip
        with pytest.raises(ValueError, match="positive residual variance and dof"):
            moderated_variances(np.array(bad_s2), np.array(bad_dof))
    moderated_variances(np.array([1e-4, 2e-4, 3e-4]), np.array([1.0, 1.0, 2.0]))  # dof 1 is fine


def test_projected_rows_keep_the_orthogonal_part_exactly():
    """project_rows against the explicit projector onto B's span: the reduced residual and
    Jacobian in an orthonormal basis of it, the orthogonal part's residual sum of squares and
    normal-equation terms; orthogonal_terms weighs each row by 1 / sigma^2."""
    from spherical_calib.calibration.variance import orthogonal_terms, project_rows

    rng = np.random.default_rng(31)
    N, m, d, n = 6, 8, 3, 2
    v, H, B = 0.1 * rng.normal(size=(N, m)), rng.normal(size=(N, m, n)), rng.normal(size=(N, m, d))
    vr, Hr, R, ssr, HtH, Htv = project_rows(v, H, B)
    for k in range(N):
        P = B[k] @ np.linalg.pinv(B[k])  # the projector onto span B_k
        O = np.eye(m) - P
        assert ssr[k] == pytest.approx(v[k] @ O @ v[k], rel=1e-10)
        np.testing.assert_allclose(HtH[k], H[k].T @ O @ H[k], atol=1e-10)
        np.testing.assert_allclose(Htv[k], H[k].T @ O @ v[k], atol=1e-10)
        assert np.linalg.norm(vr[k]) == pytest.approx(np.linalg.norm(P @ v[k]), rel=1e-10)
        np.testing.assert_allclose(Hr[k].T @ Hr[k], H[k].T @ P @ H[k], atol=1e-10)
        np.testing.assert_allclose(R[k].T @ R[k], B[k].T @ B[k], atol=1e-10)
    s2 = rng.uniform(0.5, 2.0, N)
    info, grad, const = orthogonal_terms(ssr, HtH, Htv, s2)
    np.testing.assert_allclose(info, np.einsum("k,kab->ab", 1 / s2, HtH), rtol=1e-12)
    np.testing.assert_allclose(grad, np.einsum("k,ka->a", 1 / s2, Htv), rtol=1e-12)
    assert const == pytest.approx(float(np.sum(ssr / s2)), rel=1e-12)


def test_deletion_estimates_are_the_refits_without_the_row_to_first_order():
    """leave_one_out's one-step estimate of each row's variances against the REML refit
    without that row: its error is a small part (below half) of the change the deletion
    makes."""
    from spherical_calib.calibration.variance import leave_one_out

    rng = np.random.default_rng(32)
    v, H, V0, C = _rows(rng, n_rows=60)
    names, required = ("coherent", "white"), np.array([False, True])
    rows = Rows(v, H, V0, C, names, required, np.zeros((2, 2)), np.zeros(2))
    fit = reml(rows, np.array([0.5, 1.0]))
    assert np.all(fit.active)
    loo = leave_one_out(rows, fit)
    errors, changes = [], []
    for k in (0, 17, 42):
        keep = np.arange(60) != k
        sub = Rows(v[keep], H[keep], V0[keep], C[:, keep], names, required, np.zeros((2, 2)),
                   np.zeros(2))  # fmt: skip
        exact = reml(sub, fit.theta).theta
        errors.append(np.abs(loo[k] - exact))
        changes.append(np.abs(fit.theta - exact))
    # (measured: 7-29% for the coherent term, 0.2-4% for the white noise)
    assert np.all(np.array(errors) < 0.5 * np.array(changes))


def test_row_statistics_of_iid_rows_have_the_residual_dof():
    """One variance estimated from N m iid residuals on n unknowns: every row's statistic
    against a shift in all m directions, fitted or predicted, is exactly F(m, N m - n)
    (Cochran); Satterthwaite's nu, which holds the leverages fixed, is within 15% of it (here
    up to 12%, at the rows of most leverage), with theta or each row's deletion estimate;
    with the variance known it is inf."""
    from spherical_calib.calibration.variance import leave_one_out, row_statistics

    rng = np.random.default_rng(41)
    N, m, n, extra = 40, 3, 2, 5
    H = rng.normal(size=(N + extra, m, n))
    v = 0.7 * rng.normal(size=(N + extra, m))

    def rows_of(sl):
        k = len(v[sl])
        return Rows(v[sl], H[sl], np.zeros((k, m, m)), np.broadcast_to(np.eye(m), (1, k, m, m)),
                    ("white",), np.array([True]), np.zeros((n, n)), np.zeros(n))  # fmt: skip

    rows, others = rows_of(slice(0, N)), rows_of(slice(N, None))
    fit = reml(rows, np.array([1.0]))
    A = [np.broadcast_to(np.eye(m), (N + extra, m, m))]
    for theta_rows in (None, leave_one_out(rows, fit)):
        rs = row_statistics(rows, fit.theta, A, others=others, theta_rows=theta_rows,
                            theta_covariance=fit.covariance)  # fmt: skip
        np.testing.assert_allclose(rs.dof[0], N * m - n, rtol=0.15)
    # each row's deletion estimate against the refit without it (one variance: the row's
    # share of the residual dof and sum of squares)
    loo1 = leave_one_out(rows, fit)[:, 0]
    for k in (0, 7):
        keep = np.arange(N) != k
        exact = reml(Rows(v[:N][keep], H[:N][keep], np.zeros((N - 1, m, m)),
                          np.broadcast_to(np.eye(m), (1, N - 1, m, m)), ("white",),
                          np.array([True]), np.zeros((n, n)), np.zeros(n)),
                     fit.theta).theta[0]  # fmt: skip
        assert abs(loo1[k] - exact) < 0.5 * abs(fit.theta[0] - exact)
    known = row_statistics(rows, fit.theta, A, others=others)
    assert np.all(np.isinf(known.dof[0]))
    # the statistics themselves, r^T Q^-1 r: a predicted row's Q = V + h (h = H N^-1 H^T), a
    # fitted row's V - h; with each fitted row's own (deletion) variance theta_k, the stacked
    # residual (I - P) y with y's covariance theta_k I has covariance theta_k (I - P), P the
    # fit's projection, so Q_k = (theta_k / theta) (theta I - h_k)
    theta = fit.theta[0]
    Ni = np.linalg.inv(np.einsum("kma,kmb->ab", H[:N], H[:N]) / theta)
    h = H @ Ni @ np.swapaxes(H, -1, -2)
    loo = leave_one_out(rows, fit)[:, 0]
    deleted = row_statistics(rows, fit.theta, A, others=others, theta_rows=loo[:, None])
    for k in (0, 7, N - 1):
        Q = theta * np.eye(m) - h[k]
        assert known.statistic[0][k] == pytest.approx(v[k] @ np.linalg.solve(Q, v[k]), rel=1e-9)
        Qk = loo[k] / theta * Q
        assert deleted.statistic[0][k] == pytest.approx(v[k] @ np.linalg.solve(Qk, v[k]),
                                                        rel=1e-9)  # fmt: skip
    for k in (N, N + 2):
        Q = theta * np.eye(m) + h[k]
        assert known.statistic[0][k] == pytest.approx(v[k] @ np.linalg.solve(Q, v[k]), rel=1e-9)
