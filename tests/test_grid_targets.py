"""The chessboard and Kalibr's AprilGrid (SPEC §9.2): target.json, OpenCV's and Kalibr's point
order and coordinates, the printed layout, and detection on rendered pictures."""

from __future__ import annotations

import json

import numpy as np
import pytest

import spherical_calib.cli.main as cli
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.aprilgrid import AprilGridTarget
from spherical_calib.vision.board import board_image
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.chessboard import ChessboardTarget
from spherical_calib.vision.detect import Detector
from spherical_calib.vision.render import render_target
from spherical_calib.vision.target import load_target, target_from_dict

CHESSBOARD = {"type": "chessboard", "inner_x": 7, "inner_y": 6, "square_length": 0.0036}
APRILGRID = {"type": "aprilgrid", "tags_x": 4, "tags_y": 3, "tag_size": 0.006, "tag_spacing": 0.3,
             "dictionary": "DICT_APRILTAG_36h11"}  # fmt: skip
CAMERA = Camera((800, 640), np.array([[1700.0, 0, 399.5], [0, 1700, 319.5], [0, 0, 1]]),
                np.array([-0.05, 0.1, 1e-4, -1e-4, 0.0]))  # fmt: skip
#: Kalibr's t36h11 codes of tags 0 .. 3 (kalibr_create_target_pdf, AprilTagCodes.t36h11).
KALIBR_36H11 = (0xD5D628584, 0xD97F18B49, 0xDD280910E, 0xE479E9C98)


def facing_pose(target, tilt, spin_deg, distance=0.16, offset=(0.0, 0.0)) -> np.ndarray:
    """T_C_T: the target's centre ``distance`` in front of the camera, its printed face towards
    it, turned by ``spin_deg`` in its plane and tilted by the rotation vector ``tilt``."""
    R = so3_exp(np.asarray(tilt, float)) @ so3_exp(np.array([0.0, 0.0, np.radians(spin_deg)]))
    R = R @ np.linalg.inv(target.T_board_target)[:3, :3]  # {B}: z into the board
    return make_pose(R, np.array([*offset, distance]) - R @ target.centre)


def truth_px(target, T) -> np.ndarray:
    return CAMERA.pixel_from_camera_point(target.points @ T[:3, :3].T + T[:3, 3])


@pytest.mark.parametrize("data", [CHESSBOARD, APRILGRID])
def test_target_json_round_trip(tmp_path, data):
    path = tmp_path / "target.json"
    path.write_text(json.dumps(data))
    target = load_target(path)
    assert target.as_dict() == data and target_from_dict(target.as_dict()) == target
    assert target.n_points == len(target.points) == len(target.point_ids)
    x0, y0, x1, y1 = target.extent
    assert np.all((target.points[:, 0] > x0) & (target.points[:, 0] < x1))
    assert np.all((target.points[:, 1] > y0) & (target.points[:, 1] < y1))


@pytest.mark.parametrize(
    "data, message",
    [
        (CHESSBOARD | {"inner_y": 5}, "one odd and one even"),
        (CHESSBOARD | {"inner_x": 2}, "inner_x must be an integer >= 3"),
        (CHESSBOARD | {"square_length": 0}, "square_length must be positive"),
        ({"type": "chessboard", "inner_x": 9, "inner_y": 6}, "lacks key(s) square_length"),
        (
            APRILGRID | {"dictionary": "DICT_APRILTAG_99h9"},
            "unknown dictionary 'DICT_APRILTAG_99h9'",
        ),
        (APRILGRID | {"dictionary": "DICT_5X5_100"}, "DICT_APRILTAG_36h11"),
        (APRILGRID | {"tag_spacing": 1.5}, "tag_spacing must be a number in (0, 1]"),
        (
            APRILGRID | {"tags_x": 30, "tags_y": 2, "dictionary": "DICT_APRILTAG_16h5"},
            "has only 30",
        ),
        (APRILGRID | {"tag_spacng": 0.3}, "unknown key(s) tag_spacng"),
    ],
)
def test_bad_target_json(tmp_path, data, message):
    path = tmp_path / "target.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError) as err:
        load_target(path)
    assert message in str(err.value) and err.value.file == str(path)


def test_bad_dictionary_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    if "vision_commands" not in cli.COMMAND_MODULES:
        monkeypatch.setattr(cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, "vision_commands"))
    path = tmp_path / "target.json"
    path.write_text(json.dumps(APRILGRID | {"dictionary": "DICT_APRILTAG_99h9"}))
    assert cli.main(["board", str(path), "-o", str(tmp_path / "b.pdf")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown dictionary" in err[0] and str(path) in err[0], err


def test_chessboard_points_are_opencvs():
    """OpenCV's object points for pattern (inner_x, inner_y): row-major, x along a row."""
    t = ChessboardTarget(7, 6, 0.0036)
    objp = np.zeros((6 * 7, 3))
    objp[:, :2] = np.mgrid[0:7, 0:6].T.reshape(-1, 2) * 0.0036  # the OpenCV tutorial's line
    np.testing.assert_array_equal(t.points, objp)
    assert t.extent == (-0.0036, -0.0036, 7 * 0.0036, 6 * 0.0036)


def test_chessboard_order_is_opencvs():
    """findChessboardCornersSB's order is the target's at any in-plane turn; with the colours
    swapped it would be reversed (the layout the module doc states)."""
    target = ChessboardTarget.from_dict(CHESSBOARD)
    detector = Detector(target, CAMERA)

    class Swapped(ChessboardTarget):
        def square_is_black(self):
            return ~super().square_is_black()

    swapped = Swapped(7, 6, 0.0036)
    rng = np.random.default_rng(3)
    for spin in (0, 95, 180, 265):
        T = facing_pose(target, rng.normal(0, 0.3, 3), spin + rng.uniform(-10, 10))
        d = detector.detect(render_target(T, target, CAMERA, rng=rng))
        assert d.ok and np.array_equal(d.corner_ids, np.arange(42)), d.reason
        assert np.max(np.linalg.norm(d.corners_px - truth_px(target, T), axis=1)) < 0.05
        other = Detector(swapped, CAMERA).detect(render_target(T, swapped, CAMERA, rng=rng))
        reverse = truth_px(target, T)[::-1]
        assert np.max(np.linalg.norm(other.corners_px - reverse, axis=1)) < 0.05


def test_aprilgrid_points_are_kalibrs():
    """Point 4 t + j is corner j of tag t: GridCalibrationTargetAprilgrid's grid point
    pIdx[j] (createGridPoints over 2 tags_y rows x 2 tags_x columns)."""
    t = AprilGridTarget(3, 2, 0.05, 0.25)
    rows, cols = 2 * 2, 2 * 3
    grid = np.zeros((rows * cols, 3))
    for r in range(rows):
        for c in range(cols):
            grid[r * cols + c] = [(c // 2) * 1.25 * 0.05 + (c % 2) * 0.05,
                                  (r // 2) * 1.25 * 0.05 + (r % 2) * 0.05, 0.0]  # fmt: skip
    for tag in range(6):
        base = (tag // (cols // 2)) * cols * 2 + (tag % (cols // 2)) * 2
        p_idx = [base, base + 1, base + cols + 1, base + cols]
        np.testing.assert_allclose(t.points[4 * tag : 4 * tag + 4], grid[p_idx], atol=1e-15)


def test_aprilgrid_tags_are_kalibrs():
    """The printed grid is kalibr_create_target_pdf's: its tags drawn from Kalibr's own code
    table (rotation=2, borderBits=2), its corner squares, seen from the front (y up)."""
    t = AprilGridTarget(2, 2, 0.010, 0.3)  # 1 mm bits, 3 mm gaps
    bit, gap, size = 1.0, 3.0, 10.0  # mm
    width = gap + 2 * (size + gap)  # the extent, -gap .. 2 step
    kalibr = np.zeros((int(width), int(width)), bool)  # [y up, x], 1 px per mm

    def fill(x, y, w, h):  # Kalibr's c.fill(path.rect(x, y, w, h)), x, y from tag 0's corner
        kalibr[int(y + gap) : int(y + gap + h), int(x + gap) : int(x + gap + w)] = True

    for tag, code in enumerate(KALIBR_36H11):
        x0, y0 = (tag % 2) * (size + gap), (tag // 2) * (size + gap)
        fill(x0, y0, size, 2 * bit), fill(x0, y0 + size - 2 * bit, size, 2 * bit)
        fill(x0 + size - 2 * bit, y0, 2 * bit, size), fill(x0, y0, 2 * bit, size)
        m = np.array([[0 if code & (1 << (6 * i + j)) else 1 for j in range(6)] for i in range(6)])
        m = np.rot90(m, 2)
        for i, j in zip(*np.nonzero(m), strict=True):
            fill(x0 + (j + 2) * bit, y0 + (1 + 6 - i) * bit, bit, bit)
        for cx, cy in ((x0 - gap, y0 - gap), (x0 + size, y0 - gap), (x0 + size, y0 + size),
                       (x0 - gap, y0 + size)):  # fmt: skip
            fill(cx, cy, gap, gap)
    ours = board_image(t, dpi=25.4, margin=0.0) == 0  # 1 px per mm, rows down the page
    np.testing.assert_array_equal(ours, kalibr[::-1])


def test_aprilgrid_order_and_partial_views():
    """Every found corner is at its id's projection at any turn; a grid partly outside the
    picture gives the corners of the tags in it."""
    target = AprilGridTarget.from_dict(APRILGRID)
    detector = Detector(target, CAMERA)
    rng = np.random.default_rng(4)
    for spin in (0, 90, 180, 270):
        T = facing_pose(target, rng.normal(0, 0.3, 3), spin + rng.uniform(-10, 10))
        d = detector.detect(render_target(T, target, CAMERA, rng=rng))
        assert d.ok and np.array_equal(d.corner_ids, np.arange(48)) and d.n_markers == 12
        assert np.max(np.linalg.norm(d.corners_px - truth_px(target, T), axis=1)) < 0.05
    T = facing_pose(target, [0.1, 0.2, 0.0], 10, offset=(0.024, 0.0))  # off the right edge
    d = detector.detect(render_target(T, target, CAMERA, rng=rng))
    uv = truth_px(target, T)
    inside = np.all((uv > 5) & (uv < np.array(CAMERA.image_size) - 5), axis=1).reshape(-1, 4)
    assert d.ok and 4 <= d.n_markers < 12
    assert set(d.corner_ids // 4) <= set(np.flatnonzero(inside.all(axis=1)))
    assert np.max(np.linalg.norm(d.corners_px - uv[d.corner_ids], axis=1)) < 0.05


def test_nothing_found_is_named():
    blank = np.full((640, 800), 200, np.uint8)
    for data, reason in ((CHESSBOARD, "the chessboard was not found"),
                         (APRILGRID, "no AprilTag of the grid found")):  # fmt: skip
        d = Detector(target_from_dict(data), CAMERA).detect(blank)
        assert not d.ok and reason in d.reason


@pytest.mark.parametrize(
    "data, baseline, max_rms_px, max_ratio",
    [(CHESSBOARD, "chessboard", 0.010, 0.40), (APRILGRID, "aprilgrid-kalibr", 0.014, 0.05)],
)
def test_points_beat_a_plain_opencv_loop(data, baseline, max_rms_px, max_ratio):
    """Eight independent placements (pose, turn, sub-pixel position, noise, light) in this
    800 x 640 camera gave RMS errors of 0.0073 px (chessboard; SB + cornerSubPix: 0.025 px)
    and 0.0104 px (AprilGrid; aruco + Kalibr's 2 x 2 cornerSubPix: 1.65 px, its corners ~2 px
    off); benchmarks/targets.py runs 30 a type in the default scene. The gates sit ~1.4x
    above: the RMS of ~300 points from 8 pictures varies by ~10%."""
    from spherical_calib.vision.point_study import point_study

    s = point_study(target_from_dict(data), CAMERA, n_draws=8, seed=1, baseline=baseline)
    assert s.found_ours.all() and s.gross_ours == 0 and len(s.ours) > 250
    assert s.rms_ours_px < max_rms_px and s.ratio < max_ratio, (s.rms_ours_px, s.ratio)


def test_a_wrong_chessboard_grid_is_not_returned():
    """In this placement (a 45 degree turn) findChessboardCornersSB returns a wrong grid (its
    last column repeats a neighbour's, up to 168 px off): the finder returns the right grid or
    none, never that one."""
    import cv2

    from spherical_calib.vision.point_study import random_placement
    from spherical_calib.vision.render import RenderOptions, render_with_options

    target = ChessboardTarget(7, 6, 0.004)
    rng = np.random.default_rng([2, 6])
    T = random_placement(target, rng)
    gray = render_with_options(T, target, CAMERA, RenderOptions(), rng)
    truth = truth_px(target, T)
    found, sb = cv2.findChessboardCornersSB(gray, (7, 6), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    assert found and np.max(np.linalg.norm(sb.reshape(-1, 2) - truth, axis=1)) > 10
    points, ids, n = target.finder(None).find(gray)
    assert n == len(ids) == 0 or np.max(np.linalg.norm(points - truth[ids], axis=1)) < 0.05
