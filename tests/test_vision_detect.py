"""Detection and PnP: pose within its covariance, the Jacobian, every rejection reason."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from spherical_calib.kinematics.lie import make_pose, so3_exp, so3_log
from spherical_calib.vision import detect as detect_module
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.corners import refine_corners_symmetric
from spherical_calib.vision.detect import (
    CornerFinder,
    Detection,
    DetectionOptions,
    Detector,
    collinear,
    detect_charuco_corners,
    detect_image,
    pixel_D_pose,
)
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import CharucoTarget

TARGET = CharucoTarget(8, 6, 0.004, 0.003, "DICT_5X5_100")
CAMERA = default_camera()


def pose(tilt_x: float, tilt_y: float, roll: float, distance: float = 0.25,
         target: CharucoTarget = TARGET, offset=(0.0, 0.0)) -> np.ndarray:  # fmt: skip
    R = so3_exp(np.array([tilt_x, tilt_y, 0.0])) @ so3_exp(np.array([0.0, 0.0, roll]))
    centre = np.array([target.size[0] / 2, target.size[1] / 2, 0.0])
    return make_pose(R, np.array([offset[0], offset[1], distance]) - R @ centre)


@pytest.fixture(scope="module")
def rendered():
    rng = np.random.default_rng(21)
    poses = [pose(*rng.normal(0, 0.3, 2), rng.uniform(-3, 3), offset=rng.normal(0, 0.01, 2))
             for _ in range(8)]  # fmt: skip
    return [(T, render_target(T, TARGET, CAMERA, rng=rng)) for T in poses]


def test_pose_is_within_its_covariance(rendered):
    detector = Detector(TARGET, CAMERA)
    nees = []
    for T, image in rendered:
        d = detector.detect(image, "x")
        assert d.ok, d.reason
        assert len(d.corner_ids) == TARGET.n_corners
        err = np.r_[d.T_cam_target[:3, 3] - T[:3, 3], so3_log(d.T_cam_target[:3, :3] @ T[:3, :3].T)]
        nees.append(float(err @ np.linalg.solve(d.covariance, err)))
        assert np.linalg.norm(err[:3]) < 1e-4  # 0.1 mm at 0.25 m
        assert d.rms_px < 0.03
        np.testing.assert_allclose(d.covariance, d.covariance.T, atol=1e-20)
    # Honest or conservative: the residual-based sigma includes the detector's own errors.
    assert max(nees) < 27.9  # chi2(6) 99.99 %
    assert np.mean(nees) / 6 < 1.5


def test_pixel_jacobian_matches_central_differences():
    rng = np.random.default_rng(4)
    T = pose(0.3, -0.2, 0.7)
    p = TARGET.chessboard_corners
    J = pixel_D_pose(CAMERA, T, p)
    h = 1e-7
    for i in range(6):
        d = np.zeros(6)
        d[i] = h

        def moved(sign, d=d):
            R = so3_exp(sign * d[3:]) @ T[:3, :3]
            return CAMERA.pixel_from_camera_point(p @ R.T + T[:3, 3] + sign * d[:3])

        numeric = (moved(1) - moved(-1)) / (2 * h)
        np.testing.assert_allclose(J[:, :, i], numeric, rtol=1e-5, atol=1e-3)
    del rng


def test_fixed_corner_sigma_scales_the_covariance(rendered):
    T, image = rendered[0]
    a = Detector(TARGET, CAMERA, DetectionOptions(corner_sigma_px=0.1)).detect(image)
    b = Detector(TARGET, CAMERA, DetectionOptions(corner_sigma_px=0.2)).detect(image)
    assert a.sigma_px == 0.1
    np.testing.assert_allclose(b.covariance, 4 * a.covariance, rtol=1e-9)


def test_bgr_and_file_inputs_agree(rendered, tmp_path):
    _, image = rendered[1]
    path = tmp_path / "p.png"
    cv2.imwrite(str(path), image)
    a = detect_image(path, TARGET, CAMERA)
    b = detect_image(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), TARGET, CAMERA, name="bgr")
    assert a.ok and b.ok and b.image == "bgr" and a.image == str(path)
    np.testing.assert_allclose(a.T_cam_target, b.T_cam_target)
    entry = a.as_json()
    assert entry["status"] == "ok" and len(entry["corner_ids"]) == len(entry["corners_px"]) == 35


def test_symmetric_refinement_beats_cornersubpix(rendered):
    sym, cv = [], []
    for T, image in rendered:
        truth = CAMERA.pixel_from_camera_point(TARGET.chessboard_corners @ T[:3, :3].T + T[:3, 3])
        for refinement, out in (("symmetric", sym), ("opencv", cv)):
            d = Detector(TARGET, CAMERA, DetectionOptions(refinement=refinement)).detect(image)
            out.append(d.corners_px - truth[d.corner_ids])
    rms_sym = np.sqrt(np.mean(np.concatenate(sym) ** 2))
    rms_cv = np.sqrt(np.mean(np.concatenate(cv) ** 2))
    assert rms_sym < 0.5 * rms_cv


def test_symmetric_refinement_finds_the_centre_of_a_saddle():
    """A smooth saddle I = tanh(x') tanh(y') (sheared, rotated) is exactly point-symmetric;
    the refinement finds its centre to < 0.002 px whatever the sub-pixel phase (measured
    0.0005 px; bilinear interpolation's odd-order error gave 0.007 px), and without bias on
    average."""
    rng = np.random.default_rng(8)
    v, u = np.indices((40, 40), dtype=float)
    errors = []
    for _ in range(20):
        c = np.array([20.0, 18.0]) + rng.uniform(-0.5, 0.5, 2)
        a = rng.uniform(0, np.pi)
        x = (u - c[0]) * math.cos(a) + (v - c[1]) * math.sin(a)
        y = -(u - c[0]) * math.sin(a) + (v - c[1]) * math.cos(a) + 0.3 * x
        image = 100 + 90 * np.tanh(x / 1.5) * np.tanh(y / 1.5)
        start = c + rng.uniform(-0.7, 0.7, 2)
        refined, ok = refine_corners_symmetric(image, start[None], 8.0)
        assert ok[0]
        errors.append(refined[0] - c)
    errors = np.array(errors)
    assert np.max(np.abs(errors)) < 0.002
    assert np.all(np.abs(errors.mean(axis=0)) < 0.0005)


def test_opencv4_shapes_are_accepted():
    class Fake:
        def detectBoard(self, gray):  # noqa: N802 - OpenCV's name
            corners = np.array([[[5.0, 6.0]], [[1.0, 2.0]]], dtype=np.float32)  # (M, 1, 2)
            ids = np.array([[7], [3]], dtype=np.int32)  # (M, 1)
            markers = (np.zeros((1, 4, 2), np.float32),)
            return corners, ids, markers, np.array([[0]], dtype=np.int32)

    corners, ids, marker_xy, marker_ids = detect_charuco_corners(Fake(), np.zeros((4, 4)))
    np.testing.assert_array_equal(ids, [3, 7])
    np.testing.assert_array_equal(corners, [[1.0, 2.0], [5.0, 6.0]])
    assert marker_xy.shape == (1, 4, 2) and marker_ids.tolist() == [0]


def test_collinear():
    assert collinear(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [5.0, 5.0]]))
    assert not collinear(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))


def reason(d: Detection) -> str:
    assert not d.ok
    return d.reason or ""


def test_rejections_with_reasons(rendered, tmp_path):
    detector = Detector(TARGET, CAMERA)
    T, image = rendered[2]
    (tmp_path / "garbage.png").write_bytes(b"\x89PNG not really")
    assert reason(detector.detect(tmp_path / "garbage.png")) == "unreadable image"
    assert reason(detector.detect(tmp_path / "missing.png")) == "unreadable image"
    assert "camera's is 1280x1024" in reason(detector.detect(image[:500]))
    blank = np.full_like(image, 128)
    assert "no marker" in reason(detector.detect(blank))
    # Hide all but a corner of the board: a few corners only.
    truth = CAMERA.pixel_from_camera_point(TARGET.chessboard_corners @ T[:3, :3].T + T[:3, 3])
    cut = int(np.sort(truth[:, 0])[3]) + 2
    hidden = image.copy()
    hidden[:, cut:] = 128
    d = detector.detect(hidden)
    assert "ChArUco corners found (minimum 6)" in reason(d) or "one line" in reason(d)
    far = Detector(TARGET, CAMERA, DetectionOptions(distance_range=(0.5, 2.0))).detect(image)
    assert reason(far).startswith("implausible pose: distance 0.249")
    assert far.T_cam_target is not None  # the pose is still reported
    strict = Detector(TARGET, CAMERA, DetectionOptions(max_rms_px=0.001)).detect(image)
    assert "reprojection RMS" in reason(strict)
    # A wrong lens model: the pose absorbs most of it, the worst corner shows it.
    wrong = Camera(CAMERA.image_size, CAMERA.K, np.array([0.8, 0.0, 0.0, 0.0, 0.0]))
    worst = Detector(TARGET, wrong, DetectionOptions(max_corner_error_px=0.2)).detect(image)
    assert "a corner's reprojection error" in reason(worst)


def test_ambiguous_pose_is_rejected():
    # A small board far away (weak perspective): IPPE's second solution fits nearly as well.
    target = CharucoTarget(4, 4, 0.03, 0.024, "DICT_4X4_50")
    camera = Camera((640, 480), np.array([[2700.0, 0, 319.5], [0, 2700, 239.5], [0, 0, 1]]),
                    np.zeros(5))  # fmt: skip
    T = pose(math.radians(10), 0.0, 0.3, distance=4.0, target=target)
    image = render_target(T, target, camera, rng=np.random.default_rng(0), noise_std=3)
    default = Detector(target, camera).detect(image)
    assert default.ok
    ratio = default.second_rms_px / default.rms_px
    assert 1.5 < ratio < 10
    d = Detector(target, camera, DetectionOptions(ambiguity_ratio=1.1 * ratio)).detect(image)
    assert reason(d).startswith("ambiguous pose: the other IPPE solution fits almost as well")
    assert d.T_cam_target is not None


def test_a_wrong_corner_is_dropped_as_an_outlier(rendered):
    T, image = rendered[3]
    detector = Detector(TARGET, CAMERA)
    clean = detector.detect(image)
    finder = detector._finder
    corners, ids, n = finder.find(image)
    bad = corners.copy()
    bad[10] += [2.5, -1.5]  # a corner refined onto the wrong spot
    detector._finder = type("Fixed", (), {"find": lambda self, gray: (bad, ids, n)})()
    d = detector.detect(image)
    assert d.ok and d.outlier_ids.tolist() == [int(ids[10])]
    assert len(d.corner_ids) == len(ids) - 1
    np.testing.assert_allclose(d.T_cam_target[:3, 3], clean.T_cam_target[:3, 3], atol=5e-6)
    assert d.as_json()["outlier_ids"] == [int(ids[10])]


# -- failure handling (issue 8, part 4) ------------------------------------------------------


def test_a_programming_error_stops_the_run(tmp_path, monkeypatch):
    """Only expected failures become rejections: a bug (here a TypeError in the corner search)
    propagates out of detect() and out of detect_dataset(), whatever the workers, and nothing
    is written. Before that, the same data set's detections.json records each picture's
    degrees of freedom."""
    from spherical_calib.pipeline import detect_dataset, write_dataset

    rng = np.random.default_rng(5)
    T = np.stack([pose(*rng.normal(0, 0.3, 2), rng.uniform(-3, 3)) for _ in range(3)])
    root = tmp_path / "ds"
    write_dataset(root, np.zeros((3, 2)), T, CAMERA, TARGET, rng=rng, progress=False, workers=1)
    result = detect_dataset(root, workers=1, progress=False)
    pictures = json.loads((root / "detections.json").read_text())["pictures"]
    for d, entry in zip(result.detections, pictures, strict=True):
        assert d.ok and d.dof == 2 * len(d.corner_ids) - 6 == entry["dof"] == 64
    (root / "detections.json").unlink()
    (root / "observations.csv").unlink()

    def broken(self, gray):
        raise TypeError("a bug, not a bad picture")

    monkeypatch.setattr(CornerFinder, "find_windows", broken)
    with pytest.raises(TypeError, match="a bug"):
        Detector(TARGET, CAMERA).detect(np.zeros((1024, 1280), np.uint8))
    for workers in (1, 2):
        with pytest.raises(TypeError, match="a bug"):
            detect_dataset(root, workers=workers, progress=False, backend="thread")
    assert not (root / "detections.json").exists() and not (root / "observations.csv").exists()


def test_opencv_errors_and_degenerate_detections_are_rejections(rendered, monkeypatch):
    _, image = rendered[0]

    def cv_failure(self, gray):
        raise cv2.error("OpenCV(5.1.0) detect.cpp:1: error: (-215:Assertion failed) x")

    with monkeypatch.context() as m:
        m.setattr(CornerFinder, "find_windows", cv_failure)
        d = Detector(TARGET, CAMERA).detect(image, "a.png")
    assert not d.ok and d.reason.startswith("OpenCV error: OpenCV(5.1.0) detect.cpp:1")

    def singular(*args):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(detect_module, "pose_covariance", singular)
    d = Detector(TARGET, CAMERA).detect(image, "b.png")
    assert not d.ok and d.reason == "degenerate detection: Singular matrix"
    assert d.dof is None and d.as_json()["dof"] is None


def test_a_failed_pose_refinement_rejects_the_picture(rendered, monkeypatch):
    """IPPE's pose is not kept unrefined when solvePnPRefineLM fails: the picture is rejected
    with the reason, and no pose or covariance is reported."""
    _, image = rendered[1]
    real = cv2.solvePnPRefineLM
    calls = []

    def refine(*args):
        calls.append(1)
        if len(calls) == 2:  # the second IPPE solution's refinement fails
            raise cv2.error("OpenCV(5.1.0) solvepnp.cpp:635: error: (-215:Assertion failed)")
        return real(*args)

    monkeypatch.setattr(detect_module.cv2, "solvePnPRefineLM", refine)
    d = Detector(TARGET, CAMERA).detect(image, "c.png")
    assert not d.ok
    assert d.reason.startswith("PnP failed (LM refinement of IPPE solution 2: OpenCV(5.1.0)")
    assert d.T_cam_target is None and d.covariance is None and math.isnan(d.rms_px)
    assert len(d.corner_ids) == TARGET.n_corners  # the corners are still reported
