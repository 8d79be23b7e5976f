"""``compare``'s every reported number against sums written here from its inputs (the mutants
of ``scripts/mutation.py`` that survived test_compare): the pose blocks and their sizes
(scipy's rotation vector), the test of what the single change leaves, the workspace's
uncertainty bands from the oracle's finite-difference Jacobian, the tolerance's units, the
text, and the series."""

from __future__ import annotations

import math

import numpy as np
import oracle
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation
from test_compare import _five_bar_result, _random_covariance

from spherical_calib.comparison import CONFIDENCE, compare, compare_series
from spherical_calib.io.result_json import validate_result
from spherical_calib.kinematics.lie import make_pose, so3_exp


def _pair(rng, move_camera=0.0, move_target=0.0, dparams=None):
    """Two results of one five-bar: B's parameters moved by dparams (default a draw of A +
    B's covariance), its camera and target poses moved by the given fraction of a mm/mrad."""
    C_a, C_b = _random_covariance(rng), _random_covariance(rng)
    X = make_pose(so3_exp([0.1, 0.2, 0.3]), [0.1, 0.0, 0.2])
    Y = make_pose(so3_exp([0.0, 0.05, 0.0]), [0.0, 0.0, 0.01])
    pa = rng.normal(0, 1e-4, 14)
    pb = pa + (rng.multivariate_normal(np.zeros(14), (C_a + C_b)[:14, :14])
               if dparams is None else dparams)  # fmt: skip
    Xb = X @ make_pose(so3_exp(move_camera * np.array([1e-3, -2e-3, 1e-3])),
                       move_camera * np.array([1e-3, 2e-3, -1e-3]))  # fmt: skip
    Yb = Y @ make_pose(so3_exp(move_target * np.array([-1e-3, 1e-3, 3e-3])),
                       move_target * np.array([2e-3, 0.0, 1e-3]))  # fmt: skip
    a = validate_result(_five_bar_result(pa, C_a, X, Y), "a.json")
    b = validate_result(_five_bar_result(pb, C_b, Xb, Yb), "b.json")
    return a, b, (pa, pb, C_a, C_b, (X, Xb), (Y, Yb))


def _holding(model, names, source):
    """The result ``model`` with ``names`` held (SPEC: "fixed": true, sigma 0, no covariance)."""
    d = _five_bar_result(model.parameters, model.covariance.copy(), model.T_cam_base,
                         model.T_M_target)  # fmt: skip
    order = d["covariance"]["order"]
    C = np.array(d["covariance"]["matrix"])
    for n in names:
        d["error_parameters"][n].update(fixed=True, sigma=0.0)
        k = order.index(n)
        C[k, :] = C[:, k] = 0.0
    d["covariance"]["matrix"] = C.tolist()
    return validate_result(d, source)


def _body_difference(Ta, Tb):
    D = np.linalg.inv(Ta) @ Tb
    return np.r_[D[:3, 3], Rotation.from_matrix(D[:3, :3]).as_rotvec()]


def test_pose_blocks_single_change_rest_and_text_against_independent_sums():
    rng = np.random.default_rng(51)
    a, b, (pa, pb, C_a, C_b, Xs, Ys) = _pair(rng, move_camera=1.0)
    c = compare(a, b)
    out = c.to_json_dict()
    S = C_a + C_b
    for name, (Ta, Tb), sl in (
        ("T_cam_base", Xs, slice(14, 20)),
        ("T_M_target", Ys, slice(20, 26)),
    ):
        d = _body_difference(Ta, Tb)
        sig = np.sqrt(np.diag(S[sl, sl]))
        got = out["poses"][name]
        np.testing.assert_allclose(got["difference"], d, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(got["sigma"], sig, rtol=1e-9)
        np.testing.assert_allclose(got["z"], d / sig, rtol=1e-8, atol=1e-12)
        assert got["translation_m"] == pytest.approx(np.linalg.norm(d[:3]), rel=1e-9)
        assert got["rotation_rad"] == pytest.approx(np.linalg.norm(d[3:]), rel=1e-9)
        assert got["translation_sigma_m"] == pytest.approx(np.linalg.norm(sig[:3]), rel=1e-9)
        assert got["rotation_sigma_rad"] == pytest.approx(np.linalg.norm(sig[3:]), rel=1e-9)
        chi2 = float(d @ np.linalg.solve(S[sl, sl], d))
        assert out["tests"][name]["chi2"] == pytest.approx(chi2, rel=1e-6)
        assert out["tests"][name]["p_value"] == pytest.approx(stats.chi2.sf(chi2, 6), rel=1e-6)
    assert out["camera_moved"] and not out["target_moved"]
    # the device: what the single most likely change leaves, chi2(13)
    d = pb - pa
    Si = np.linalg.inv(S[:14, :14])
    w2 = (Si @ d) ** 2 / np.diag(Si)
    chi2 = float(d @ Si @ d)
    sc = out["single_change"]
    assert sc["name"] == a.parameter_names[int(np.argmax(w2))]
    assert sc["rest"]["chi2"] == pytest.approx(chi2 - w2.max(), rel=1e-6)
    assert sc["rest"]["dof"] == 13
    assert sc["rest"]["p_value"] == pytest.approx(stats.chi2.sf(chi2 - w2.max(), 13), rel=1e-6)
    # the sentence and the table say it with a capital, in the units of each size
    text = out["interpretation"]
    assert text == c.interpretation and text.endswith(".")
    assert text == f"The device is consistent at {100 * CONFIDENCE:g}%; the camera moved."
    table = c.table()
    for p in c.poses:
        line = next(x for x in table.splitlines() if x.startswith(f"{p.name}: moved "))
        moved, turned = line.split(" moved ")[1].split(", turned ")
        assert moved.split()[-1] in ("µm", "mm", "m") and turned.split()[-1] in (
            "arcsec", "arcmin", "°")  # fmt: skip


def test_the_rest_is_none_for_one_parameter_and_the_device_text_names_the_largest():
    """A change of many sigmas in da2 only: the device changed and the sentence names the
    three largest z; with one parameter compared (13 held in both) there is no rest."""
    rng = np.random.default_rng(52)
    dp = np.zeros(14)
    dp[5] = 1e-4
    a, b, _ = _pair(rng, dparams=dp)
    c = compare(a, b)
    names = ", ".join(p.name for p in c.parameters[:3])
    assert c.interpretation == f"The device changed (largest z: {names})."
    assert c.parameters[0].name == "da2"
    rest = c.single_change_rest()  # da2 alone changed, exactly: nothing is left
    assert rest.n == 13 and rest.dof == 13
    assert rest.chi2 == pytest.approx(0.0, abs=1e-6) and rest.p_value == pytest.approx(1.0)
    others = [n for n in a.parameter_names if n != "da2"]
    one = compare(_holding(a, others, "a1.json"), b)
    assert len(one.parameters) == 1 and one.single_change_rest() is None
    assert one.tests["device"].dof == 1 and one.tests["device"].changed  # 1 dof can change
    table = one.table()
    assert all(f"{n}: not compared (held in A)" in table for n in others)
    both = compare(_holding(a, others, "a1.json"), _holding(b, others, "b1.json")).table()
    assert f"not compared (held in both): {', '.join(others)}" in both
    every = list(a.parameter_names)
    none = compare(_holding(a, every, "a2.json"), _holding(b, every, "b2.json"))
    t = none.tests["device"]  # an empty block: nothing to test
    assert (t.n, t.dof, t.chi2, t.p_value) == (0, 0, 0.0, 1.0)
    assert none.interpretation == ("No device parameter is estimated in both; the poses are "
                                   f"consistent at {100 * CONFIDENCE:g}%.")  # fmt: skip


def _jacobian(q, p, h=1e-7):
    """d [position; rotation vector of R(p) R(p0)^T] / d p, by central differences."""
    T0 = oracle.platform_pose(q, p)
    cols = []
    for k in range(14):
        e = np.zeros(14)
        e[k] = h
        plus = oracle.pose_difference(oracle.platform_pose(q, p + e), T0)
        minus = oracle.pose_difference(oracle.platform_pose(q, p - e), T0)
        cols.append((plus - minus) / (2 * h))
    return np.array(cols).T


def test_workspace_bands_and_tolerances_against_the_oracle():
    """The workspace grid has n x n points (n^2 <= grid_points); each point's band and claimed
    accuracies are sqrt(tr(J S J^T)) with the oracle's finite-difference Jacobian (J the mean
    of A's and B's for the band, S = Sigma_A + Sigma_B; A's and B's own for the claims); the
    summaries are the arrays' own; the tolerance's JSON is in mm and arcmin."""
    rng = np.random.default_rng(53)
    a, b, (pa, pb, C_a, C_b, _, _) = _pair(rng)
    for points, n in ((20, 4), (16, 4), (4, 2), (3, 2), (225, 15)):  # n x n, at least 2 x 2
        assert len(compare(a, b, grid_points=points).workspace.joints) == n * n
    c = compare(a, b, grid_points=16, tolerance_rad=math.radians(1 / 60), tolerance_m=1e-4)
    ws = c.workspace
    table = c.table()
    assert "platform rotation" in table and "platform position" in table
    q = {x.name: x for x in ws.quantities}
    assert not q["platform rotation"].is_length and q["platform position"].is_length
    S = (C_a + C_b)[:14, :14]
    for g in (0, 5, 15):
        Ja, Jb = _jacobian(ws.joints[g], pa), _jacobian(ws.joints[g], pb)
        J = 0.5 * (Ja + Jb)
        for name, rows in (("platform position", slice(0, 3)), ("platform rotation", slice(3, 6))):
            x = q[name]
            assert x.sigma[g] == pytest.approx(np.sqrt(np.trace(J[rows] @ S @ J[rows].T)), rel=1e-4)
            assert x.claimed_a[g] == pytest.approx(
                np.sqrt(np.trace(Ja[rows] @ C_a[:14, :14] @ Ja[rows].T)), rel=1e-4)  # fmt: skip
            assert x.claimed_b[g] == pytest.approx(
                np.sqrt(np.trace(Jb[rows] @ C_b[:14, :14] @ Jb[rows].T)), rel=1e-4)  # fmt: skip
    out = c.to_json_dict()
    for name in ("platform rotation", "platform position"):
        j = out["workspace"][name.replace(" ", "_")]
        diff, sig = np.array(j["difference"]), np.array(j["sigma"])
        assert j["rms"] == pytest.approx(np.sqrt(np.mean(diff**2)))
        assert j["largest_band"] == pytest.approx(np.max(2 * sig))
        assert j["rms_claimed_a"] == pytest.approx(np.sqrt(np.mean(np.array(j["claimed_a"]) ** 2)))
        assert j["rms_claimed_b"] == pytest.approx(np.sqrt(np.mean(np.array(j["claimed_b"]) ** 2)))
        assert j["outside_band"] == int(np.sum(diff > 2 * sig))
    tol = {t["quantity"]: t for t in out["tolerance"]}
    angle = "pointing" if "pointing" in q else "platform rotation"
    rot, pos = tol[angle], tol["platform position"]
    assert rot["tolerance_arcmin"] == pytest.approx(1.0)
    assert rot["largest_arcmin"] == pytest.approx(np.max(q[angle].difference) * 60 * 180 / math.pi)
    assert pos["tolerance_mm"] == pytest.approx(0.1)
    p = q["platform position"]
    assert pos["largest_mm"] == pytest.approx(1e3 * np.max(p.difference))
    assert pos["largest_upper_mm"] == pytest.approx(1e3 * np.max(p.difference + 2 * p.sigma))
    assert pos["largest_lower_mm"] == pytest.approx(1e3 * np.max(p.difference - 2 * p.sigma))


def test_series_is_its_pairs_and_the_first_against_the_last():
    """Three results: the series' consecutive tests are compare's of each pair, its overall
    test compare(first, last), and its per-result values NaN where a result holds it."""
    rng = np.random.default_rng(54)
    a, b, _ = _pair(rng)
    _, c3, _ = _pair(np.random.default_rng(55))
    b = _holding(b, ["dd1"], "b.json")
    out = compare_series([a, b, c3], labels=["a", "b", "c"]).to_json_dict()
    pairs = [compare(a, b, labels=("a", "b")), compare(b, c3, labels=("b", "c"))]
    got = out["series"]["consecutive"]
    assert [(g["a"], g["b"]) for g in got] == [("a", "b"), ("b", "c")]
    for g, want in zip(got, pairs, strict=True):
        assert g["p_value"] == pytest.approx(want.top.p_value, rel=1e-9)
        assert g["chi2"] == pytest.approx(want.top.chi2, rel=1e-9)
    first_last = compare(a, c3, labels=("a", "c")).top
    assert out["p_value"] == pytest.approx(first_last.p_value, rel=1e-9)
    assert out["chi2"] == pytest.approx(first_last.chi2, rel=1e-9)
    for k, n in enumerate(a.parameter_names):
        value, sigma = (np.array(out["series"]["trends"][n][x], float) for x in ("value", "sigma"))
        want = [a.parameters[k], np.nan if n == "dd1" else b.parameters[k], c3.parameters[k]]
        np.testing.assert_allclose(value, want)
        np.testing.assert_allclose(sigma, [a.sigma[k], np.nan if n == "dd1" else b.sigma[k],
                                           c3.sigma[k]])  # fmt: skip


def test_two_files_in_time_order_and_the_tolerance_units(tmp_path):
    """compare_files with order "time" puts the earlier result first whichever is given
    first (the differences are then later minus earlier); --tolerance-arcmin and
    --tolerance-mm are arcmin and mm."""
    import json

    from spherical_calib.comparison import compare_files

    rng = np.random.default_rng(56)
    a, b, _ = _pair(rng)
    paths = []
    for name, m, ts in (("late.json", b, "2026-12-02T10:00:00+00:00"),
                        ("early.json", a, "2026-12-01T10:00:00+00:00")):  # fmt: skip
        d = _five_bar_result(m.parameters, m.covariance, m.T_cam_base, m.T_M_target)
        d["timestamp"] = ts
        (tmp_path / name).write_text(json.dumps(d))
        paths.append(tmp_path / name)
    for order, first in (("time", "early.json"), ("given", "late.json")):
        c = compare_files(paths, order=order, tolerance_arcmin=2.0, tolerance_mm=0.5)
        assert c.a.label == first
        sign = 1.0 if order == "time" else -1.0
        for p in c.parameters:
            k = list(a.parameter_names).index(p.name)
            assert p.difference == pytest.approx(sign * (b.parameters[k] - a.parameters[k]))
        tol = {t.quantity: t for t in c.tolerances}
        assert tol["platform position"].tolerance == pytest.approx(0.5e-3)
        angle = next(n for n in tol if n != "platform position")
        assert tol[angle].tolerance == pytest.approx(math.radians(2.0 / 60.0))


def _known_poses(C, X, Y, source):
    from spherical_calib.io.result_json import POSE_TANGENT_NAMES

    return validate_result({
        "method": "factor-graph", "converged": True, "iterations": 1,
        "mechanism": {"type": "known-poses"}, "error_parameters": {},
        "covariance": {"order": list(POSE_TANGENT_NAMES), "matrix": C.tolist()},
        "T_cam_base": {"matrix": X.tolist()}, "T_M_target": {"matrix": Y.tolist()},
        "residuals": {}, "outliers": [],
    }, source)  # fmt: skip


def test_known_poses_tolerances_judge_each_pose():
    """A device without parameters has no workspace: the tolerances judge the two poses, each
    pose's rotation (translation) difference (scipy) against its sigmas' root sum of squares;
    a series with such a result among five-bars is refused, wherever it stands."""
    from spherical_calib.exceptions import InputError

    rng = np.random.default_rng(57)
    scale = np.tile(np.r_[[5e-6] * 3, [5e-5] * 3], 2)
    C_a, C_b = (np.diag((rng.uniform(0.5, 2.0, 12) * scale) ** 2) for _ in range(2))
    X, Y = make_pose(so3_exp([0.1, 0.2, 0.3]), [0.1, 0, 0.2]), make_pose(np.eye(3), [0, 0, 0.01])
    Xb = X @ make_pose(so3_exp([2e-4, 0, -1e-4]), [1e-4, -2e-5, 0])
    Yb = Y @ make_pose(so3_exp([0, 3e-4, 0]), [0, 0, 3e-5])
    a, b = _known_poses(C_a, X, Y, "ka.json"), _known_poses(C_b, Xb, Yb, "kb.json")
    c = compare(a, b, tolerance_rad=1e-3, tolerance_m=1e-4)
    assert c.workspace is None
    S = np.sqrt(np.diag(C_a + C_b))
    d = [_body_difference(X, Xb), _body_difference(Y, Yb)]
    tol = {t.quantity: t for t in c.tolerances}
    assert set(tol) == {"pose rotation", "pose translation"}
    for name, sl, value in (("pose rotation", slice(3, 6), 1e-3),
                            ("pose translation", slice(0, 3), 1e-4)):  # fmt: skip
        t = tol[name]
        diff = np.array([np.linalg.norm(x[sl]) for x in d])
        sig = np.array([np.linalg.norm(S[sl]), np.linalg.norm(S[6:][sl])])
        assert t.tolerance == value and t.is_length == (name == "pose translation")
        assert t.largest == pytest.approx(diff.max(), rel=1e-8)
        assert t.largest_upper == pytest.approx(np.max(diff + 2 * sig), rel=1e-8)
    five, other, _ = _pair(rng)
    for models in ([five, other, a], [five, a, other]):
        with pytest.raises(InputError):
            compare_series(models, labels=["x", "y", "z"])


def test_the_first_difference_of_two_mechanism_files_is_named():
    """Where two results' mechanisms first differ (what a refusal of different devices
    names): a nested key, a key only in one, a list's length or entry, a number beyond 1e-12
    relative, a flag; nothing for equal ones or numbers within rounding."""
    from spherical_calib.comparison import _first_difference

    a = {"mechanism": {"type": "serial", "joint": [{"a_m": 0.03, "revolute": True}]}}
    same = {"mechanism": {"type": "serial", "joint": [{"a_m": 0.03 * (1 + 1e-14),
                                                       "revolute": True}]}}  # fmt: skip
    assert _first_difference(a, same) is None
    b = {"mechanism": {"type": "serial", "joint": [{"a_m": 0.031, "revolute": True}]}}
    assert _first_difference(a, b) == "mechanism.joint.0.a_m (0.03 against 0.031)"
    c = {"mechanism": {"type": "serial", "joint": [{"a_m": 0.03, "revolute": False}]}}
    assert _first_difference(a, c) == "mechanism.joint.0.revolute (True against False)"
    d = {"mechanism": {"type": "serial", "joint": [{"a_m": 0.03, "revolute": True}] * 2}}
    assert _first_difference(a, d) == "mechanism.joint (1 against 2 entries)"
    e = {"mechanism": {"type": "serial", "joint": [{"a_m": 0.03, "revolute": True}]}, "x": 1}
    assert _first_difference(a, e) == "x (only in B)"
    assert _first_difference(e, a) == "x (only in A)"
    assert (
        _first_difference({"t": "serial"}, {"t": "five-bar"}) == "t ('serial' against 'five-bar')"
    )
