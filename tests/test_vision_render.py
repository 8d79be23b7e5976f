"""The renderer is geometrically exact and unbiased (OpenCV pixel convention, distortion)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.board import BoardTexture
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.detect import DetectionOptions, Detector
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import CharucoTarget

TARGET = CharucoTarget(8, 6, 0.004, 0.003, "DICT_5X5_100")


def random_pose(rng: np.random.Generator, target: CharucoTarget, distance: float = 0.25,
                tilt: float = 0.3) -> np.ndarray:  # fmt: skip
    """Board centre near the optical axis at ``distance``, random tilt (rad std) and roll."""
    R = so3_exp(np.r_[rng.normal(0, tilt, 2), rng.uniform(-np.pi, np.pi)])
    centre = np.array([target.size[0] / 2, target.size[1] / 2, 0.0])
    t = np.r_[rng.normal(0, 0.01, 2), distance] - R @ centre
    return make_pose(R, t)


def polygon_moments(uv: np.ndarray) -> tuple[float, float, float]:
    """Area and centroid of a closed polygon (shoelace). uv: (N, 2)."""
    x, y = uv[:, 0], uv[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = cross.sum() / 2
    return abs(area), ((x + x1) * cross).sum() / (6 * area), ((y + y1) * cross).sum() / (6 * area)


def test_rendered_ink_has_the_true_area_and_centroid():
    """The ink of a sharp, noise-free picture has the area and centroid of the black regions
    projected exactly (densely sampled outlines, lens distortion included) -- a half-pixel
    slip or a scale error would show here."""
    camera = default_camera()
    rng = np.random.default_rng(11)
    black, white = 25.0, 225.0
    n = 12
    s = np.linspace(0.0, 1.0, n, endpoint=False)
    for _ in range(3):
        T = random_pose(rng, TARGET)
        area = mx = my = 0.0
        for x0, y0, x1, y1 in BoardTexture.of(TARGET).black_rectangles():
            outline = np.concatenate([
                np.stack([x0 + s * (x1 - x0), np.full(n, y0)], -1),
                np.stack([np.full(n, x1), y0 + s * (y1 - y0)], -1),
                np.stack([x1 - s * (x1 - x0), np.full(n, y1)], -1),
                np.stack([np.full(n, x0), y1 - s * (y1 - y0)], -1),
            ])  # fmt: skip
            p_cam = np.column_stack([outline, np.zeros(len(outline))]) @ T[:3, :3].T + T[:3, 3]
            a, cx, cy = polygon_moments(camera.pixel_from_camera_point(p_cam))
            area, mx, my = area + a, mx + a * cx, my + a * cy
        image = render_target(T, TARGET, camera, supersample=10, blur_sigma_px=0, noise_std=0,
                              illumination=0, black_level=black, white_level=white)  # fmt: skip
        # Only the board and half of its white margin: no background in the sum.
        m = 0.5 * TARGET.square_length
        w, h = TARGET.size
        rim = np.array([[-m, -m, 0], [w + m, -m, 0], [w + m, h + m, 0], [-m, h + m, 0]])
        rim_px = camera.pixel_from_camera_point(rim @ T[:3, :3].T + T[:3, 3])
        mask = np.zeros(image.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.round(rim_px).astype(np.int32), 1)
        ink = (white - image) / (white - black) * mask
        v, u = np.indices(image.shape)
        measured = ink.sum()
        assert measured == pytest.approx(area, rel=1e-4)
        assert abs((ink * u).sum() / measured - mx / area) < 0.004
        assert abs((ink * v).sum() / measured - my / area) < 0.004


def test_adaptive_supersampling_equals_full():
    camera = Camera((320, 240), np.array([[700.0, 0, 160], [0, 700, 120], [0, 0, 1]]),
                    np.array([-0.1, 0.05, 0, 0, 0]))  # fmt: skip
    T = random_pose(np.random.default_rng(2), TARGET, distance=0.12, tilt=0.2)
    kwargs = dict(supersample=4, blur_sigma_px=0.7, noise_std=0, illumination=0.3,
                  rng=np.random.default_rng(0))  # fmt: skip
    a = render_target(T, TARGET, camera, adaptive=True, **kwargs)
    kwargs["rng"] = np.random.default_rng(0)
    b = render_target(T, TARGET, camera, adaptive=False, **kwargs)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (240, 320) and a.dtype == np.uint8


def test_render_is_reproducible_and_the_back_is_blank():
    camera = default_camera()
    T = random_pose(np.random.default_rng(5), TARGET)
    a = render_target(T, TARGET, camera, rng=np.random.default_rng(1))
    b = render_target(T, TARGET, camera, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    flip = T.copy()
    flip[:3, :3] = T[:3, :3] @ so3_exp(np.array([np.pi, 0.0, 0.0]))
    back = render_target(flip, TARGET, camera, noise_std=0, illumination=0, blur_sigma_px=0)
    assert np.all(back == 80)


def test_detected_corners_sit_on_the_true_projections():
    """Unbiased renderer + detector: mean corner error < 0.002 px (6 sigma of the mean of 350
    errors), RMS ~0.005 px at 2 grey levels of noise (the bilinear refinement on the former,
    aliased renderer: 0.008 px)."""
    camera = default_camera()
    rng = np.random.default_rng(7)
    detector = Detector(TARGET, camera)
    opencv = Detector(TARGET, camera, DetectionOptions(refinement="opencv"))
    errors, errors_opencv = [], []
    for _ in range(10):
        T = random_pose(rng, TARGET)
        image = render_target(T, TARGET, camera, rng=rng)  # defaults: blur, noise, light
        for det, out in ((detector, errors), (opencv, errors_opencv)):
            d = det.detect(image)
            assert d.ok, d.reason
            truth = camera.pixel_from_camera_point(
                TARGET.chessboard_corners[d.corner_ids] @ T[:3, :3].T + T[:3, 3]
            )
            out.append(d.corners_px - truth)
    e = np.concatenate(errors)
    e_cv = np.concatenate(errors_opencv)
    rms = float(np.sqrt(np.mean(e**2)))
    rms_cv = float(np.sqrt(np.mean(e_cv**2)))
    print(f"corner error: mean {e.mean(0)} px, RMS {rms:.4f} px (OpenCV cornerSubPix {rms_cv:.4f})")
    assert len(e) == 350
    assert np.all(np.abs(e.mean(axis=0)) < 0.002)
    assert rms < 0.008
    assert rms < 0.5 * rms_cv
