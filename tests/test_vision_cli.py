"""The ``board``, ``camera`` and ``detect`` subcommands: outputs, and bad input -> exit 2."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import spherical_calib.cli.main as cli
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.pipeline import write_dataset
from spherical_calib.vision.camera import Camera, load_camera
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import CharucoTarget, save_target

TARGET = CharucoTarget(8, 6, 0.004, 0.003, "DICT_5X5_100")
CAMERA = Camera((640, 512), np.array([[1800.0, 0, 319.5], [0, 1800, 255.5], [0, 0, 1]]),
                np.array([-0.1, 0.2, 1e-4, -1e-4, 0.0]))  # fmt: skip


@pytest.fixture(autouse=True)
def vision_commands(monkeypatch):
    if "vision_commands" not in cli.COMMAND_MODULES:
        monkeypatch.setattr(cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, "vision_commands"))


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, *fragments: str) -> None:
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in lines[0]


def test_board(tmp_path, capsys):
    save_target(TARGET, tmp_path / "target.json")
    code, out, _ = run(capsys, "board", str(tmp_path / "target.json"), "-o",
                       str(tmp_path / "board.pdf"))  # fmt: skip
    assert code == 0 and "square 4.000 mm" in out
    assert (tmp_path / "board.pdf").read_bytes().startswith(b"%PDF-1.4")
    code, out, _ = run(capsys, "board", str(tmp_path / "target.json"), "-o",
                       str(tmp_path / "board.png"), "--dpi", "300")  # fmt: skip
    assert code == 0 and "300 dpi" in out
    assert cv2.imread(str(tmp_path / "board.png")) is not None
    code, _, err = run(capsys, "board", str(tmp_path / "nope.json"), "-o", str(tmp_path / "b.pdf"))
    assert_one_line_error(code, err, "nope.json", "file not found")
    code, _, err = run(capsys, "board", str(tmp_path / "target.json"), "-o",
                       str(tmp_path / "missing-dir" / "b.pdf"))  # fmt: skip
    assert_one_line_error(code, err, "output folder does not exist")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rng = np.random.default_rng(3)
    n = 4
    R = so3_exp(np.c_[rng.normal(0, 0.25, (n, 2)), rng.uniform(-1, 1, n)])
    centre = np.array([TARGET.size[0] / 2, TARGET.size[1] / 2, 0.0])
    T = make_pose(R, np.c_[np.zeros((n, 2)), np.full(n, 0.2)] - R @ centre)
    root = tmp_path_factory.mktemp("cli") / "ds"
    write_dataset(root, rng.normal(size=(n, 2)), T, CAMERA, TARGET, rng=rng, progress=False)
    return root


def test_detect(dataset, capsys):
    code, out, err = run(capsys, "detect", str(dataset))
    assert code == 0, err
    assert "4 of 4 pictures usable" in out
    assert (dataset / "observations.csv").is_file() and (dataset / "detections.json").is_file()
    code, out, _ = run(capsys, "detect", str(dataset), "--json", "--workers", "1")
    summary = json.loads(out)
    assert summary["n_ok"] == 4 and summary["rejected"] == []


def test_detect_bad_input(dataset, tmp_path, capsys):
    code, _, err = run(capsys, "detect", str(tmp_path / "nowhere"))
    assert_one_line_error(code, err, "nowhere", "data set folder not found")
    code, _, err = run(capsys, "detect", str(dataset), "--min-pictures", "5")
    assert_one_line_error(code, err, "joints.csv", "only 4 of 4 pictures", "minimum 5")
    code, _, err = run(capsys, "detect", str(dataset), "--min-corners", "2")
    assert_one_line_error(code, err, "min_corners must be at least 4")


def test_camera(tmp_path, capsys):
    target = CharucoTarget(10, 8, 0.02, 0.015, "DICT_5X5_100")
    camera = Camera((640, 480), np.array([[700.0, 0, 322.0], [0, 702.0, 238.0], [0, 0, 1]]),
                    np.array([-0.15, 0.05, 0.0, 0.0, 0.0]))  # fmt: skip
    save_target(target, tmp_path / "target.json")
    images = tmp_path / "pictures"
    images.mkdir()
    rng = np.random.default_rng(5)
    centre = np.array([target.size[0] / 2, target.size[1] / 2, 0.0])
    for k in range(8):
        R = so3_exp(np.r_[rng.uniform(-0.6, 0.6, 2), rng.normal(0, 0.3)])
        p = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), rng.uniform(0.4, 0.5)])
        cv2.imwrite(str(images / f"{k}.png"), render_target(make_pose(R, p - R @ centre), target,
                                                             camera, rng=rng))  # fmt: skip
    (images / "broken.png").write_bytes(b"nope")
    (images / "notes.txt").write_text("not a picture")
    out_path = tmp_path / "camera.json"
    code, out, err = run(capsys, "camera", str(images), "--target", str(tmp_path / "target.json"),
                         "-o", str(out_path))  # fmt: skip
    assert code == 0, err
    assert "8 of 9 pictures used" in out and "broken.png: unreadable image" in out
    calibrated = load_camera(out_path)
    assert calibrated.image_size == (640, 480)
    assert abs(calibrated.K[0, 0] - 700.0) < 1.0
    assert "calibration" in json.loads(out_path.read_text())
    code, _, err = run(capsys, "camera", str(tmp_path / "empty"), "--target",
                       str(tmp_path / "target.json"), "-o", str(tmp_path / "c2.json"))  # fmt: skip
    assert_one_line_error(code, err, "picture folder not found")
    assert not (tmp_path / "c2.json").exists()
