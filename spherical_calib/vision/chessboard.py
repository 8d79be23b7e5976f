"""The chessboard target (SPEC §9.2): OpenCV's pattern, point order and object points (numpy only).

``{"type": "chessboard", "inner_x": 9, "inner_y": 6, "square_length": 0.025}``: a board of
(inner_x + 1) x (inner_y + 1) squares with inner_x x inner_y inner corners, OpenCV's pattern
size ``(inner_x, inner_y)``. The target frame {T} is OpenCV's: corner id ``r * inner_x + c``
(row r, column c of the pattern as ``findChessboardCornersSB`` orders it) at ``(c s, r s, 0)``,
so the origin is the first inner corner, x runs along a row, y along a column (downwards seen
from the front), z = x × y into the board. The printed board spans [-s, inner_x s] x
[-s, inner_y s]. Its top-left square (seen from the front, {B}), the one diagonally outside
corner 0, is white: ``findChessboardCornersSB`` starts its order at the corner next to a white
outer square (the layout is measured, ``test_chessboard_order_is_opencvs``: with the colours
swapped it returns every corner in the reverse order). One of inner_x, inner_y must be odd and
the other even: a board of two odd or two even counts looks the same turned by 180 degrees,
and OpenCV's order then flips with the picture's orientation, which would make one picture's
pose a half-turn from another's.

Detection (:class:`~spherical_calib.vision.finders.ChessboardFinder`):
``findChessboardCornersSB`` finds the grid and its order, then every corner is refined to the
picture's centre of point symmetry (:func:`~spherical_calib.vision.corners.
refine_corners_symmetric`, the refinement the ChArUco corners get). A chessboard is
point-symmetric about an inner corner out to its four squares, so the window's radius is set
from the distance to the neighbouring corners.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.vision.target import (
    PlanarTarget,
    check_keys,
    positive_int,
    positive_length,
    register_target,
)

_KEYS = ("type", "inner_x", "inner_y", "square_length")
SYMMETRIC_BOARD = (
    "inner_x and inner_y must be one odd and one even: a board of {} x {} inner corners looks "
    "the same turned by 180 degrees, and its point order would flip between pictures"
)


@register_target
@dataclass(frozen=True)
class ChessboardTarget(PlanarTarget):
    """A chessboard (SPEC §9.2), hashable.

    Attributes:
        inner_x: Inner corners along the board's x axis (OpenCV's pattern width), >= 3.
        inner_y: Inner corners along y (the pattern height), >= 3.
        square_length: Side of a square, m.
    """

    inner_x: int
    inner_y: int
    square_length: float

    type: ClassVar[str] = "chessboard"
    point_name: ClassVar[str] = "chessboard corners"
    not_found: ClassVar[str] = "the chessboard was not found (findChessboardCornersSB)"
    pitch_name: ClassVar[str] = "square"
    #: ChArUco's planning figure (0.0185 px) times this type's point noise over ChArUco's on
    #: the same rendered placements (benchmarks/targets.py: 0.0044 / 0.0043 px per axis).
    nominal_sigma_px: ClassVar[float | None] = 0.019
    LENGTH_FIELDS: ClassVar[tuple[str, ...]] = ("square_length",)

    def __post_init__(self) -> None:
        if self.inner_x < 3 or self.inner_y < 3:
            raise ValueError("a chessboard needs at least 3 x 3 inner corners")
        if (self.inner_x - self.inner_y) % 2 == 0:
            raise ValueError(SYMMETRIC_BOARD.format(self.inner_x, self.inner_y))
        if not self.square_length > 0:
            raise ValueError("need square_length > 0")

    # -- geometry -------------------------------------------------------------------------------

    @property
    def point_ids(self) -> np.ndarray:
        """Corner ids 0 .. inner_x inner_y - 1 (OpenCV's order). Shape (N,)."""
        return np.arange(self.inner_x * self.inner_y)

    @property
    def points(self) -> np.ndarray:
        """Corner ``r * inner_x + c`` at (c s, r s, 0), m (OpenCV's object points). Shape (N, 3)."""
        c, r = np.meshgrid(np.arange(self.inner_x), np.arange(self.inner_y))
        s = self.square_length
        xyz = np.stack([c.ravel() * s, r.ravel() * s, np.zeros(c.size)], axis=-1)
        xyz.setflags(write=False)
        return xyz

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """The squares, [-s, inner_x s] x [-s, inner_y s] in {T}, m."""
        s = self.square_length
        return (-s, -s, self.inner_x * s, self.inner_y * s)

    @property
    def pitch(self) -> float:
        """The square length, m."""
        return self.square_length

    def square_is_black(self) -> np.ndarray:
        """Whether square (row, column) is black, the top-left one (in {B}) white. Shape
        (inner_y + 1, inner_x + 1)."""
        r, c = np.indices((self.inner_y + 1, self.inner_x + 1))
        return (r + c) % 2 == 1

    def black_outline(self) -> np.ndarray:
        """The black squares' outline in {T}, collinear runs merged. Shape (E, 4)."""
        from spherical_calib.vision.board import grid_outline

        s = self.square_length
        return grid_outline(self.square_is_black(), -s, -s, s)

    def black_rectangles(self) -> np.ndarray:
        """The black squares [x0, y0, x1, y1] in {B}, m. Shape (R, 4)."""
        s = self.square_length
        r, c = np.nonzero(self.square_is_black())
        return np.stack([c * s, r * s, (c + 1) * s, (r + 1) * s], axis=-1).astype(float)

    def finder(self, options: Any = None) -> Any:
        """A :class:`~spherical_calib.vision.finders.ChessboardFinder`."""
        from spherical_calib.vision.finders import ChessboardFinder

        return ChessboardFinder(self, options)

    def describe(self) -> list[str]:
        w, h = self.size
        return [
            f"Chessboard {self.inner_x} x {self.inner_y} inner corners "
            f"({self.inner_x + 1} x {self.inner_y + 1} squares)",
            f"square {self.square_length * 1e3:.3f} mm; board {w * 1e3:.3f} x {h * 1e3:.3f} mm",
        ]

    # -- files ----------------------------------------------------------------------------------

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str | None = None) -> ChessboardTarget:
        """Validate a ``target.json`` mapping of a chessboard (SPEC §9.2).

        Raises:
            InputError: a missing or unknown key, a wrong type or a bad value.
        """
        check_keys(data, _KEYS, (), source)
        if data["type"] != "chessboard":
            raise InputError(f"target type must be 'chessboard', got {data['type']!r}", source)
        nx = positive_int(data, "inner_x", 3, source)
        ny = positive_int(data, "inner_y", 3, source)
        if (nx - ny) % 2 == 0:
            raise InputError(SYMMETRIC_BOARD.format(nx, ny), source)
        s = positive_length(data, "square_length", source)
        return ChessboardTarget(inner_x=nx, inner_y=ny, square_length=s)

    def as_dict(self) -> dict[str, Any]:
        """The ``target.json`` mapping (SPEC §9.2)."""
        return {
            "type": "chessboard",
            "inner_x": self.inner_x,
            "inner_y": self.inner_y,
            "square_length": self.square_length,
        }
