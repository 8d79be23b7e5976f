"""simulate -> detect -> calibrate DATASET, and the demo, at small sizes (issues 4 and 5)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from spherical_calib.api import calibrate_dataset
from spherical_calib.cli.main import main
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.workflow import TRUTH_FILE, demo_table, run_demo, simulate_dataset


def _truth(root) -> np.ndarray:
    data = json.loads((root / TRUTH_FILE).read_text())
    return np.array([data["error_parameters"][n] for n in PARAMETER_NAMES])


@pytest.fixture(scope="module")
def detected(tmp_path_factory):
    """A 5 x 5 grid of rendered pictures, one of them broken, detected."""
    from spherical_calib.pipeline import detect_dataset

    root = tmp_path_factory.mktemp("pipeline") / "ds"
    sim = simulate_dataset(root, grid=5, seed=4, progress=False)
    (root / sim.images[7]).write_bytes(b"this is not a PNG")
    result = detect_dataset(root, progress=False)
    return root, result


@pytest.fixture(scope="module")
def held_out(tmp_path_factory, detected):
    """Six more pictures of the same device at other poses (the same picture names), detected."""
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.workflow import default_device

    root = tmp_path_factory.mktemp("pipeline") / "held"
    q = np.random.default_rng(8).uniform(-0.6, 0.6, (6, 2))
    simulate_dataset(root, device=default_device(4), q=q, seed=44, progress=False)
    detect_dataset(root, progress=False)
    return root


def test_broken_picture_is_skipped_with_its_reason(detected):
    root, result = detected
    assert result.n_ok == 24
    ((image, reason),) = result.rejected
    assert image.endswith("0007.png") and reason
    data = json.loads((root / "detections.json").read_text())
    assert [p["status"] for p in data["pictures"]].count("rejected") == 1


@pytest.mark.parametrize("level", ["corner", "pose"])
def test_dataset_calibration_lands_within_sigmas_of_truth(detected, level):
    root, _ = detected
    res = calibrate_dataset(root, level=level)
    assert res.converged and res.info["level"] == level
    z = (res.errors.vector - _truth(root)) / res.sigma
    assert np.max(np.abs(z)) < 4.0, dict(zip(PARAMETER_NAMES, z.round(2), strict=True))


@pytest.mark.parametrize("level", ["corner", "pose"])
def test_robust_kernels_keep_the_gaussian_sigmas_on_clean_pictures(detected, level):
    """Issue 8.1 at both levels: with no outlier named, huber and cauchy report the Gaussian
    solve's sigmas (target: within 1%), because the estimate is the Gaussian refit."""
    root, _ = detected
    gauss = calibrate_dataset(root, level=level)
    for kernel in ("huber", "cauchy"):
        res = calibrate_dataset(root, level=level, robust=kernel)
        assert res.outliers == gauss.outliers == ()
        np.testing.assert_allclose(res.sigma, gauss.sigma, rtol=0.01)


def test_refined_intrinsics_stay_consistent_with_the_truth(detected):
    root, _ = detected
    res = calibrate_dataset(root, refine_intrinsics=True)
    z = (res.errors.vector - _truth(root)) / res.sigma
    assert np.max(np.abs(z)) < 4.0
    truth = json.loads((root / TRUTH_FILE).read_text())["camera"]["K"]
    k = res.info["intrinsics"]
    assert abs(k["fx"] - truth[0][0]) / truth[0][0] < 0.01
    assert abs(k["cx"] - truth[0][2]) < 5.0


def test_first_order_on_a_dataset(detected):
    root, _ = detected
    res = calibrate_dataset(root, "first-order")
    z = (res.errors.vector - _truth(root)) / res.sigma
    assert res.method == "first-order" and np.max(np.abs(z)) < 4.0


def test_calibrating_a_detected_dataset_loads_no_opencv(detected, tmp_path):
    """Its detections are read, not made: a fresh interpreter's ``calibrate`` leaves cv2
    (and the parallel detector with its progress bars) unimported, the start-up the speed
    figures count."""
    import subprocess
    import sys

    root, _ = detected
    code = (
        "import sys; from spherical_calib.cli.main import main; "
        f"code = main(['calibrate', {str(root)!r}, '-o', {str(tmp_path / 'r.json')!r}, '-q']); "
        "print(code, sorted(m for m in ('cv2', 'tqdm', 'spherical_calib.pipeline') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")[-2]  # fmt: skip
    assert out == "0 []", out


def test_cli_simulate_then_calibrate_dataset(tmp_path, capsys):
    root = tmp_path / "sim"
    assert main(["simulate", str(root), "--grid", "4", "--seed", "2", "-q"]) == 0
    assert (root / "truth.json").exists() and (root / "joints.csv").exists()
    out = tmp_path / "result.json"
    assert main(["calibrate", str(root), "-o", str(out)]) == 0  # detects first
    assert (root / "observations.csv").exists() and (root / "detections.json").exists()
    data = json.loads(out.read_text())
    assert data["info"]["level"] == "corner"
    est = np.array([data["error_parameters"][n]["value"] for n in PARAMETER_NAMES])
    sig = np.array([data["error_parameters"][n]["sigma"] for n in PARAMETER_NAMES])
    assert np.max(np.abs(est - _truth(root)) / sig) < 4.0
    assert "dtheta1" in capsys.readouterr().out


def test_cli_calibrate_empty_dataset_is_bad_input(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["calibrate", str(tmp_path / "empty"), "-o", str(tmp_path / "r.json")]) == 2
    assert "empty" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_demo_small(tmp_path):
    demo = run_demo(tmp_path / "demo", grid=4, n_holdout=4, progress=False, log=lambda *a: None)
    data = json.loads(demo.result_path.read_text())
    for key in ("comparison", "validation", "measurement", "truth"):
        assert key in data
    table = demo_table(demo)
    assert "true" in table and "first-order" in table and "pointing" in table
    v = data["validation"]
    assert v["pointing_rms_arcmin"]["after"] < v["pointing_rms_arcmin"]["before"]
    assert "T_M_cam.tz" not in table  # the standoff's note is the camera-on-platform rig's
    shutil.rmtree(tmp_path / "demo")


def test_demo_with_the_camera_on_the_platform_says_the_standoff_needs_exact_intrinsics(tmp_path):
    """The simulated camera is exact, so the demo's standoff sigma is the corners' alone: the
    table says so, with the sigma result.json states for T_M_cam.tz."""
    demo = run_demo(tmp_path / "demo", grid=4, n_holdout=4, progress=False, log=lambda *a: None,
                    camera_on="platform")  # fmt: skip
    data = json.loads(demo.result_path.read_text())
    order = data["covariance"]["order"]
    k = order.index("T_M_cam.tz")
    sigma_um = math.sqrt(data["covariance"]["matrix"][k][k]) * 1e6
    note = demo_table(demo).splitlines()[-1]
    assert note.startswith("note: T_M_cam.tz") and f"sigma {sigma_um:.2g} µm" in note


@pytest.mark.parametrize("case", ["clean", "robot", "platform"])
def test_corner_level_noise_model_is_honest_small(tmp_path, case):
    """Issue 13's study at a small size (benchmarks/corner_level.py runs >= 30 devices a case):
    four independent devices and placements. The mean of D draws of NEES/n (n = 14 for the
    five-bar, 12 pose unknowns for the robot) has a standard error of about sqrt(2 / (n D))
    (0.19 and 0.20) when honest, the mean of D draws of the held-out chi2/6 (10 pictures a
    draw) about sqrt(2 / (60 D)) = 0.09; the bounds are 3 standard errors. The tests name
    0.2% of clean pictures: at most one of these 100 or 64. With the camera on the five-bar,
    the mount against its stated covariance too (chi2/6, SE 0.29 over 4 draws): the
    detector's perspective pass is what brings it near 1 (without it, 4.3 over 100 draws)."""
    from spherical_calib.validation.corner_study import corner_study

    seen = []

    def on_fit(problem, corners, result, true_px):
        # each draw's fitted pictures, their corners and true projections, as the fit saw them
        assert corners.n_rows == len(problem.observations) and result.converged
        seen.append(float(np.sqrt(np.mean((corners.pixels - true_px) ** 2))))

    s = corner_study(tmp_path, case=case, n_draws=4, grid=5, n_robot=12, n_holdout=10, seed=2,
                     on_fit=on_fit)  # fmt: skip
    # the hook's true projections are the ones the study's detector noise is measured against
    assert len(seen) == 4 and 0.002 < np.mean(seen) < 0.05
    np.testing.assert_allclose(np.mean(seen), np.sqrt(np.mean(s.detector_sigma_px**2)),
                               rtol=0.2)  # fmt: skip
    se = np.sqrt(2 / (s.n_params * 4))
    assert 1.0 - 3 * se <= np.mean(s.nees) <= 1.0 + 3 * se
    assert np.mean(s.nse) <= 1.2 + 3 * se
    assert 1.0 - 0.27 <= np.mean(s.predictive) <= 1.0 + 0.27
    assert np.sum(s.false_outliers) <= 1
    assert 0.002 < np.mean(s.detector_sigma_px) < 0.05
    if case == "platform":
        mount = s.extras["mount chi2/6"]
        assert np.all(np.isfinite(mount)) and np.mean(mount) <= 1.0 + 3 * np.sqrt(2 / 24), mount
    if case == "robot":  # 2 mm and 0.2 deg per pose: found every time, within its precision
        for term, z in s.per_pose_z.items():
            assert np.all(s.per_pose_found[term]) and np.all(np.abs(z) < 3.5), (term, z)


def test_report_of_a_dataset_with_its_measurement_and_validation(detected, held_out, tmp_path,
                                                                 capsys):  # fmt: skip
    """A result records its fitted rows: validating on them is refused (exit 2, naming them)
    unless --in-sample, which the report then says; the held-out pictures (other poses, the
    same file names) validate as held out, with each row's predicted covariance and chi2."""
    root, _ = detected
    out, val, html = tmp_path / "r.json", tmp_path / "v.json", tmp_path / "r.html"
    assert main(["calibrate", str(root), "-o", str(out), "-q"]) == 0
    data = json.loads(out.read_text())
    assert data["measurement"]["n_images"] == 25 and data["measurement"]["n_used"] == 24
    assert data["measurement"]["rejected"][0]["image"].endswith("0007.png")
    assert len(data["fitted_rows"]) == 24 and set(data["fitted_rows"][0]) == {"image", "q1", "q5"}
    capsys.readouterr()
    assert main(["validate", "--model", str(out), str(root), "-q"]) == 2
    err = capsys.readouterr().err
    assert "24 of 24 rows were fitted" in err and "images/0000.png" in err and "--in-sample" in err
    assert main(["validate", "--model", str(out), str(root), "--in-sample", "-o", str(val),
                 "-q"]) == 0  # fmt: skip
    assert json.loads(val.read_text())["label"] == "in-sample"
    assert main(["report", str(out), "--validation", str(val), "-o", str(html), "-q"]) == 0
    text = html.read_text()
    assert "0007.png" in text and "In-sample" in text
    # the corner noise prior follows the boards' tilt and distance (24 pictures), and the
    # report plots each picture's noise against its tilt
    cn = data["info"]["noise_model"]["corner_noise"]
    assert len(cn["tilt_deg"]) == len(cn["prior_sigma_px"]) == 24
    assert all(0 <= t < 90 for t in cn["tilt_deg"])
    # each picture's tilt and distance are its board's, from the rendered truth
    truth = {p["image"]: np.array(p["T_cam_target"]) for p in
             json.loads((root / "truth.json").read_text())["pictures"]}  # fmt: skip
    T = np.array([truth[r["image"]] for r in data["fitted_rows"]])
    los = T[:, :3, 3] / np.linalg.norm(T[:, :3, 3], axis=1)[:, None]
    tilt = np.degrees(np.arccos(np.abs(np.sum(T[:, :3, 2] * los, axis=1))))
    np.testing.assert_allclose(cn["tilt_deg"], tilt, atol=0.2)
    np.testing.assert_allclose(cn["distance_m"], np.linalg.norm(T[:, :3, 3], axis=1), atol=1e-3)
    assert data["measurement_noise"]["trend"]["covariates"] == ["log_cos_tilt", "log_distance_m"]
    assert 'alt="corner noise per picture against tilt"' in text
    assert main(["validate", "--model", str(out), str(held_out), "-o", str(val), "-q"]) == 0
    v = json.loads(val.read_text())
    assert v["label"] == "held-out" and len(v["rows"]) == 6
    for row in v["rows"]:
        r, S = np.array(row["residual"]), np.array(row["predicted_covariance"])
        assert np.isclose(row["chi2"], r @ np.linalg.solve(S, r), rtol=1e-9)
    assert main(["report", str(out), "--validation", str(val), "-o", str(html), "-q"]) == 0
    assert "held-out poses, not used to calibrate" in html.read_text()


def test_serial_chain_end_to_end_from_rendered_pictures(tmp_path):
    """simulate --mechanism, detect, calibrate at the corner level: the positioner's two base
    parameters land within 3 sigma of the truth, the six others are held with their reasons,
    and validate and report run on the result."""
    from spherical_calib.cli.main import main

    toml = Path(__file__).parent / "data" / "real_positioner" / "mechanism.toml"
    root = tmp_path / "ds"
    mech = ["--mechanism", str(toml)]
    argv = ["simulate", str(root), "--grid", "4", "--range-deg", "20", "--seed", "3", "-q"]
    assert main(argv + mech) == 0
    assert main(["detect", str(root), "-q", *mech]) == 0
    result_path = tmp_path / "r.json"
    assert main(["calibrate", str(root), "-o", str(result_path), "-q", *mech]) == 0
    data = json.loads(result_path.read_text())
    truth = json.loads((root / "truth.json").read_text())["error_parameters"]
    est = [n for n, e in data["error_parameters"].items() if not e.get("fixed")]
    assert est == ["dalpha1", "da1"]
    for n in est:
        e = data["error_parameters"][n]
        assert abs(e["value"] - truth[n]) < 3 * e["sigma"], (n, e, truth[n])
    reasons = {f["name"]: f["reason"] for f in data["fixed"]}
    assert reasons["dd1"] == "absorbed by T_cam_base" and reasons["da2"] == "absorbed by T_M_target"
    assert data["mechanism"]["type"] == "serial"
    assert main(["validate", "--model", str(result_path), str(root), "-q"]) == 2  # fitted rows
    assert main(["validate", "--model", str(result_path), str(root), "--in-sample", "-q"]) == 0
    assert main(["report", str(result_path), "-o", str(tmp_path / "r.html"), "-q"]) == 0


def test_crossval_of_a_rendered_dataset_at_the_corner_level(detected, capsys):
    """The command on a simulated DATASET (24 usable pictures, 4 folds spread over the grid):
    SPEC §7's keys with the pointing figure of a pointing device, every picture held out once,
    and the held-out chi2/6 of 24 rows (sd sqrt(2/6)/sqrt(24) = 0.12 when honest) within 4 sd
    of 1."""
    root, _ = detected
    assert main(["crossval", str(root), "--folds", "4", "--workers", "1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data["pointing_rms_arcmin"]) == {"mean", "sd"}
    assert sorted(r for f in data["folds"] for r in f["rows"]) == list(range(24))
    assert abs(data["rows_mean_chi2_per_dof"] - 1.0) < 4 * 0.12
    assert (
        data["pointing_rms_arcmin"]["mean"] < 0.1 * data["nominal"]["pointing_rms_arcmin"]["mean"]
    )


def test_a_first_batch_calibrates_at_the_corner_level_from_its_corners_alone(tmp_path, capsys):
    """Issue 15: the corner level starts from the nominal model and the closed-form hand-eye
    poses and judges the data by its corners. The five-bar's 26 unknowns need 7 pictures (each
    after the third adds two combinations; planning.information finds the same): 6 are
    refused with the undetermined unknowns named, 7 calibrate and land within 5 sigma."""
    q = np.radians(np.random.default_rng(3).uniform(-40, 40, (7, 2)))
    root = tmp_path / "ds"
    simulate_dataset(root, q=q, seed=5, progress=False)
    assert main(["detect", str(root), "-q"]) == 0
    res = calibrate_dataset(root)
    z = (res.errors.vector - _truth(root)) / res.sigma
    assert res.info["level"] == "corner" and np.max(np.abs(z)) < 5.0
    six = tmp_path / "six"
    simulate_dataset(six, q=q[:6], seed=5, progress=False)
    assert main(["detect", str(six), "-q"]) == 0
    capsys.readouterr()
    assert main(["calibrate", str(six), "-o", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert "corners of these 6 pictures cannot determine 2 combination(s)" in err
    assert "dtheta1" in err and not (tmp_path / "r.json").exists()
