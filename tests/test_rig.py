"""The camera on the platform (issue 26, SPEC §9.1): the rig as a mechanism, its Jacobians,
its files, and calibrations of simulated devices against their truth."""

from __future__ import annotations

import json
import math

import gtsam
import numpy as np
import oracle
import pytest
from conftest import analytic_jacobian, numerical_jacobian, random_errors

from factors import keys
from factors.pose_factor import PoseBatch, pose_factor
from spherical_calib.calibration import calibrate
from spherical_calib.calibration.result import require_usable
from spherical_calib.exceptions import ConvergenceError, InputError
from spherical_calib.io.result_json import dumps_json, validate_result
from spherical_calib.kinematics.lie import make_pose, pose_inverse, so3_exp, so3_log
from spherical_calib.kinematics.mechanism import (
    FiveBar,
    KnownPoses,
    Parameters,
    mechanism_from_dict,
)
from spherical_calib.kinematics.observation import axis_sigma
from spherical_calib.kinematics.rig import (
    CameraOnPlatform,
    covariance_to_user,
    device_pose,
    inverse_tangent_map,
    pointed_direction,
    with_rig,
)
from spherical_calib.kinematics.scene import (
    default_T_base_target,
    default_T_M_cam,
    joint_grid,
    workspace_grid,
)
from spherical_calib.kinematics.serial import SerialChain
from spherical_calib.simulation import Device, simulate_observations
from spherical_calib.validation.corner_study import PAN_TILT_HEAD

SIGMA_T, SIGMA_R = 2e-5, 1e-4

PAN_TILT = {"mechanism": PAN_TILT_HEAD}  # the camera-on-platform study's pan-tilt head


def _tangent(T_hat: np.ndarray, T: np.ndarray) -> np.ndarray:
    """[dt; dr] body-frame tangent of T at T_hat (R = R_hat Exp(dr), t = t_hat + R_hat dt)."""
    R = T_hat[:3, :3]
    return np.concatenate([R.T @ (T[:3, 3] - T_hat[:3, 3]), so3_log(R.T @ T[:3, :3])])


def _perturb(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    return make_pose(T[:3, :3] @ so3_exp(xi[3:]), T[:3, 3] + T[:3, :3] @ xi[:3])


# ---- the mechanism the camera on the platform sees ---------------------------------------------
@pytest.mark.parametrize("device", ["five-bar", "serial"])
def test_camera_on_platform_jacobian(rng, device):
    """T_M_0 and its SPEC §1.4 Jacobian against the oracle's five-bar (or the chain's own pose)
    inverted, differentiated by central differences: dp' the change of {0}'s origin in {M},
    dphi' = Log(R'(l + h) R'(l)^T)."""
    mech = FiveBar() if device == "five-bar" else mechanism_from_dict(PAN_TILT)
    wrapped = CameraOnPlatform(mech)
    n = mech.n_params
    p0 = random_errors(rng, 3e-4, 0.3) if n == 14 else rng.normal(0, 3e-4, n)
    q = rng.uniform(-0.5, 0.5, (2, len(mech.joint_names)))

    def inverse_pose(params):
        if n == 14:
            return np.array([pose_inverse(oracle.platform_pose(qk, params)) for qk in q])
        return pose_inverse(mech.pose_and_jacobian(params, q)[0])

    T, J = wrapped.pose_and_jacobian(p0, q)
    np.testing.assert_allclose(T, inverse_pose(p0), atol=1e-9)
    h = 1e-6
    Jn = np.zeros_like(J)
    for i in range(n):
        d = np.zeros(n)
        d[i] = h
        Tp, Tm = inverse_pose(p0 + d), inverse_pose(p0 - d)
        dp = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        Rt = np.swapaxes(T[:, :3, :3], -1, -2)
        dphi = (so3_log(Tp[:, :3, :3] @ Rt) - so3_log(Tm[:, :3, :3] @ Rt)) / (2 * h)
        Jn[:, :, i] = np.concatenate([dp, dphi], axis=-1)
    np.testing.assert_allclose(J, Jn, atol=1e-6 * np.abs(Jn).max())
    # The device's own pose and Jacobian come back exactly.
    T0, J0 = device_pose(wrapped, T, J)
    T_dev, J_dev = mech.pose_and_jacobian(p0, q)
    np.testing.assert_allclose(T0, T_dev, atol=1e-12)
    np.testing.assert_allclose(J0, J_dev, atol=1e-12)


def test_pose_factor_jacobians_with_the_camera_on_the_platform(rng):
    """The pose factor over the camera-on-platform mechanism: its analytic Jacobian (all 26
    columns) against central differences on the manifold, at a random point."""
    mech = CameraOnPlatform(FiveBar())
    q = rng.uniform(-0.3, 0.3, (3, 2))
    e = random_errors(rng, 3e-4, 0.3)
    X = pose_inverse(default_T_M_cam())
    home = FiveBar().pose_and_jacobian(np.zeros(14), np.zeros((1, 2)))[0][0]
    Y = default_T_base_target(home, default_T_M_cam(), (0.16, 0.12))
    T_meas, _ = mech.pose_and_jacobian(e, q)
    batch = PoseBatch(mech, q, X @ T_meas @ Y)
    values = gtsam.Values()
    values.insert(keys.ERRORS, e + 0.1 * random_errors(rng, 3e-4, 0.3))
    values.insert(keys.CAM_BASE, gtsam.Pose3(X).retract(rng.normal(0, 0.01, 6)))
    values.insert(keys.M_TARGET, gtsam.Pose3(Y).retract(rng.normal(0, 0.01, 6)))
    unit = gtsam.noiseModel.Unit.Create(6)
    for k in range(len(q)):
        f = pose_factor(batch, k, unit)
        Ja, Jn = analytic_jacobian(f, values), numerical_jacobian(f, values)
        np.testing.assert_allclose(Ja, Jn, atol=2e-6 * np.abs(Jn).max())


def test_the_tangent_of_an_inverse_by_monte_carlo(rng):
    """inverse_tangent_map against sampling: body-frame draws of X mapped through the
    inverse and read in T_M_cam's own tangent have the covariance M C M^T (within 4 SE), and
    covariance_to_user at the user's pose maps back exactly."""
    X = make_pose(so3_exp(rng.normal(size=3)), rng.normal(0, 0.1, 3))
    L = rng.normal(size=(6, 6)) * np.r_[[1e-3] * 3, [2e-3] * 3][:, None]
    C = L @ L.T
    draws = rng.multivariate_normal(np.zeros(6), C, 4000)
    inv = pose_inverse(X)
    tangents = np.array([_tangent(inv, pose_inverse(_perturb(X, xi))) for xi in draws])
    M = inverse_tangent_map(X)
    predicted = M @ C @ M.T
    sample = np.cov(tangents.T)
    se = np.sqrt((predicted**2 + np.outer(np.diag(predicted), np.diag(predicted))) / len(draws))
    assert np.all(np.abs(sample - predicted) < 4 * se)
    full = np.zeros((26, 26))
    full[14:20, 14:20] = C
    mech = CameraOnPlatform(FiveBar())
    user = covariance_to_user(mech, full, X)
    np.testing.assert_allclose(user[14:20, 14:20], predicted, rtol=1e-12, atol=0)
    np.testing.assert_allclose(covariance_to_user(mech, user, inv), full, atol=1e-18)


# ---- the files -----------------------------------------------------------------------------------
def test_rig_table_in_a_mechanism_file(tmp_path):
    """[rig] camera = "platform" gives the camera-on-platform device; the file round-trips;
    a misspelt table, an unknown key and an unknown rig are refused naming the file."""
    from spherical_calib.kinematics.mechanism import load_mechanism, save_mechanism

    path = tmp_path / "m.toml"
    path.write_text('[mechanism]\ntype = "five-bar"\n\n[rig]\ncamera = "platform"\n')
    mech = load_mechanism(path)
    assert isinstance(mech, CameraOnPlatform) and mech.rig == "platform"
    assert mech.parameter_names == FiveBar().parameter_names
    save_mechanism(mech, tmp_path / "back.toml")
    assert load_mechanism(tmp_path / "back.toml").to_toml_dict() == mech.to_toml_dict()
    fixed = tmp_path / "f.toml"
    fixed.write_text('[mechanism]\ntype = "five-bar"\n[rig]\ncamera = "fixed"\n')
    assert isinstance(load_mechanism(fixed), FiveBar)
    for text, words in [
        (
            '[mechanism]\ntype = "five-bar"\n[rigg]\ncamera = "platform"\n',
            "unknown table(s) [rigg]",
        ),
        ('[mechanism]\ntype = "five-bar"\n[rig]\ncamera = "wrist"\n', "'wrist'"),
        ('[mechanism]\ntype = "five-bar"\n[rig]\ncamera = "fixed"\nlens = 1\n', "lens"),
        ('[mechanism]\ntype = "known-poses"\nnmae = "robot"\n', "nmae"),
    ]:
        path.write_text(text)
        with pytest.raises(InputError) as err:
            load_mechanism(path)
        assert words in str(err.value) and str(path) in str(err.value)


def _platform_device(rng, mech=None, q=None):
    """A new device, camera mount and board placement (the draw of the issue's studies)."""
    mech = with_rig(mech or FiveBar(), "platform")
    n = mech.n_params
    errors = random_errors(rng, 3e-4, 0.3) if n == 14 else rng.normal(0, 3e-4, n)
    T_M_cam = _perturb(default_T_M_cam(), np.r_[rng.normal(0, 2e-3, 3), rng.normal(0, 0.02, 3)])
    home = mech.device.pose_and_jacobian(np.zeros(n), np.zeros((1, len(mech.joint_names))))[0]
    Y = default_T_base_target(home[0], T_M_cam, (0.16, 0.12), rng.uniform(0.3, 0.5))
    Y = _perturb(Y, np.r_[rng.normal(0, 5e-3, 3), rng.normal(0, 0.03, 3)])
    return Device(errors=Parameters(mech.parameter_names, errors),
                  T_cam_base=pose_inverse(T_M_cam), T_M_target=Y, mechanism=mech)  # fmt: skip


def _nees(result, truth: np.ndarray) -> float:
    est = result.estimated
    d = (result.errors.vector - truth)[est]
    C = result.covariance[: len(truth), : len(truth)][np.ix_(est, est)]
    return float(d @ np.linalg.solve(C, d))


def test_result_json_of_the_camera_on_the_platform(rng):
    """result.json holds rig, T_M_cam (the inverse of the chain's X) and T_base_target, and the
    covariance named by their tangents; reading it back gives the chain's covariance exactly."""
    dev = _platform_device(rng)
    obs, _ = simulate_observations(dev, workspace_grid(5, 15.0), SIGMA_T, SIGMA_R, rng)
    r = calibrate(obs, mechanism=dev.model, sigma_t=SIGMA_T, sigma_r=SIGMA_R,
                  per_pose_error="none")  # fmt: skip
    data = json.loads(dumps_json(r.to_json_dict()))
    assert data["rig"] == {"camera": "platform"}
    assert "T_cam_base" not in data and "T_M_target" not in data
    np.testing.assert_allclose(data["T_M_cam"]["matrix"], pose_inverse(r.T_cam_base), atol=1e-15)
    np.testing.assert_allclose(data["T_base_target"]["matrix"], r.T_M_target, atol=1e-15)
    order = data["covariance"]["order"]
    assert order[14:] == [f"{p}.{c}" for p in ("T_M_cam", "T_base_target")
                          for c in ("tx", "ty", "tz", "rx", "ry", "rz")]  # fmt: skip
    back = validate_result(data, "r.json")
    assert back.rig == "platform" and isinstance(back.mechanism, CameraOnPlatform)
    np.testing.assert_allclose(
        back.covariance, r.covariance, atol=1e-12 * np.abs(r.covariance).max()
    )
    np.testing.assert_allclose(back.T_cam_base, r.T_cam_base, atol=1e-15)
    broken = dict(data)
    del broken["T_M_cam"]
    with pytest.raises(InputError, match="lacks T_M_cam"):
        validate_result(broken, "r.json")


# ---- calibrations against the truth -------------------------------------------------------------
def test_pose_level_nees_over_independent_devices(rng):
    """Six independent devices, mounts and placements, 7 x 7 poses over +-25 deg, noise
    given: NEES/14 over them is chi2(84)/84 (its 99.9% range 0.57–1.59), at both methods;
    the mount's error against its stated covariance, chi2(36)/36 over them (99.9%: 0.40–1.96).
    (Over +-15 deg at this pose noise, 20 µm and 1e-4 rad, the mount is known to ~10 mrad and
    the linearised covariance no longer holds: mount chi2/6 of 9 over 16 devices. The rendered
    devices' poses are 10x sharper, so there the visible range suffices:
    benchmarks/camera_on_platform.py.)"""
    nees = {"factor-graph": [], "first-order": []}
    mount = []
    for _ in range(6):
        dev = _platform_device(rng)
        obs, _ = simulate_observations(dev, workspace_grid(7, 25.0), SIGMA_T, SIGMA_R, rng)
        for method in nees:
            r = calibrate(obs, method, mechanism=dev.model, sigma_t=SIGMA_T, sigma_r=SIGMA_R,
                          per_pose_error="none")  # fmt: skip
            assert r.converged and not r.outliers
            nees[method].append(_nees(r, dev.errors.vector))
        C = r.user_covariance[14:20, 14:20]
        d = _tangent(pose_inverse(dev.T_cam_base), r.T_M_cam)
        mount.append(d @ np.linalg.solve(C, d))
    assert 0.40 < np.mean(mount) / 6 < 1.96, mount
    for method, values in nees.items():
        assert 0.57 < np.mean(values) / 14 < 1.59, (method, values)


def test_a_pan_tilt_head_and_a_robot_carrying_the_camera(rng):
    """A serial two-axis chain with the camera on its last link (NEES/n over six devices in the
    chi2 99.9% range), and a robot that reports its flange poses carrying the camera (the
    eye-in-hand closed form AX = ZB, then the fit: T_M_cam within its sigmas)."""
    chain = SerialChain.from_table(PAN_TILT["mechanism"], "pan-tilt")
    stats, dof = 0.0, 0
    for _ in range(6):
        dev = _platform_device(rng, chain)
        q = joint_grid(dev.model, 6, 15.0)
        obs, _ = simulate_observations(dev, q, SIGMA_T, SIGMA_R, rng)
        r = calibrate(obs, mechanism=dev.model, sigma_t=SIGMA_T, sigma_r=SIGMA_R,
                      per_pose_error="none")  # fmt: skip
        assert r.converged and r.fixed  # the chain's last offsets are absorbed by T_M_cam
        stats += _nees(r, dev.errors.vector)
        dof += int(r.estimated.sum())
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.9995)
    assert abs(stats - dof) < z * math.sqrt(2 * dof) + 2, (stats, dof)

    robot = with_rig(KnownPoses(), "platform")
    T_M_cam = _perturb(default_T_M_cam(), np.r_[0.01, -0.02, 0.05, 0.1, -0.2, 0.3])
    T_base_M = np.array([make_pose(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 0.1, 3) +
                                   [0.6, 0.0, 0.5]) for _ in range(12)])  # fmt: skip
    T_base_target = make_pose(np.diag([1.0, -1.0, -1.0]), [0.6, 0.0, -0.3])
    T_cam_target = pose_inverse(T_M_cam) @ pose_inverse(T_base_M) @ T_base_target
    from spherical_calib.kinematics.lie import matrix_to_quat
    from spherical_calib.measurements import Observations
    from spherical_calib.simulation import add_pose_noise

    joints = np.concatenate([T_base_M[:, :3, 3], matrix_to_quat(T_base_M[:, :3, :3])], axis=1)
    meas = add_pose_noise(T_cam_target, SIGMA_T, SIGMA_R, rng)
    obs = Observations.from_arrays(joints, meas, SIGMA_T, SIGMA_R,
                                   joint_names=robot.joint_names)  # fmt: skip
    r = calibrate(obs, mechanism=robot, sigma_t=SIGMA_T, sigma_r=SIGMA_R, per_pose_error="none")
    d = _tangent(T_M_cam, r.T_M_cam)
    assert d @ np.linalg.solve(r.user_covariance[:6, :6], d) < 22.5
    assert np.max(np.abs(r.T_base_target[:3, 3] - T_base_target[:3, 3])) < 1e-3


def test_the_wrong_rig_is_refused_with_the_right_one_named(rng):
    """Pictures of a camera on the platform calibrated as a fixed camera (and the reverse) are
    refused with the rig to give, not fitted into a result of outliers."""
    dev = _platform_device(rng)
    obs, _ = simulate_observations(dev, workspace_grid(6, 15.0), SIGMA_T, SIGMA_R, rng)
    with pytest.raises(InputError, match="--camera-on platform"):
        calibrate(obs, mechanism=FiveBar(), sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target

    fixed = Device(errors=dev.errors, T_cam_base=default_T_cam_base(),
                   T_M_target=default_T_M_target(), mechanism=FiveBar())  # fmt: skip
    obs, _ = simulate_observations(fixed, workspace_grid(6, 30.0), SIGMA_T, SIGMA_R, rng)
    with pytest.raises(InputError, match="--camera-on fixed"):
        calibrate(obs, mechanism=dev.model, sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    # Right rigs pass, and with_rig(fixed) is the device itself.
    assert with_rig(dev.model, "fixed") is dev.model.device
    calibrate(obs, mechanism=FiveBar(), sigma_t=SIGMA_T, sigma_r=SIGMA_R, per_pose_error="none")


def test_a_result_of_outliers_or_nan_is_a_failure(rng):
    """require_usable: a result whose every row is an outlier, or with a NaN, is refused."""
    import dataclasses

    dev = _platform_device(rng)
    obs, _ = simulate_observations(dev, workspace_grid(5, 15.0), SIGMA_T, SIGMA_R, rng)
    r = calibrate(obs, mechanism=dev.model, sigma_t=SIGMA_T, sigma_r=SIGMA_R,
                  per_pose_error="none")  # fmt: skip
    assert require_usable(r) is r
    with pytest.raises(ConvergenceError, match="all 25 rows are outliers"):
        require_usable(dataclasses.replace(r, outliers=tuple(range(25))), "obs.csv")
    bad = r.covariance.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ConvergenceError, match="not finite"):
        require_usable(dataclasses.replace(r, covariance=bad))


def test_the_camera_axis_and_its_sigma(rng):
    """The pointed axis with the camera on the platform is z of T_0_C = T_0_M T_M_C (against
    the oracle's five-bar), and axis_sigma with the mount's covariance is the first-order
    spread sqrt(tr(P G C G^T P)) with G the central differences of that axis over the 14
    errors and the mount's tangent (P = I - u u^T)."""
    mech = CameraOnPlatform(FiveBar())
    q = rng.uniform(-0.3, 0.3, (3, 2))
    e = random_errors(rng, 3e-4, 0.3)
    T_M_cam = _perturb(default_T_M_cam(), np.r_[0, 0, 0, 0.02, -0.03, 0.1])
    X = pose_inverse(T_M_cam)
    P, J = mech.pose_and_jacobian(e, q)
    u = np.array([(oracle.platform_pose(qk, e) @ T_M_cam)[:3, 2] for qk in q])
    np.testing.assert_allclose(pointed_direction(mech, X, P), u, atol=1e-9)

    def axis(x: np.ndarray) -> np.ndarray:
        return pointed_direction(
            mech, _perturb(X, x[14:]), mech.pose_and_jacobian(e + x[:14], q)[0]
        )

    h = 1e-6
    G = np.stack([(axis(h * np.eye(20)[i]) - axis(-h * np.eye(20)[i])) / (2 * h)
                  for i in range(20)], axis=-1)  # fmt: skip
    A = rng.normal(size=(20, 20)) * np.r_[np.where(np.arange(14) % 2, 1e-5, 1e-4), [1e-4] * 6]
    C = A @ A.T
    proj = np.eye(3) - u[:, :, None] * u[:, None, :]
    expected = np.sqrt(np.trace(proj @ G @ C @ np.swapaxes(G, -1, -2) @ proj, axis1=1, axis2=2))
    T0, J0 = device_pose(mech, P, J)
    np.testing.assert_allclose(axis_sigma(T0, J0, C, X), expected, rtol=1e-5)
    # Without the mount the camera's sigma is smaller: its covariance counts.
    assert np.all(axis_sigma(T0, J0, C) < expected)


def test_the_commands_with_the_camera_on_the_platform(tmp_path, capsys):
    """simulate --camera-on platform renders the fixed board from the moving camera; calibrate
    DATASET --camera-on platform recovers the device within its sigmas (NEES of one device:
    chi2(14) 99.9% is 2.51 per dof), writes rig, T_M_cam and T_base_target and warns that
    the standoff's sigma (read back from the file) needs exact intrinsics; compensate
    points the camera's optical axis; export-geometry says the rig; a plain calibrate of the
    data names the rig to give (exit 2)."""
    from spherical_calib.cli.main import main

    data = tmp_path / "d"
    assert main(["simulate", str(data), "--camera-on", "platform", "--grid", "5", "--seed",
                 "4", "-q"]) == 0  # fmt: skip
    truth = json.loads((data / "truth.json").read_text())
    assert truth["rig"] == {"camera": "platform"} and "T_M_cam" in truth
    out = tmp_path / "r.json"
    capsys.readouterr()
    assert main(["calibrate", str(data), "--camera-on", "platform", "-o", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["rig"] == {"camera": "platform"} and "T_base_target" in r
    # the standoff's sigma, said with the warning that it holds for exact intrinsics only
    order = r["covariance"]["order"]
    k = order.index("T_M_cam.tz")
    sigma_um = np.sqrt(np.array(r["covariance"]["matrix"])[k, k]) * 1e6
    note = next(line for line in capsys.readouterr().out.splitlines() if "T_M_cam.tz" in line)
    assert f"sigma {sigma_um:.2g} µm only if camera.json's intrinsics are exact" in note
    assert "--refine-intrinsics" in note
    names = list(truth["error_parameters"])
    e = np.array([r["error_parameters"][n]["value"] - truth["error_parameters"][n] for n in names])
    idx = [order.index(n) for n in names]
    C = np.array(r["covariance"]["matrix"])[np.ix_(idx, idx)]
    assert e @ np.linalg.solve(C, e) / 14 < 2.51
    assert main(["compensate", "--model", str(out), "--direction=-0.95,0.1,0.2", "--json"]) == 0
    comp = json.loads(capsys.readouterr().out)
    assert comp["axis"] == "the camera's optical axis"
    assert main(["export-geometry", "--model", str(out), "-o", str(tmp_path / "g.toml")]) == 0
    assert "camera rides the platform" in (tmp_path / "g.toml").read_text()
    capsys.readouterr()
    assert main(["calibrate", str(data), "-o", str(tmp_path / "wrong.json")]) == 2
    assert "--camera-on platform" in capsys.readouterr().err
    assert not (tmp_path / "wrong.json").exists()
