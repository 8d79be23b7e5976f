"""Cross-validation (issue 14): folds spread over joint space that are disjoint and cover every
row, predictive chi-square near its dof on a simulated device, the command's SPEC §7 JSON and
its report, and bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats as st
from dof_reference import reference_dof

from spherical_calib.api import calibrate
from spherical_calib.calibration import calibrate_rows
from spherical_calib.cli.main import main
from spherical_calib.io.observations import Observations, read_observations
from spherical_calib.kinematics.mechanism import load_mechanism
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.simulation import random_device, simulate_observations
from spherical_calib.validation import validate
from spherical_calib.validation.crossval import cross_validate_rows, spread_folds

POSITIONER = Path(__file__).parent / "data" / "real_positioner"


def test_folds_are_disjoint_cover_every_row_and_are_spread_over_joint_space():
    q = workspace_grid(10, 40.0)
    rng = np.random.default_rng(0)
    folds = spread_folds(q, 10, rng)
    rows = np.concatenate(folds)
    assert sorted(rows) == list(range(len(q)))  # disjoint and covering
    assert {len(f) for f in folds} == {10}
    for f in folds:  # every fold has rows in all four quadrants of the grid
        quadrants = {(a > 0, b > 0) for a, b in q[f]}
        assert len(quadrants) == 4
        assert np.all(np.abs(q[f].mean(axis=0)) < np.radians(15))
    # halves of the grid (the split the spread avoids) would not: a control for the check
    half = np.flatnonzero(q[:, 0] < 0)
    assert len({(a > 0, b > 0) for a, b in q[half]}) == 2
    # 103 rows into 10 folds: sizes 10 or 11; a new dealing differs
    q2 = np.random.default_rng(1).uniform(-1, 1, (103, 2))
    f1, f2 = spread_folds(q2, 10, np.random.default_rng(2)), spread_folds(q2, 10, rng)
    assert {len(f) for f in f1} <= {10, 11} and sum(len(f) for f in f1) == 103
    assert any(not np.array_equal(a, b) for a, b in zip(f1, f2, strict=True))


def test_small_sets_are_left_out_one_row_at_a_time_and_seven_columns_work():
    q = np.random.default_rng(3).normal(size=(7, 7))
    folds = spread_folds(q, 7, np.random.default_rng(0))
    assert [list(f) for f in folds] == [[i] for i in range(7)]
    f = spread_folds(np.random.default_rng(4).normal(size=(40, 7)), 5, np.random.default_rng(0))
    assert sorted(np.concatenate(f)) == list(range(40))


def test_predictive_chi2_of_a_simulated_device_is_near_its_dof():
    """A five-bar with known pose noise (the rows' sigmas) and no per-pose error, 10 folds
    over 64 rows dealt once (a row dealt again is not a new draw): the held-out rows' chi2 / 6
    has mean 1 and sd sqrt(2 / 6) each, so the mean of the 64 is within 4 x 0.072 of 1. The
    calibration predicts far better than the nominal model (errors of tenths of a mm and a
    degree).

    That tolerance cannot see the estimate's own share of the prediction, H C H^T (about 7% of
    chi2 / 6 at 58 fitted rows), so it is checked against the truth: 20 independent devices
    (each a new device, placement and poses), each calibrated on 16 noisy rows and predicting
    one new pose of its truth without noise. Its residual is then the prediction error alone,
    whose covariance is the predicted covariance less the (known) noise of a row: the sum of
    the 20 chi2 is chi2(120), within its 99.9% interval [75, 178]. Without H C H^T that
    covariance is 0; with it doubled the sum is 56 here, halved 224."""
    rng = np.random.default_rng(5)
    device = random_device(rng)
    q = workspace_grid(8, 40.0)
    obs, _ = simulate_observations(device, q, 20e-6, 1e-4, rng)
    cv = cross_validate_rows(obs, level="pose", folds=10, repeat=1, seed=1, workers=1)
    chi = cv.rows_chi2()
    assert sorted(np.concatenate([f.rows for f in cv.folds])) == list(range(64))
    assert abs(np.mean(chi) - 1.0) < 4 * math.sqrt(2 / 6 / chi.size)
    assert cv.figure("position_mean_m")["mean"] < 0.2 * cv.nominal_figure("position_mean_m")["mean"]
    data = cv.to_json_dict()
    assert data["pointing_rms_arcmin"]["mean"] > 0 and "nominal" in data

    sigma_t, sigma_r = 20e-6, 1e-4
    noise = np.diag([sigma_t**2] * 3 + [sigma_r**2] * 3)
    total, n = 0.0, 20
    for k in range(n):
        rng = np.random.default_rng(1000 + k)
        device = random_device(rng, scene_jitter=0.05)
        q = rng.uniform(-1, 1, (17, 2)) * np.radians(40.0)
        fit, _ = simulate_observations(device, q[:16], sigma_t, sigma_r, rng)
        result = calibrate(fit, "factor-graph", per_pose_error="none")
        truth = Observations.from_arrays(q[16:], device.T_cam_target(q[16:]), sigma_t, sigma_r)
        v = validate(result, truth)
        own = v.predicted_covariance[0] - noise  # H C H^T
        assert np.linalg.eigvalsh(own).min() > 0, "no estimate's uncertainty in the prediction"
        e = v.residuals_after.r[0]
        total += float(e @ np.linalg.solve(own, e))
    lo, hi = st.chi2.ppf([5e-4, 1 - 5e-4], 6 * n)
    assert lo < total < hi, (total, lo, hi)


def test_crossval_command_json_follows_the_spec(tmp_path, capsys):
    out, html = tmp_path / "cv.json", tmp_path / "cv.html"
    argv = ["crossval", str(POSITIONER / "observations.csv"), "--mechanism",
            str(POSITIONER / "mechanism.toml"), "--folds", "5", "--workers", "1", "--json",
            "-o", str(out), "--report", str(html)]  # fmt: skip
    assert main(argv) == 0
    data = json.loads(capsys.readouterr().out)
    assert data == json.loads(out.read_text())
    for key in ("position_mean_m", "rotation_mean_rad", "mean_chi2_per_dof"):
        assert set(data[key]) == {"mean", "sd"} and data[key]["mean"] > 0
    assert "pointing_rms_arcmin" not in data  # the positioner does not point
    assert len(data["folds"]) == 5
    for f in data["folds"]:
        assert {"rows", "position_mean_m", "rotation_mean_rad", "mean_chi2_per_dof"} <= set(f)
    rows = sorted(r for f in data["folds"] for r in f["rows"])
    assert rows == list(range(103))
    # the noise is estimated: each held-out row is referred to F(6, nu) (scipy's F and chi2)
    for f in data["folds"]:
        chi2 = np.array([r["chi2"] for r in f["held_out"]])
        nu = np.array([r["reference_dof"] for r in f["held_out"]], float)
        assert np.all(np.isfinite(nu) & (nu > 6))
        p = st.f.sf(chi2 / 6, 6, nu)
        np.testing.assert_allclose([r["p_value"] for r in f["held_out"]], p, rtol=1e-7)
        np.testing.assert_allclose([r["chi2_equivalent_per_dof"] for r in f["held_out"]],
                                   st.chi2.isf(p, 6) / 6, rtol=1e-7)  # fmt: skip
        assert f["mean_chi2_equivalent_per_dof"] == pytest.approx(
            np.mean(st.chi2.isf(p, 6) / 6), rel=1e-7)  # fmt: skip
    assert set(data["mean_chi2_equivalent_per_dof"]) == {"mean", "sd"}
    # nu itself, for the first fold: its calibration again (the same predicted covariances),
    # and Satterthwaite's nu rebuilt from its definition (tests/dof_reference.py)
    mech = load_mechanism(POSITIONER / "mechanism.toml")
    obs = read_observations(POSITIONER / "observations.csv", mech.joint_names)
    fold = data["folds"][0]
    held = np.array(fold["rows"])
    fit = calibrate_rows(obs.subset(np.setdiff1d(np.arange(103), held)), level="pose",
                         mechanism=mech)  # fmt: skip
    S = np.array([r["predicted_covariance"] for r in fold["held_out"]])
    np.testing.assert_allclose(validate(fit, obs.subset(held)).predicted_covariance, S,
                               rtol=1e-6, atol=1e-18)  # fmt: skip
    nu = np.array([r["reference_dof"] for r in fold["held_out"]], float)
    np.testing.assert_allclose(nu, reference_dof(fit, mech, obs.subset(held), S), rtol=1e-5)
    page = html.read_text()
    assert "Cross-validation" in page and "Predicted against actual" in page
    assert "referred to F(6, ν)" in page
    assert "http://" not in page.replace("http://www.w3.org", "")


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--folds", "1"], "--folds must be at least 2"),
        (["--repeat", "0"], "--repeat must be at least 1"),
        (["--refine-intrinsics"], "--refine-intrinsics needs a DATASET"),
        (["--level", "corner"], "--level corner needs a DATASET"),
    ],
)
def test_crossval_bad_options_exit_2(extra, message, capsys):
    argv = ["crossval", str(POSITIONER / "observations.csv"), "--mechanism",
            str(POSITIONER / "mechanism.toml"), "--workers", "1", *extra]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_crossval_of_a_missing_file_exits_2(tmp_path, capsys):
    assert main(["crossval", str(tmp_path / "none.csv")]) == 2
    assert "none.csv" in capsys.readouterr().err


def test_a_fold_that_does_not_converge_is_named(monkeypatch):
    """A fold whose calibration does not converge (a fake solve raises for the fold that holds
    out row 3) stops the cross-validation with the fold's held-out rows in the message."""
    import spherical_calib.calibration as calibration
    from spherical_calib.exceptions import ConvergenceError

    rng = np.random.default_rng(2)
    device = random_device(rng)
    obs, _ = simulate_observations(device, workspace_grid(4, 40.0), 20e-6, 1e-4, rng)
    real = calibration.calibrate_rows

    def flaky(observations, corners=None, **options):
        if not np.any(np.all(np.isclose(observations.joints, obs.joints[2]), axis=1)):
            raise ConvergenceError("hand-eye refinement did not converge in 50 iterations")
        return real(observations, corners, **options)

    monkeypatch.setattr(calibration, "calibrate_rows", flaky)
    with pytest.raises(ConvergenceError, match=r"the fold holding out row 3 \(fitted to 15 rows\)"):
        cross_validate_rows(obs, level="pose", workers=1, baseline=False)


def test_a_fold_whose_calibration_does_not_converge_is_flagged(monkeypatch):
    """A fold whose calibration returns converged: false (here its noise model is given one
    round, so it cannot settle) still counts in the figures, and the table, the JSON and the
    report say which folds and why; the others are not flagged."""
    import spherical_calib.calibration as calibration
    from spherical_calib.calibration import noise_model
    from spherical_calib.report.crossval import build_folds, build_summary

    rng = np.random.default_rng(2)
    device = random_device(rng)
    obs, _ = simulate_observations(device, workspace_grid(4, 40.0), 20e-6, 1e-4, rng)
    # No noise given: the noise model estimates it, so it has rounds to settle (with the noise
    # given and no per-pose term supported, one round settles it).
    from spherical_calib.measurements import Observations

    obs = Observations.from_arrays(obs.joints, obs.T_cam_target)
    real, rounds = calibration.calibrate_rows, noise_model.NOISE_ROUNDS

    def one_round_for_row_3(observations, corners=None, **options):
        held_3 = not np.any(np.all(np.isclose(observations.joints, obs.joints[2]), axis=1))
        monkeypatch.setattr(noise_model, "NOISE_ROUNDS", 1 if held_3 else rounds)
        return real(observations, corners, **options)

    monkeypatch.setattr(calibration, "calibrate_rows", one_round_for_row_3)
    cv = cross_validate_rows(obs, level="pose", workers=1, baseline=False)
    bad = cv.unconverged()
    assert [list(f.rows) for f in bad] == [[2]]
    assert "did not settle in 1 rounds" in bad[0].convergence
    assert "warning: 1 of 16 fold(s) did not converge" in cv.table()
    data = cv.to_json_dict()
    assert data["folds_not_converged"] == 1
    assert [f["converged"] for f in data["folds"]].count(False) == 1
    card = [c for c in build_summary(cv)["cards"] if c["k"] == "fits converged"]
    assert card and card[0]["v"] == "15 of 16" and card[0]["cls"] == "warn"
    assert sum(r[-1] != "yes" for r in build_folds(cv)["rows"]) == 1


def test_a_free_poses_derivative_by_the_intrinsics_is_its_numerical_one():
    """FreePoses.d_intrinsics (the normal equations moved with the intrinsics) against
    central differences of the fit itself, every intrinsic, three pictures of a 6 x 5 grid
    seen through a distorting lens (exact pixels: the Gauss-Newton derivative is then exact)."""
    from dataclasses import replace

    from factors.camera import pixel_from_camera_point
    from spherical_calib.calibration.corners import free_pose_fit
    from spherical_calib.kinematics.lie import make_pose, so3_exp, so3_log
    from spherical_calib.measurements import CornerData

    k = np.array([900.0, 905.0, 640.0, 500.0, -0.12, 0.05, 4e-4, -3e-4, 0.01])
    gx, gy = np.meshgrid(np.arange(6) * 0.02, np.arange(5) * 0.02)
    grid = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    poses = [make_pose(so3_exp(np.array(w)), np.array(t)) for w, t in (
        ([0.3, -0.2, 0.1], [-0.05, -0.04, 0.45]), ([-0.25, 0.35, -0.2], [0.0, -0.06, 0.5]),
        ([0.1, 0.4, 0.6], [-0.08, 0.01, 0.4]))]  # fmt: skip
    pixels = [pixel_from_camera_point(grid @ T[:3, :3].T + T[:3, 3], k) for T in poses]
    corners = CornerData(
        picture=np.repeat(np.arange(3), len(grid)), points_target=np.tile(grid, (3, 1)),
        pixels=np.concatenate(pixels), intrinsics=k, image_size=(1280, 1024),
        pnp_ssr_px2=np.full(3, np.nan), n_rows=3,
    )  # fmt: skip
    start = np.array([T @ make_pose(so3_exp(np.full(3, 0.01)), np.full(3, 0.002)) for T in poses])
    fit = free_pose_fit(corners, start)
    assert np.allclose(fit.T_cam_target, poses, atol=1e-10)
    step = np.array([0.01, 0.01, 0.01, 0.01, 1e-5, 1e-5, 1e-6, 1e-6, 1e-5])
    numeric = np.zeros((3, 6, 9))
    for j in range(9):
        moved = []
        for sign in (1.0, -1.0):
            kj = k.copy()
            kj[j] += sign * step[j]
            moved.append(free_pose_fit(replace(corners, intrinsics=kj),
                                       fit.T_cam_target).T_cam_target)  # fmt: skip
        plus, minus = moved
        numeric[:, :3, j] = (plus[:, :3, 3] - minus[:, :3, 3]) / (2 * step[j])
        dR = plus[:, :3, :3] @ np.swapaxes(minus[:, :3, :3], -1, -2)
        numeric[:, 3:, j] = so3_log(dR) / (2 * step[j])
    scale = np.max(np.abs(numeric), axis=(0, 1))
    assert np.all(np.abs(fit.d_intrinsics - numeric) <= 1e-5 * scale + 1e-12), np.max(
        np.abs(fit.d_intrinsics - numeric) / scale
    )


def test_held_out_pictures_at_refined_intrinsics_are_predicted_honestly(tmp_path):
    """A held-out picture posed at the fold's refined intrinsics shares their error with the
    fitted mount: without counting that share its predictive chi2/6 read 0.49 over 100
    rendered devices with the camera on the platform, now 0.978 (benchmarks/corner_level.py
    --cases platform --draws 100 --refine-intrinsics). Three devices, 10 held-out pictures
    each (0.93 here; 0.49 without the share): the SE of the mean is about 0.075, the bounds
    about 3 of them."""
    from spherical_calib.validation.corner_study import corner_study

    study = corner_study(tmp_path, case="platform", n_draws=3, seed=4, refine_intrinsics=True)
    assert 0.65 <= float(np.mean(study.predictive)) <= 1.3, study.predictive


def test_the_refined_intrinsics_share_survives_result_json_and_validate_uses_it(tmp_path):
    """With the camera on the platform (whose mount tangent result.json names as T_M_cam's):
    calibrate --refine-intrinsics writes the intrinsics' covariance and cross-covariance, they
    read back to the result's own (chain tangents), and validate of the DATASET, its poses
    re-solved at the refined camera, predicts every picture as the in-memory result does with
    crossval's held-out poses (free_pose_rows): the same chi2 to 2% (the detector's PnP and the
    corners' own fit differ slightly), where without the share the mean is 0.73 of it; the
    validate command prints the same figure."""
    from spherical_calib.api import calibrate_dataset
    from spherical_calib.cli.main import main
    from spherical_calib.io.detections import read_corner_data
    from spherical_calib.io.result_json import read_result
    from spherical_calib.validation.crossval import free_pose_rows
    from spherical_calib.validation.sources import read_validation_input

    data = tmp_path / "d"
    assert main(["simulate", str(data), "--camera-on", "platform", "--grid", "4", "--seed",
                 "5", "-q"]) == 0  # fmt: skip
    assert main(["detect", str(data), "-q"]) == 0
    out = tmp_path / "r.json"
    assert main(["calibrate", str(data), "--camera-on", "platform", "--refine-intrinsics",
                 "-o", str(out), "-q"]) == 0  # fmt: skip
    saved = json.loads(out.read_text())
    assert saved["intrinsics_covariance"]["cross_order"] == saved["covariance"]["order"]
    assert any(n.startswith("T_M_cam.") for n in saved["covariance"]["order"])
    model = read_result(out)
    res = calibrate_dataset(data, refine_intrinsics=True, mechanism=model.mechanism)
    C_kk, C_uk = res.intrinsics_covariance
    np.testing.assert_allclose(model.intrinsics_covariance[0], C_kk, rtol=1e-6,
                               atol=1e-9 * np.abs(C_kk).max())  # fmt: skip
    np.testing.assert_allclose(model.intrinsics_covariance[1], C_uk, rtol=1e-6,
                               atol=1e-9 * np.abs(C_uk).max())  # fmt: skip
    data_in = read_validation_input(model, data)
    assert data_in.intrinsics_jacobian.shape == (len(data_in.observations), 6, 9)
    from_file = validate(model, data_in.observations, in_sample=True,
                         corner_variance=data_in.corner_variance,
                         intrinsics_jacobian=data_in.intrinsics_jacobian)  # fmt: skip
    obs = read_observations(data / "observations.csv", model.mechanism.joint_names)
    rows, variance, d_k = free_pose_rows(res, obs, read_corner_data(data, obs))
    in_memory = validate(res, rows, in_sample=True, corner_variance=variance,
                         intrinsics_jacobian=d_k)  # fmt: skip
    np.testing.assert_allclose(from_file.chi2, in_memory.chi2, rtol=0.02)
    without = validate(model, data_in.observations, in_sample=True,
                       corner_variance=data_in.corner_variance)  # fmt: skip
    assert np.mean(without.chi2) < 0.9 * np.mean(from_file.chi2)  # the share matters here
    report = tmp_path / "v.json"
    assert main(["validate", "--model", str(out), str(data), "--in-sample", "-o", str(report),
                 "-q"]) == 0  # fmt: skip
    printed = json.loads(report.read_text())
    rows_chi2 = [row["chi2"] for row in printed["rows"]]
    np.testing.assert_allclose(rows_chi2, from_file.chi2, rtol=1e-9)
