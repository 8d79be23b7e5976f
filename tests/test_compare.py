"""``compare`` (SPEC §7): two or more calibrations of one device, against their uncertainty.

- The statistics against closed forms (scipy, an explicit weighted least-squares fit).
- Simulated devices (:mod:`spherical_calib.validation.compare_study`; every draw a new device,
  placement, poses and PnP-like noise at the demo's level): the same device twice is called
  consistent at the nominal rate, a 10 µm change of da2 is found and named first, a moved
  camera is a moved camera with the device consistent. The default run is small; the big runs
  are ``slow``. ``benchmarks/compare.py`` prints the rates over many draws.
- Real data: the real positioner's two checkerboard halves are consistent.
- The command line: SPEC §7's JSON, the report, exit 2 on bad input.
"""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from spherical_calib.cli.main import main
from spherical_calib.comparison import (
    RANK_RTOL,
    block_test,
    compare,
    compare_series,
    pose_difference,
)
from spherical_calib.exceptions import InputError
from spherical_calib.io.result_json import dumps_json, validate_result, write_json
from spherical_calib.kinematics.lie import make_pose, pose_inverse, so3_exp
from spherical_calib.report.compare import build_compare_report
from spherical_calib.validation.compare_study import draw_pair, study

DATA = Path(__file__).parent / "data" / "real_positioner"
#: Two-sided 99.9% critical value of the one-sample Kolmogorov-Smirnov distance, times sqrt(n).
KS_999 = 1.949


def binomial_max(n: int, p: float, alpha: float = 1e-3) -> int:
    """The largest count k with P(Bin(n, p) > k) >= alpha: more than k has chance < alpha."""
    return int(stats.binom.ppf(1.0 - alpha, n, p))


def binomial_min(n: int, p: float, alpha: float = 1e-3) -> int:
    """The smallest count k with P(Bin(n, p) < k) < alpha."""
    return int(stats.binom.ppf(alpha, n, p))


# ---- the statistics ---------------------------------------------------------------------------
def test_pose_difference_recovers_a_body_frame_move(rng):
    """T_b = T_a P(delta) with P(delta) = (Exp(dr), dt) gives back delta exactly."""
    T_a = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    delta = np.r_[rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3)]
    T_b = T_a @ make_pose(so3_exp(delta[3:]), delta[:3])
    np.testing.assert_allclose(pose_difference(T_a, T_b), delta, atol=1e-15, rtol=1e-12)
    # A seen from B is minus B seen from A, up to second order (|dr| |dt| ~ 2e-5 here).
    np.testing.assert_allclose(pose_difference(T_b, T_a), -delta, atol=1e-4)


def test_block_test_against_scipy(rng):
    n = 9
    units = np.r_[[1e-6] * 4, [1e-3] * 5]  # m and rad scales of the variables
    A = units[:, None] * rng.normal(size=(n, n))
    S = A @ A.T
    d = rng.multivariate_normal(np.zeros(n), S)
    t = block_test("x", d, S)
    chi2 = float(d @ np.linalg.solve(S, d))
    assert t.dof == n and math.isclose(t.chi2, chi2, rel_tol=1e-8)
    assert math.isclose(t.p_value, stats.chi2.sf(chi2, n), rel_tol=1e-8)
    # Rank 4 (up to rounding): the dof is the rank, the chi2 that of the range.
    B = units[:, None] * rng.normal(size=(n, 4))
    S4 = B @ B.T + 1e-3 * RANK_RTOL * np.diag(np.diag(B @ B.T))
    d4 = B @ rng.normal(size=4)
    t4 = block_test("x", d4, S4)
    coef = np.linalg.lstsq(B, d4, rcond=None)[0]
    assert t4.dof == 4 and math.isclose(t4.chi2, coef @ coef, rel_tol=1e-3)
    assert block_test("empty", np.zeros(0), np.zeros((0, 0))).verdict == "consistent"


def _five_bar_result(params, cov, X, Y) -> dict:
    """A minimal valid five-bar result.json dict with the given unknowns and covariance."""
    from spherical_calib.io.result_json import POSE_TANGENT_NAMES
    from spherical_calib.kinematics.geometry import IS_LENGTH, PARAMETER_NAMES

    sig = np.sqrt(np.diag(cov))
    return {
        "method": "factor-graph",
        "converged": True,
        "iterations": 3,
        "error_parameters": {
            n: {
                "value": float(params[k]),
                "sigma": float(sig[k]),
                "unit": "m" if IS_LENGTH[k] else "rad",
            }
            for k, n in enumerate(PARAMETER_NAMES)
        },
        "covariance": {
            "order": list(PARAMETER_NAMES) + list(POSE_TANGENT_NAMES),
            "matrix": cov.tolist(),
        },
        "T_cam_base": {"matrix": X.tolist()},
        "T_M_target": {"matrix": Y.tolist()},
        "residuals": {},
        "outliers": [],
    }


def _random_covariance(rng, n=26):
    from spherical_calib.kinematics.geometry import IS_LENGTH

    scale = np.r_[np.where(IS_LENGTH, 2e-6, 2e-5), [5e-6] * 3, [5e-5] * 3, [5e-6] * 3, [5e-5] * 3]
    A = rng.normal(size=(n, n)) / math.sqrt(n)
    C = A @ A.T + 0.05 * np.eye(n)
    return C * np.outer(scale, scale)


def test_single_change_statistic_is_the_weighted_fit(rng):
    """w_k, the single-change size and its sigma against an explicit weighted LS fit of
    "only parameter k changed" over the device block (whitened by S's Cholesky factor and
    solved by lstsq, not the closed form the code uses)."""
    C_a, C_b = _random_covariance(rng), _random_covariance(rng)
    X, Y = make_pose(so3_exp([0.1, 0.2, 0.3]), [0.1, 0, 0.2]), make_pose(np.eye(3), [0, 0, 0.01])
    pa = rng.normal(0, 1e-4, 14)
    pb = pa + rng.multivariate_normal(np.zeros(14), (C_a + C_b)[:14, :14])
    a = validate_result(_five_bar_result(pa, C_a, X, Y), "a.json")
    b = validate_result(_five_bar_result(pb, C_b, X, Y), "b.json")
    c = compare(a, b)
    S = (C_a + C_b)[:14, :14]
    d = pb - pa
    # the fit, whitened by S's Cholesky factor and solved by least squares (numpy's lstsq):
    # min_s |L^-1 (d - s e_k)|^2, its sigma from the whitened column, the chi2 it removes
    L = np.linalg.cholesky(S)
    wd = np.linalg.solve(L, d)
    names = list(a.parameter_names)
    for p in c.parameters:
        k = names.index(p.name)
        col = np.linalg.solve(L, np.eye(14)[k])[:, None]
        (size,), rss, _, _ = np.linalg.lstsq(col, wd, rcond=None)
        assert math.isclose(p.single_change, size, rel_tol=1e-6)
        assert math.isclose(p.single_change_sigma, 1 / np.linalg.norm(col), rel_tol=1e-6)
        assert math.isclose(p.w**2, wd @ wd - rss[0], rel_tol=1e-6)
        assert math.isclose(p.z, d[k] / math.sqrt(S[k, k]), rel_tol=1e-9)
    assert [abs(p.z) for p in c.parameters] == sorted(
        (abs(p.z) for p in c.parameters), reverse=True
    )
    assert math.isclose(c.tests["device"].chi2, wd @ wd, rel_tol=1e-6)


def test_model_level_draws_give_uniform_p_values(rng):
    """Results drawn around one truth with their covariances (truth = estimate (+) delta, the
    body-frame pose convention): every block's p-values are uniform, and each block's chi2
    summed over the 150 independent draws is chi2(150 dof) exactly, within its 99.9% interval
    (scipy; for the 26 dof of "all" 3900 +- 7.5%). A sign or frame error in the pose
    difference, or a missed cross term, would show here, and so would a covariance of the
    difference off by a third either way (Sigma_A + Sigma_B scaled by 4/3 or 3/4)."""
    C_a, C_b = _random_covariance(rng), _random_covariance(rng)
    X = make_pose(so3_exp([0.5, -1.0, 2.0]), [0.1, -0.05, 0.25])
    Y = make_pose(so3_exp([2.0, 0.3, -0.4]), [0.01, 0.02, 0.012])
    truth = rng.normal(0, 1e-4, 14)
    p = {k: [] for k in ("device", "T_cam_base", "T_M_target", "all")}
    chi2 = {k: 0.0 for k in p}
    n = 150
    for _ in range(n):
        models = []
        for C in (C_a, C_b):
            e = rng.multivariate_normal(np.zeros(26), C)  # truth = estimate (+) e
            Xh = X @ pose_inverse(make_pose(so3_exp(e[17:20]), e[14:17]))
            Yh = Y @ pose_inverse(make_pose(so3_exp(e[23:26]), e[20:23]))
            models.append(validate_result(_five_bar_result(truth - e[:14], C, Xh, Yh)))
        c = compare(*models, labels=("a", "b"), grid_points=4)
        for k in p:
            p[k].append(c.tests[k].p_value)
            chi2[k] += c.tests[k].chi2
    for k, v in p.items():
        assert stats.kstest(v, "uniform").statistic < KS_999 / math.sqrt(n), k
        dof = n * {"device": 14, "all": 26}.get(k, 6)
        lo, hi = stats.chi2.ppf([5e-4, 1 - 5e-4], dof)
        assert lo < chi2[k] < hi, (k, chi2[k], lo, hi)


# ---- simulated devices ---------------------------------------------------------------------------
def _check_null(summary, mean_tolerance: float | None = None) -> None:
    """The verdicts and p-values of the 'same device' draws against their laws.

    With ``mean_tolerance`` the device's mean chi2 / dof is held to 1 +- that (a stated bias of
    the calibrations' covariances) instead of the exact interval of its sum, and the T_cam_base
    p-values only to their verdict rate (see the slow test)."""
    n = summary.n
    for k in (summary.device_changed, summary.camera_moved):
        assert k <= binomial_max(n, 1e-3), (k, n)
    pools = (summary.p_values,) if mean_tolerance else (summary.p_values, summary.camera_p_values)
    for p in pools:
        assert stats.kstest(p, "uniform").statistic < KS_999 / math.sqrt(n)
    total = stats.chi2.isf(summary.p_values, 14).sum()
    if mean_tolerance:
        assert abs(total / (14 * n) - 1.0) < mean_tolerance, total / (14 * n)
        return
    # The sum of the device chi2 is chi2(14 n): its 99.9% two-sided interval.
    lo, hi = stats.chi2.ppf([5e-4, 1 - 5e-4], 14 * n)
    assert lo < total < hi, (total, lo, hi)


def test_same_device_twice_is_consistent_at_the_nominal_rate():
    """16 independent draws. At the nominal 0.1% false-alarm rate more than one "changed" of
    either test has a chance below 1e-3 (binomial); the p-values' KS distance to uniform is
    below its 99.9% point (0.49 for 16) and the summed chi2 (224 dof) within its 99.9%
    interval [161, 300]: the covariance of the difference halved or doubled fails it (the sum
    near 460 or 115). Off by a third it would pass at 16 draws (the power against 4/3 is
    0.22), and the calibrations' own covariances are a few per cent optimistic here (the slow
    test), so that the exact scale is held by test_model_level_draws_give_uniform_p_values,
    whose draws follow their covariances exactly."""
    _check_null(study("same", 16, seed=11))


@pytest.mark.slow
def test_same_device_twice_is_consistent_at_the_nominal_rate_many_draws():
    """300 draws: at most 3 false alarms of either test (P(more) < 1e-3 at 0.1%), the device's
    p-values uniform (KS < 0.113) and its mean chi2 / dof within 10% of 1.

    Not held to the exact law here: benchmarks/compare.py measures the calibrations' own
    covariances as slightly optimistic at this noise (400 draws: device chi2 / dof 1.05 +- 0.02,
    T_cam_base 1.13 +- 0.03, whose p-values fail a KS test at that size), a property of the
    pose-level calibration with PnP covariances, not of the comparison (the NEES of T_cam_base
    against the truth shows the same), and still far from changing a verdict."""
    _check_null(study("same", 300, seed=12), mean_tolerance=0.1)


def _check_change(summary, alpha: float = 1e-3) -> None:
    n = summary.n
    # At a detection (and naming) rate of 99% (the benchmark's), fewer has a chance < alpha.
    k_min = binomial_min(n, 0.99, alpha)
    assert summary.device_changed >= k_min and summary.named_first >= k_min, summary
    assert summary.camera_moved <= binomial_max(n, 1e-3)


def test_a_10_micrometre_change_of_da2_is_found_and_named_first():
    """8 draws, da2 + 10 µm (about 8 sigma of the difference at the demo's noise, da2 known
    to 0.9 µm in each calibration): the device test says "changed" and da2 comes first by |z|
    in at least 7 (at a true rate of 99%, fewer has a chance of 0.003), the camera stays
    put."""
    s = study("device", 8, seed=21, size=10e-6)
    assert 3.0 < 10e-6 / s.changed_sigma < 10.0  # "a few sigma"
    assert binomial_min(8, 0.99, alpha=3e-3) == 7
    _check_change(s, alpha=3e-3)


@pytest.mark.slow
def test_a_10_micrometre_change_of_da2_many_draws():
    """200 draws: >= 95% detected and named first (the issue's target), and as many as a true
    rate of 99% gives with chance 1 - 1e-3."""
    s = study("device", 200, seed=22, size=10e-6)
    assert s.device_changed >= 190 and s.named_first >= 190
    _check_change(s)


def _check_camera(summary, mean_tolerance: float | None = None) -> None:
    """The device block of "camera moved" draws against its law: uniform p-values and the
    summed chi2 within the 99.9% interval of chi2(14 n) (with ``mean_tolerance``: its mean
    chi2 / dof within 1 +- that, the calibrations' own slight optimism, see the slow test
    of the same device twice)."""
    n = summary.n
    assert summary.camera_moved == n
    assert summary.device_changed <= binomial_max(n, 1e-3)
    assert stats.kstest(summary.p_values, "uniform").statistic < KS_999 / math.sqrt(n)
    total = stats.chi2.isf(summary.p_values, 14).sum()
    if mean_tolerance:
        assert abs(total / (14 * n) - 1.0) < mean_tolerance, total / (14 * n)
    else:
        lo, hi = stats.chi2.ppf([5e-4, 1 - 5e-4], 14 * n)
        assert lo < total < hi, (total, lo, hi)


def test_a_moved_camera_is_a_moved_camera():
    """5 draws, camera moved by 1 mm and 0.5 deg: camera_moved every time, the device
    consistent: its p-values uniform, and its chi2 summed over the 5 independent draws within
    the 99.9% interval of chi2(70), [37, 116] (the device block's covariance tripled gives
    about 23, divided by 3 about 210), and the sentence says so."""
    _check_camera(study("camera", 5, seed=31))
    c = draw_pair(np.random.default_rng(32), "camera").comparison
    assert c.camera_moved and not c.target_moved and c.verdict == "consistent"
    assert "camera moved" in c.interpretation and "device is consistent" in c.interpretation


@pytest.mark.slow
def test_a_moved_camera_many_draws():
    _check_camera(study("camera", 150, seed=33), mean_tolerance=0.1)


def test_a_small_camera_move_is_seen_by_the_camera_block_only():
    """A move of 30 µm and 20 arcsec, a few sigma of T_cam_base's difference: the camera block
    fires, the device test does not."""
    c = draw_pair(
        np.random.default_rng(34),
        "camera",
        camera_move_m=30e-6,
        camera_move_rad=np.radians(20 / 3600),
    ).comparison
    assert c.camera_moved and c.verdict == "consistent"


# ---- real data ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def positioner_halves(tmp_path_factory) -> tuple[Path, Path]:
    """The real positioner calibrated on two disjoint halves of its rows: a checkerboard over
    its 13 x 8 joint grid (parity flipped every other block of 8 rows), so both halves see
    every q1 and every q2."""
    from spherical_calib.api import calibrate
    from spherical_calib.io.observations import read_observations
    from spherical_calib.kinematics.mechanism import load_mechanism

    def checkerboard(n: int, block: int = 8):
        first = (np.arange(n) + np.arange(n) // block) % 2 == 0
        return first, ~first

    folder = tmp_path_factory.mktemp("positioner")
    mech = load_mechanism(DATA / "mechanism.toml")
    obs = read_observations(DATA / "observations.csv", mech.joint_names)
    paths = []
    for name, mask in zip(("even.json", "odd.json"), checkerboard(len(obs)), strict=True):
        result = calibrate(obs.subset(np.flatnonzero(mask)), mechanism=mech)
        write_json(result.to_json_dict(), folder / name)
        paths.append(folder / name)
    return paths[0], paths[1]


def test_real_positioner_halves_are_consistent(positioner_halves, capsys):
    code = main(["compare", *map(str, positioner_halves), "--json", "--tolerance-mm", "1"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["verdict"] == "consistent" and out["dof"] == 2  # dalpha1 and da1
    assert [p["name"] for p in out["parameters"]] != [] and not out["camera_moved"]
    assert all(t["verdict"] == "consistent" for t in out["tests"].values())
    assert "workspace" in out and "pointing" not in out["workspace"]  # not a pointing device
    assert out["tolerance"][0]["quantity"] == "platform position"


# ---- the command line -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A, B: one device twice; C: da2 + 20 µm; D: the camera moved (one device and scene)."""
    from spherical_calib.kinematics.geometry import PARAMETER_NAMES, ErrorParameters
    from spherical_calib.simulation import Device, random_device
    from spherical_calib.validation.compare_study import (
        calibrated_model,
        draw_poses,
        pnp_observations,
    )

    folder = tmp_path_factory.mktemp("compare")
    rng = np.random.default_rng(41)
    dev = random_device(rng, scene_jitter=0.02)
    e = dev.errors.as_vector()
    e[PARAMETER_NAMES.index("da2")] += 20e-6
    move = make_pose(so3_exp([0.0, 0.005, 0.003]), [5e-4, -3e-4, 0.0])
    devices = {
        "A": dev,
        "B": dev,
        "C": Device(ErrorParameters(e), dev.T_cam_base, dev.T_M_target),
        "D": Device(dev.errors, dev.T_cam_base @ move, dev.T_M_target),
    }
    out = {}
    for name, d in devices.items():
        model = calibrated_model(pnp_observations(d, draw_poses(rng), rng), name)
        out[name] = folder / f"{name}.json"
        write_json(model.data, out[name])
    return out


def run(capsys, argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    o, e = capsys.readouterr()
    return code, o, e


def test_json_has_the_spec_keys_sorted_by_z(files, capsys):
    code, out, _ = run(capsys, ["compare", files["A"], files["C"], "--json"])
    d = json.loads(out)
    assert code == 0
    assert {"chi2", "dof", "p_value", "verdict", "parameters", "camera_moved"} <= set(d)
    assert d["verdict"] == "changed" and d["dof"] == 14 and not d["camera_moved"]
    z = [abs(p["z"]) for p in d["parameters"]]
    assert z == sorted(z, reverse=True) and d["parameters"][0]["name"] == "da2"
    assert all({"name", "difference", "sigma", "z"} <= set(p) for p in d["parameters"])
    p = d["parameters"][0]
    assert math.isclose(p["z"], p["difference"] / p["sigma"], rel_tol=1e-12)
    assert d["single_change"]["name"] == "da2"
    # About the device: the device block's figures are the top level.
    assert d["chi2"] == d["tests"]["device"]["chi2"]


def test_moved_camera_on_the_command_line(files, capsys):
    code, out, _ = run(capsys, ["compare", files["A"], files["D"], "--json"])
    d = json.loads(out)
    assert code == 0 and d["verdict"] == "consistent" and d["camera_moved"]
    assert d["tests"]["T_cam_base"]["verdict"] == "changed"
    assert d["poses"]["T_cam_base"]["translation_m"] == pytest.approx(
        np.hypot(5e-4, 3e-4), rel=0.05
    )


def test_report_is_self_contained(files, tmp_path, capsys):
    path = tmp_path / "compare.html"
    code, out, _ = run(
        capsys, ["compare", files["A"], files["B"], "--report", path, "--tolerance-arcmin", "1"]
    )
    assert code == 0 and "wrote" in out and "consistent" in out
    html = path.read_text()
    assert "http://" not in html and "https://" not in html and "<script" not in html
    sources = re.findall(r'src="([^"]*)"', html)
    assert len(sources) >= 3 and all(s.startswith("data:image/png;base64,") for s in sources)
    for anchor in (
        "compare_summary",
        "compare_tests",
        "compare_parameters",
        "compare_poses",
        "compare_workspace",
    ):
        assert f'id="{anchor}"' in html
    assert "pointing difference" in html and ".card" in html


def test_series_trends_and_consecutive_tests(files, tmp_path, capsys):
    path = tmp_path / "series.html"
    argv = ["compare", files["A"], files["B"], files["C"], files["D"], "--json", "--report", path]
    code, out, _ = run(capsys, argv)
    d = json.loads(out)
    s = d["series"]
    assert code == 0 and s["order"] == "given" and len(s["consecutive"]) == 3
    assert [c["verdict"] for c in s["consecutive"]] == ["consistent", "changed", "changed"]
    assert [c["camera_moved"] for c in s["consecutive"]] == [False, False, True]
    assert len(s["trends"]["da2"]["value"]) == 4
    assert d["results"][0]["label"] == "A.json" and d["results"][1]["label"] == "D.json"
    assert 'id="compare_series"' in path.read_text()


def test_series_by_timestamp(files, tmp_path, capsys):
    stamped = []
    for k, name in enumerate(("A", "B", "C")):
        data = json.loads(files[name].read_text())
        data["timestamp"] = f"2026-0{3 - k}-01T10:00:00+00:00"  # C first, A last
        stamped.append(tmp_path / f"{name}.json")
        write_json(data, stamped[-1])
    code, out, _ = run(capsys, ["compare", *stamped, "--order", "time", "--json"])
    labels = [r["label"] for r in json.loads(out)["series"]["results"]]
    assert code == 0 and labels == ["C.json", "B.json", "A.json"]


def test_the_same_in_the_python_api(files):
    from spherical_calib.api import compare as api_compare

    # da2 is a length: it moves the platform (by its 20 µm) and hardly turns its axis
    c = api_compare([files["A"], files["C"]], tolerance_arcmin=1.0, tolerance_mm=0.01)
    assert c.verdict == "changed" and c.parameters[0].name == "da2"
    verdicts = {t.quantity: t.verdict for t in c.tolerances}
    assert verdicts == {"pointing": "does not matter", "platform position": "matters"}
    s = api_compare([files["A"], files["B"], files["D"]])
    assert s.changed_between == [] and s.consecutive[1].camera_moved
    assert "series of 3" in s.table() and "first against last" in s.table()


# ---- bad input ---------------------------------------------------------------------------------
def _refused(capsys, argv, *fragments, folder=None) -> str:
    before = sorted(p.name for p in folder.iterdir()) if folder else None
    code, out, err = run(capsys, argv)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    for f in fragments:
        assert f in lines[0], lines[0]
    if folder:
        assert sorted(p.name for p in folder.iterdir()) == before
    return lines[0]


def test_different_mechanisms_are_refused(files, positioner_halves, tmp_path, capsys):
    report = tmp_path / "r.html"
    _refused(
        capsys,
        ["compare", files["A"], positioner_halves[0], "--report", report],
        "not the same mechanism",
        "five-bar",
        "serial",
        folder=tmp_path,
    )
    # Another nominal geometry: named by its key.
    data = json.loads(files["B"].read_text())
    data["mechanism"]["geometry"]["joints"][1]["alpha_deg"] = 91.0
    other = tmp_path / "other.json"
    write_json(data, other)
    _refused(
        capsys,
        ["compare", files["A"], other],
        "not the same nominal five-bar",
        "alpha_deg",
        "other.json",
    )


def test_different_parameter_names_are_refused(positioner_halves, tmp_path, capsys):
    """A three-joint chain against the two-joint positioner: the extra names are named."""
    data = json.loads(positioner_halves[1].read_text())
    joints = data["mechanism"]["joint"]
    joints.append(copy.deepcopy(joints[-1]))
    for k in range(4):  # dtheta3, dd3, dalpha3, da3 held
        n = ("dtheta3", "dd3", "dalpha3", "da3")[k]
        data["error_parameters"][n] = {"value": 0.0, "sigma": 0.0, "fixed": True}
    del data["fitted_rows"]  # rows of two joints: not this chain's
    path = tmp_path / "three.json"
    write_json(data, path)
    _refused(
        capsys,
        ["compare", positioner_halves[0], path],
        "not the same parameter names",
        "dtheta3",
        "three.json",
    )


def test_a_result_without_covariance_is_refused(files, tmp_path, capsys):
    data = json.loads(files["B"].read_text())
    n = len(data["covariance"]["order"])
    data["covariance"]["matrix"] = np.zeros((n, n)).tolist()
    zero = tmp_path / "zero.json"
    write_json(data, zero)
    _refused(capsys, ["compare", files["A"], zero], "zero.json", "no covariance", "dtheta1")
    del data["covariance"]
    write_json(data, zero)
    _refused(capsys, ["compare", files["A"], zero], "zero.json", "lacks covariance")


@pytest.mark.parametrize(
    "case, fragment",
    [
        ("missing", "file not found"),
        ("not json", "zzz.json"),
        ("not a result", "not a calibration result"),
        ("twice", "given twice"),
        ("one", "at least two results"),
        ("time", "has no 'timestamp'"),
        ("tolerance", "--tolerance-mm must be a positive number"),
        ("report folder", "output folder does not exist"),
    ],
)
def test_bad_input_is_exit_2_with_one_line(case, fragment, files, tmp_path, capsys):
    bad = tmp_path / "zzz.json"
    argv = ["compare", files["A"], bad]
    if case == "not json":
        bad.write_text("{not json")
    elif case == "not a result":
        bad.write_text('{"method": "factor-graph"}')
    elif case == "twice":
        argv = ["compare", files["A"], files["A"]]
    elif case == "one":
        argv = ["compare", files["A"]]
    elif case == "time":
        argv = ["compare", files["A"], files["B"], "--order", "time"]
    elif case == "tolerance":
        argv = ["compare", files["A"], files["B"], "--tolerance-mm", "-1"]
    elif case == "report folder":
        argv = ["compare", files["A"], files["B"], "--report", tmp_path / "no" / "r.html"]
    _refused(capsys, argv, fragment, folder=tmp_path)


def test_known_poses_compare_the_poses(rng):
    """A device without parameters: the top level is the test of all unknowns (the poses), the
    workspace is absent and the tolerance judges the two poses."""
    from spherical_calib.io.result_json import POSE_TANGENT_NAMES

    scale = np.r_[[5e-6] * 3, [5e-5] * 3, [5e-6] * 3, [5e-5] * 3]
    C = np.diag(scale**2)
    X, Y = make_pose(so3_exp([0.1, 0.2, 0.3]), [0.1, 0, 0.2]), make_pose(np.eye(3), [0, 0, 0.01])

    def result(Xh):
        return validate_result(
            json.loads(
                dumps_json(
                    {
                        "method": "factor-graph",
                        "converged": True,
                        "iterations": 1,
                        "mechanism": {"type": "known-poses"},
                        "error_parameters": {},
                        "covariance": {"order": list(POSE_TANGENT_NAMES), "matrix": C.tolist()},
                        "T_cam_base": {"matrix": Xh.tolist()},
                        "T_M_target": {"matrix": Y.tolist()},
                        "residuals": {},
                        "outliers": [],
                    }
                )
            ),
            "kp.json",
        )

    moved = X @ make_pose(np.eye(3), [1e-4, 0, 0])  # 14 sigma of the difference
    c = compare(result(X), result(moved), tolerance_m=1e-3)
    assert c.verdict == "changed" and c.camera_moved and c.workspace is None
    assert c.to_json_dict()["dof"] == 12 and "all unknowns" in c.tested
    assert c.tolerances[0].quantity == "pose translation"
    assert c.tolerances[0].verdict == "does not matter"
    html = build_compare_report(c)
    assert "This device has no parameters" in html


def test_series_api_checks_every_result(files):
    from spherical_calib.io.result_json import read_result

    models = [read_result(files[n]) for n in ("A", "B", "C")]
    with pytest.raises(InputError, match="unknown order"):
        compare_series(models, order="sideways")
    s = compare_series(models)
    assert len(s.consecutive) == 2 and s.overall.b.label == "C.json"


def test_workspace_differences_against_the_oracle_and_the_tolerance_band(rng):
    """Two five-bars' platform rotation and position differences over the workspace grid
    against the oracle's own kinematics (SPEC §1.3) and scipy's rotation angle of
    R_b R_a^T; a tolerance's band is the largest difference -+ 2 sigma."""
    import oracle
    from scipy.spatial.transform import Rotation

    C = _random_covariance(rng)
    X, Y = make_pose(so3_exp([0.1, 0.2, 0.3]), [0.1, 0, 0.2]), make_pose(np.eye(3), [0, 0, 0.01])
    pa, pb = rng.normal(0, 3e-4, 14), rng.normal(0, 3e-4, 14)
    a = validate_result(_five_bar_result(pa, C, X, Y), "a.json")
    b = validate_result(_five_bar_result(pb, C, X, Y), "b.json")
    c = compare(a, b, grid_points=16, tolerance_rad=1e-3)
    ws = c.workspace
    q = {x.name: x for x in ws.quantities}
    Ta = np.array([oracle.platform_pose(g, pa) for g in ws.joints])
    Tb = np.array([oracle.platform_pose(g, pb) for g in ws.joints])
    angle = Rotation.from_matrix(Tb[:, :3, :3] @ np.swapaxes(Ta[:, :3, :3], -1, -2)).magnitude()
    np.testing.assert_allclose(q["platform rotation"].difference, angle, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(q["platform position"].difference,
                               np.linalg.norm(Tb[:, :3, 3] - Ta[:, :3, 3], axis=1),
                               rtol=1e-6, atol=1e-12)  # fmt: skip
    (tol,) = c.tolerances
    p = q[tol.quantity]
    assert tol.largest == pytest.approx(np.max(p.difference))
    assert tol.largest_lower == pytest.approx(np.max(p.difference - 2 * p.sigma))
    assert tol.largest_upper == pytest.approx(np.max(p.difference + 2 * p.sigma))
