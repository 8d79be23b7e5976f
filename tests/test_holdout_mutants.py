"""validate()'s predictions where test_validation does not look (for scripts/mutation.py):
the noise assumed for rows without sigmas, each row's chi2 and p-value against a closed form
and scipy, and which rows count as fitted."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats as st

from spherical_calib.api import calibrate
from spherical_calib.exceptions import InputError
from spherical_calib.io.observations import Observations
from spherical_calib.simulation import random_device, simulate_observations
from spherical_calib.validation import validate
from spherical_calib.validation.holdout import (
    fitted_overlap,
    measurement_covariance,
    predicted_covariance,
)


@pytest.fixture(scope="module")
def device_and_rows():
    rng = np.random.default_rng(41)
    device = random_device(rng)
    q = rng.uniform(-1, 1, (6, 2)) * np.radians(40.0)
    obs, _ = simulate_observations(device, q, 20e-6, 1e-4, rng)
    return device, obs


def test_rows_without_sigmas_get_the_stated_default_noise_or_the_given_one(device_and_rows):
    """A model without covariance or noise of its own (the simulated truth) predicts each row
    with the row's own sigmas, else the given ones, else 20 µm and 1e-4 rad; chi2 is
    r^T S^-1 r and its p-value chi2(6)'s (scipy), nothing estimated (nu inf)."""
    device, obs = device_and_rows
    bare = Observations.from_arrays(obs.q, obs.T_cam_target, np.r_[math.nan, 5e-6, [math.nan] * 4],
                                    np.r_[math.nan, 3e-5, [math.nan] * 4])  # fmt: skip
    for kwargs, (st_, sr_) in (({}, (20e-6, 1e-4)), ({"sigma_t": 7e-6, "sigma_r": 4e-5},
                                                     (7e-6, 4e-5))):  # fmt: skip
        v = validate(device, bare, **kwargs)
        want = np.tile(np.diag([st_**2] * 3 + [sr_**2] * 3), (6, 1, 1))
        want[1] = np.diag([5e-6**2] * 3 + [3e-5**2] * 3)  # the row's own sigmas
        np.testing.assert_allclose(v.predicted_covariance, want, rtol=1e-12, atol=0)
        r = v.residuals_after.r
        chi2 = np.array([r[k] @ np.linalg.inv(want[k]) @ r[k] for k in range(6)])
        np.testing.assert_allclose(v.chi2, chi2, rtol=1e-9)
        assert np.all(np.isinf(v.chi2_dof))
        np.testing.assert_allclose(v.p_value, st.chi2.sf(chi2, 6), rtol=1e-9)
        np.testing.assert_allclose(v.chi2_equivalent, chi2 / 6, rtol=1e-12)
        assert v.mean_chi2_per_dof == pytest.approx(np.mean(chi2) / 6, rel=1e-12)
        # no per-pose error: the residuals' Mahalanobis norm is the same chi2
        np.testing.assert_allclose(v.residuals_after.mahalanobis2, chi2, rtol=1e-9)
        rows = v.to_json_dict()["rows"]
        assert [x["chi2"] for x in rows] == pytest.approx(list(chi2), rel=1e-9)
        assert all(x["reference_dof"] == "inf" for x in rows)
    # the truth on its own noisy rows: chi2 sums to chi2(36) (6 independent rows)
    lo, hi = st.chi2.ppf([5e-4, 1 - 5e-4], 36)
    assert lo < np.sum(validate(device, obs).chi2) < hi


def test_fitted_rows_are_the_same_joints_and_the_same_picture(device_and_rows):
    """Rows count as fitted when their joints match one the result was fitted to and, where
    both have pictures, the picture too; fitted rows are refused unless in-sample, and then
    named."""
    device, _ = device_and_rows
    rng = np.random.default_rng(42)
    q = rng.uniform(-1, 1, (16, 2)) * np.radians(40.0)
    obs, _ = simulate_observations(device, q, 20e-6, 1e-4, rng)
    named = Observations.from_arrays(obs.q, obs.T_cam_target, obs.sigma_t, obs.sigma_r,
                                     image=[f"img{k:02d}.png" for k in range(16)])  # fmt: skip
    result = calibrate(named, "factor-graph", per_pose_error="none")
    mixed = named.subset([3, 5])
    other_q = Observations.from_arrays(obs.q[[3]] + 1e-3, obs.T_cam_target[[3]], 20e-6, 1e-4,
                                       image=["img03.png"])  # fmt: skip
    other_image = Observations.from_arrays(obs.q[[3]], obs.T_cam_target[[3]], 20e-6, 1e-4,
                                           image=["elsewhere.png"])  # fmt: skip
    assert list(fitted_overlap(result, mixed)) == [0, 1]
    assert list(fitted_overlap(result, other_q)) == []
    assert list(fitted_overlap(result, other_image)) == []
    no_images = Observations.from_arrays(obs.q[[5]], obs.T_cam_target[[5]], 20e-6, 1e-4)
    assert list(fitted_overlap(result, no_images)) == [0]
    with pytest.raises(InputError, match=r"2 of 2 rows were fitted .*img03.png, img05.png"):
        validate(result, mixed)
    with pytest.raises(InputError, match=r"1 of 1 rows were fitted .*\(row 1\)"):
        validate(result, no_images)
    v = validate(result, mixed, in_sample=True)
    # the prediction itself, with the result's own mechanism
    r, S = predicted_covariance(result, mixed.joints, mixed.T_cam_target,
                                measurement_covariance(result, mixed))  # fmt: skip
    np.testing.assert_allclose(S, v.predicted_covariance, rtol=1e-12)
    np.testing.assert_allclose(r, v.residuals_after.r, rtol=1e-12, atol=1e-18)
    assert v.label == "in-sample" and v.in_sample_rows == (0, 1)
    assert v.to_json_dict()["in_sample_rows"] == [0, 1]
    assert validate(result, other_image).label == "held-out"
    assert "IN-SAMPLE" in v.table() and "IN-SAMPLE" not in validate(result, other_image).table()


def test_a_pictures_own_corner_variance_gives_its_posterior_dof():
    """At the corner level with a finite prior dof nu0, a new picture's PnP covariance is
    scaled by its moderated corner variance, whose relative variance is 2 / (nu_k + nu0): with
    nothing else estimated and S that covariance alone, Satterthwaite's nu is nu_k + nu0."""
    from types import SimpleNamespace

    from spherical_calib.calibration.problem import as_mechanism
    from spherical_calib.measurements import MeasurementNoise
    from spherical_calib.validation.holdout import prediction_dof

    mech = as_mechanism(None)
    noise = MeasurementNoise("corners", s0_px=0.1, prior_dof=50.0)
    model = SimpleNamespace(info={}, measurement_noise=noise, per_pose_error=None)
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 6, 6))
    M = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(6)
    own_dof = np.array([30.0, 94.0, 250.0])
    nu = prediction_dof(model, mech, M, np.zeros((3, 6, 6)), np.zeros((3, 6, mech.n_params)), M,
                        (np.ones(3), own_dof))  # fmt: skip
    np.testing.assert_allclose(nu, own_dof + 50.0, rtol=1e-9)
    # an infinite prior dof (one common variance) leaves nothing estimated: chi2(6)
    flat = SimpleNamespace(info={}, measurement_noise=MeasurementNoise("corners", s0_px=0.1),
                           per_pose_error=None)  # fmt: skip
    nu = prediction_dof(flat, mech, M, np.zeros((3, 6, 6)), np.zeros((3, 6, mech.n_params)), M,
                        (np.ones(3), own_dof))  # fmt: skip
    assert np.all(np.isinf(nu))


def test_pointing_errors_in_arcmin_and_the_nominal_refit_from_three_rows(device_and_rows):
    """The pointing figures are the angles in arcmin (60 per degree), their RMS and maximum;
    three rows are enough to re-fit the nominal model's two poses ("before"), two are not."""
    device, obs = device_and_rows
    v = validate(device, obs.subset([0, 1, 2]))
    assert v.has_pointing and v.residuals_before is not None
    np.testing.assert_allclose(v.pointing_after_arcmin, np.degrees(v.pointing_after_rad) * 60.0,
                               rtol=1e-12)  # fmt: skip
    np.testing.assert_allclose(v.pointing_before_arcmin,
                               np.degrees(v.pointing_before_rad) * 60.0, rtol=1e-12)  # fmt: skip
    j = v.to_json_dict()
    before = np.degrees(v.pointing_before_rad) * 60.0
    assert j["pointing_rms_arcmin"]["before"] == pytest.approx(np.sqrt(np.mean(before**2)))
    assert j["pointing_max_arcmin"]["before"] == pytest.approx(np.max(before))
    assert j["position_rms_um"]["before"] is not None
    two = validate(device, obs.subset([0, 1]))
    assert two.residuals_before is None and two.to_json_dict()["pointing_arcmin"]["before"] is None


def test_a_corner_level_result_on_rows_without_their_corner_variance():
    """Rows without their own corner variance (a CSV validated against a corner-level result):
    nothing of the row's own is estimated, and with no components recorded nu is inf."""
    from types import SimpleNamespace

    from spherical_calib.calibration.problem import as_mechanism
    from spherical_calib.measurements import MeasurementNoise
    from spherical_calib.validation.holdout import prediction_dof

    mech = as_mechanism(None)
    model = SimpleNamespace(info={}, measurement_noise=MeasurementNoise("corners", s0_px=0.1,
                            prior_dof=50.0), per_pose_error=None)  # fmt: skip
    M = np.tile(np.eye(6), (2, 1, 1))
    nu = prediction_dof(model, mech, M, np.zeros((2, 6, 6)), np.zeros((2, 6, mech.n_params)), M)
    assert np.all(np.isinf(nu))


def test_a_device_that_does_not_point_has_no_pointing_figures():
    """The real positioner (a serial chain, not a pointing device): no pointing errors, and
    none of the pointing keys in the JSON or lines in the table."""
    from pathlib import Path

    from spherical_calib.calibration import calibrate_rows
    from spherical_calib.io.observations import read_observations
    from spherical_calib.kinematics.mechanism import load_mechanism

    data = Path(__file__).parent / "data" / "real_positioner"
    mech = load_mechanism(data / "mechanism.toml")
    obs = read_observations(data / "observations.csv", mech.joint_names)
    fit = calibrate_rows(obs.subset(np.arange(80)), level="pose", mechanism=mech)
    v = validate(fit, obs.subset(np.arange(80, 103)))
    assert not v.has_pointing and v.pointing_after_rad.size == 0
    j = v.to_json_dict()
    assert not {"pointing_arcmin", "pointing_rms_arcmin", "pointing_max_arcmin"} & set(j)
    assert "pointing" not in v.table().split("before: nominal")[0]
