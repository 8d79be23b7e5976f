"""Pointing compensation: the analytic Jacobian, the solver, issue 5's target, export and CLI."""

from __future__ import annotations

import csv
import json

import numpy as np
import oracle
import pytest

from spherical_calib.api import calibrate
from spherical_calib.cli.main import main
from spherical_calib.compensation import (
    RAD_TO_ARCMIN,
    angle_between,
    compensate,
    pointing_direction_and_jacobian,
    pointing_sigma,
    pointing_study,
    workspace_directions,
)
from spherical_calib.exceptions import KinematicsError
from spherical_calib.io.result_json import read_result, write_json
from spherical_calib.kinematics import (
    Geometry,
    inverse_kinematics,
    load_geometry,
    platform_pose,
    pointing_direction,
)
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.simulation import random_device, random_errors, simulate_observations

NOMINAL = Geometry.nominal()


@pytest.fixture(scope="module")
def calibrated():
    """Issue 5's set-up: a device with realistic errors (0.3 mm / 0.3 deg), calibrated from 64
    noisy poses (20 µm, 1e-4 rad) with the factor graph. Returns (device, result)."""
    rng = np.random.default_rng(1)
    device = random_device(rng)
    obs, _ = simulate_observations(device, workspace_grid(8, 40.0), 20e-6, 1e-4, rng)
    return device, calibrate(obs, "factor-graph")


@pytest.fixture(scope="module")
def result_json(calibrated, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "result.json"
    write_json(calibrated[1].to_json_dict(), path)
    return path


def _true_geometry(device) -> Geometry:
    return device.geometry.with_errors(device.errors)


def test_direction_jacobian_matches_central_differences():
    rng = np.random.default_rng(7)
    geometry = NOMINAL.with_errors(random_errors(rng, 1e-3, 1.0))
    q = rng.uniform(-0.7, 0.7, (6, 2))
    u, u_D_q = pointing_direction_and_jacobian(q, geometry)
    assert u.shape == (6, 3) and u_D_q.shape == (6, 3, 2)
    h = 1e-6
    for j in range(2):
        dq = np.zeros(2)
        dq[j] = h
        up = pointing_direction(platform_pose(q + dq, None, geometry))
        um = pointing_direction(platform_pose(q - dq, None, geometry))
        np.testing.assert_allclose(u_D_q[..., j], (up - um) / (2 * h), atol=1e-9)


def test_nominal_model_gives_the_closed_form_inverse():
    d = workspace_directions(np.random.default_rng(2), 20)
    res = compensate(d, NOMINAL)
    np.testing.assert_allclose(res.q, inverse_kinematics(d), atol=1e-12)
    assert res.max_iterations <= 1 and np.all(res.residual_rad < 1e-10)


def test_compensation_is_exact_on_a_known_geometry():
    rng = np.random.default_rng(3)
    true = NOMINAL.with_errors(random_errors(rng, 1e-3, 1.0))
    d = workspace_directions(rng, 60, 38.0).reshape(3, 20, 3)
    res = compensate(d, true)
    assert res.q.shape == (3, 20, 2) and res.residual_rad.shape == (3, 20)
    achieved = pointing_direction(platform_pose(res.q, None, true))
    assert np.max(angle_between(achieved, d)) < 1e-10
    assert np.max(res.residual_rad) < 1e-10 and res.max_iterations <= 5
    # The nominal command is visibly off on this device, and the start was the nominal IK.
    assert np.min(res.nominal_error_rad) > 1e-4
    np.testing.assert_allclose(res.q_nominal, inverse_kinematics(d), atol=1e-12)


def test_bad_directions_raise_with_their_indices():
    geometry = NOMINAL.with_errors(random_errors(np.random.default_rng(4), 3e-4, 0.3))
    good = workspace_directions(np.random.default_rng(5), 4)
    beyond = pointing_direction(platform_pose(np.radians([[44.0, 60.0]])))
    cases = {
        "out_of_limits": beyond[0],
        "unreachable": np.array([1.0, 0.0, 0.0]),  # home points along -x
        "singular": np.array([0.0, 0.0, 1.0]),  # along joint 1's axis
    }
    for kind, bad in cases.items():
        d = np.concatenate([good[:2], bad[None], good[2:]])
        with pytest.raises(KinematicsError) as info:
            compensate(d, geometry)
        assert info.value.kind == kind and info.value.indices == (2,), (kind, info.value)
    assert compensate(beyond, geometry, check_limits=False).residual_rad[0] < 1e-10
    with pytest.raises(ValueError):
        compensate(np.zeros(3), geometry)


def _true_pointing_arcmin(device, directions, model_geometry):
    """Compensate on the calibrated model; measure on the truth with the independent oracle.

    Returns (before, after, sigma, residual): per direction, the angle between the wanted
    direction and the true platform axis z_M at the nominal command and at the compensated
    command, the predicted pointing sigma of the compensated command, all arcmin, and the
    solver's model residual (rad). Shapes (N,).
    """
    comp = compensate(directions, model_geometry)
    e = device.errors.vector
    u_before = np.array([oracle.platform_pose(q, e)[:3, 2] for q in comp.q_nominal])
    u_after = np.array([oracle.platform_pose(q, e)[:3, 2] for q in comp.q])
    return (
        angle_between(u_before, directions) * RAD_TO_ARCMIN,
        angle_between(u_after, directions) * RAD_TO_ARCMIN,
        comp.q,
        comp.residual_rad,
    )


#: Per direction the compensated error is a 2-D Gaussian (first order) whose total variance is
#: the predicted sigma^2; |err|^2 / sigma^2 exceeds 4.5^2 with probability at most
#: P(chi2_1 > 20.25) = 6.8e-6 (the rank-1 worst case), so over 50 directions at most 3.4e-4.
K_PER_DIRECTION = 4.5
#: The RMS over directions: (after / predicted)^2 is a weighted chi-square of mean 1; it exceeds
#: 4^2 with probability at most P(chi2_1 > 16) = 6.3e-5.
K_RMS = 4.0


def _check_always_holds(device, result, n_directions=50, seed=11):
    """What holds for every calibrated device, not only a lucky seed (see the constants)."""
    d = workspace_directions(np.random.default_rng(seed), n_directions)
    before, after, q, residual = _true_pointing_arcmin(device, d, result.calibrated_geometry)
    sigma = pointing_sigma(q, result.calibrated_geometry, result.covariance) * RAD_TO_ARCMIN
    predicted_rms = np.sqrt(np.mean(sigma**2))
    assert np.max(residual) < 1e-10  # the model is compensated exactly
    assert np.all(after <= K_PER_DIRECTION * sigma), np.max(after / sigma)
    assert np.sqrt(np.mean(after**2)) <= K_RMS * predicted_rms
    # So compensation never makes a direction worse by more than the calibration's uncertainty.
    assert np.all(after - before <= K_PER_DIRECTION * sigma)
    return np.sqrt(np.mean(before**2)), np.sqrt(np.mean(after**2)), before.max() / after.max()


def test_pointing_on_held_out_directions(calibrated):
    """Issue 5 on held-out directions, measured on the true device with the oracle: after
    compensation the true pointing error is as small as the calibration's covariance says
    (every direction within 4.5 predicted sigmas, the RMS within 4), and the nominal command
    is many arcmin off (0.3 mm / 0.3 deg errors: 11 to 60 arcmin RMS over seeds 0-39)."""
    device, result = calibrated
    before_rms, after_rms, _ = _check_always_holds(device, result)
    assert before_rms > 5.0
    assert after_rms < before_rms
    study = pointing_study(
        workspace_directions(np.random.default_rng(11), 50),
        result.calibrated_geometry,
        _true_geometry(device),
    )
    assert study.summary()["n"] == 50 and "RMS" in study.table()
    # The package's study measures the same before / after as the oracle.
    np.testing.assert_allclose(study.summary()["after_arcmin"]["rms"], after_rms, rtol=1e-6)


@pytest.mark.slow
def test_tenfold_gain_pass_rate_over_seeds():
    """The issue's "10x smaller after compensation" is statistical, not a law.

    The gain is before / after: "before" is set by the device's random errors, "after" by the
    calibration's noise, so a device with small errors and an unlucky calibration gains less.
    Measured on seeds 0-39 (this set-up, 50 held-out directions): the RMS and the max both
    improve at least 10x on 35 of 40 seeds (87.5 %; smallest gains 3.4, 5.5, 5.6, 6.1, 8.2 in
    RMS), median RMS gain about 26x. The test asserts what always holds on every seed, a pass
    rate of at least 75 % (30 of 40: the lower end of a 95 % binomial interval around 35/40)
    and a median gain of at least 10x.
    """
    gains_rms, gains_max = [], []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        device = random_device(rng)
        obs, _ = simulate_observations(device, workspace_grid(8, 40.0), 20e-6, 1e-4, rng)
        before_rms, after_rms, gain_max = _check_always_holds(device, calibrate(obs))
        gains_rms.append(before_rms / after_rms)
        gains_max.append(gain_max)
    passed = (np.array(gains_rms) >= 10) & (np.array(gains_max) >= 10)
    assert np.mean(passed) >= 0.75, np.round(gains_rms, 1)
    assert np.median(gains_rms) >= 10


def test_export_geometry_round_trips_the_calibrated_model(calibrated, result_json, tmp_path):
    _, result = calibrated
    out = tmp_path / "calibrated.toml"
    assert main(["export-geometry", "--model", str(result_json), "-o", str(out), "-q"]) == 0
    text = out.read_text()
    assert "# source:" in text and "# date:" in text and "# method: factor-graph" in text
    loaded = load_geometry(out)
    q = workspace_grid(7, 44.0)
    np.testing.assert_allclose(
        platform_pose(q, geometry=loaded), platform_pose(q, errors=result.errors), atol=1e-12
    )
    # --geometry accepts it.
    assert main(["identifiability", "--geometry", str(out), "--grid", "4", "--json", "-q"]) == 0


def test_compensate_cli_one_direction(calibrated, result_json, capsys):
    _, result = calibrated
    d = workspace_directions(np.random.default_rng(12), 1)[0]
    arg = ",".join(repr(float(x)) for x in d)
    expected = compensate(d, result.calibrated_geometry).q
    assert main(["compensate", "--model", str(result_json), f"--direction={arg}"]) == 0
    printed = capsys.readouterr().out
    assert "q1" in printed and "deg" in printed and "rad" in printed
    assert f"{expected[0]:+.12f}" in printed and f"{expected[1]:+.12f}" in printed
    assert main(["compensate", "--model", str(result_json), f"--direction={arg}", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(data["q_rad"], expected, atol=1e-15)
    assert data["predicted_error_rad"] < 1e-10 and data["frame"] == "base {0}"


def test_compensate_cli_csv(calibrated, result_json, tmp_path, capsys):
    _, result = calibrated
    d = workspace_directions(np.random.default_rng(13), 8)
    src = tmp_path / "dirs.csv"
    src.write_text("x,y,z\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in d))
    out = tmp_path / "q.csv"
    assert (
        main(["compensate", "--model", str(result_json), "--directions", str(src), "-o", str(out)])
        == 0
    )
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    q = np.array([[float(r["q1"]), float(r["q5"])] for r in rows])
    np.testing.assert_allclose(q, compensate(d, result.calibrated_geometry).q, atol=1e-15)
    assert all(float(r["predicted_error_rad"]) < 1e-10 for r in rows)
    assert all(float(r["pointing_sigma_rad"]) > 0 for r in rows)
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--direction=1,2"], "three"),
        (["--direction=0,0,0"], "not all zero"),
        (["--direction=1,0,0"], "unreachable"),
        (["--directions", "CSV:x,y,z\n-1,0,0\n1,0,0\n"], "row 2"),
        (["--directions", "CSV:x,y\n-1,0\n"], "header lacks"),
        (["--directions", "CSV:x,y,z\n-1,a,0\n"], "not a number"),
        (["--directions", "missing.csv"], "file not found"),
    ],
)
def test_compensate_cli_bad_input_exits_2(args, expected, result_json, tmp_path, capsys):
    if len(args) == 1:
        pass
    elif args[1].startswith("CSV:"):
        path = tmp_path / "bad.csv"
        path.write_text(args[1][4:])
        args = [args[0], str(path)]
    elif args[1] == "missing.csv":
        args = [args[0], str(tmp_path / "missing.csv")]
    out = tmp_path / "q.csv"
    extra = ["-o", str(out)] if args[0] == "--directions" else []
    assert main(["compensate", "--model", str(result_json), *args, *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not out.exists() and not list(tmp_path.glob("*.part"))


def test_model_commands_reject_a_bad_model(tmp_path, capsys):
    bad = tmp_path / "result.json"
    bad.write_text('{"method": "first-order"}')
    assert main(["export-geometry", "--model", str(bad), "-o", str(tmp_path / "g.toml")]) == 2
    assert main(["compensate", "--model", str(tmp_path / "none.json"), "--direction=-1,0,0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "error_parameters" in err[0] and "file not found" in err[1]
    assert not (tmp_path / "g.toml").exists()


def test_read_result_model_matches_the_result(calibrated, result_json):
    _, result = calibrated
    model = read_result(result_json)
    d = workspace_directions(np.random.default_rng(14), 5)
    np.testing.assert_allclose(
        compensate(d, model.calibrated_geometry, model.geometry).q,
        compensate(d, result.calibrated_geometry).q,
        atol=1e-14,
    )
