"""The renderer is geometrically exact and unbiased (OpenCV pixel convention, distortion)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.special import erf

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision import render
from spherical_calib.vision.board import BoardTexture
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.detect import DetectionOptions, Detector
from spherical_calib.vision.render import add_noise_and_quantise, render_clean, render_target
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


def true_ink_moments(T: np.ndarray, camera: Camera, n: int) -> tuple[float, float, float]:
    """Area (px^2) and centroid (px) of the black regions projected exactly: outlines of n
    points per side, lens distortion included."""
    s = np.linspace(0.0, 1.0, n, endpoint=False)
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
    return area, mx / area, my / area


def ink_moments(image: np.ndarray, T: np.ndarray, camera: Camera, black: float,
                white: float) -> tuple[float, float, float]:  # fmt: skip
    """Area and centroid of the ink of a picture over the board and half of its white margin
    (no background in the sum)."""
    m = 0.5 * TARGET.square_length
    w, h = TARGET.size
    rim = np.array([[-m, -m, 0], [w + m, -m, 0], [w + m, h + m, 0], [-m, h + m, 0]])
    rim_px = camera.pixel_from_camera_point(rim @ T[:3, :3].T + T[:3, 3])
    mask = np.zeros(image.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(rim_px).astype(np.int32), 1)
    ink = (white - image.astype(float)) / (white - black) * mask
    v, u = np.indices(image.shape)
    measured = ink.sum()
    return measured, (ink * u).sum() / measured, (ink * v).sum() / measured


@pytest.mark.parametrize("method", ["exact", "lattice"])
def test_rendered_ink_has_the_true_area_and_centroid(method):
    """The ink of a sharp, noise-free picture has the area and centroid of the black regions
    projected exactly (densely sampled outlines, lens distortion included) -- a half-pixel
    slip or a scale error would show here."""
    camera = default_camera()
    rng = np.random.default_rng(11)
    black, white = 25.0, 225.0
    for _ in range(3):
        T = random_pose(rng, TARGET)
        area, cx, cy = true_ink_moments(T, camera, 12)
        image = render_target(T, TARGET, camera, supersample=10, blur_sigma_px=0, noise_std=0,
                              illumination=0, black_level=black, white_level=white,
                              method=method)  # fmt: skip
        measured, mx, my = ink_moments(image, T, camera, black, white)
        assert measured == pytest.approx(area, rel=1e-4)
        assert abs(mx - cx) < 0.004
        assert abs(my - cy) < 0.004


@pytest.mark.parametrize("blur", [0.0, 0.7])
def test_exact_picture_keeps_the_ink_area_and_centroid_to_the_chord_bound(blur):
    """The same, on the exact method's unquantised picture, sharp and blurred (the Gaussian
    and the pixel box are normalised and symmetric: they keep area and centroid): the area to
    1e-5 (float32 levels), the centroid within SAGITTA_PX = 1e-4 px (the chords' bound; the
    reference outlines have 400 points a side, chords of < 0.05 px)."""
    camera = default_camera()
    rng = np.random.default_rng(12)
    black, white = 25.0, 225.0
    for _ in range(3):
        T = random_pose(rng, TARGET)
        area, cx, cy = true_ink_moments(T, camera, 400)
        image = render_clean(T, TARGET, camera, blur_sigma_px=blur, illumination=0,
                             black_level=black, white_level=white)  # fmt: skip
        measured, mx, my = ink_moments(image, T, camera, black, white)
        assert measured == pytest.approx(area, rel=1e-5)
        assert abs(mx - cx) < render.SAGITTA_PX
        assert abs(my - cy) < render.SAGITTA_PX


def test_adaptive_supersampling_equals_full():
    """The lattice method's adaptive supersampling changes nothing."""
    camera = Camera((320, 240), np.array([[700.0, 0, 160], [0, 700, 120], [0, 0, 1]]),
                    np.array([-0.1, 0.05, 0, 0, 0]))  # fmt: skip
    T = random_pose(np.random.default_rng(2), TARGET, distance=0.12, tilt=0.2)
    kwargs = dict(supersample=4, blur_sigma_px=0.7, noise_std=0, illumination=0.3,
                  rng=np.random.default_rng(0), method="lattice")  # fmt: skip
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
    for method in ("exact", "lattice"):
        back = render_target(flip, TARGET, camera, noise_std=0, illumination=0, blur_sigma_px=0,
                             method=method)  # fmt: skip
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


def test_exact_and_lattice_renderers_agree():
    """Two independent implementations of the same model (exact area coverage of the
    projected polygons; inverse mapping with 12 x 12 lattice samples per pixel), with
    distortion, uneven light and blur, no noise: the same picture to a small fraction of a grey
    level on average (the lattice's sampling error flips a few roundings: mean |difference|
    ~0.02-0.03 grey level), and the same corners: mean offset < 1e-3 px (the lattice's
    sampling noise moves each corner by ~1e-3 px RMS, 35 corners: 5 sigma of their mean)."""
    camera = Camera((480, 360), np.array([[1100.0, 0, 239.5], [0, 1100, 179.5], [0, 0, 1]]),
                    np.array([-0.25, 0.1, 3e-4, -2e-4, 0.0]))  # fmt: skip
    T = random_pose(np.random.default_rng(0), TARGET, distance=0.12, tilt=0.25)
    kwargs = dict(noise_std=0, illumination=0.3)
    exact = render_target(T, TARGET, camera, rng=np.random.default_rng(3), **kwargs)
    lattice = render_target(T, TARGET, camera, rng=np.random.default_rng(3), method="lattice",
                            supersample=12, **kwargs)  # fmt: skip
    diff = lattice.astype(float) - exact
    assert abs(diff.mean()) < 0.01
    assert np.abs(diff).mean() < 0.06
    assert np.abs(diff).max() <= 3
    detector = Detector(TARGET, camera)
    a, b = detector.detect(exact), detector.detect(lattice)
    assert a.ok and b.ok
    np.testing.assert_array_equal(a.corner_ids, b.corner_ids)
    offset = b.corners_px - a.corners_px
    assert len(offset) >= 30
    assert np.abs(offset.mean(axis=0)).max() < 1e-3
    assert np.sqrt(np.mean(offset**2)) < 4e-3


def test_board_across_the_camera_plane_is_clipped():
    """A big board so steep and close that part of it lies behind the camera (and far
    outside the view), and one larger than the view: the exact method clips the polygons to
    the field of view and agrees with the lattice method's ray casting (mean |difference|
    below a tenth of a grey level; the two differ only by the lattice's sampling error)."""
    camera = Camera((320, 240), np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]),
                    np.array([-0.2, 0.05, 1e-3, -1e-3, 0]))  # fmt: skip
    big = CharucoTarget(8, 6, 0.04, 0.03, "DICT_5X5_100")
    R = so3_exp(np.array([1.4, 0.0, 0.3]))
    centre = np.array([big.size[0] / 2, big.size[1] / 2, 0.0])
    steep = make_pose(R, np.array([0.0, 0.0, 0.08]) - R @ centre)
    p_cam = np.array([[0, 0, 0], [big.size[0], big.size[1], 0]]) @ steep[:3, :3].T + steep[:3, 3]
    assert p_cam[:, 2].min() < 0 < p_cam[:, 2].max()  # the board crosses the camera plane
    close = make_pose(so3_exp(np.array([0.2, -0.1, 0.4])), np.array([-0.15, -0.1, 0.05]))
    for T in (steep, close):
        kwargs = dict(noise_std=0, illumination=0.3)
        exact = render_target(T, big, camera, rng=np.random.default_rng(1), **kwargs)
        lattice = render_target(T, big, camera, rng=np.random.default_rng(1), method="lattice",
                                supersample=8, **kwargs)  # fmt: skip
        assert exact.std() > 30  # a board, not a blank picture
        diff = exact.astype(float) - lattice
        assert abs(diff.mean()) < 0.02 and np.abs(diff).mean() < 0.1


def blurred_step(x: np.ndarray, sigma: float) -> np.ndarray:
    """A sign function blurred by a Gaussian (sigma px) and integrated over a 1 px pixel: the
    exact pixel values of an edge at 0, in [-1, 1] (Phi differences, integrated)."""
    a = 1.0 / (math.sqrt(2.0) * sigma)

    def antiderivative(u: np.ndarray) -> np.ndarray:  # of erf(a u)
        return u * erf(a * u) + np.exp(-((a * u) ** 2)) / (a * math.sqrt(math.pi))

    return antiderivative(x + 0.5) - antiderivative(x - 0.5)


def edge_profile_error(sigma: float, phases: np.ndarray) -> float:
    """Largest |picture - analytic box x Gaussian profile| across a long straight edge (the
    board's margin against the background, along the pixel rows), noise-free, unquantised."""
    f = 2700.0
    camera = Camera((480, 400), np.array([[f, 0, 239.5], [0, f, 199.5], [0, 0, 1]]), np.zeros(5))
    bg, white = 80.0, 225.0
    rows = np.arange(90, 111)
    worst = 0.0
    for phase in phases:
        v_edge = 100.0 + phase
        ty = (v_edge - 199.5) * 0.25 / f + TARGET.square_length
        T = make_pose(np.eye(3), np.array([-TARGET.size[0] / 2, ty, 0.25]))
        model = bg + (white - bg) * (1.0 + blurred_step(rows - v_edge, sigma)) / 2.0
        image = render_clean(T, TARGET, camera, blur_sigma_px=sigma, illumination=0,
                             background_level=bg, white_level=white)  # fmt: skip
        worst = max(worst, float(np.abs(image[90:111, 200:280] - model[:, None]).max()))
    return worst


def test_blurred_edge_is_the_analytic_profile(monkeypatch):
    """The exact method's noise-free picture of a straight edge is the analytic box x
    Gaussian profile to the fine grid's quadrature error (module doc): 0.0036 of the contrast
    (0.52 grey level) at worst over the sub-pixel phases at sigma 0.7 px with B = 3 (0.50 over
    these ten), and that error falls as 1/B^2 (B = 6: 0.27 of it). Without the fine grid
    (B = 1, blurring the pixels) it is ~11 times larger."""
    phases = np.linspace(0.0, 1.0, 10, endpoint=False)
    at_3 = edge_profile_error(0.7, phases)
    assert at_3 < 0.0036 * 145
    monkeypatch.setattr(render, "psf_oversample", lambda sigma: 6)
    at_6 = edge_profile_error(0.7, phases)
    assert at_6 < 0.35 * at_3
    monkeypatch.setattr(render, "psf_oversample", lambda sigma: 1)
    assert edge_profile_error(0.7, phases) > 5 * at_3  # the error the fine grid removes


@pytest.mark.parametrize("phase", [(0.0, 0.0), (0.5, 0.5), (0.0, 0.5)])
def test_fronto_parallel_corner_is_point_symmetric(phase):
    """A chessboard corner seen head-on through a distortion-free lens, at a pixel centre or a
    pixel corner: the pixel grid, the blur and the pixel box are symmetric about it, so the
    noise-free picture is point-symmetric there, to float32 rounding."""
    target = CharucoTarget(4, 4, 0.004, 0.002, "DICT_4X4_50")
    f, z = 2700.0, 0.2
    camera = Camera((200, 200), np.array([[f, 0, 99.0], [0, f, 99.0], [0, 0, 1]]), np.zeros(5))
    corner = np.array([100.0, 100.0]) + phase  # pixel position of the board point (s, s)
    s = target.square_length
    T = make_pose(np.eye(3), np.r_[(corner - 99.0) * z / f - s, z])
    image = render_clean(T, target, camera, illumination=0.0).astype(float)
    k = np.arange(-5, 6)
    rows = (corner[1] + k).astype(int) if phase[1] == 0 else np.floor(corner[1] + k).astype(int)
    cols = (corner[0] + k).astype(int) if phase[0] == 0 else np.floor(corner[0] + k).astype(int)
    window = image[np.ix_(rows, cols)]
    mirrored = image[np.ix_((2 * corner[1] - rows).astype(int), (2 * corner[0] - cols).astype(int))]
    assert window.max() - window.min() > 150  # black and white squares meet here
    np.testing.assert_allclose(window, mirrored, atol=2e-4)


def test_chords_of_distorted_edges_stay_within_the_sagitta_bound():
    """Strong barrel distortion, boards near the image corners: between consecutive points of
    each projected edge the true curve (41 points of the sub-edge, projected exactly) stays
    within SAGITTA_PX of the chord."""
    camera = Camera((1280, 1024), np.array([[900.0, 0, 640], [0, 900, 512], [0, 0, 1]]),
                    np.array([-0.3, 0.1, 2e-3, -1e-3, -0.01]))  # fmt: skip
    rng = np.random.default_rng(8)
    edges, _ = render._board_edges(TARGET, 1.0)
    p0, p1 = edges[:, :2], edges[:, 2:]
    s = np.linspace(0.0, 1.0, 41)
    for corner in ((-0.45, -0.45), (0.45, 0.4)):
        R = so3_exp(np.r_[rng.normal(0, 0.5, 2), rng.uniform(-3, 3)])
        z = 0.05
        c = np.array([corner[0] * 1280 / 900, corner[1] * 1024 / 900, 1.0]) * z
        T = make_pose(R, c - R @ np.r_[np.array(TARGET.size) / 2, 0])
        H = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])
        pts, n = render._subdivide(p0, p1, H, camera)
        start = np.cumsum(n + 1) - n - 1
        owner = np.repeat(np.arange(len(n)), n)
        k = np.arange(n.sum()) - (np.cumsum(n) - n)[owner]
        a, b = pts[start[owner] + k], pts[start[owner] + k + 1]
        t = (k[:, None] + s) / n[owner, None]  # (chords, 41) parameters along the edge
        xy = p0[owner, None] * (1 - t[..., None]) + p1[owner, None] * t[..., None]
        curve = render._project(xy, H, camera)
        d = b - a
        dev = np.abs(d[:, None, 0] * (curve[..., 1] - a[:, None, 1])
                     - d[:, None, 1] * (curve[..., 0] - a[:, None, 0]))  # fmt: skip
        dev /= np.hypot(d[:, 0], d[:, 1])[:, None]
        assert dev.max() < render.SAGITTA_PX
        assert n.max() > 1  # the distortion does bend the edges here


def test_noise_and_quantisation_are_gaussian_and_rounded():
    """The one-pass noise and rounding equals numpy's round-half-even and clip of the float32
    sum with the same draws, and the noise has the stated sigma (1.3M draws: 0.3 %)."""
    rng = np.random.default_rng(9)
    clean = rng.uniform(-20.0, 280.0, (1024, 1280)).astype(np.float32)
    clean[0, :200] = np.arange(-50, 50, 0.5)  # exact halves: to even
    out = add_noise_and_quantise(clean, 2.5, np.random.default_rng(4))
    draws = np.random.default_rng(4).standard_normal(clean.shape, dtype=np.float32)
    expected = np.clip(np.rint(clean + np.float32(2.5) * draws), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(add_noise_and_quantise(clean[:1, :200], 0.0, rng)[0],
                                  np.clip(np.rint(clean[0, :200]), 0, 255))  # fmt: skip
    flat = add_noise_and_quantise(np.full((1024, 1280), 100.25, np.float32), 2.5, rng)
    assert float(flat.std()) == pytest.approx(math.sqrt(2.5**2 + 1 / 12), rel=3e-3)
