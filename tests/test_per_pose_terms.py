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

import json
import math

import numpy as np
import pytest
import scipy.stats as st
from test_noise_model import _one_way, _predict_new_group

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


@pytest.mark.slow
def test_a_dropped_term_keeps_predictions_honest_with_its_uncertainty_counted():
    """Six groups with a group variance 0.3 (against 1 within): REML estimates it above 0 in
    most data sets, and the test drops it in about 60% of them (the data do not show it). A
    new group predicted by the fit, its chi2 / 6 against F(6, nu): where the test dropped the
    term, holding it at 0 with its uncertainty counted (the rule) rejects 4.9% at 5% (1500
    draws: within 3 SE), and the same predictions with its Cov(theta) row 0 (removed
    outright) 6.6%: the paired difference is at least 1% (every prediction the rule rejects,
    the removed one rejects too)."""
    rng = np.random.default_rng(11)
    g, m, reps = 6, 6, 1500
    one = np.ones((m, m))
    dS = np.stack([one, np.eye(m)])[:, None]
    rule, removed = [], []
    for _ in range(reps):
        _, rows = _one_way(rng, g, m, 0.3, 1.0)
        fit = select(rows, np.array([0.3, 1.0]))
        dropped = not fit.active[0] and reml(rows, np.array([0.3, 1.0])).active[0]
        stat, S = _predict_new_group(rng, rows, fit, 0.3)
        if not dropped:
            continue
        gone = reml(rows, fit.theta, active=np.array([False, True]))
        assert np.all(gone.covariance[0] == 0.0) and fit.covariance[0, 0] > 0
        rule.append(stats.f_sf(stat, m, prediction_dof(S[None], dS, fit.covariance)[0]))
        removed.append(stats.f_sf(stat, m, prediction_dof(S[None], dS, gone.covariance)[0]))
    rule, removed = np.array(rule) < 0.05, np.array(removed) < 0.05
    assert 0.45 < rule.size / reps < 0.75, rule.size
    se = math.sqrt(0.05 * 0.95 / rule.size)
    assert abs(np.mean(rule) - 0.05) < 3 * se, np.mean(rule)
    assert np.all(removed[rule]) and np.mean(removed) - np.mean(rule) >= 0.01, np.mean(removed)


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
    term is supported, and its stated 95% interval holds the truth in >= 95% of the 40 (the
    issue's target; 39 of 40 here, 97.5% of 400 over 200 devices in the benchmark; the
    symmetric sigma (1 -+ 1.96 p) held it in 95.3% of those, its misses the low estimates)."""
    s = pose_level_terms(20, math.radians(0.01), seed=0)
    assert np.all(s.joint_sigma > 0)
    assert np.mean(s.found_within_precision()) >= 0.95


def test_joint_noise_at_the_pose_level_is_found_small():
    """Three devices with 0.01° of joint noise: both terms supported, each within 3 stated
    precisions of the truth, and the held-out poses (whose readings are as noisy) predicted
    at chi2/6 within 4 SE (0.27 for 48 rows) of 1."""
    s = pose_level_terms(3, math.radians(0.01), seed=2)
    assert np.all(s.joint_sigma > 0)
    assert np.all(s.found_within_precision(0.9973)), (np.degrees(s.joint_sigma), s.joint_precision)
    assert abs(np.mean(s.holdout_equivalent) - 1.0) < 0.27, np.mean(s.holdout_equivalent)


# ---- what the result, the summary and the report say ------------------------------------------
@pytest.fixture(scope="module")
def joint_noise_result():
    """A pose-level five-bar whose readings carry 0.01° per joint, and a clean one."""
    from spherical_calib.calibration import prepare
    from spherical_calib.calibration.solve import solve
    from spherical_calib.kinematics.scene import workspace_grid
    from spherical_calib.measurements import Observations
    from spherical_calib.simulation import add_pose_noise, random_device

    out = []
    for sigma_q in (math.radians(0.01), 0.0):
        rng = np.random.default_rng([7, 29])
        device = random_device(rng, scene_jitter=0.03)
        q = workspace_grid(8, 40.0)
        T = add_pose_noise(device.T_cam_target(q + rng.normal(0, sigma_q, q.shape)), 2e-5, 1e-4,
                           rng)  # fmt: skip
        problem = prepare(Observations.from_arrays(q, T, 2e-5, 1e-4), device.model)
        out.append(solve(problem, "factor-graph"))
    return out


def test_result_json_states_each_term_with_its_test(joint_noise_result):
    """SPEC §11: every term with name, kind, sigma, unit, supported, lr_statistic, p_value;
    the p-value the mixture's of the statistic; supported exactly where p < 1% / 4; a term
    not supported has sigma 0; the file reads back."""
    from spherical_calib.kinematics.per_pose import PerPoseError

    noisy, clean = joint_noise_result
    for res, want in ((noisy, {"q1", "q5"}), (clean, set())):
        data = res.to_json_dict()["per_pose_error"]
        terms = data["terms"]
        assert [t["name"] for t in terms] == ["q1", "q5", "platform translation",
                                              "platform rotation"]  # fmt: skip
        for t in terms:
            assert {"name", "kind", "sigma", "unit", "supported", "lr_statistic",
                    "p_value"} <= set(t)  # fmt: skip
            assert t["p_value"] == pytest.approx(float(boundary_p_value(t["lr_statistic"])))
            assert t["supported"] == (t["p_value"] < 0.0025)
            if not t["supported"]:
                assert t["sigma"] == 0.0
        assert {t["name"] for t in terms if t["supported"]} == want
        assert data["test_size"] == {"each": 0.0025, "family": 0.01}
        back = PerPoseError.from_json_dict(data, ("q1", "q5"))
        assert back.tests == res.per_pose_error.tests
        assert back.to_json_dict()["terms"] == terms
    noise = noisy.info["noise_model"]["components"]
    assert all("p_value" in c and "supported" in c for c in noise if "reading" in c["name"])


def test_the_summary_and_the_report_state_each_term_with_its_test(joint_noise_result):
    from spherical_calib.report.html import build_report
    from spherical_calib.report.text import result_summary

    noisy, clean = joint_noise_result
    text = result_summary(noisy)
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("q1 reading"))
    lr, p = noisy.per_pose_error.tests["q1"]
    assert f"{lr:.3g}" in line and f"{p:.2g}" in line and "supported at 1%" in line
    assert "not supported" in next(ln for ln in text.splitlines()
                                   if ln.strip().startswith("platform rotation"))  # fmt: skip
    described = clean.per_pose_error.describe()
    assert described.startswith("per-pose error none found")
    assert "not supported at 1%: q1 reading (LR" in described
    html = build_report(json.loads(json.dumps(noisy.to_json_dict())))
    assert "Per-pose error terms" in html and "supported at 1%" in html
    assert f"{lr:.3g}" in html


def test_compare_columns_stay_apart_and_units_follow_the_size():
    from types import SimpleNamespace

    from spherical_calib.comparison import Comparison
    from spherical_calib.report.text import format_quantity, unit_for

    assert unit_for(5e-4, True) == (1e6, "µm") and unit_for(0.2, True)[1] == "mm"
    assert unit_for(math.radians(179), False)[1] == "°"
    assert unit_for(math.radians(0.5), False)[1] == "arcmin"
    assert unit_for(math.radians(1e-3), False)[1] == "arcsec"
    assert format_quantity(math.radians(179.0), False, math.radians(0.2)) == "+179 ± 0.2 °"
    par = SimpleNamespace(name="da2", difference=6.5282e-4, is_length=True, sigma=1e-6,
                          z=652.82, w=3281.02)  # fmt: skip
    pose = SimpleNamespace(name="T_cam_base", translation_m=0.25, translation_sigma_m=1e-5,
                           rotation_rad=math.radians(179.0), rotation_sigma_rad=1e-5)  # fmt: skip
    c = SimpleNamespace(a=SimpleNamespace(label="A"), b=SimpleNamespace(label="B"),
                        mechanism_name="five-bar", interpretation="", tests={},
                        parameters=[par], not_compared={}, poses=[pose], workspace=None,
                        tolerances=[])  # fmt: skip
    lines = Comparison.table(c).splitlines()
    row = next(ln for ln in lines if ln.startswith("da2"))
    assert row.split()[-2:] == ["+652.82", "+3281.02"]
    moved = next(ln for ln in lines if ln.startswith("T_cam_base"))
    assert "250 ± 0.01 mm" in moved and "179 ± 0.00057 °" in moved and "arcsec" not in moved


@pytest.mark.slow
def test_the_demo_reports_no_term_for_its_clean_device_and_finds_joint_noise(tmp_path):
    """The demo's own device (seed 0, 8 x 8 pictures) has exact readings: no term supported
    (before, "q5 reading 0.655 arcsec ± 48%"). With ``--joint-noise-deg 0.003`` (6 x 6
    pictures) both reading terms are supported, within 3 stated precisions of 0.003°, and the
    demo's table says so."""
    from spherical_calib.cli.main import main
    from spherical_calib.workflow import demo_table, run_demo

    clean = run_demo(tmp_path / "clean", n_holdout=4, progress=False, log=lambda *a: None)
    ppe = clean.factor_graph.per_pose_error
    assert ppe.estimated == () and len(ppe.tests) == 4, ppe.describe()
    assert "none found" in demo_table(clean)
    assert main(["demo", str(tmp_path / "noisy"), "--grid", "6", "--holdout", "4",
                 "--joint-noise-deg", "0.003", "-q"]) == 0  # fmt: skip
    data = json.loads((tmp_path / "noisy" / "result.json").read_text())
    terms = {t["name"]: t for t in data["per_pose_error"]["terms"]}
    for j in ("q1", "q5"):
        t = terms[j]
        assert t["supported"], t
        assert abs(t["sigma"] - math.radians(0.003)) < 3 * t["relative_precision"] * t["sigma"]
    assert "supported at 1%" in (tmp_path / "noisy" / "report.html").read_text()


def test_simulate_draws_joint_noise_and_refuses_a_bad_one(tmp_path, capsys):
    """``--joint-noise-deg``: the pictures show joints off the readings by about that much
    (truth.json's true joints against joints.csv's); a negative one is bad input."""
    from spherical_calib.cli.main import main

    root = tmp_path / "sim"
    assert main(["simulate", str(root), "--grid", "3", "--joint-noise-deg", "0.01", "-q"]) == 0
    truth = json.loads((root / "truth.json").read_text())
    d = np.array([np.subtract(p["joints_true"], [p["q1"], p["q5"]]) for p in truth["pictures"]])
    assert d.shape == (9, 2) and 0.003 < np.degrees(np.std(d)) < 0.02, np.degrees(d)
    assert main(["simulate", str(tmp_path / "bad"), "--joint-noise-deg", "-1"]) == 2
    assert "--joint-noise-deg" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_the_report_shows_each_pictures_fit_beside_its_prediction():
    """Item 3: per picture, the fit's corner RMS (sqrt(ssr / 2M)) and how well the others
    predict it (its pose test / 6), with the explanation of which one measures the
    calibration; a picture its test rejects is marked."""
    from spherical_calib.report.sections import Context, build_fit_prediction

    ssr, n = [8.0, 50.0, 18.0], [100, 100, 50]
    result = {
        "mechanism": {"kind": "known poses", "name": "robot"},
        "outliers": [],
        "per_pose_error": {"terms": [{"name": "platform translation", "sigma": 6e-4}]},
        "info": {"level": "corner", "picture_ssr_px2": ssr, "picture_n_corners": n,
                 "picture_sigma_px": [0.2, 0.5, 0.4], "rows": {"image": ["a", "b", "c"]},
                 "row_tests": {"tests": [{"name": "pose"}, {"name": "corners"}],
                               "statistic": [[3.0, 1.0], [30.0, 1.0], [6.6, 1.0]],
                               "threshold": [[25.0, 9.0], [25.0, 9.0], [25.0, 9.0]]}},
    }  # fmt: skip
    d = build_fit_prediction(Context.of(result))
    rms = [row[2] for row in d["rows"]]
    assert rms == [f"{math.sqrt(s / (2 * m)):.3f}" for s, m in zip(ssr, n, strict=True)]
    assert [row[4]["text"] for row in d["rows"]] == ["0.5", "5", "1.1"]
    assert d["rows"][1][4]["cls"] == "bad" and d["rows"][0][4]["cls"] == ""
    assert [row[0] for row in d["rows"]] == ["a", "b", "c"]
    assert d["fit_rms"] == f"{math.sqrt(76 / 500):.3f}" and d["predictive"] == "2.2"
    assert d["has_per_pose"]


def test_a_terms_stated_interval_is_satterthwaites(joint_noise_result):
    """Each estimated sigma's 95% interval is Satterthwaite's: sigma sqrt(nu / chi2_nu(0.975))
    .. sigma sqrt(nu / chi2_nu(0.025)), nu = 1 / (2 p^2), p its relative precision, the
    quantiles scipy's (the package's cube-root approximation within 0.2% at these nu): in
    result.json, the summary's table, the description and the report; a term held at 0 has
    none."""
    from spherical_calib.report.html import build_report
    from spherical_calib.report.text import result_summary

    noisy, _ = joint_noise_result
    ppe = noisy.per_pose_error
    terms = {t["name"]: t for t in noisy.to_json_dict()["per_pose_error"]["terms"]}
    for j in ("q1", "q5"):
        s, p = terms[j]["sigma"], terms[j]["relative_precision"]
        nu = 1 / (2 * p**2)
        assert nu > 12
        exact = [s * math.sqrt(nu / st.chi2.ppf(q, nu)) for q in (0.975, 0.025)]
        np.testing.assert_allclose(terms[j]["interval_95"], exact, rtol=2e-3)
        lo, hi = (math.degrees(v) for v in terms[j]["interval_95"])  # 0.01°: in degrees
        want = f"{lo:.3g}–{hi:.3g}°"
        assert f"(95% {want}; LR" in ppe.describe()
        line = next(ln for ln in result_summary(noisy).splitlines()
                    if ln.strip().startswith(f"{j} reading"))  # fmt: skip
        assert want in line
        assert f"(95% {want})" in build_report(json.loads(json.dumps(noisy.to_json_dict())))
    assert "interval_95" not in terms["platform rotation"]
    assert ppe.interval("platform rotation") is None
    lo50, hi50 = ppe.interval("q1", 0.5)
    lo, hi = ppe.interval("q1")
    assert lo < lo50 < ppe.joint_sigma[0] < hi50 < hi
