"""Real photographs (tests/data/real_charuco): all 24 corners and a sane pose in each, and the
relative motions agree with the robot's flange poses."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from spherical_calib.kinematics.lie import make_pose, pose_inverse, quat_to_matrix, so3_log
from spherical_calib.vision.camera import load_camera
from spherical_calib.vision.detect import Detector
from spherical_calib.vision.study import repeatability_from_images
from spherical_calib.vision.target import load_target

DATA = Path(__file__).parent / "data" / "real_charuco"
NAMES = ("0", "6", "8", "13")


@pytest.fixture(scope="module")
def detections():
    target = load_target(DATA / "target.json")
    camera = load_camera(DATA / "camera.json")
    detector = Detector(target, camera)
    return {n: detector.detect(DATA / "images" / f"{n}.jpg", n) for n in NAMES}


def robot_pose(name: str) -> np.ndarray:
    values = {}
    for line in (DATA / "robot_poses" / f"{name}.yaml").read_text().splitlines():
        key, _, value = line.partition(":")
        values[key.strip()] = float(value)
    quat = np.array([values["qw"], values["qx"], values["qy"], values["qz"]])
    return make_pose(quat_to_matrix(quat), np.array([values["x"], values["y"], values["z"]]))


@pytest.mark.parametrize("name", NAMES)
def test_every_photo_gives_24_corners_and_a_sane_pose(detections, name):
    d = detections[name]
    assert d.ok, d.reason
    assert len(d.corner_ids) == 24
    assert 0.2 < np.linalg.norm(d.T_cam_target[:3, 3]) < 1.0  # metres
    assert 0.3 < d.rms_px < 1.0  # the lens distortion was not published
    assert d.T_cam_target[2, 2] > 0  # the board faces the camera


def screw(T: np.ndarray) -> tuple[float, float]:
    """Rotation angle (rad) and translation along the axis (m): invariant under conjugation."""
    phi = so3_log(T[:3, :3])
    angle = float(np.linalg.norm(phi))
    return angle, float(T[:3, 3] @ phi / angle)


def test_relative_motions_match_the_robot(detections):
    # Static camera, target on the flange: T_C_T(i)^-1 T_C_T(j) is conjugate to the flange's
    # relative motion, so their rotation angles and screw pitches are equal.
    for a, b in itertools.combinations(NAMES, 2):
        cam = screw(pose_inverse(detections[a].T_cam_target) @ detections[b].T_cam_target)
        rob = screw(pose_inverse(robot_pose(a)) @ robot_pose(b))
        assert abs(np.degrees(cam[0] - rob[0])) < 0.6, (a, b)
        assert abs(cam[1] - rob[1]) < 0.015, (a, b)


def test_repeatability_runs_on_real_pictures():
    result = repeatability_from_images(DATA / "images", load_target(DATA / "target.json"),
                                       load_camera(DATA / "camera.json"), workers=1)  # fmt: skip
    assert len(result.images) == 4 and not result.rejected
    # The robot moved between these pictures: the spread is the motion, tens of mm.
    assert result.spread["t_lateral_um"] > 1e4
