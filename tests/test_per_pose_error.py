"""The device's per-pose error on rendered pictures, and the outlier tests' power (issue 13).

A rendered five-bar whose joint readings carry 0.003° of noise per joint, coherent per picture
(the pictures show the true joints, joints.csv holds the readings): the corner level finds the
two reading terms and lands within their stated precision of the truth; the outlier tests
find a joint reading offset by a few per-pose sigmas, and a picture with three corners moved
by 1 px, and name no clean picture. The full Monte Carlo (>= 95% power over independent
devices) is ``-m slow``; ``benchmarks/corner_level.py`` has the other cases' figures.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from spherical_calib.calibration import noise_model, prepare
from spherical_calib.calibration.corners import solve_corner_level
from spherical_calib.io.detections import read_corner_data
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.pipeline import detect_dataset
from spherical_calib.simulation import random_device
from spherical_calib.stats import chi2_quantile
from spherical_calib.workflow import simulate_dataset

SIGMA_Q = math.radians(0.003)


def _rendered(root, seed: int, grid: int = 6):
    rng = np.random.default_rng([seed, 13])
    device = random_device(rng, scene_jitter=0.03)
    q = workspace_grid(grid, 40.0)
    q_true = q + rng.normal(0, SIGMA_Q, q.shape)
    simulate_dataset(root, device=device, q=q, q_true=q_true, seed=seed, progress=False)
    obs = detect_dataset(root, progress=False).observations
    return device, obs, read_corner_data(root, obs)


@pytest.fixture(scope="module")
def joint_noise(tmp_path_factory):
    return _rendered(tmp_path_factory.mktemp("ppe") / "ds", seed=3)


def _calibrate(obs, corners, robust_kernel: str = "none"):
    return solve_corner_level(prepare(obs, check_identifiability=False), corners,
                              robust_kernel=robust_kernel)  # fmt: skip


def test_joint_reading_noise_is_found_within_its_stated_precision(joint_noise):
    device, obs, corners = joint_noise
    res = _calibrate(obs, corners)
    ppe = res.per_pose_error
    assert set(ppe.estimated) >= {"q1", "q5"}
    for name, s in zip(ppe.joint_names, ppe.joint_sigma, strict=True):
        p = ppe.precision[name]
        assert 0.05 < p < 0.3  # 36 pictures: about 1 / sqrt(2 * 36)
        assert abs(s - SIGMA_Q) < 3 * p * s, (name, math.degrees(s), p)
    e = res.errors.vector - device.errors.vector
    nees = float(e @ np.linalg.solve(res.covariance[:14, :14], e))
    assert nees < chi2_quantile(14, 0.999), dict(zip(PARAMETER_NAMES, e / res.sigma, strict=True))
    assert res.outliers == () and res.converged
    data = res.to_json_dict()
    assert data["per_pose_error"]["description"].startswith("per-pose error q1 reading")
    assert "q1 reading" in res.info["noise"]


def _reading_off(obs, k: int, joint: int, offset_rad: float):
    """The observations with picture k's reading of ``joint`` off by ``offset_rad``."""
    q = obs.joints.copy()
    q[k, joint] += offset_rad
    return dataclasses.replace(obs, joints=q)


def _corners_moved(corners, k: int, rng: np.random.Generator):
    """The corners with three of picture k's moved by 1 px in random directions."""
    pixels = corners.pixels.copy()
    idx = rng.choice(np.flatnonzero(corners.picture == k), 3, replace=False)
    ang = rng.uniform(0, 2 * np.pi, 3)
    pixels[idx] += np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    return dataclasses.replace(corners, pixels=pixels)


def _rejected_by(res, k: int, test: str) -> bool:
    tests = res.info["row_tests"]
    j = [t["name"] for t in tests["tests"]].index(test)
    return tests["statistic"][k][j] > tests["threshold"][k][j]


def test_outlier_tests_find_a_joint_reading_off_and_moved_corners(joint_noise):
    """A reading off by a few per-pose sigmas, 6 sigma_q (the power at 99.9% / 3 is 0.99 when
    the reading's noise dominates its direction), in q1 of picture 4 and in q5 of picture 20,
    each rejected by its reading's test, and three corners of picture 11 moved by 1 px,
    rejected by the corner test, all in one data set; no clean picture is named.

    With the robust path: the Gaussian fit names outliers but keeps them, so one bad row's
    pull on the noise model can hide another (the slow test measures it); the robust path
    leaves them out one at a time and settles the noise again."""
    _, obs, corners = joint_noise
    bad = _reading_off(_reading_off(obs, 4, 0, 6 * SIGMA_Q), 20, 1, -6 * SIGMA_Q)
    res = _calibrate(bad, _corners_moved(corners, 11, np.random.default_rng(0)), "huber")
    assert res.outliers == (4, 11, 20), res.outliers
    assert _rejected_by(res, 4, "q1 reading") and _rejected_by(res, 20, "q5 reading")
    assert _rejected_by(res, 11, "corners")
    assert "jointly" in res.info["outlier_rule"] and "F(2M-6" in res.info["outlier_rule"]


def test_a_noise_model_that_does_not_settle_is_not_converged(joint_noise, monkeypatch):
    _, obs, corners = joint_noise
    monkeypatch.setattr(noise_model, "NOISE_ROUNDS", 1)
    res = _calibrate(obs, corners)
    assert not res.converged and "did not settle in 1 rounds" in res.convergence
    assert res.to_json_dict()["converged"] is False


def test_robust_kernels_give_the_gaussian_answer_with_the_per_pose_error(joint_noise):
    _, obs, corners = joint_noise
    p = prepare(obs, check_identifiability=False)
    gauss = solve_corner_level(p, corners)
    for kernel in ("huber", "cauchy"):
        rob = solve_corner_level(p, corners, robust_kernel=kernel)
        assert rob.outliers == gauss.outliers == ()
        np.testing.assert_allclose(rob.sigma, gauss.sigma, rtol=0.01)
        np.testing.assert_allclose(rob.per_pose_error.sigmas, gauss.per_pose_error.sigmas,
                                   rtol=0.01)  # fmt: skip


@pytest.mark.slow
def test_outlier_power_over_independent_devices(tmp_path):
    """>= 95% power for each fault over 20 independent devices and placements, two draws a
    device: a reading off by 7 per-pose sigmas alone, three corners of a picture moved by
    1 px alone (Gaussian fit), and both in one data set (robust path); the clean pictures'
    false outliers near their 0.2%. 40 faults each, binomial: at most 2 misses of 40 at a
    true power of 99%.

    7 sigma and not 6: the fit absorbs part of a reading's offset (its redundancy), which
    lowers the test's non-centrality below 36; over these draws a reading alone off by
    6 sigma is found in 37 of 40, by 7 in 39, by 8 in 40 (against chi2; against the
    slightly more conservative F reference the test now uses, 37 of 40 at 6 sigma and the
    bound below holds at 7). Both faults in one set under the
    Gaussian fit: the moved corners inflate the noise model and 5 of 40 readings go unseen;
    the robust path's one-at-a-time snooping finds all."""
    missed = {"reading": 0, "corners": 0, "both, robust": 0}
    false = clean = 0
    for d in range(20):
        _, obs, corners = _rendered(tmp_path / f"d{d}", seed=100 + d)
        rng = np.random.default_rng(d)
        for _ in range(2):
            k_read, k_corner = (int(k) for k in rng.choice(len(obs), 2, replace=False))
            bad = _reading_off(obs, k_read, int(rng.integers(2)),
                               rng.choice([-1, 1]) * 7 * SIGMA_Q)  # fmt: skip
            moved = _corners_moved(corners, k_corner, rng)
            for key, o, c, kernel, faults in (("reading", bad, corners, "none", {k_read}),
                                              ("corners", obs, moved, "none", {k_corner}),
                                              ("both, robust", bad, moved, "huber",
                                               {k_read, k_corner})):  # fmt: skip
                res = _calibrate(o, c, kernel)
                missed[key] += len(faults - set(res.outliers))
                false += len(set(res.outliers) - faults)
                clean += len(obs) - len(faults)
    assert max(missed["reading"], missed["corners"]) <= 2, missed
    assert missed["both, robust"] <= 4, missed  # 80 faults
    assert false / clean < 0.01, (false, clean)


def _opencv_pnp_ssr(corners, k: int, intrinsics: np.ndarray) -> float:
    """Picture k's least sum of squared corner residuals over its pose: OpenCV's PnP (its
    iterative solve, then its Levenberg–Marquardt refinement) at these intrinsics."""
    import cv2

    fx, fy, cx, cy, *dist = intrinsics
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    sel = corners.picture == k
    P, u = corners.points_target[sel], corners.pixels[sel]
    ok, rvec, tvec = cv2.solvePnP(P, u, K, np.array(dist), flags=cv2.SOLVEPNP_ITERATIVE)
    rvec, tvec = cv2.solvePnPRefineLM(P, u, K, np.array(dist), rvec, tvec,
                                      (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200,
                                       1e-15))  # fmt: skip
    proj = cv2.projectPoints(P, rvec, tvec, K, np.array(dist))[0].reshape(-1, 2)
    return float(np.sum((proj - u) ** 2))


def test_a_pictures_corner_noise_is_its_residual_at_its_own_best_pose(joint_noise):
    """The corner variances and the corner test use each picture's residual at its own best
    pose, at the calibration's intrinsics: OpenCV's PnP residual, wherever the rows are
    linearised: at the calibration, and at a point 3 mm and 0.3° off (a robot's per-pose error)
    with another camera (refined intrinsics). There, the residual orthogonal to the pose
    directions (the first-order value, used before) is off by up to a third of the corner
    variance; on a robot's sharp pictures that part moved with the solution and made the
    noise loop cycle."""
    from spherical_calib.calibration import calibrate_rows
    from spherical_calib.calibration.corners import INTRINSIC_NAMES, corner_rows_linearisation
    from spherical_calib.calibration.noise_model import CornerRows
    from spherical_calib.calibration.variance import project_rows
    from spherical_calib.kinematics.lie import so3_exp

    _, obs, corners = joint_noise
    problem = prepare(obs, check_identifiability=False)
    res = calibrate_rows(obs, None, level="pose")
    Y = res.T_M_target.copy()
    Y[:3, :3] = so3_exp(np.radians([0.3, -0.2, 0.1])) @ Y[:3, :3]
    Y[:3, 3] += [0.003, -0.002, 0.001]
    # another camera, as a refinement gives: focal lengths, principal point and k1 moved
    k = corners.intrinsics * np.r_[1.002, 0.998, np.ones(7)] + np.r_[0, 0, 1.5, -1.0, 0.01,
                                                                       np.zeros(4)]  # fmt: skip
    refined = dict(zip(INTRINSIC_NAMES, k.tolist(), strict=True))
    off = dataclasses.replace(res, T_M_target=Y, info=dict(res.info, intrinsics=refined))
    m = corners.corners_per_picture()
    for result, intrinsics in ((res, corners.intrinsics), (off, k)):
        lin = corner_rows_linearisation(problem, corners, result, refine_intrinsics=True)
        ssr = CornerRows.of(lin).ssr
        oracle = np.array([_opencv_pnp_ssr(corners, j, intrinsics) for j in range(len(obs))])
        np.testing.assert_allclose(ssr, oracle, rtol=1e-6)
    projected = project_rows(lin.v, lin.H, lin.D)[3]
    excess = (projected - ssr) / (2 * m - 6)  # px^2 per coordinate, against the noise's s^2
    # the test has power: there, the first-order value is off by up to a third of the noise
    assert np.max(np.abs(excess) / (ssr / (2 * m - 6))) > 0.1


def _three_robot_pictures(root, robot: int):
    """Pictures 1-3 of four rendered pictures of simulated robot ``robot`` (2 mm / 0.2° of
    reported-pose error): (mechanism, observations, corners)."""
    from spherical_calib.io.observations import read_observations
    from spherical_calib.workflow import robot_scene

    scene = robot_scene(np.random.default_rng([0, robot]), 4)
    simulate_dataset(root, device=scene.device, q=scene.q_reported, q_true=scene.q_true,
                     camera=scene.camera, target=scene.target, seed=robot,
                     progress=False)  # fmt: skip
    mech = scene.device.model
    detect_dataset(root, progress=False, joint_names=mech.joint_names)
    obs = read_observations(root / "observations.csv", mech.joint_names)
    fit = np.array([1, 2, 3])
    return mech, obs.subset(fit), read_corner_data(root, obs).subset(fit)


def test_three_pictures_of_a_robot_find_its_per_pose_error_at_the_corner_level(tmp_path):
    """Three rendered pictures of a simulated robot (2 mm / 0.2° reported-pose error) whose
    motions leave T_cam_base and T_M_target nearly free along one direction (condition number
    about 4e4). The corner level's first solve, at no per-pose error, cannot converge there;
    its residuals still give the noise, and the loop goes on: it finds the per-pose error the
    pose level finds from the same pictures, names no picture an outlier, and lands where the
    pose level does, well within its sigmas. (Before, that first solve was reported: two of
    the three pictures named outliers, the sigmas 50x too small.)"""
    from spherical_calib.calibration import calibrate_rows
    from spherical_calib.kinematics.lie import so3_log

    mech, obs3, corners3 = _three_robot_pictures(tmp_path / "robot", 1)
    corner = calibrate_rows(obs3, corners3, mechanism=mech, level="corner")
    pose = calibrate_rows(obs3, None, mechanism=mech, level="pose")
    assert corner.outliers == () and pose.outliers == ()
    c, p = corner.per_pose_error, pose.per_pose_error
    assert c.platform_sigma_t > 0 and c.platform_sigma_r > 0
    assert c.platform_sigma_t == pytest.approx(p.platform_sigma_t, rel=0.1)
    assert c.platform_sigma_r == pytest.approx(p.platform_sigma_r, rel=0.1)
    sd = np.sqrt(np.diag(corner.covariance))
    assert np.max(sd[:3]) > 0.1  # T_cam_base's position: tenths of a metre along the weak direction
    # the pose level's T_cam_base in the corner level's tangent ([dt; dr], body frame)
    R, t = corner.T_cam_base[:3, :3], corner.T_cam_base[:3, 3]
    d = np.concatenate([R.T @ (pose.T_cam_base[:3, 3] - t),
                        so3_log(R.T @ pose.T_cam_base[:3, :3])])  # fmt: skip
    m2 = float(d @ np.linalg.solve(corner.covariance[:6, :6], d))
    assert m2 < 1.0, m2  # inside the corner level's own 1-sigma ellipsoid (6 dof)


def test_three_sharp_pictures_of_a_robot_settle_their_noise(tmp_path):
    """Three rendered pictures of another simulated robot (corner noise 0.005 px, per-pose
    error 2 mm / 0.2°): each picture's corner variance comes from its own best pose, so it
    does not move with the solution, and the noise loop settles within a few rounds where it
    cycled for all twelve before (the first-order within-pose residual moved by 2.5% a round),
    at the per-pose error the pose level finds."""
    from spherical_calib.calibration import calibrate_rows

    mech, obs3, corners3 = _three_robot_pictures(tmp_path / "robot", 0)
    corner = calibrate_rows(obs3, corners3, mechanism=mech, level="corner")
    info = corner.info["noise_model"]
    assert corner.converged and info["converged"], info["reason"]
    assert len(info["rounds"]) <= noise_model.NOISE_ROUNDS // 2
    pose = calibrate_rows(obs3, None, mechanism=mech, level="pose")
    c, p = corner.per_pose_error, pose.per_pose_error
    assert c.platform_sigma_r == pytest.approx(p.platform_sigma_r, rel=0.1)
    assert c.platform_sigma_t == pytest.approx(p.platform_sigma_t, rel=0.1)
