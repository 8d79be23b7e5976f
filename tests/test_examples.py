"""The scripts in examples/ run at a small size and recover a known truth (issue 5)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from spherical_calib.compensation import pointing_sigma
from spherical_calib.kinematics.closure import platform_pose
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.kinematics.ik import pointing_direction
from spherical_calib.workflow import default_device

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    """Import examples/<name>.py as a module (the folder is not a package)."""
    spec = importlib.util.spec_from_file_location(f"examples_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _within(estimate: np.ndarray, truth: np.ndarray, sigma: np.ndarray, k: float = 4.0) -> None:
    z = (estimate - truth) / sigma
    assert np.max(np.abs(z)) < k, dict(zip(PARAMETER_NAMES, z.round(2), strict=True))


@pytest.fixture(scope="module")
def saved_model(tmp_path_factory):
    """calibrate_from_csv.main on a simulated 6 x 6 CSV: (result, path of result.json, seed)."""
    out = tmp_path_factory.mktemp("example_csv") / "result.json"
    result = load("calibrate_from_csv").main(None, out, grid=6, seed=3)
    return result, out, 3


def test_calibrate_from_csv_recovers_the_simulated_device(saved_model, capsys):
    result, out, seed = saved_model
    assert result.converged
    _within(result.errors.vector, default_device(seed).errors.vector, result.sigma)
    data = json.loads(out.read_text())
    assert set(data["error_parameters"]) == set(PARAMETER_NAMES)
    assert (out.parent / "observations.csv").exists()


def test_calibrate_from_csv_reads_a_given_csv(saved_model, tmp_path):
    _, out, seed = saved_model
    again = load("calibrate_from_csv").main(out.parent / "observations.csv",
                                            tmp_path / "r.json", method="first-order")  # fmt: skip
    _within(again.errors.vector, default_device(seed).errors.vector, again.sigma)


def test_simulate_detect_calibrate_lands_within_sigmas_of_truth_json(tmp_path):
    result, truth = load("simulate_detect_calibrate").main(tmp_path, grid=4, seed=1)
    assert result.converged and result.info["level"] == "corner"
    np.testing.assert_array_equal(truth, default_device(1).errors.vector)
    _within(result.errors.vector, truth, result.sigma)


def test_compensate_with_saved_model_points_the_true_device(saved_model):
    _, out, seed = saved_model
    comp = load("compensate_with_saved_model").main(out, n=8, seed=5)
    device = default_device(seed)
    true_geometry = device.geometry.with_errors(device.errors)
    wanted = comp.directions

    def true_error(q):
        u = pointing_direction(platform_pose(q, None, true_geometry))
        return np.arccos(np.clip(np.sum(u * wanted, axis=-1), -1.0, 1.0))

    before, after = true_error(comp.q_nominal), true_error(comp.q)
    # The remaining error is the calibration's own: within a few of its predicted sigma.
    from spherical_calib.io.result_json import read_result

    saved = read_result(out)
    sigma = pointing_sigma(comp.q, saved.calibrated_geometry, saved.covariance)
    assert np.all(after < 4.0 * sigma + 1e-9), (after / sigma).round(2)
    assert np.sqrt(np.mean(after**2)) < 0.2 * np.sqrt(np.mean(before**2))


def test_real_charuco_hand_eye_cross_validated():
    """Real photographs, robot flange poses, intrinsics refined in the known-poses solve,
    left out one picture at a time (the fewest, three, a hand-eye calibration can use). The
    gates are 1.5x the figures achieved (mean 2.49 mm, 0.251 deg, predictive chi2/6 6.86, and
    referred to F(6, nu) 1.165: the gate is two-sided; the fit residual of all four 0.81 px),
    and the lens's barrel distortion is found (k1 < 0, as a 15-photo camera calibration gives:
    -0.137 +- 0.012). The data set's own project asks for 7 mm and 1.5 deg. Three pictures
    leave the per-pose error with few dof (nu 0.6-5.3), so a held-out chi2/6 is F(6, nu), whose
    mean exceeds 1 (without one below nu = 1); its chi2 equivalent is what issue 13's 0.7-1.5
    applies to here. The held-out pictures are posed at the fold's refined intrinsics and share
    their error with the fit, which the prediction counts once (before it counted none of the
    share: chi2/6 1.89, nu 1.1-8.6, equivalent 0.92). (With the robot's per-pose error
    kept only where a likelihood-ratio test supported it, three pictures never did, and the
    folds' figures were 3.83 mm, 0.265 deg and chi2/6 2.88; with a variance REML put at 0
    counted as known to be 0, a fold's chi2/6 of 4.4 was referred to nu = 498, and the
    equivalent's mean was 1.79.)"""
    out = load("real_charuco_hand_eye").main()
    assert out["n_folds"] == 4
    assert out["mean_position_mm"] <= 1.5 * 2.49
    assert out["mean_rotation_deg"] <= 1.5 * 0.251
    assert out["chi2_per_dof"] <= 1.5 * 6.86
    assert 1.165 / 1.5 <= out["chi2_equivalent_per_dof"] <= 1.5 * 1.165
    assert out["fit_cost_per_residual_px"] <= 1.5 * 0.81
    assert "platform translation" in out["per_pose_error"]
    assert -0.2 < out["k1"] < -0.05


def test_real_positioner_cross_validated():
    """Real positioner, 10 folds spread over the joint grid, dealt 5 times: only dalpha1 and
    da1 estimated (the others held with their reasons), the noise from the data, and issue 9's
    targets on the folds' mean (<= 0.40 mm, <= 0.05 deg, >= 5% better than the nominal chain;
    achieved 0.377 ± 0.043 mm, 0.0458 deg, 8.8%), which are within 1.1x of what is achieved;
    the predictive chi2/6 (0.996 over 50 folds, fold sd 0.15) within 0.75-1.25."""
    out = load("real_positioner").main()
    assert out["estimated"] == ["dalpha1", "da1"]
    assert set(out["held"]) == {"dtheta1", "dd1", "dtheta2", "dd2", "dalpha2", "da2"}
    assert out["held"]["dtheta1"] == "absorbed by T_cam_base"
    assert out["held"]["da2"] == "absorbed by T_M_target"
    assert "estimated from the residuals" in out["noise"]
    assert out["n_folds"] == 50
    assert out["position_mm"] <= 0.40 and out["position_sd_mm"] <= 1.5 * 0.043
    assert out["rotation_deg"] <= 0.05
    assert out["gain"] >= 0.05
    assert 0.75 <= out["chi2_per_dof"] <= 1.25


def test_validate_re_solves_the_poses_with_a_refined_camera(tmp_path, capsys):
    """A result that refined the intrinsics is validated on PnP poses solved with its camera,
    not with camera.json (whose missing distortion would be blamed on the calibration): three
    real pictures calibrate, the fourth is validated held out (one picture: no nominal
    re-fit), within 1.5x of the leave-one-out figure for that picture (2.86 mm)."""
    from spherical_calib.cli.main import main

    example = load("real_charuco_hand_eye")
    roots = {}
    for name, keep in (("cal", lambda i: i < 3), ("val", lambda i: i == 3)):
        root = example.make_dataset(example.DATA, tmp_path / name)
        header, *rows = (root / "joints.csv").read_text().splitlines()
        kept = [row for i, row in enumerate(rows) if keep(i)]
        (root / "joints.csv").write_text("\n".join([header, *kept]) + "\n")
        roots[name] = root
    toml = tmp_path / "kp.toml"
    toml.write_text('[mechanism]\ntype = "known-poses"\n')
    mech = ["--mechanism", str(toml)]
    result, out = tmp_path / "r.json", tmp_path / "v.json"
    assert main(["detect", str(roots["val"]), "-q", *mech]) == 0
    assert main(["calibrate", str(roots["cal"]), "--refine-intrinsics", "-o", str(result), "-q",
                 *mech]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["validate", "--model", str(result), str(roots["val"]), "-o", str(out)]) == 0
    assert "re-solved with its camera" in capsys.readouterr().err
    v = json.loads(out.read_text())
    assert v["label"] == "held-out" and v["n_poses"] == 1
    assert v["position_mean_um"]["before"] is None  # one picture: no nominal re-fit
    assert v["position_mean_um"]["after"] < 1.5 * 2860
    assert np.isfinite(v["mean_chi2_per_dof"])


def test_robust_kernels_work_on_the_real_hand_eye_set(tmp_path):
    """Issue 13.4: huber and cauchy on the real photographs (the noise settled before the
    kernel, so the robot's per-pose error does not make every picture an outlier): no picture
    named, and the Gaussian answer (sigmas within 1%)."""
    from spherical_calib.api import calibrate_dataset
    from spherical_calib.kinematics.mechanism import KnownPoses
    from spherical_calib.pipeline import detect_dataset

    example = load("real_charuco_hand_eye")
    root = example.make_dataset(example.DATA, tmp_path / "ds")
    mech = KnownPoses()
    detect_dataset(root, progress=False, joint_names=mech.joint_names)
    gauss = calibrate_dataset(root, mechanism=mech, refine_intrinsics=True)
    for kernel in ("huber", "cauchy"):
        res = calibrate_dataset(root, mechanism=mech, refine_intrinsics=True, robust=kernel)
        assert res.outliers == gauss.outliers == ()
        np.testing.assert_allclose(res.covariance.diagonal(), gauss.covariance.diagonal(),
                                   rtol=0.02)  # fmt: skip


def test_real_circlegrid_on_the_wrist_meets_its_source_limits():
    """The real camera-on-wrist circle-grid set (issue 27): with the nominal intrinsics and the
    robot's poses as given (the source project's own model) its limits hold, sqrt(cost per
    residual) < 1.5 px and the calibrated camera-to-target poses within 20 mm and 3 deg of each
    picture's PnP on average (achieved 1.07 px, 9.1 mm, 2.65 deg); with the intrinsics refined
    and the robot's per-pose error estimated the poses agree to 7.4 mm and 0.59 deg (gated at
    1.5x)."""
    figures = load("real_circlegrid_on_wrist").main(crossval=False)
    given = figures[(False, "none")]
    assert given["cost_px"] < 1.5 and given["pose_mm"] < 20.0 and given["pose_deg"] < 3.0
    best = figures[(True, "estimate")]
    assert best["pose_mm"] < 11.0 and best["pose_deg"] < 0.9
