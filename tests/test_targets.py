"""The target protocol (vision/target.py): the registry, target.json dispatch, the board frame,
and the printed and rendered pictures of a target whose y runs up the page."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pytest

import spherical_calib.cli.main as cli
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.board import board_frame_edges, board_image, inside_outline
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.render import render_clean
from spherical_calib.vision.target import (
    CharucoTarget,
    PlanarTarget,
    load_target,
    target_from_dict,
    target_types,
)

CHARUCO = {"type": "charuco", "squares_x": 8, "squares_y": 6, "square_length": 0.004,
           "marker_length": 0.003, "dictionary": "DICT_5X5_100",
           "legacy_pattern": False}  # fmt: skip
CAMERA = Camera((640, 512), np.array([[1800.0, 0, 319.5], [0, 1800, 255.5], [0, 0, 1]]),
                np.zeros(5))  # fmt: skip


@dataclass(frozen=True)
class UpSquare(PlanarTarget):
    """A 4 x 4 mm sheet, y up the page (z out of it), with one black rectangle
    [1, 2] x [2.5, 3.5] mm: an independent check of the board frame's flip."""

    type: ClassVar[str] = "test-up-square"
    front_z: ClassVar[int] = 1

    @property
    def point_ids(self) -> np.ndarray:
        return np.arange(4)

    @property
    def points(self) -> np.ndarray:
        return np.array([[1, 2.5, 0], [2, 2.5, 0], [2, 3.5, 0], [1, 3.5, 0]]) * 1e-3

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, 0.004, 0.004)

    @property
    def pitch(self) -> float:
        return 0.001

    def black_outline(self) -> np.ndarray:
        p = self.points[:, :2]  # counter-clockwise in (x, y): positive orientation
        return np.concatenate([p, np.roll(p, -1, axis=0)], axis=1)

    def as_dict(self) -> dict[str, Any]:
        return {"type": self.type}

    def describe(self) -> list[str]:
        return ["a 4 x 4 mm test sheet"]


def test_target_json_dispatches_on_type(tmp_path):
    types = target_types()
    assert types["charuco"] is CharucoTarget
    target = target_from_dict(CHARUCO, "t.json")
    assert isinstance(target, CharucoTarget) and target.as_dict() == CHARUCO
    assert target.n_points == 35 and np.array_equal(target.point_ids, np.arange(35))
    np.testing.assert_array_equal(target.points_of([7, 0]), target.chessboard_corners[[7, 0]])
    with pytest.raises(ValueError):
        target.points_of([35])
    for data, message in [
        ({"type": "hexagons"}, "unknown target type 'hexagons'; known types: "),
        ({"squares_x": 8}, "lacks key(s) type"),
        ([1], "JSON object"),
    ]:
        (tmp_path / "t.json").write_text(json.dumps(data))
        with pytest.raises(InputError) as err:
            load_target(tmp_path / "t.json")
        assert message in str(err.value) and err.value.file == str(tmp_path / "t.json")
    (tmp_path / "t.json").write_text(json.dumps({"type": "hexagons"}))
    with pytest.raises(InputError) as err:
        load_target(tmp_path / "t.json")
    assert all(name in str(err.value) for name in types)


def test_unknown_target_type_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    if "vision_commands" not in cli.COMMAND_MODULES:
        monkeypatch.setattr(cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, "vision_commands"))
    path = tmp_path / "target.json"
    path.write_text(json.dumps({"type": "hexagons", "rows": 3}))
    code = cli.main(["board", str(path), "-o", str(tmp_path / "b.pdf")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert (
        str(path) in err[0] and "unknown target type 'hexagons'" in err[0] and "charuco" in err[0]
    )
    assert not (tmp_path / "b.pdf").exists()


def test_charuco_board_frame_is_its_target_frame():
    target = CharucoTarget.from_dict(CHARUCO)
    np.testing.assert_array_equal(target.T_board_target, np.eye(4))
    w, h = target.size
    assert target.extent == (0.0, 0.0, w, h)
    np.testing.assert_array_equal(board_frame_edges(target), target.black_outline())
    np.testing.assert_allclose(target.centre, [w / 2, h / 2, 0.0])


def test_a_target_with_y_up_is_printed_and_rendered_from_the_front():
    target = UpSquare()
    # {B}: x right, y down from the top-left corner: the rectangle is at y_B in [0.5, 1.5] mm.
    np.testing.assert_allclose(target.T_board_target[:3, :3], np.diag([1.0, -1.0, -1.0]))
    expected = np.zeros((40, 40), bool)
    expected[5:15, 10:20] = True  # 10 px per mm
    image = board_image(target, dpi=0.0254 / 1e-4, margin=0.0)
    np.testing.assert_array_equal(image == 0, expected)
    np.testing.assert_array_equal(inside_outline(board_frame_edges(target) * 1e4 - 0.5,
                                                 (40, 40)), expected)  # fmt: skip
    outline = target.outline(2)  # counter-clockwise from {B}'s origin, the top-left corner
    np.testing.assert_allclose(outline[:2, :2], [[0, 0.004], [0.002, 0.004]], atol=1e-15)
    # Seen from z > 0 (the printed side), 0.1 m away: the rectangle's ink is where its corners
    # project, and seen from behind there is no board at all.
    R = so3_exp(np.array([np.pi, 0.0, 0.0]))  # z_T towards the camera
    T = make_pose(so3_exp(np.array([0.1, -0.05, 0.2])) @ R, np.array([0.0, 0.0, 0.1]))
    T[:3, 3] -= T[:3, :3] @ target.centre
    picture = render_clean(T, target, CAMERA, blur_sigma_px=0.0, illumination=0.0)
    uv = CAMERA.pixel_from_camera_point(target.points @ T[:3, :3].T + T[:3, 3])
    v, u = np.indices(picture.shape)
    near = ((u > uv[:, 0].min() - 5) & (u < uv[:, 0].max() + 5) & (v > uv[:, 1].min() - 5)
            & (v < uv[:, 1].max() + 5))  # fmt: skip
    assert np.all(picture[near] > 24.9)  # ink and paper, no background
    ink = np.where(near, (225.0 - picture) / 200.0, 0.0)
    shoelace = 0.5 * abs(np.dot(uv[:, 0], np.roll(uv[:, 1], -1)) -
                         np.dot(uv[:, 1], np.roll(uv[:, 0], -1)))  # fmt: skip
    assert ink.sum() == pytest.approx(shoelace, rel=1e-3)
    centroid = np.array([(u * ink).sum(), (v * ink).sum()]) / ink.sum()
    np.testing.assert_allclose(centroid, uv.mean(axis=0), atol=0.05)  # a small perspective
    back = T @ make_pose(so3_exp(np.array([np.pi, 0.0, 0.0])), np.zeros(3))
    behind = render_clean(back, target, CAMERA, blur_sigma_px=0.0, illumination=0.0)
    assert np.all(behind == 80.0)


def test_pdf_of_a_target_without_rectangles_fills_its_outline(tmp_path):
    """A target made of other shapes is filled along its outline's cycles: UpSquare's one
    rectangle, turned into the board frame (y down) and onto the page (y up again)."""
    import re

    from spherical_calib.vision.board import write_board

    result = write_board(UpSquare(), tmp_path / "b.pdf", margin=0.0)
    text = result.path.read_bytes().decode("latin-1")
    path = re.findall(r"([\d.]+) ([\d.]+) ([ml])\n", text)
    assert [op for _, _, op in path] == ["m", "l", "l", "l"] and "\nh\nf\n" in text
    pt = 72 / 0.0254
    page_w, page_h = result.page_size_m
    x_off, top = (page_w - 0.004) / 2, page_h  # the caption is below the board
    xy = np.array([[float(x), float(y)] for x, y, _ in path]) / pt
    # {B} corners of the rectangle: x in [1, 2] mm, y_B in [0.5, 1.5] mm; page y = top - y_B
    expected = {(x_off + x, top - y) for x in (0.001, 0.002) for y in (0.0005, 0.0015)}
    got = {tuple(p) for p in np.round(xy, 7)}
    assert got == {tuple(np.round(p, 7)) for p in expected}
