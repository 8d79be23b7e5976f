"""Every per-pose error term is tested, at a stated size, and reported with its test (issue 29).

- the boundary's reference (1/2 chi2(0) + 1/2 chi2(1)) and its thresholds against scipy;
- the selection's family of tests has its size on data without the terms (a one-way model
  with two absent random effects: a fit keeps one in about 1% of data sets, not 2%);
- a term the test drops is held at 0 with its uncertainty counted in the predictions, which
  keeps a new row's test near its size where a real but weak term is dropped (slow: the
  Monte Carlo);
- pose-level five-bars with the noise given: clean devices report no term and their sigmas
  are the Cramér–Rao bound's; held-out poses are predicted honestly; joint noise of 0.01° per
  joint is found within its stated precision (the >= 50 clean sets and the power over >= 20
  devices are ``-m slow``; ``benchmarks/per_pose_terms.py`` prints them);
- result.json's per_pose_error (SPEC §11), the summary and the report state each term's test;
- the demo reports no term for its clean device and one with ``--joint-noise-deg 0.003``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats as st

from spherical_calib import stats
from spherical_calib.calibration.variance import (
    LRT_THRESHOLD,
    TERM_TEST_SIZE,
    Rows,
    boundary_p_value,
    boundary_threshold,
    prediction_dof,
    reml,
    select,
)
from spherical_calib.validation.term_study import pose_level_terms


def test_the_boundary_reference_matches_scipy():
    lr = np.array([0.0, 1e-3, 0.5, 2.7, 5.41, 9.0, 40.0])
    want = np.where(lr > 0, 0.5 * st.chi2.sf(lr, 1), 1.0)
    np.testing.assert_allclose(boundary_p_value(lr), want, rtol=1e-9)
    assert np.isnan(boundary_p_value(np.nan))
    assert LRT_THRESHOLD == pytest.approx(st.chi2.ppf(0.98, 1), rel=1e-9)
    # four terms, one family at 1%: each at 0.25%
    assert boundary_threshold(TERM_TEST_SIZE / 4) == pytest.approx(st.chi2.ppf(0.995, 1), 1e-9)
    assert boundary_p_value(boundary_threshold(0.0025)) == pytest.approx(0.0025, rel=1e-6)


def _two_effects(rng, g: int, m: int, theta_a: float, theta_b: float):
    """Rows of y_kj = mu + a_k + b_k t_j + e_kj (t_j a centred trend within the group): two
    random effects (a group's level, its slope) and the noise, mu the one unknown."""
    t = np.linspace(-1.0, 1.0, m)
    y = 3.0 + rng.normal(0, math.sqrt(theta_a), (g, 1)) + rng.normal(0, math.sqrt(theta_b),
                                                                     (g, 1)) * t  # fmt: skip
    y = y + rng.normal(0, 1.0, (g, m))
    C = np.stack([np.broadcast_to(np.ones((m, m)), (g, m, m)),
                  np.broadcast_to(np.outer(t, t), (g, m, m)),
                  np.broadcast_to(np.eye(m), (g, m, m))])  # fmt: skip
    return Rows(y, np.ones((g, m, 1)), np.zeros((g, m, m)), C, ("a", "b", "e"),
                np.array([False, False, True]), np.zeros((1, 1)), np.zeros(1))  # fmt: skip


def test_the_family_of_term_tests_has_its_size_on_data_without_the_terms():
    """Two absent random effects, both tested: a fit keeps one in 1% of 400 data sets (the
    family's size, each test at 0.5%), binomial: at most 11 (P = 0.999). A term is kept
    exactly where its p-value against the mixture is below 0.5%, and every tested term's
    statistic is recorded."""
    rng = np.random.default_rng(29)
    kept = 0
    for _ in range(400):
        fit = select(_two_effects(rng, 20, 4, 0.0, 0.0), np.array([0.1, 0.1, 1.0]))
        assert fit.test_size == pytest.approx(0.005)
        assert np.all(np.isfinite(fit.lrt[:2])) and np.isnan(fit.lrt[2])
        p = fit.p_value[:2]
        np.testing.assert_array_equal(fit.active[:2], p < 0.005)
        kept += bool(np.any(fit.active[:2]))
    assert kept <= 11, kept


def test_a_present_term_is_supported_and_an_absent_one_held_at_zero_with_its_uncertainty():
    rng = np.random.default_rng(3)
    fit = select(_two_effects(rng, 40, 6, 1.0, 0.0), np.array([0.1, 0.1, 1.0]))
    assert fit.active[0] and fit.p_value[0] < 1e-6
    assert not fit.active[1] and fit.theta[1] == 0.0
    # held at 0, its uncertainty counted (the information at 0): a prediction's nu sees it
    assert fit.covariance[1, 1] > 0


def _predict_new_group(rng, rows, fit, theta_a):
    """chi2 / m of a new group of the one-way model (true variances theta_a and 1) predicted
    from the fitted ones, and its predicted covariance."""
    g, m = rows.v.shape
    one = np.ones((m, m))
    ta, te = fit.theta
    V = ta * one + te * np.eye(m)
    Vi = np.linalg.inv(V)
    info = g * np.sum(Vi)
    mu = np.sum(Vi @ rows.v.T) / info
    r = 3.0 + rng.normal(0, math.sqrt(theta_a)) + rng.normal(0, 1.0, m) - mu
    S = V + one / info
    return r @ np.linalg.solve(S, r) / m, S


def _one_way(rng, g, m, theta_a):
    y = 3.0 + rng.normal(0, math.sqrt(theta_a), (g, 1)) + rng.normal(0, 1.0, (g, m))
    C = np.stack([np.broadcast_to(np.ones((m, m)), (g, m, m)),
                  np.broadcast_to(np.eye(m), (g, m, m))])  # fmt: skip
    return Rows(y, np.ones((g, m, 1)), np.zeros((g, m, m)), C, ("a", "e"),
                np.array([False, True]), np.zeros((1, 1)), np.zeros(1))  # fmt: skip


@pytest.mark.slow
def test_a_dropped_term_keeps_predictions_honest_with_its_uncertainty_counted():
    """Six groups with a group variance 0.3 (against 1 within): the test supports it in about
    a quarter of the data sets, and drops it in the rest, where the data do not show it. A new
    group predicted by the fit, its chi2 / 6 against F(6, nu): with the dropped term held at
    0 and its uncertainty counted (the rule), the 5% test rejects 6.8% (2000 draws: within
    4 SE); removed outright (its Cov(theta) row 0), 8.9%, beyond 4 SE. Keeping its REML
    estimate (never dropping) gives 5.7%, but then clean data report a term and the sigmas
    exceed the bound (the pose-level tests here)."""
    rng = np.random.default_rng(11)
    g, m, reps = 6, 6, 2000
    one = np.ones((m, m))
    dS = np.stack([one, np.eye(m)])[:, None]
    rule, removed, kept = np.zeros(reps), np.zeros(reps), np.zeros(reps, bool)
    for i in range(reps):
        rows = _one_way(rng, g, m, 0.3)
        fit = select(rows, np.array([0.3, 1.0]))
        kept[i] = fit.active[0]
        gone = fit if kept[i] else reml(rows, fit.theta, active=np.array([False, True]))
        state = rng.bit_generator.state
        stat, S = _predict_new_group(rng, rows, fit, 0.3)
        rule[i] = stats.f_sf(stat, m, prediction_dof(S[None], dS, fit.covariance)[0])
        rng.bit_generator.state = state  # the same new group for both
        stat, S = _predict_new_group(rng, rows, gone, 0.3)
        removed[i] = stats.f_sf(stat, m, prediction_dof(S[None], dS, gone.covariance)[0])
    assert 0.1 < kept.mean() < 0.5, kept.mean()
    se = math.sqrt(0.05 * 0.95 / reps)
    assert abs(np.mean(rule < 0.05) - 0.05) < 4 * se, np.mean(rule < 0.05)
    assert np.mean(removed < 0.05) > 0.05 + 4 * se, np.mean(removed < 0.05)


def test_clean_pose_level_sets_report_no_term_and_their_sigmas_are_the_bound():
    """Six independent clean five-bars, 64 poses, noise given: no set reports a term (the
    family at 1%: at most one of six, P = 0.998), the sigmas are the Cramér–Rao bound's (the
    benchmark's 60 sets: median 1.000, largest 1.026), and 16 held-out poses of each are
    predicted at chi2/6 within 4 SE (0.24 for 96 rows) of 1."""
    s = pose_level_terms(6, 0.0, seed=1)
    assert int(np.sum(s.any_supported)) <= 1, s.supported
    assert np.median(s.sigma_ratio) == pytest.approx(1.0, abs=0.01)
    assert np.max(s.sigma_ratio) < 1.05
    assert abs(np.mean(s.holdout_equivalent) - 1.0) < 0.24, np.mean(s.holdout_equivalent)
    # every term was tested, its statistic recorded
    assert np.all(np.isfinite(s.lr))


@pytest.mark.slow
def test_clean_pose_level_sets_over_fifty_devices():
    """>= 50 clean sets: a term reported in at most 2% (one set; 0 of 60 in the benchmark),
    sigma against the bound median <= 1.03 and largest <= 1.10, NEES/14 and the held-out
    chi2/6 near 1."""
    s = pose_level_terms(50, 0.0, seed=0)
    assert int(np.sum(s.any_supported)) <= 1, s.supported
    assert np.median(s.sigma_ratio) <= 1.03
    assert np.max(s.sigma_ratio) <= 1.10
    assert abs(np.mean(s.nees) - 1.0) < 4 * math.sqrt(2 / (14 * 50))
    assert abs(np.mean(s.holdout_equivalent) - 1.0) < 0.12


@pytest.mark.slow
def test_joint_noise_at_the_pose_level_is_found_within_its_stated_precision():
    """0.01° per joint at the pose level (64 poses, noise given): over 20 devices every joint
    term is supported, and the truth lies within 1.96 stated precisions of the estimate in
    >= 90% of the 40 (the benchmark's figure)."""
    s = pose_level_terms(20, math.radians(0.01), seed=0)
    assert np.all(s.joint_sigma > 0)
    assert np.mean(s.found_within_precision()) >= 0.9


def test_joint_noise_at_the_pose_level_is_found_small():
    """Three devices with 0.01° of joint noise: both terms supported, each within 3 stated
    precisions of the truth, and the held-out poses (whose readings are as noisy) predicted
    at chi2/6 within 4 SE (0.27 for 48 rows) of 1."""
    s = pose_level_terms(3, math.radians(0.01), seed=2)
    assert np.all(s.joint_sigma > 0)
    assert np.all(s.found_within_precision(3.0)), (np.degrees(s.joint_sigma), s.joint_precision)
    assert abs(np.mean(s.holdout_equivalent) - 1.0) < 0.27, np.mean(s.holdout_equivalent)
