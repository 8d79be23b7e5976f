"""Circle-grid targets: geometry, the centre of a projected circle, and detection.

Independent references: a dense projection of each circle's boundary (its polygon's area
centroid) for the closed-form conic centre and the distorted centroid; the issue's figure
(0.12 px) for the size of the bias; OpenCV's own order on pictures drawn with OpenCV; the
robot's own motion for the real set's order; pictures drawn here by supersampling (not the
package's renderer) for the finder's accuracy.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, pose_inverse, quat_to_matrix, so3_exp, so3_log
from spherical_calib.vision.camera import Camera, default_camera, load_camera
from spherical_calib.vision.circle_finder import CircleGridFinder, CircleGridNotFound
from spherical_calib.vision.circles import (
    CirclesTarget,
    ModifiedCircleGridTarget,
    circle_image_centre,
    circle_image_centroid,
)
from spherical_calib.vision.detect import Detector
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import TargetNotFound, load_target

REAL = Path(__file__).parent / "data" / "real_circlegrid"
REAL_PICTURES = (0, 3, 6, 9, 12)


def _pose(rotvec, t) -> np.ndarray:
    return make_pose(so3_exp(np.asarray(rotvec, float)), np.asarray(t, float))


def _dense_boundary_centroid(T, K, dist, centre, radius, n=20000):
    """Area centroid (shoelace) of the polygon of n projected boundary points, px."""
    a = 2 * math.pi * np.arange(n) / n
    p = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), 0 * a], -1)
    cam = Camera((2000, 2000), K, dist)
    uv = cam.pixel_from_camera_point(p @ T[:3, :3].T + T[:3, 3])
    x, y = uv[:, 0], uv[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * area)


def _random_view(rng):
    tilt = rng.uniform(0, math.radians(65))
    axis = rng.uniform(-math.pi, math.pi)
    rot = so3_exp(np.array([math.cos(axis), math.sin(axis), 0.0]) * tilt)
    spin = so3_exp(np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)]))
    return make_pose(rot @ spin, np.array([*rng.uniform(-0.05, 0.05, 2), rng.uniform(0.2, 0.5)]))


def test_conic_centre_is_the_dense_projections_centroid(rng):
    """The closed-form centre of the projected circle's ellipse is the area centroid of the
    densely projected boundary (no distortion: the ellipse's centre), to 1e-7 px; and it is
    not the projected centre."""
    K = np.array([[1400.0, 0, 640], [0, 1400.0, 512], [0, 0, 1]])
    for _ in range(10):
        T = _random_view(rng)
        centre = rng.uniform(-0.03, 0.03, 2)
        radius = rng.uniform(0.002, 0.01)
        e, p = circle_image_centre(T, centre[None], np.array([radius]))
        e_px = e[0] * 1400 + [640, 512]
        dense = _dense_boundary_centroid(T, K, np.zeros(5), centre, radius)
        assert np.abs(e_px - dense).max() < 1e-7
        tilt = math.degrees(math.acos(abs(T[2, 2])))
        if tilt > 20:
            assert np.linalg.norm(e_px - (p[0] * 1400 + [640, 512])) > 1e-3


def test_distorted_centroid_is_the_dense_projections_centroid(rng):
    """With a strong lens, the quadrature centroid of the dot's image equals the area
    centroid of the densely projected, distorted boundary to 1e-5 px (the distortion's own
    shift of the centroid, here up to ~0.01 px, included)."""
    K = np.array([[1200.0, 0, 640], [0, 1200.0, 512], [0, 0, 1]])
    dist = np.array([-0.3, 0.12, 1e-3, -8e-4, -0.02])
    worst_shift = 0.0
    for _ in range(10):
        T = _random_view(rng)
        centre = rng.uniform(-0.05, 0.05, 2)
        radius = rng.uniform(0.004, 0.012)
        mean, _ = circle_image_centroid(T, K, dist, centre[None], np.array([radius]))
        dense = _dense_boundary_centroid(T, K, dist, centre, radius)
        assert np.abs(mean[0] - dense).max() < 1e-5
        e, _ = circle_image_centre(T, centre[None], np.array([radius]))
        plain = Camera((2000, 2000), K, dist).pixel_from_normalized(e)[0]
        worst_shift = max(worst_shift, float(np.linalg.norm(plain - dense)))
    assert worst_shift > 1e-3  # the quadrature does matter with this lens


def test_the_bias_is_the_issues_figure():
    """A 4 mm dot at 0.3 m seen at f = 1400 px, tilted by 40 degrees: 0.12 px (issue 27)."""
    K = np.array([[1400.0, 0, 640], [0, 1400.0, 512], [0, 0, 1]])
    T = _pose([math.radians(40), 0, 0], [0, 0, 0.3])
    mean, centre = circle_image_centroid(T, K, np.zeros(5), np.zeros((1, 2)), np.array([0.004]))
    assert abs(np.linalg.norm(mean - centre) - 0.12) < 0.005


def test_points_and_outline():
    """OpenCV's object points, ids and the dot polygons (area and centroid of each dot)."""
    sym = CirclesTarget(4, 3, 0.02)
    assert sym.points[5].tolist() == [0.02, 0.02, 0.0]  # i = 1, j = 1
    asym = CirclesTarget(4, 11, 0.02, asymmetric=True)
    # OpenCV's calibration sample: ((2 j + i % 2) s, i s, 0)
    assert asym.points[4 * 3 + 2].tolist() == pytest.approx([(2 * 2 + 1) * 0.02, 3 * 0.02, 0])
    mcg = ModifiedCircleGridTarget(3, 5, 0.0254)
    assert mcg.points[7].tolist() == pytest.approx([2 * 0.0254, 0.0254, 0.0])  # r 1, c 2
    assert mcg.radii[0] == pytest.approx(0.0254 / 2) and mcg.radii[1] == pytest.approx(0.0254 / 4)
    for t in (sym, asym, mcg):
        e = t.black_outline().reshape(t.n_points, -1, 4)
        x0, y0, x1, y1 = (e[..., k] for k in range(4))
        cross = x0 * y1 - x1 * y0
        area = cross.sum(-1) / 2
        assert np.allclose(area, math.pi * t.radii**2, rtol=1e-12)  # positive: counter-clockwise
        cx = ((x0 + x1) * cross).sum(-1) / (6 * area)
        cy = ((y0 + y1) * cross).sum(-1) / (6 * area)
        assert np.allclose(np.stack([cx, cy], -1), t.points[:, :2], atol=1e-15)
        assert np.allclose(e[:, :, 2:], np.roll(e[:, :, :2], -1, axis=1))  # closed cycles
        x0, y0, x1, y1 = t.extent
        assert np.isclose(np.min(t.points[:, 0] - t.radii), x0)
        assert np.isclose(np.max(t.points[:, 1] + t.radii), y1)


def test_target_json_round_trip_and_errors():
    for t in (CirclesTarget(4, 11, 0.02, True), ModifiedCircleGridTarget(10, 10, 0.0254)):
        assert type(t).from_dict(t.as_dict()) == t
    assert ModifiedCircleGridTarget.from_dict(
        {"type": "modified-circle-grid", "rows": 10, "cols": 10, "spacing": 0.0254}
    ) == ModifiedCircleGridTarget(10, 10, 0.0254)
    bad = [
        ({"type": "circles", "cols": 4, "rows": 11}, r"lacks key\(s\) spacing"),
        ({"type": "circles", "cols": 1, "rows": 11, "spacing": 0.02}, "cols must be"),
        ({"type": "circles", "cols": 4, "rows": 5, "spacing": -1}, "spacing must be"),
        ({"type": "circles", "cols": 4, "rows": 5, "spacing": 0.02, "colour": 1}, "unknown key"),
        ({"type": "circles", "cols": 4, "rows": 5, "spacing": 0.02, "diameter": 0.03},
         "smaller than their spacing"),
    ]  # fmt: skip
    for data, text in bad:
        with pytest.raises(InputError, match=text):
            CirclesTarget.from_dict(data, "target.json")
    with pytest.raises(InputError, match="large dot must be larger"):
        ModifiedCircleGridTarget.from_dict({"type": "modified-circle-grid", "rows": 3, "cols": 3,
                                            "spacing": 0.02, "large_diameter": 0.005})  # fmt: skip


# -- pictures drawn here: supersampled exact coverage, then blur and noise ----------------------


def _board_points(camera: Camera, T: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Where the rays of pixels uv (..., 2) meet the board plane z = 0 of {T}, m (..., 2)."""
    xy = camera.normalized_from_pixel(uv)
    ray = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1)
    R, t = T[:3, :3], T[:3, 3]
    o = -R.T @ t
    d = ray @ R  # R^T ray
    lam = -o[2] / d[..., 2]
    return o[:2] + lam[..., None] * d[..., :2]


def draw_dots(target, T, camera: Camera, rng, blur_px=0.8, noise=1.5, ss=8, light=0.15):
    """A picture of the target's dots by supersampling: each of ss x ss samples per pixel near
    a dot is undistorted, intersected with the board plane and tested against the circle (the
    paper's edge by the pixel centres); then a Gaussian blur, a light gradient, noise and
    8-bit rounding. Independent of the package's renderer."""
    w, h = camera.image_size
    black, white, background = 30.0, 220.0, 90.0
    yy, xx = np.mgrid[0:h, 0:w]
    p = _board_points(camera, T, np.stack([xx, yy], -1).astype(float))
    x0, y0, x1, y1 = target.extent
    x0, y0, x1, y1 = x0 - target.pitch, y0 - target.pitch, x1 + target.pitch, y1 + target.pitch
    paper = (p[..., 0] > x0) & (p[..., 0] < x1) & (p[..., 1] > y0) & (p[..., 1] < y1)
    img = np.where(paper, white, background)
    s = (np.arange(ss) + 0.5) / ss - 0.5
    for c, r in zip(target.points[:, :2], target.radii, strict=True):
        a = np.linspace(0, 2 * math.pi, 64)
        rim = np.stack([c[0] + 1.2 * r * np.cos(a), c[1] + 1.2 * r * np.sin(a), 0 * a], -1)
        uv = camera.pixel_from_camera_point(rim @ T[:3, :3].T + T[:3, 3])
        u0, v0 = np.floor(uv.min(0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(0)).astype(int) + 2
        U, V = np.meshgrid((np.arange(u0, u1)[:, None] + s).ravel(),
                           (np.arange(v0, v1)[:, None] + s).ravel())  # fmt: skip
        q = _board_points(camera, T, np.stack([U, V], -1))
        inside = np.sum((q - c) ** 2, -1) <= r * r
        cover = inside.reshape(v1 - v0, ss, u1 - u0, ss).mean(axis=(1, 3))
        img[v0:v1, u0:u1] -= (white - black) * cover
    img = cv2.GaussianBlur(img, (0, 0), blur_px)
    gx, gy = rng.normal(size=2) * light / max(w, h)
    img = img * (1 + gx * (xx - w / 2) + gy * (yy - h / 2))
    img = img + rng.normal(size=img.shape) * noise
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _truth_px(target, T, camera):
    return camera.pixel_from_camera_point(target.points @ T[:3, :3].T + T[:3, 3])


def test_opencv_order_is_the_targets(rng):
    """On a head-on picture, OpenCV's findCirclesGrid order is the targets' points (symmetric
    and asymmetric): the plain blob centres lie within 0.3 px of the projected points."""
    camera = Camera((640, 480), np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]),
                    np.zeros(5))  # fmt: skip
    for target in (CirclesTarget(4, 5, 0.012), CirclesTarget(4, 11, 0.008, asymmetric=True)):
        w, h = target.size
        x0, y0, _, _ = target.extent
        T = _pose([0.1, -0.05, 0.03], [-(x0 + w / 2) + 0.002, -(y0 + h / 2), 0.2])
        gray = draw_dots(target, T, camera, rng, ss=4)
        flags = cv2.CALIB_CB_ASYMMETRIC_GRID if target.asymmetric else cv2.CALIB_CB_SYMMETRIC_GRID
        ok, centres = cv2.findCirclesGrid(gray, (target.cols, target.rows), flags=flags)
        assert ok
        err = centres.reshape(-1, 2) - _truth_px(target, T, camera)
        assert np.abs(err).max() < 0.3


def test_finder_removes_the_perspective_bias(rng):
    """A tilted board (50 degrees), dots of 1/4 of the spacing: the area centroids carry the
    perspective bias (coherent, > 0.1 px at the near side); the corrected points are within
    0.03 px of the truth on average, and their mean error is < 1/4 of the centroids'."""
    camera = Camera((640, 480), np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]]),
                    np.array([-0.1, 0.05, 0, 0, 0]))  # fmt: skip
    target = ModifiedCircleGridTarget(5, 6, 0.012)
    w, h = target.size
    x0, y0, _, _ = target.extent
    centre = np.array([x0 + w / 2, y0 + h / 2, 0.0])
    R = so3_exp(np.array([math.radians(50), 0.0, 0.0])) @ np.diag([1.0, -1.0, -1.0])
    T = make_pose(R, np.array([0.0, 0.0, 0.16]) - R @ centre)
    gray = draw_dots(target, T, camera, rng)
    found = CircleGridFinder(target, camera).find_grid(gray)
    assert found.ids.tolist() == list(range(target.n_points))
    truth = _truth_px(target, T, camera)
    before = np.linalg.norm(found.centroid_px - truth, axis=1)
    after = np.linalg.norm(found.points_px - truth, axis=1)
    assert before.max() > 0.1
    assert after.mean() < 0.03
    assert after.mean() < 0.25 * before.mean()


# -- the package's renderer ----------------------------------------------------------------------


def _placement(target, tilt: float, axis: float, roll: float, distance: float, shift) -> np.ndarray:
    """T_cam_target: the pattern's centre at ``distance`` on the optical axis (+ ``shift``),
    rolled about its normal, tilted about an in-plane axis (the board frame {B} faces the
    camera at zero tilt)."""
    R = so3_exp(np.array([math.cos(axis), math.sin(axis), 0.0]) * tilt) @ so3_exp(
        np.array([0.0, 0.0, roll])
    )
    x0, y0, x1, y1 = target.extent
    centre = (target.T_board_target @ np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0, 1.0]))[:3]
    T_cam_board = make_pose(R, np.array([shift[0], shift[1], distance]) - R @ centre)
    return T_cam_board @ target.T_board_target


def _opencv_error(gray, target, truth) -> np.ndarray | None:
    """cv2.findCirclesGrid with its defaults, each point against its nearest true dot (None
    when OpenCV does not find the grid)."""
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if getattr(target, "asymmetric", False) else \
        cv2.CALIB_CB_SYMMETRIC_GRID  # fmt: skip
    ok, centres = cv2.findCirclesGrid(gray, (target.cols, target.rows), flags=flags)
    if not ok:
        return None
    c = centres.reshape(-1, 2).astype(float)
    return c - truth[np.argmin(np.linalg.norm(c[:, None] - truth[None], axis=-1), axis=1)]


def test_detector_on_rendered_tilted_board(rng):
    """The package's renderer, a modified grid of 4 mm dots at 0.3 m tilted by 40 degrees
    (f = 1400 px): the plain centroids are off by the closed-form bias (0.13 px on average),
    the detector's points by < 0.015 px on average, and its PnP pose error is within its own
    covariance (chi2 over 6 dof below its 0.999 quantile, 22.5)."""
    camera = Camera((1280, 1024), np.array([[1400.0, 0, 639.5], [0, 1400.0, 511.5], [0, 0, 1]]),
                    np.zeros(5))  # fmt: skip
    target = ModifiedCircleGridTarget(6, 7, 0.016)
    T = _placement(target, math.radians(40), 0.0, 0.05, 0.3, [3e-4, -2e-4])
    gray = render_target(T, target, camera, rng=rng)
    truth = _truth_px(target, T, camera)
    found = CircleGridFinder(target).find_grid(gray)  # no camera: the centroids
    before = np.linalg.norm(found.points_px - truth[found.ids], axis=1)
    det = Detector(target, camera).detect(gray)
    assert det.ok, det.reason
    after = np.linalg.norm(det.corners_px - truth[det.corner_ids], axis=1)
    assert before.mean() > 0.1 and after.mean() < 0.015
    dt = det.T_cam_target[:3, 3] - T[:3, 3]
    dr = so3_log(det.T_cam_target[:3, :3] @ T[:3, :3].T)
    e = np.concatenate([dt, dr])
    assert float(e @ np.linalg.solve(det.covariance, e)) < 22.5


@pytest.mark.slow
def test_rendered_point_error_half_of_opencvs():
    """30 independent placements per circle type (tilt 0-50 degrees about a random axis, 0.25-
    0.4 m, roll, sub-pixel position, noise and light), the default camera: the detector's RMS
    point error against the renderer's truth is at most half findCirclesGrid's (defaults), on
    the pictures where OpenCV finds the grid (all but a few); ours finds it in every one."""
    camera = default_camera()
    targets = (CirclesTarget(6, 5, 0.008), CirclesTarget(4, 11, 0.006, asymmetric=True),
               ModifiedCircleGridTarget(7, 6, 0.008))  # fmt: skip
    for k, target in enumerate(targets):
        rng = np.random.default_rng([7, k])
        ours, theirs = [], []
        for _ in range(30):
            T = _placement(target, rng.uniform(0, math.radians(50)), rng.uniform(-math.pi, math.pi),
                           rng.uniform(-0.4, 0.4), rng.uniform(0.25, 0.4),
                           rng.uniform(-0.01, 0.01, 2))  # fmt: skip
            gray = render_target(T, target, camera, rng=rng)
            truth = _truth_px(target, T, camera)
            det = Detector(target, camera).detect(gray)
            assert det.ok, det.reason  # ours finds every picture
            theirs_k = _opencv_error(gray, target, truth)
            if theirs_k is not None:  # compared where both find the grid
                ours.append(det.corners_px - truth[det.corner_ids])
                theirs.append(theirs_k)
        assert len(ours) >= 25
        rms = [math.sqrt(np.mean(np.concatenate(e) ** 2)) for e in (ours, theirs)]
        assert rms[0] <= 0.5 * rms[1], (type(target).__name__, rms)


# -- the real set ------------------------------------------------------------------------------


def _real_camera() -> Camera:
    return Camera((640, 480), np.array([[550.0, 0, 320], [0, 550.0, 240], [0, 0, 1]]), np.zeros(5))


@pytest.fixture(scope="module")
def real_found():
    target = ModifiedCircleGridTarget(10, 10, 0.0254)
    finder = CircleGridFinder(target, _real_camera())
    out = {}
    for n in REAL_PICTURES:
        gray = cv2.imread(str(REAL / "images" / f"{n}.png"), cv2.IMREAD_GRAYSCALE)
        out[n] = (gray, finder.find_grid(gray))
    return target, out


def test_real_grid_found_in_every_picture_in_one_order(real_found):
    """All 100 dots in each of the 5 photographs; id 0 is the largest blob OpenCV's blob
    detector sees; the reprojection RMS with the nominal intrinsics is below 0.5 px; and the
    order is the same in every picture: the camera's rotation between any two pictures, from
    the detected poses, is the robot flange's (an invariant of the hand-eye problem) to 8
    degrees, where a flipped order would differ by 90 or 180."""
    target, found = real_found
    camera = _real_camera()
    poses = {}
    for n, (gray, f) in found.items():
        assert f.ids.tolist() == list(range(100))
        params = cv2.SimpleBlobDetector_Params()
        keypoints = cv2.SimpleBlobDetector_create(params).detect(gray)
        largest = max(keypoints, key=lambda k: k.size).pt
        assert np.linalg.norm(f.points_px[0] - largest) < 1.5
        T = f.T_cam_target
        r = camera.pixel_from_camera_point(target.points @ T[:3, :3].T + T[:3, 3]) - f.points_px
        assert math.sqrt(np.mean(r**2)) < 0.5
        assert T[2, 2] < 0  # the target's z (out of the print) points at the camera
        d = yaml.safe_load((REAL / "robot_poses" / f"{n}.yaml").read_text())
        B = make_pose(quat_to_matrix(np.array([d["qw"], d["qx"], d["qy"], d["qz"]])),
                      np.array([d["x"], d["y"], d["z"]]))  # fmt: skip
        poses[n] = (T, B)
    for i in REAL_PICTURES:
        for j in REAL_PICTURES:
            if i < j:
                A = poses[i][0] @ pose_inverse(poses[j][0])
                B = pose_inverse(poses[i][1]) @ poses[j][1]
                angle_cam = np.linalg.norm(so3_log(A[:3, :3]))
                angle_robot = np.linalg.norm(so3_log(B[:3, :3]))
                assert abs(math.degrees(angle_cam - angle_robot)) < 8.0


def _without_large_dot(gray: np.ndarray, found) -> np.ndarray:
    """The photograph with its large dot painted over by the paper and a copy of its
    neighbour (a small dot) put in its place."""
    painted = gray.copy()
    x, y = np.round(found.points_px[0]).astype(int)
    around = gray[y - 14 : y + 15, x - 14 : x + 15]
    cv2.circle(painted, (int(x), int(y)), 11, int(np.median(around[around > 150])), -1)
    small = np.round(found.points_px[1]).astype(int)
    painted[y - 7 : y + 8, x - 7 : x + 8] = gray[small[1] - 7 : small[1] + 8,
                                                 small[0] - 7 : small[0] + 8]  # fmt: skip
    return painted


def test_real_missing_large_dot_and_no_grid(real_found):
    """The large dot painted over with a small one: "no large dot"; a blank picture: "not
    found"."""
    target, found = real_found
    gray, f = found[0]
    finder = CircleGridFinder(target, _real_camera())
    with pytest.raises(CircleGridNotFound, match="no large dot at a corner"):
        finder.find_grid(_without_large_dot(gray, f))
    blank = np.full_like(gray, 200)
    with pytest.raises(CircleGridNotFound, match="circle grid 10 x 10 not found"):
        finder.find_grid(blank)
    with pytest.raises(TargetNotFound, match="circle grid 10 x 10 not found"):
        finder.find(blank)


def test_real_detection_and_bad_input_through_the_detector_and_the_cli(tmp_path, real_found):
    """The Detector (what ``detect`` runs) gives the finder's corrected points and pose on a
    real photograph; ``detect DATASET`` on pictures without the grid or without its large dot
    ends with exit 2 and one line naming the reasons, and writes nothing."""
    target, found = real_found
    detection = Detector(load_target(REAL / "target.json"), load_camera(REAL / "camera.json")
                         ).detect(REAL / "images" / "0.png")  # fmt: skip
    assert detection.ok, detection.reason
    assert np.abs(detection.corners_px - found[0][1].points_px).max() < 1e-6
    gray, f = found[0]
    ds = tmp_path / "ds"
    (ds / "images").mkdir(parents=True)
    for name in ("camera.json", "target.json"):
        (ds / name).write_text((REAL / name).read_text())
    cv2.imwrite(str(ds / "images" / "blank.png"), np.full_like(gray, 200))
    cv2.imwrite(str(ds / "images" / "small.png"), _without_large_dot(gray, f))
    (ds / "joints.csv").write_text("image,q1,q5\nimages/blank.png,0.1,0.2\n"
                                   "images/small.png,0.2,0.1\n")  # fmt: skip
    run = subprocess.run([sys.executable, "-m", "spherical_calib.cli.main", "detect", str(ds)],
                         capture_output=True, text=True)  # fmt: skip
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in run.stderr
    assert "circle grid 10 x 10 not found" in lines[0]
    assert "no large dot at a corner" in lines[0]
    assert not (ds / "observations.csv").exists()


@pytest.mark.slow
def test_camera_intrinsics_from_rendered_circle_grids(tmp_path):
    """``camera``'s calibration from 12 rendered pictures of a tilted modified grid (f = 1400
    px, a mild lens): with the dots centred by each picture's pose the intrinsics are within 4
    of their reported sigmas of the truth (the plain centroids put fx 3.5 sigmas off in this
    set)."""
    from spherical_calib.vision.intrinsics import calibrate_intrinsics

    camera = Camera((1280, 1024), np.array([[1400.0, 0, 639.5], [0, 1400.0, 511.5], [0, 0, 1]]),
                    np.array([-0.1, 0.05, 0, 0, 0]))  # fmt: skip
    target = ModifiedCircleGridTarget(6, 7, 0.016)
    rng = np.random.default_rng(3)
    for i in range(12):
        T = _placement(target, rng.uniform(0.3, 0.9), rng.uniform(-math.pi, math.pi),
                       rng.uniform(-0.5, 0.5), rng.uniform(0.3, 0.45),
                       rng.uniform(-0.04, 0.04, 2))  # fmt: skip
        cv2.imwrite(str(tmp_path / f"{i:02d}.png"), render_target(T, target, camera, rng=rng))
    result = calibrate_intrinsics(tmp_path, target, progress=False, fix_k3=True)
    K = result.camera.K
    for name, value, truth in (("fx", K[0, 0], 1400.0), ("fy", K[1, 1], 1400.0),
                               ("cx", K[0, 2], 639.5), ("cy", K[1, 2], 511.5),
                               ("k1", result.camera.dist[0], -0.1)):  # fmt: skip
        assert abs(value - truth) < 4 * result.std[name], (name, value, result.std[name])


def test_board_prints_the_grids_at_true_scale(tmp_path):
    """``board`` PNG and PDF of the circle targets: in the PNG (seen from the front) every dot
    has the circle's area at the print's resolution and its place (spacing apart), and the
    modified grid's large dot is at the bottom left; the PDF's page is the pattern plus the
    margins."""
    from spherical_calib.vision.board import write_board

    for target in (ModifiedCircleGridTarget(4, 5, 0.01), CirclesTarget(4, 5, 0.01, True)):
        png = write_board(target, tmp_path / "b.png", dpi=600, margin=0.005)
        gray = cv2.imread(str(png.path), cv2.IMREAD_GRAYSCALE)
        n, labels, stats, centres = cv2.connectedComponentsWithStats((gray < 128).astype(np.uint8))
        ppm = 600 / 0.0254
        area = stats[1:, cv2.CC_STAT_AREA] / ppm**2
        assert n - 1 == target.n_points
        assert np.allclose(np.sort(area), np.sort(math.pi * target.radii**2), rtol=0.01)
        c = centres[1:] / ppm
        d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c))
        nearest = target.spacing * (math.sqrt(2) if getattr(target, "asymmetric", False) else 1)
        assert np.allclose(d.min(axis=1), nearest, atol=2 / ppm)
        if isinstance(target, ModifiedCircleGridTarget):
            big = c[np.argmax(area)]
            assert big[0] < c[:, 0].min() + 1e-3 and big[1] > c[:, 1].max() - 1e-3
        pdf = write_board(target, tmp_path / "b.pdf", margin=0.005)
        w, h = target.size
        assert pdf.page_size_m[0] == pytest.approx(max(w + 0.01, 0.09))
        assert pdf.path.read_bytes().startswith(b"%PDF")


def test_symmetric_grid_order_is_a_front_view_at_any_roll(rng):
    """A symmetric grid at in-plane rotations all round (tilted by 30 degrees): every picture
    gives a pose in front of the print (OpenCV's mirrored orders are turned round), and its
    points are the truth's in OpenCV's order or in that order turned by 180 degrees (the
    grid's own symmetry, which no detector can resolve)."""
    camera = default_camera()
    target = CirclesTarget(7, 5, 0.0045, diameter=0.00225)
    turned = (target.n_points - 1) - np.arange(target.n_points)  # id -> the 180-degree id
    kinds = set()
    for roll in np.linspace(0, 2 * math.pi, 8, endpoint=False):
        T = _placement(target, math.radians(30), rng.uniform(-3, 3), roll, 0.27,
                       rng.uniform(-0.005, 0.005, 2))  # fmt: skip
        det = Detector(target, camera).detect(render_target(T, target, camera, rng=rng))
        assert det.ok, det.reason
        truth = _truth_px(target, T, camera)
        same = np.abs(det.corners_px - truth[det.corner_ids]).max()
        flipped = np.abs(det.corners_px - truth[turned[det.corner_ids]]).max()
        assert min(same, flipped) < 0.05
        kinds.add(same < flipped)
    assert kinds == {True, False}  # both happen: the ambiguity is real
