"""Intrinsic calibration on rendered pictures recovers the true camera within its sigmas."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.intrinsics import calibrate_intrinsics
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import CharucoTarget

TARGET = CharucoTarget(10, 8, 0.02, 0.015, "DICT_5X5_100")
TRUE = Camera((800, 600), np.array([[900.0, 0, 401.3], [0, 905.0, 297.8], [0, 0, 1]]),
              np.array([-0.2, 0.1, 1e-3, -5e-4, 0.0]))  # fmt: skip


@pytest.fixture(scope="module")
def pictures(tmp_path_factory):
    folder = tmp_path_factory.mktemp("intrinsics")
    rng = np.random.default_rng(1)
    centre = np.array([TARGET.size[0] / 2, TARGET.size[1] / 2, 0.0])
    for k in range(14):
        R = so3_exp(np.r_[rng.uniform(-0.6, 0.6, 2), rng.normal(0, 0.3)])
        p = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.05, 0.05), rng.uniform(0.35, 0.5)])
        image = render_target(make_pose(R, p - R @ centre), TARGET, TRUE, rng=rng)
        cv2.imwrite(str(folder / f"{k:02d}.png"), image)
    return folder


def test_calibration_recovers_the_camera(pictures):
    result = calibrate_intrinsics(pictures, TARGET, progress=False)
    assert result.n_used == 14
    assert result.rms_px < 0.03
    K = result.camera.K
    estimate = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    truth = {"fx": 900.0, "fy": 905.0, "cx": 401.3, "cy": 297.8}
    for name, value in estimate.items():
        z = (value - truth[name]) / result.std[name]
        assert abs(z) < 4.0, (name, value, result.std[name])
        assert result.std[name] < 0.5
    assert np.all(np.abs(result.camera.dist[:4] - TRUE.dist[:4]) < [5e-3, 0.05, 1e-4, 1e-4])
    assert all(np.isfinite(p.rms_px) and p.rms_px < 0.05 for p in result.pictures)
    assert "fx" in result.summary()


def test_failed_pictures_are_listed(pictures, tmp_path):
    files = sorted(pictures.glob("*.png"))[:5]
    (tmp_path / "blank.png").write_bytes(cv2.imencode(".png", np.full((600, 800), 90, np.uint8))[1])
    (tmp_path / "small.png").write_bytes(cv2.imencode(".png", np.zeros((60, 80), np.uint8))[1])
    result = calibrate_intrinsics([*files, tmp_path / "blank.png", tmp_path / "small.png"], TARGET,
                                  progress=False, fix_k3=True)  # fmt: skip
    reasons = {p.image: p.reason for p in result.pictures if not p.used}
    assert reasons["blank.png"] == "only 0 ChArUco corners found (minimum 8)"
    assert reasons["small.png"] == "picture is 80x60 px, the others 800x600 px"
    assert result.n_used == 5 and result.camera.dist[4] == 0.0
    with pytest.raises(InputError, match="only 2 usable pictures"):
        calibrate_intrinsics(files[:2], TARGET, progress=False)
