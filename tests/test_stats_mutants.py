"""The distribution functions against scipy over the inputs each branch serves (the mutants of
``scripts/mutation.py`` that survived test_noise_model's checks): single quantiles and
batches with repeated or distinct triples, d1 above d2, every regime of d2, the closed-form
chi-square tails, the polygamma functions at both ends, and the edge values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.special as sp
import scipy.stats as st

from spherical_calib import stats

D1 = (1, 2, 3, 6, 7, 40)
D2 = (0.7, 3.0, 29.0, 31.0, 200.0, 1e5, 2e6, np.inf)


def _f_isf(p, d1, d2):
    """scipy's F quantile; chi2(d1) / d1's beyond F_AS_CHI2_DOF, as documented."""
    return st.chi2.isf(p, d1) / d1 if d2 > stats.F_AS_CHI2_DOF else st.f.isf(p, d1, d2)


@pytest.mark.parametrize("d1", D1)
def test_single_f_quantiles_against_scipy(d1):
    """One (p, d1, d2) at a time (the remembered single-triple path), d1 above d2 included."""
    for d2 in D2:
        for p in (0.5, 0.95, 0.999):
            got = float(stats.f_quantile(p, d1, d2)[0])
            assert got == pytest.approx(_f_isf(1 - p, d1, d2), rel=1e-6), (p, d1, d2)


def test_batched_f_quantiles_repeated_and_distinct_against_scipy():
    """A batch with repeated triples (computed once each) and one of distinct triples."""
    d1 = np.array([6, 6, 1, 40, 6, 3, 3, 1])
    d2 = np.array([12.0, 12.0, 400.0, 5.0, np.inf, 2.5, 2.5, 400.0])
    want = np.array([_f_isf(0.01, a, b) for a, b in zip(d1, d2, strict=True)])
    np.testing.assert_allclose(stats.f_quantile(0.99, d1, d2), want, rtol=1e-7)
    distinct = np.array([3.0, 17.0, 45.0, 700.0])
    want = np.array([_f_isf(0.05, 7, b) for b in distinct])
    np.testing.assert_allclose(stats.f_quantile(0.95, 7, distinct), want, rtol=1e-7)
    # the chi2 quantile keeps the shape of its dof: a number for a number
    assert np.ndim(stats.chi2_quantile(6, 0.99)) == 0
    assert stats.chi2_quantile([1, 6], 0.99).shape == (2,)
    np.testing.assert_allclose(stats.chi2_quantile([1, 6, 51], 0.9),
                               st.chi2.ppf(0.9, [1, 6, 51]), rtol=1e-9)  # fmt: skip


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 6, 7, 12, 51, 1000, 1001])
def test_chi2_survival_closed_forms_against_scipy(k):
    """Both parities, from the bulk to a far tail (relative accuracy there)."""
    x = k * np.array([1e-3, 0.3, 1.0, 2.0, 4.0]) + np.array([0, 0, 0, 0, 60.0])
    np.testing.assert_allclose(stats.chi2_sf(x, k), st.chi2.sf(x, k), rtol=1e-9)
    assert stats.chi2_sf(0.0, k)[()] == pytest.approx(1.0, abs=1e-12)


def test_polygamma_functions_at_both_ends():
    x = np.array([1e-3, 0.05, 0.5, 1.0, 7.9, 8.0, 8.1, 30.0, 1e4])
    # digamma's stated accuracy: error below 1e-12 (the series at x >= 8 is 3e-13 off)
    np.testing.assert_allclose(stats.digamma(x), sp.digamma(x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(stats.trigamma(x), sp.polygamma(1, x), rtol=1e-9)
    for v in (0.2, 3.0, 7.5, 9.0, 50.0):
        assert stats._tetragamma(v) == pytest.approx(float(sp.polygamma(2, v)), rel=1e-8)
    # Newton's root to 1e-9 wherever it runs (a stop on the step's size relative to x, not
    # absolute, matters where x is small); the closed forms beyond within their 2e-7
    for y in (2e-6, 1e-3, 0.4, 1.0, 10.0, 1e3, 1e5, 1e6, 5e6, 9e6):
        x = stats.trigamma_inverse(y)
        assert float(sp.polygamma(1, x)) == pytest.approx(y, rel=1e-9), y
    for y in (1e-8, 5e-7, 2e7, 1e9):
        x = stats.trigamma_inverse(y)
        assert float(sp.polygamma(1, x)) == pytest.approx(y, rel=2e-7), y
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="y > 0"):
            stats.trigamma_inverse(bad)


def test_incomplete_beta_on_both_sides_of_its_flip():
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0.2, 300, 200), rng.uniform(0.2, 300, 200)
    x = np.clip((a + 1) / (a + b + 2) * rng.uniform(0.5, 1.5, 200), 0, 1)
    np.testing.assert_allclose(stats.betainc(a, b, x), sp.betainc(a, b, x), rtol=1e-9, atol=1e-14)
    ends = stats.betainc([2.0, 2.0, 0.5], [3.0, 3.0, 0.5], [0.0, 1.0, 0.5])
    np.testing.assert_allclose(ends, [0.0, 1.0, 0.5], atol=1e-13)


def test_f_survival_edges_and_paths():
    """x <= 0 is 1, x = inf is 0; an even d1 beyond the finite sum's range and an odd d1 take
    the continued fraction; d2 beyond F_AS_CHI2_DOF is chi2(d1) / d1."""
    assert np.all(stats.f_sf([-1.0, 0.0], 6, 10.0) == 1.0)
    assert stats.f_sf(np.inf, 6, 10.0)[()] == 0.0
    for d1, d2 in ((2002, 50.0), (7, 13.0), (6, 3e6), (1, 2e6)):
        x = _f_isf(np.array([0.3, 1e-4]), d1, d2)
        np.testing.assert_allclose(stats.f_sf(x, d1, d2), [0.3, 1e-4], rtol=1e-6)
    assert stats.f_sf(np.ones((2, 3)), 6, [[5.0], [50.0]]).shape == (2, 3)


def test_f_as_chi2_edges():
    """0 stays 0 (P = 1), a far tail (P below 1e-300) and d2 = inf stay x."""
    got = stats.f_as_chi2([0.0, 1e80, 2.0, 2.0, 1e9], 6, [10.0, 10.0, np.inf, 40.0, 10.0])
    want = st.chi2.isf(st.f.sf([2.0, 1e9], 6, [40.0, 10.0]), 6) / 6
    np.testing.assert_allclose(got, [0.0, 1e80, 2.0, *want], rtol=1e-8)


def test_normal_upper_quantile_beyond_the_standard_librarys_range():
    log_p = np.array([-0.7, -10.0, -600.0, -750.0, -5000.0])
    want = -sp.ndtri_exp(log_p)
    np.testing.assert_allclose(stats._normal_upper_quantile(log_p), want, rtol=2e-3)


def test_dof_range_text():
    assert stats.dof_range_text([35.04, 51.2]) == "35–51.2"
    assert stats.dof_range_text([12.0, 12.0]) == "12"
    assert stats.dof_range_text([7.0, np.inf]) == "7–inf"
    assert stats.dof_range_text([np.inf]) == "inf"
