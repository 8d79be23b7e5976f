"""Target, camera and board files: OpenCV agreement, round trips, validation."""

from __future__ import annotations

import json
import re
import struct

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spherical_calib.exceptions import InputError
from spherical_calib.vision.board import BoardTexture, board_image, charuco_board, write_board
from spherical_calib.vision.camera import (
    default_camera,
    load_camera,
    pixel_from_camera_point,
    save_camera,
)
from spherical_calib.vision.target import (
    DICTIONARY_SIZES,
    CharucoTarget,
    load_target,
    save_target,
)

SPEC_TARGET = {
    "type": "charuco",
    "squares_x": 8,
    "squares_y": 6,
    "square_length": 0.004,
    "marker_length": 0.003,
    "dictionary": "DICT_5X5_100",
    "legacy_pattern": False,
}


@pytest.mark.parametrize("size", [(8, 6), (5, 7), (3, 2), (11, 4)])
@pytest.mark.parametrize("legacy", [False, True])
def test_chessboard_corners_are_opencvs(size, legacy):
    target = CharucoTarget(size[0], size[1], 0.01, 0.007, "DICT_4X4_250", legacy)
    expected = charuco_board(target).getChessboardCorners()
    np.testing.assert_allclose(target.chessboard_corners, expected, atol=1e-9)
    assert target.n_corners == len(expected)
    assert target.n_markers == len(charuco_board(target).getIds())


def test_dictionary_table_matches_opencv():
    for name, size in DICTIONARY_SIZES.items():
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        assert dictionary.bytesList.shape[0] == size, name


def test_spec_example_loads(tmp_path):
    path = tmp_path / "target.json"
    path.write_text(json.dumps(SPEC_TARGET))
    target = load_target(path)
    assert target.size == pytest.approx((0.032, 0.024))
    assert target.chessboard_corners.shape == (35, 3)
    save_target(target, tmp_path / "again.json")
    assert load_target(tmp_path / "again.json") == target


@settings(max_examples=40, deadline=None)
@given(
    sx=st.integers(2, 12),
    sy=st.integers(2, 12),
    square=st.floats(1e-3, 0.1),
    ratio=st.floats(0.3, 0.9),
    legacy=st.booleans(),
)
def test_target_dict_round_trip(sx, sy, square, ratio, legacy):
    target = CharucoTarget(sx, sy, square, square * ratio, "DICT_6X6_250", legacy)
    again = CharucoTarget.from_dict(json.loads(json.dumps(target.as_dict())))
    assert again == target


@pytest.mark.parametrize(
    "change, message",
    [
        ({"type": "hexagons"}, "unknown target type 'hexagons'; known types: "),
        ({"dictionary": "DICT_9X9_1"}, "unknown dictionary"),
        ({"dictionary": 5}, "unknown dictionary"),
        ({"squares_x": 1}, "squares_x must be an integer >= 2"),
        ({"squares_y": 6.0}, "squares_y must be an integer"),
        ({"square_length": -0.004}, "square_length must be positive"),
        ({"marker_length": "3mm"}, "marker_length must be a number"),
        ({"marker_length": 0.004}, "must be smaller than square_length"),
        ({"legacy_pattern": "no"}, "legacy_pattern must be true or false"),
        ({"squares_x": 20, "squares_y": 20}, "has only 100"),
        ({"legacy_patern": True}, "unknown key(s) legacy_patern"),
    ],
)
def test_bad_target_is_input_error(tmp_path, change, message):
    path = tmp_path / "target.json"
    path.write_text(json.dumps({**SPEC_TARGET, **change}))
    with pytest.raises(InputError) as err:
        load_target(path)
    assert message in str(err.value)
    assert err.value.file == str(path)


def test_target_file_problems(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        load_target(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="not a valid JSON file"):
        load_target(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="JSON object"):
        load_target(tmp_path / "list.json")
    partial = {k: v for k, v in SPEC_TARGET.items() if k != "marker_length"}
    (tmp_path / "partial.json").write_text(json.dumps(partial))
    with pytest.raises(InputError, match="lacks key"):
        load_target(tmp_path / "partial.json")


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    k=st.tuples(st.floats(-0.4, 0.4), st.floats(-0.3, 0.3), st.floats(-0.2, 0.2)),
    p=st.tuples(st.floats(-2e-3, 2e-3), st.floats(-2e-3, 2e-3)),
)
def test_projection_and_jacobian_match_opencv(seed, k, p):
    rng = np.random.default_rng(seed)
    K = np.array(
        [
            [rng.uniform(500, 3000), 0.0, rng.uniform(300, 700)],
            [0.0, rng.uniform(500, 3000), rng.uniform(200, 600)],
            [0.0, 0.0, 1.0],
        ]
    )
    dist = np.array([k[0], k[1], p[0], p[1], k[2]])
    points = rng.uniform([-0.1, -0.08, 0.2], [0.1, 0.08, 0.6], size=(20, 3))
    uv, J = pixel_from_camera_point(K, dist, points)
    uv_cv, jac = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(uv, uv_cv.reshape(-1, 2), atol=1e-8)
    # With rvec = 0 the Jacobian with respect to tvec is d pixel / d p_cam.
    np.testing.assert_allclose(J, jac[:, 3:6].reshape(-1, 2, 3), rtol=1e-7, atol=1e-6)


def test_undistortion_inverts_distortion():
    camera = default_camera()
    rng = np.random.default_rng(3)
    xy = rng.uniform([-0.25, -0.2], [0.25, 0.2], size=(1000, 2))
    uv = camera.pixel_from_normalized(xy)
    np.testing.assert_allclose(camera.normalized_from_pixel(uv), xy, atol=1e-12)


def test_camera_json_round_trip_and_errors(tmp_path):
    camera = default_camera()
    save_camera(camera, tmp_path / "camera.json", calibration={"rms_px": 0.1})
    again = load_camera(tmp_path / "camera.json")
    assert again == camera
    good = camera.as_dict()
    cases = [
        ({"image_size": [1280]}, "image_size"),
        ({"image_size": [0, 1024]}, "image_size"),
        ({"K": [[1, 0], [0, 1]]}, "K must have shape [3, 3]"),
        ({"K": [[0, 0, 1], [0, 1, 1], [0, 0, 1]]}, "positive focal"),
        ({"K": [[1, 0, 1], [0, 1, 1], [0, 1, 1]]}, "[0, 0, 1]"),
        ({"K": [[1, 0.5, 1], [0, 1, 1], [0, 0, 1]]}, "no skew"),
        ({"dist": [0, 0, 0, 0]}, "dist must have shape [5]"),
        ({"dist": [0, 0, 0, 0, "x"]}, "dist must be numbers"),
        ({"dist": [0, 0, float("nan"), 0, 0]}, "non-finite"),
    ]
    for change, message in cases:
        path = tmp_path / "bad.json"
        path.write_text(json.dumps({**good, **change}))
        with pytest.raises(InputError) as err:
            load_camera(path)
        assert message in str(err.value), change


def test_board_texture_is_opencvs_image():
    # 100 px per square and 10 px per marker cell: OpenCV's image has no rounding to hide.
    for legacy in (False, True):
        target = CharucoTarget(8, 6, 0.004, 0.0028, "DICT_5X5_100", legacy)
        expected = charuco_board(target).generateImage((800, 600), marginSize=0, borderBits=1)
        ours = board_image(target, dpi=100 / 0.004 * 0.0254, margin=0.0)
        np.testing.assert_array_equal(ours, expected)
        assert BoardTexture.of(target).black_rectangles().shape[1] == 4


def test_board_png_and_pdf_at_true_scale(tmp_path):
    target = CharucoTarget.from_dict(SPEC_TARGET)
    png = write_board(target, tmp_path / "board.png", dpi=1200, margin=0.005)
    image = cv2.imread(str(png.path), cv2.IMREAD_GRAYSCALE)
    assert image.shape == (png.pixels[1], png.pixels[0])
    assert png.pixels[0] == round(0.042 * 1200 / 0.0254)
    data = png.path.read_bytes()
    at = data.index(b"pHYs")
    ppm_x, ppm_y, unit = struct.unpack(">IIB", data[at + 4 : at + 13])
    assert unit == 1 and ppm_x == ppm_y == round(1200 / 0.0254)
    pdf = write_board(target, tmp_path / "board.pdf", margin=0.005)
    text = pdf.path.read_bytes().decode("latin-1")
    box = [float(v) for v in re.search(r"/MediaBox \[0 0 ([\d.]+) ([\d.]+)\]", text).groups()]
    assert box == pytest.approx([v / 0.0254 * 72 for v in pdf.page_size_m], abs=1e-3)
    assert "square 4.000 mm" in text and "DICT_5X5_100" in text
    with pytest.raises(InputError, match=".png or .pdf"):
        write_board(target, tmp_path / "board.svg")
    assert not list(tmp_path.glob("*.part"))


def test_pdf_rectangles_paint_the_board(tmp_path):
    """The PDF's vector content (black_rectangles) reproduces OpenCV's board image."""
    target = CharucoTarget(8, 6, 0.004, 0.0028, "DICT_5X5_100")
    scale = 100 / 0.004  # px per metre: 100 px squares, 10 px marker cells
    painted = np.full((600, 800), 255, np.uint8)
    rects = BoardTexture.of(target).black_rectangles()
    for x0, y0, x1, y1 in np.rint(rects * scale).astype(int):
        painted[y0:y1, x0:x1] = 0
    expected = charuco_board(target).generateImage((800, 600), marginSize=0, borderBits=1)
    np.testing.assert_array_equal(painted, expected)
    text = write_board(target, tmp_path / "b.pdf").path.read_bytes().decode("latin-1")
    assert text.count(" re") == len(rects) + 1  # the rectangles and the 10 mm bar
