"""Calibrating from pictures of a chessboard or an AprilGrid: the commands end to end, and the
honesty (NEES) of the corner-level calibration from rendered pictures of each type."""

from __future__ import annotations

import json

import numpy as np
import pytest

import spherical_calib.cli.main as cli
from spherical_calib.kinematics.geometry import PARAMETER_NAMES

TARGETS = {
    "chessboard": {"type": "chessboard", "inner_x": 7, "inner_y": 6, "square_length": 0.004},
    "aprilgrid": {"type": "aprilgrid", "tags_x": 4, "tags_y": 3, "tag_size": 0.006,
                  "tag_spacing": 0.3, "dictionary": "DICT_APRILTAG_36h11"},
}  # fmt: skip


@pytest.fixture(autouse=True)
def every_command(monkeypatch):
    extra = [m for m in ("vision_commands",) if m not in cli.COMMAND_MODULES]
    monkeypatch.setattr(cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, *extra))


def _nees(kind: str, n_draws: int, grid: int, tmp_path) -> tuple[float, float]:
    from spherical_calib.validation.corner_study import corner_study
    from spherical_calib.vision.target import target_from_dict

    s = corner_study(tmp_path, case="clean", n_draws=n_draws, grid=grid, n_holdout=2, seed=5,
                     target=target_from_dict(TARGETS[kind]))  # fmt: skip
    assert np.sum(s.false_outliers) <= 1
    assert 0.002 < np.mean(s.detector_sigma_px) < 0.02
    return float(np.mean(s.nees)), float(np.sqrt(2 / (s.n_params * n_draws)))


@pytest.mark.parametrize("kind", list(TARGETS))
def test_simulate_detect_calibrate_plan_board_camera(kind, tmp_path, capsys):
    """The whole job with a chessboard or an AprilGrid: simulate --target, detect, calibrate
    (within 4 sigmas of the truth), plan (the target's own noise), board, camera."""
    (tmp_path / "target.json").write_text(json.dumps(TARGETS[kind]))
    root = tmp_path / "sim"
    assert cli.main(["simulate", str(root), "--grid", "4", "--seed", "3", "-q",
                     "--target", str(tmp_path / "target.json")]) == 0  # fmt: skip
    assert json.loads((root / "target.json").read_text()) == TARGETS[kind]
    assert cli.main(["detect", str(root), "-q"]) == 0
    pictures = json.loads((root / "detections.json").read_text())["pictures"]
    assert all(p["status"] == "ok" for p in pictures), [p["reason"] for p in pictures]
    assert cli.main(["calibrate", str(root), "-o", str(tmp_path / "r.json"), "-q"]) == 0
    data = json.loads((tmp_path / "r.json").read_text())
    truth = json.loads((root / "truth.json").read_text())["error_parameters"]
    est = np.array([data["error_parameters"][n]["value"] for n in PARAMETER_NAMES])
    sig = np.array([data["error_parameters"][n]["sigma"] for n in PARAMETER_NAMES])
    assert np.max(np.abs(est - np.array([truth[n] for n in PARAMETER_NAMES])) / sig) < 4.0
    capsys.readouterr()
    assert cli.main(["plan", "--camera", str(root / "camera.json"), "--target",
                     str(root / "target.json"), "--pictures", "12", "--json"]) == 0  # fmt: skip
    plan = json.loads(capsys.readouterr().out)
    assert len(plan["joints"]) == 12 and plan["predicted"]["pointing_rms_arcmin"] > 0
    assert cli.main(["board", str(root / "target.json"), "-o", str(tmp_path / "b.pdf"), "-q"]) == 0
    assert (tmp_path / "b.pdf").read_bytes().startswith(b"%PDF")
    assert cli.main(["camera", str(root / "images"), "--target", str(root / "target.json"),
                     "-o", str(tmp_path / "camera.json"), "--json", "--fix-k3"]) == 0  # fmt: skip
    fitted = json.loads((tmp_path / "camera.json").read_text())
    true_K = np.array(json.loads((root / "camera.json").read_text())["K"])
    assert abs(fitted["K"][0][0] / true_K[0, 0] - 1) < 0.02


@pytest.mark.parametrize("kind", list(TARGETS))
def test_calibration_from_each_type_is_honest_small(kind, tmp_path):
    """Two independent devices and placements (the slow test and benchmarks/targets.py run
    12): the mean NEES/14 of D honest draws has a standard error sqrt(2 / (14 D)) = 0.27; the
    bounds are 3 of them. A weak test: with the covariance scaled by 0.4 on purpose it failed
    (AprilGrid, 1.91 against 1.80); by 0.5 it would pass."""
    mean, se = _nees(kind, n_draws=2, grid=4, tmp_path=tmp_path)
    assert 1 - 3 * se <= mean <= 1 + 3 * se, mean


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(TARGETS))
def test_calibration_from_each_type_is_honest(kind, tmp_path):
    """Twelve independent devices and placements a type (benchmarks/targets.py --draws 0
    --nees-draws 12 --seed 5 prints the same figures: AprilGrid 0.953, chessboard 0.719, the
    chessboard conservative and below issue 27's 0.8, see finders.CHESSBOARD_MAX_RADIUS_PX):
    the mean NEES/14 within 3 standard errors (0.11) of 1."""
    mean, se = _nees(kind, n_draws=12, grid=4, tmp_path=tmp_path)
    assert 1 - 3 * se <= mean <= 1 + 3 * se, mean


@pytest.mark.parametrize("kind", list(TARGETS))
def test_a_grid_not_found_exits_2_with_one_line(kind, tmp_path, capsys):
    import cv2

    from spherical_calib.vision.camera import Camera, save_camera

    (tmp_path / "images").mkdir()
    rows = ["image,q1,q5"]
    for k in range(3):
        cv2.imwrite(str(tmp_path / "images" / f"{k}.png"), np.full((240, 320), 180, np.uint8))
        rows.append(f"images/{k}.png,{0.1 * k},{-0.1 * k}")
    (tmp_path / "joints.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "target.json").write_text(json.dumps(TARGETS[kind]))
    K = np.array([[600.0, 0, 159.5], [0, 600, 119.5], [0, 0, 1]])
    save_camera(Camera((320, 240), K, np.zeros(5)), tmp_path / "camera.json")
    assert cli.main(["detect", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    reason = "the chessboard was not found" if kind == "chessboard" else "no AprilTag"
    assert len(err) == 1 and reason in err[0] and "Traceback" not in err[0], err
    assert not (tmp_path / "observations.csv").exists()
