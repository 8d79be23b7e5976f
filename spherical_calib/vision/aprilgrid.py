"""Kalibr's AprilGrid target (SPEC §9.2), read with OpenCV's AprilTag dictionaries (numpy only).

``{"type": "aprilgrid", "tags_x": 6, "tags_y": 6, "tag_size": 0.088, "tag_spacing": 0.3,
"dictionary": "DICT_APRILTAG_36h11"}``, the layout of Kalibr's ``kalibr_create_target_pdf``
and ``GridCalibrationTargetAprilgrid`` (ethz-asl/kalibr):

- Tag id t sits in column ``t % tags_x`` and row ``t // tags_x``, its lower-left corner at
  ``(c (1 + tag_spacing) tag_size, r (1 + tag_spacing) tag_size)``: the target frame {T} has
  its origin at tag 0's lower-left corner, x along a row of tags, y *up* the page (Kalibr draws
  with y up), so z = x × y points out of the printed face, towards the camera (``front_z``
  = +1). ``tag_spacing`` is the gap between tags as a fraction of ``tag_size``.
- A tag is ``tag_size`` wide including its black border of 2 bits (Kalibr's ``borderBits``;
  OpenCV then reads it with ``markerBorderBits = 2``): n + 4 bits across for an n x n family.
  Kalibr prints the family's code turned by 180 degrees (``rotation=2``); its printed face is
  OpenCV's ``generateImageMarker`` image turned by 180 degrees (checked against Kalibr's own
  code table in ``test_aprilgrid_tags_are_kalibrs``).
- A black square of side ``tag_spacing * tag_size`` sits at each tag corner, in the gaps, so
  that each tag corner is a chessboard-like saddle point, point-symmetric out to
  min(gap, border) (Kalibr's ``symmCorners``).
- Point id ``4 t + j`` is corner j of tag t at Kalibr's coordinates: j = 0 lower left
  (x0, y0), 1 lower right (x0 + s, y0), 2 upper right (x0 + s, y0 + s), 3 upper left
  (x0, y0 + s) (``GridCalibrationTargetAprilgrid::computeObservation``'s order).

Detection (:class:`~spherical_calib.vision.finders.AprilGridFinder`): ``cv2.aruco`` with the
dictionary and a 2-bit border finds the tags; each tag corner is refined by ``cornerSubPix``
and then to the picture's centre of point symmetry (the ChArUco corners' refinement).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.vision.target import (
    DICTIONARY_SIZES,
    PlanarTarget,
    check_keys,
    positive_int,
    positive_length,
    register_target,
)

_KEYS = ("type", "tags_x", "tags_y", "tag_size", "tag_spacing", "dictionary")
#: Kalibr's tag border, bits.
BORDER_BITS = 2
#: OpenCV's AprilTag dictionaries and their bits across (without the border).
APRILTAG_BITS: dict[str, int] = {
    "DICT_APRILTAG_16h5": 4,
    "DICT_APRILTAG_25h9": 5,
    "DICT_APRILTAG_36h10": 6,
    "DICT_APRILTAG_36h11": 6,
}
#: OpenCV corner k of a detected tag (marker image: 0 top left, clockwise) is Kalibr's corner
#: KALIBR_FROM_OPENCV[k]: the printed tag is OpenCV's marker image turned by 180 degrees.
KALIBR_FROM_OPENCV = np.array([1, 0, 3, 2])


@register_target
@dataclass(frozen=True)
class AprilGridTarget(PlanarTarget):
    """Kalibr's AprilGrid (SPEC §9.2), hashable.

    Attributes:
        tags_x: Tags along x (Kalibr's ``tagCols``), >= 1.
        tags_y: Tags along y (``tagRows``), >= 1; tags_x tags_y >= 2.
        tag_size: Side of a tag, its black border included, m.
        tag_spacing: Gap between tags / tag_size, in (0, 1].
        dictionary: An OpenCV AprilTag dictionary (:data:`APRILTAG_BITS`).
    """

    tags_x: int
    tags_y: int
    tag_size: float
    tag_spacing: float
    dictionary: str = "DICT_APRILTAG_36h11"

    type: ClassVar[str] = "aprilgrid"
    point_name: ClassVar[str] = "AprilGrid tag corners"
    not_found: ClassVar[str] = "no AprilTag of the grid found"
    pitch_name: ClassVar[str] = "tag"
    front_z: ClassVar[int] = 1
    #: ChArUco's planning figure (0.0185 px) times this type's point noise over ChArUco's on
    #: the same rendered placements (benchmarks/targets.py: 0.0053 / 0.0043 px per axis).
    nominal_sigma_px: ClassVar[float | None] = 0.023
    LENGTH_FIELDS: ClassVar[tuple[str, ...]] = ("tag_size",)

    def __post_init__(self) -> None:
        if self.tags_x < 1 or self.tags_y < 1 or self.n_tags < 2:
            raise ValueError("an AprilGrid needs at least 2 tags")
        if not self.tag_size > 0 or not 0 < self.tag_spacing <= 1:
            raise ValueError("need tag_size > 0 and 0 < tag_spacing <= 1")
        if self.dictionary not in APRILTAG_BITS:
            raise ValueError(f"not an AprilTag dictionary: {self.dictionary!r}")
        if self.n_tags > DICTIONARY_SIZES[self.dictionary]:
            raise ValueError(f"{self.dictionary} has fewer than {self.n_tags} tags")

    # -- geometry -------------------------------------------------------------------------------

    @property
    def n_tags(self) -> int:
        return self.tags_x * self.tags_y

    @property
    def gap(self) -> float:
        """The gap between tags, tag_spacing x tag_size, m."""
        return self.tag_spacing * self.tag_size

    @property
    def step(self) -> float:
        """From one tag to the next, (1 + tag_spacing) tag_size, m."""
        return (1.0 + self.tag_spacing) * self.tag_size

    @property
    def bits(self) -> int:
        """Bits across a tag, border included (n + 4)."""
        return APRILTAG_BITS[self.dictionary] + 2 * BORDER_BITS

    def tag_origins(self) -> np.ndarray:
        """Lower-left corner (x0, y0) of every tag, by id, in {T}, m. Shape (T, 2)."""
        t = np.arange(self.n_tags)
        return np.stack([(t % self.tags_x) * self.step, (t // self.tags_x) * self.step], -1)

    @property
    def point_ids(self) -> np.ndarray:
        """4 t + j for tag t and corner j. Shape (4 T,)."""
        return np.arange(4 * self.n_tags)

    @property
    def points(self) -> np.ndarray:
        """Point 4 t + j at Kalibr's coordinates of corner j of tag t, m. Shape (4 T, 3)."""
        s = self.tag_size
        corner = np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]])
        xy = (self.tag_origins()[:, None, :] + corner[None]).reshape(-1, 2)
        xyz = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
        xyz.setflags(write=False)
        return xyz

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """The tags and their corner squares, [-gap, tags_x step] x [-gap, tags_y step], m."""
        g = self.gap
        return (-g, -g, self.tags_x * self.step, self.tags_y * self.step)

    @property
    def pitch(self) -> float:
        """The tag size, m."""
        return self.tag_size

    def tag_cells(self) -> np.ndarray:
        """Black bits of each tag as printed, seen from the front, row 0 at the top, border
        included (OpenCV's marker image turned by 180 degrees). Shape (T, n + 4, n + 4) bool."""
        from spherical_calib.vision.finders import marker_cells

        cells = marker_cells(self.dictionary, self.n_tags, BORDER_BITS)
        return cells[:, ::-1, ::-1]

    def black_outline(self) -> np.ndarray:
        """Each tag's black cells and the corner squares, as directed edges in {T}, m. Shape
        (E, 4)."""
        from spherical_calib.vision.board import grid_outline

        cell = self.tag_size / self.bits
        cells = self.tag_cells()[:, ::-1, :]  # row 0 at the bottom: y up in {T}
        origins = self.tag_origins()
        edges = [grid_outline(cells[t], *origins[t], cell) for t in range(self.n_tags)]
        g, p = self.gap, self.step
        square = grid_outline(np.ones((1, 1), bool), 0.0, 0.0, g)
        for r in range(self.tags_y + 1):
            for c in range(self.tags_x + 1):
                edges.append(square + np.array([c * p - g, r * p - g] * 2))
        return np.concatenate(edges)

    def black_rectangles(self) -> np.ndarray:
        """The black bits (merged along rows) and corner squares [x0, y0, x1, y1] in {B}, m.
        Shape (R, 4)."""
        cell = self.tag_size / self.bits
        x_min, _, _, y_max = self.extent
        rects = []
        cells = self.tag_cells()
        for t, (x0, y0) in enumerate(self.tag_origins()):
            left, top = x0 - x_min, y_max - (y0 + self.tag_size)  # the tag's top left in {B}
            for row in range(self.bits):
                black = np.flatnonzero(np.diff(np.r_[0, cells[t, row].astype(int), 0]))
                for a, b in zip(black[::2], black[1::2], strict=True):
                    rects.append((left + a * cell, top + row * cell, left + b * cell,
                                  top + (row + 1) * cell))  # fmt: skip
        g, p = self.gap, self.step
        for r in range(self.tags_y + 1):
            for c in range(self.tags_x + 1):
                x, y = c * p - g - x_min, y_max - r * p  # {B} y of the square's top: y_T = r p
                rects.append((x, y, x + g, y + g))
        return np.array(rects, dtype=float)

    def finder(self, options: Any = None) -> Any:
        """A :class:`~spherical_calib.vision.finders.AprilGridFinder`."""
        from spherical_calib.vision.finders import AprilGridFinder

        return AprilGridFinder(self, options)

    def describe(self) -> list[str]:
        w, h = self.size
        return [
            f"AprilGrid (Kalibr) {self.tags_x} x {self.tags_y} tags, {self.dictionary}",
            f"tag {self.tag_size * 1e3:.3f} mm, spacing {self.tag_spacing:g} "
            f"({self.gap * 1e3:.3f} mm); board {w * 1e3:.3f} x {h * 1e3:.3f} mm",
        ]

    # -- files ----------------------------------------------------------------------------------

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str | None = None) -> AprilGridTarget:
        """Validate a ``target.json`` mapping of an AprilGrid (SPEC §9.2).

        Raises:
            InputError: a missing or unknown key, a wrong type or a bad value, a dictionary
                that is not one of OpenCV's AprilTag dictionaries, or one with too few tags.
        """
        check_keys(data, _KEYS, (), source)
        if data["type"] != "aprilgrid":
            raise InputError(f"target type must be 'aprilgrid', got {data['type']!r}", source)
        nx = positive_int(data, "tags_x", 1, source)
        ny = positive_int(data, "tags_y", 1, source)
        if nx * ny < 2:
            raise InputError("an AprilGrid needs at least 2 tags", source)
        size = positive_length(data, "tag_size", source)
        spacing = data["tag_spacing"]
        if (isinstance(spacing, bool) or not isinstance(spacing, int | float)
                or not 0 < spacing <= 1):  # fmt: skip
            raise InputError(
                f"tag_spacing must be a number in (0, 1] (the gap over the tag size, as in "
                f"Kalibr), got {spacing!r}",
                source,
            )
        name = data["dictionary"]
        folded = {k.upper(): k for k in APRILTAG_BITS}
        canonical = folded.get(name.upper()) if isinstance(name, str) else None
        if canonical is None:
            raise InputError(
                f"unknown dictionary {name!r}; an AprilGrid is read with one of OpenCV's "
                f"AprilTag dictionaries: {', '.join(APRILTAG_BITS)}",
                source,
            )
        if nx * ny > DICTIONARY_SIZES[canonical]:
            raise InputError(
                f"the grid needs {nx * ny} tags but {canonical} has only "
                f"{DICTIONARY_SIZES[canonical]}",
                source,
            )
        return AprilGridTarget(nx, ny, size, float(spacing), canonical)

    def as_dict(self) -> dict[str, Any]:
        """The ``target.json`` mapping (SPEC §9.2)."""
        return {
            "type": "aprilgrid",
            "tags_x": self.tags_x,
            "tags_y": self.tags_y,
            "tag_size": self.tag_size,
            "tag_spacing": self.tag_spacing,
            "dictionary": self.dictionary,
        }
