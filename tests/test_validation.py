"""Validation on held-out data: known truths, the JSON form, and the validate command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from dof_reference import reference_dof

from spherical_calib.api import calibrate
from spherical_calib.calibration.problem import as_mechanism
from spherical_calib.cli.main import main
from spherical_calib.compensation import angle_between
from spherical_calib.io.observations import Observations, write_observations
from spherical_calib.io.result_json import read_result, write_json
from spherical_calib.kinematics import platform_pose, pointing_direction
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.simulation import random_device, simulate_observations
from spherical_calib.validation import validate

SIGMA_T, SIGMA_R = 20e-6, 1e-4
ARCSEC = 180 / math.pi * 3600


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    """A device calibrated on 64 poses and 40 held-out noisy poses at other joint values.
    Returns (device, result, held-out observations, result.json path, held-out CSV path)."""
    rng = np.random.default_rng(21)
    device = random_device(rng)
    obs, _ = simulate_observations(device, workspace_grid(8, 40.0), SIGMA_T, SIGMA_R, rng)
    result = calibrate(obs, "factor-graph")
    q_held = rng.uniform(-1, 1, (40, 2)) * np.radians(42.0)
    held, _ = simulate_observations(device, q_held, SIGMA_T, SIGMA_R, rng)
    folder = tmp_path_factory.mktemp("validation")
    write_json(result.to_json_dict(), folder / "result.json")
    dataset = folder / "DATASET"
    dataset.mkdir()
    write_observations(held, dataset / "observations.csv")
    return device, result, held, folder / "result.json", dataset


def test_the_true_model_on_noise_free_data_is_exact(scenario):
    device, _, held, _, _ = scenario
    clean = Observations.from_arrays(held.q, device.T_cam_target(held.q), SIGMA_T, SIGMA_R)
    v = validate(device, clean)
    assert v.residuals_after.rms_position_um() < 1e-6
    assert v.residuals_after.rms_rotation_arcsec() < 1e-6
    assert np.max(v.pointing_after_rad) < 1e-10
    # "before" pointing: the angle between the nominal and the true platform axes at q.
    truth = angle_between(
        pointing_direction(platform_pose(held.q)),
        pointing_direction(platform_pose(held.q, device.errors)),
    )
    np.testing.assert_allclose(v.pointing_before_rad, truth, atol=1e-12)
    assert v.residuals_before.rms_position_um() > 50.0


def test_held_out_residuals_fall_to_the_noise(scenario):
    device, result, held, _, _ = scenario
    v = validate(result, held)
    j = v.to_json_dict()
    # |n_t| and |n_r| of 3-D isotropic noise have RMS sqrt(3) sigma.
    noise_um, noise_arcsec = math.sqrt(3) * SIGMA_T * 1e6, math.sqrt(3) * SIGMA_R * ARCSEC
    assert 0.7 * noise_um < j["position_rms_um"]["after"] < 1.4 * noise_um
    assert 0.7 * noise_arcsec < j["rotation_rms_arcsec"]["after"] < 1.4 * noise_arcsec
    assert j["position_rms_um"]["before"] > 3 * j["position_rms_um"]["after"]
    assert j["rotation_rms_arcsec"]["before"] > 3 * j["rotation_rms_arcsec"]["after"]
    assert j["pointing_rms_arcmin"]["after"] < j["pointing_rms_arcmin"]["before"] / 5
    assert j["n_poses"] == 40 and len(j["pointing_arcmin"]["after"]) == 40
    rms = math.sqrt(np.mean(np.square(j["pointing_arcmin"]["before"])))
    assert j["pointing_rms_arcmin"]["before"] == pytest.approx(rms)
    # A CalibratedModel read back from result.json gives the same figures.
    again = validate(read_result(scenario[3]), held).to_json_dict()
    assert again["pointing_rms_arcmin"] == pytest.approx(j["pointing_rms_arcmin"], rel=1e-9)
    assert "pointing" in v.table()


def test_validate_cli_on_a_dataset(scenario, tmp_path, capsys):
    _, result, held, model, dataset = scenario
    out = tmp_path / "validation.json"
    assert main(["validate", "--model", str(model), str(dataset), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "before" in printed and "after" in printed and "arcmin" in printed
    data = json.loads(out.read_text())
    for key in ("position_rms_um", "rotation_rms_arcsec", "pointing_rms_arcmin"):
        assert set(data[key]) >= {"before", "after"}
    expected = validate(result, held).to_json_dict()["pointing_rms_arcmin"]["after"]
    assert data["pointing_rms_arcmin"]["after"] == pytest.approx(expected, rel=1e-6)
    csv_path = dataset / "observations.csv"
    assert main(["validate", "--model", str(model), str(csv_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n_poses"] == 40


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (None, "file not found"),
        ("DIR", "no observations.csv"),
        ("q1,q5\n0,0\n", "header lacks"),
        ("q1,q5,tx,ty,tz,qw,qx,qy,qz\n", "no observations"),
        ("FAR", "outside the limits"),
    ],
)
def test_validate_cli_bad_input_exits_2(content, expected, scenario, tmp_path, capsys):
    _, _, held, model, dataset = scenario
    path = tmp_path / "bad.csv"
    if content == "DIR":
        path = tmp_path / "EMPTYSET"
        path.mkdir()
    elif content == "FAR":
        lines = (dataset / "observations.csv").read_text().splitlines()
        cells = lines[2].split(",")
        cells[0] = repr(math.radians(60.0))
        path.write_text("\n".join([lines[0], lines[1], ",".join(cells), *lines[3:]]) + "\n")
    elif content is not None:
        path.write_text(content)
    out = tmp_path / "v.json"
    assert main(["validate", "--model", str(model), str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    if content == "FAR":
        assert "row 2" in err[0]
    assert not out.exists()


def test_a_held_out_set_of_two_rows_validates_without_the_nominal_refit(scenario, tmp_path,
                                                                       capsys):  # fmt: skip
    """Two rows are too few to re-fit the nominal model's two poses ("before" is absent), but
    each row's prediction, covariance and chi2 are there."""
    _, _, held, model, _ = scenario
    path = tmp_path / "two.csv"
    write_observations(held.subset([0, 1]), path)
    assert main(["validate", "--model", str(model), str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["n_poses"] == 2 and data["position_rms_um"]["before"] is None
    assert len(data["rows"]) == 2 and all(np.isfinite(r["chi2"]) for r in data["rows"])


def test_validate_takes_the_results_own_mechanism_and_refuses_another(scenario, tmp_path,
                                                                      capsys):  # fmt: skip
    _, _, held, model, _ = scenario
    path = tmp_path / "held.csv"
    write_observations(held, path)
    same = tmp_path / "five_bar.toml"
    same.write_text('[mechanism]\ntype = "five-bar"\n')
    assert main(["validate", "--model", str(model), str(path), "--mechanism", str(same),
                 "-q"]) == 0  # fmt: skip
    other = tmp_path / "known.toml"
    other.write_text('[mechanism]\ntype = "known-poses"\n')
    assert main(["validate", "--model", str(model), str(path), "--mechanism", str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "known.toml" in err[0] and "five-bar" in err[0]


def test_held_out_rows_are_referred_to_f_with_the_noise_models_dof(scenario):
    """Each held-out row's chi2 / 6 against F(6, nu), nu from what the noise model estimated
    (here the measurement noise, from 24 rows without sigmas): nu is Satterthwaite's from
    the recorded Cov(theta), rebuilt from its definition (tests/dof_reference.py: the
    components' dS by central differences), the p-value and the chi2 equivalent are scipy's
    F and chi2 of that nu, the same after result.json is read back
    (Cov(theta) is recorded), and with nothing estimated nu is infinite (chi2(6))."""
    import scipy.stats as st

    device, _, held, _, _ = scenario
    rng = np.random.default_rng(5)
    fit, _ = simulate_observations(device, workspace_grid(5, 40.0), SIGMA_T, SIGMA_R, rng)

    def bare(o):
        return Observations.from_arrays(o.q, o.T_cam_target, math.nan, math.nan)

    result = calibrate(bare(fit), "factor-graph")
    assert result.measurement_noise.kind == "estimated"
    path = scenario[3].parent / "estimated.json"
    write_json(result.to_json_dict(), path)
    held = bare(held)
    v = validate(result, held)
    j = v.to_json_dict()
    nu = np.array([r["reference_dof"] for r in j["rows"]], float)
    chi2 = np.array([r["chi2"] for r in j["rows"]])
    assert np.all(np.isfinite(nu)) and np.all((nu > 6) & (nu < 500)), nu
    # nu itself against Satterthwaite's, built from its definition (tests/dof_reference.py)
    mech = as_mechanism(result.mechanism)
    np.testing.assert_allclose(nu, reference_dof(result, mech, held, v.predicted_covariance),
                               rtol=1e-5)  # fmt: skip
    p = st.f.sf(chi2 / 6, 6, nu)
    np.testing.assert_allclose([r["p_value"] for r in j["rows"]], p, rtol=1e-7)
    np.testing.assert_allclose([r["chi2_equivalent_per_dof"] for r in j["rows"]],
                               st.chi2.isf(p, 6) / 6, rtol=1e-7)  # fmt: skip
    assert j["mean_chi2_equivalent_per_dof"] == pytest.approx(np.mean(st.chi2.isf(p, 6) / 6))
    again = validate(read_result(path), held)
    np.testing.assert_allclose(again.chi2_dof, v.chi2_dof, rtol=1e-9)
    assert "referred to F(6, nu)" in v.table()
    none = calibrate(scenario[2], "factor-graph", per_pose_error="none")  # sigmas given
    w = validate(none, scenario[2].subset(np.arange(5)), in_sample=True)
    assert np.all(np.isinf(w.chi2_dof))
    assert all(r["reference_dof"] == "inf" for r in w.to_json_dict()["rows"])
    np.testing.assert_allclose(w.p_value, st.chi2.sf(w.chi2, 6), rtol=1e-9)


def test_a_malformed_noise_model_record_is_named(scenario, tmp_path):
    """A hand-edited result.json whose Cov(theta) is not a matrix: validate names the key."""
    from spherical_calib.exceptions import InputError

    _, _, held, path, _ = scenario
    data = json.loads(path.read_text())
    data["info"]["noise_model"]["covariance"] = {"names": ["q1 reading"], "matrix": [[1, 2]]}
    bad = tmp_path / "bad.json"
    write_json(data, bad)
    with pytest.raises(InputError, match="info.noise_model.covariance is malformed"):
        validate(read_result(bad), held)
