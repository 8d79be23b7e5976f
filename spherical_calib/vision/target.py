"""Calibration targets: ``target.json`` (SPEC §2.2, §9.2) as immutable value objects (numpy only).

**The target protocol.** Every printed pattern the package reads is a frozen dataclass that
derives from :class:`PlanarTarget` and is registered by its SPEC ``type`` string
(:func:`register_target`). Everything downstream (detection, PnP, the renderer, the printable
board, planning, simulation, the corner-level calibration) sees only this protocol, so a new type
needs no special case anywhere else:

- ``type``: the SPEC string; ``from_dict(data, source)`` / ``as_dict()``: ``target.json``;
- ``point_ids`` (N,) int and ``points`` (N, 3) m: the points' ids and their coordinates in the
  target frame {T} (z = 0), SPEC §9.2; ``n_points``; :meth:`PlanarTarget.points_of` maps
  detected ids to coordinates;
- ``extent`` (x0, y0, x1, y1) m: the printed pattern's bounding box in {T}; ``size``
  (width, height); ``outline(per_side)``: points along its outer edge in {T};
- ``front_z``: the sign of z in {T} on the printed side (-1 for OpenCV's boards, whose z points
  into the board; +1 for Kalibr's AprilGrid and ros-industrial's grid, whose y runs up the
  page); ``T_board_target``: {T} in the canonical *board frame* {B} (origin at the pattern's
  top-left outer corner seen from the front, x right, y down, z into the board), the frame in
  which the renderer and the default placements are written;
- ``black_outline()``: the black regions as directed edges [x0, y0, x1, y1] in {T}, positive
  orientation in (x, y) of {T}, closed cycles (what the exact-coverage renderer draws and the
  PDF fills); ``pitch``: the pattern's step (square side, dot spacing), the unit of the
  renderer's paper margin; ``describe()``: the printed board's caption;
- ``finder(options)``: an object whose ``find(gray)`` returns ``(points_px (M, 2), ids (M,),
  n_features)`` (``n_features``: markers or grids found; 0 means the target was not seen);
- ``point_name`` and ``not_found``: the words detection uses in its reasons;
- ``scaled(factor)``: the same pattern printed ``factor`` times larger (planning).

:func:`target_from_dict` / :func:`load_target` dispatch on ``type`` through :data:`TARGET_TYPES`;
the type modules listed in :data:`TARGET_MODULES` register themselves there when first needed.
A type module must not import cv2 at import time (``calibrate`` reads target.json without
loading OpenCV): its finder and drawing helpers import the OpenCV modules when called.

**ChArUco** (:class:`CharucoTarget`). The target frame {T} is OpenCV's board frame, the frame of
``CharucoBoard.getChessboardCorners()``: origin at the outer corner of square (0, 0), x along the
``squares_x`` squares, y along the ``squares_y`` squares (downwards on the printed board as seen
from the front), z = x × y, i.e. pointing *into* the board, away from a camera that sees its
printed face ({T} = {B}). Chessboard (ChArUco) corner ``id = j * (squares_x - 1) + i`` sits at
``((i + 1) s, (j + 1) s, 0)`` with ``s`` the square length. Metres throughout.

This module does not import cv2, so the kinematics, factors and file layers can use the point
geometry; the finders and :mod:`spherical_calib.vision.board` bring OpenCV in when used.
"""

from __future__ import annotations

import importlib
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.vision.jsonfile import read_json, write_json

#: Marker count of every OpenCV predefined ArUco dictionary, by its ``cv2.aruco`` name.
DICTIONARY_SIZES: dict[str, int] = {
    **{f"DICT_{b}X{b}_{n}": n for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)},
    "DICT_ARUCO_ORIGINAL": 1024,
    "DICT_APRILTAG_16h5": 30,
    "DICT_APRILTAG_25h9": 35,
    "DICT_APRILTAG_36h10": 2320,
    "DICT_APRILTAG_36h11": 587,
    "DICT_ARUCO_MIP_36h12": 250,
}

_REQUIRED_KEYS = ("type", "squares_x", "squares_y", "square_length", "marker_length", "dictionary")
_OPTIONAL_KEYS = ("legacy_pattern",)


def _dictionary_name(name: str) -> str | None:
    """The canonical dictionary name for ``name`` (exact, else case-insensitive), or None."""
    if name in DICTIONARY_SIZES:
        return name
    folded = {k.upper(): k for k in DICTIONARY_SIZES}
    return folded.get(name.upper())


#: Registered target types: SPEC ``type`` string -> class (see :func:`register_target`).
TARGET_TYPES: dict[str, type[PlanarTarget]] = {}
#: Modules that define and register target types; imported on the first look-up.
TARGET_MODULES: tuple[str, ...] = (
    "spherical_calib.vision.chessboard",
    "spherical_calib.vision.aprilgrid",
    "spherical_calib.vision.circles",
)


def register_target(cls: type[PlanarTarget]) -> type[PlanarTarget]:
    """Class decorator: register a target type under its ``type`` string."""
    name = cls.type
    if name in TARGET_TYPES and TARGET_TYPES[name] is not cls:
        raise ValueError(f"target type {name!r} is registered twice")
    TARGET_TYPES[name] = cls
    return cls


def target_types() -> dict[str, type[PlanarTarget]]:
    """Every registered target type (importing :data:`TARGET_MODULES` first)."""
    for module in TARGET_MODULES:
        importlib.import_module(module)
    return TARGET_TYPES


class TargetNotFound(Exception):
    """Raised by a finder's ``find`` that can say why the target is not in a picture (a grid
    not found, a modified circle grid without its large dot); the detector rejects the picture
    with this message as its reason (a finder may also just return no points)."""


class PlanarTarget:
    """The protocol of a printed planar target (see the module doc); a base for frozen dataclasses.

    Subclasses define ``type``, ``point_name``, ``not_found``, ``point_ids``, ``points``,
    ``extent``, ``pitch``, ``black_outline``, ``finder``, ``from_dict``, ``as_dict`` and
    ``describe``; set ``front_z = 1`` when z of {T} points out of the printed face; and list
    their length fields in ``LENGTH_FIELDS`` (for :meth:`scaled`). The rest derives from those.
    """

    #: The SPEC ``type`` string.
    type: ClassVar[str] = ""
    #: What a detected point is called in messages, plural ("ChArUco corners").
    point_name: ClassVar[str] = "points"
    #: Why a picture is rejected when the target is not seen at all.
    not_found: ClassVar[str] = "the target was not found"
    #: Sign of z in {T} on the printed side: -1, z into the board (OpenCV); +1, out of it.
    front_z: ClassVar[int] = -1
    #: What :attr:`pitch` is, for messages ("square", "spacing").
    pitch_name: ClassVar[str] = "pitch"
    #: The point noise per image axis to plan with, px (the planner's default): ChArUco's
    #: figure of issue 10, and for another type that figure times the ratio of the type's
    #: point noise to ChArUco's on the same rendered placements (``benchmarks/targets.py``);
    #: None: not measured (the planner then uses ChArUco's).
    nominal_sigma_px: ClassVar[float | None] = None
    #: The dataclass fields that are lengths (m), scaled by :meth:`scaled`.
    LENGTH_FIELDS: ClassVar[tuple[str, ...]] = ()

    # -- to define ------------------------------------------------------------------------------

    @property
    def point_ids(self) -> np.ndarray:
        """Ids of the target's points (SPEC §9.2), ascending. Shape (N,) int."""
        raise NotImplementedError

    @property
    def points(self) -> np.ndarray:
        """The points p_target in {T}, m, in the order of :attr:`point_ids`. Shape (N, 3)."""
        raise NotImplementedError

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """Bounding box (x0, y0, x1, y1) of the printed pattern in {T}, m."""
        raise NotImplementedError

    @property
    def pitch(self) -> float:
        """The pattern's step (square side, dot spacing), m: the unit of the paper margin."""
        raise NotImplementedError

    def black_outline(self) -> np.ndarray:
        """The boundary of the black regions as directed straight edges [x0, y0, x1, y1] in
        {T}, m, positive orientation in (x, y) of {T} (the black side of an edge (dx, dy) is
        (-dy, dx)), forming closed cycles. Shape (E, 4)."""
        raise NotImplementedError

    def finder(self, options: Any = None) -> Any:
        """An object with ``find(gray) -> (points_px (M, 2), ids (M,), n_features)``, the
        points sorted by id, px (OpenCV convention); ``options`` a
        :class:`~spherical_calib.vision.detect.DetectionOptions` or None."""
        raise NotImplementedError

    def describe(self) -> list[str]:
        """The printed board's caption: what it is and its sizes (lines of text)."""
        raise NotImplementedError

    def as_dict(self) -> dict[str, Any]:
        """The ``target.json`` mapping (SPEC §9.2)."""
        raise NotImplementedError

    def centred_points(
        self, camera: Any, ids: np.ndarray, points_px: np.ndarray, T_cam_target: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The finder's points moved, with the pose, to the projections of the target's points,
        for a finder that measures something else (a circle grid's dots: the area centroid of
        each dot's image, :mod:`spherical_calib.vision.circles`); the detector calls it after
        its PnP and solves again. Returns (points_px (M, 2), T_cam_target (4, 4)); the default
        returns them unchanged."""
        return points_px, T_cam_target

    def black_rectangles(self) -> np.ndarray | None:
        """The black regions as axis-aligned rectangles [x0, y0, x1, y1] in the board frame {B},
        m, where the pattern is made of them (a compact PDF); None otherwise. Shape (R, 4)."""
        return None

    # -- derived --------------------------------------------------------------------------------

    @property
    def n_points(self) -> int:
        """Number of points, N."""
        return len(self.point_ids)

    @property
    def size(self) -> tuple[float, float]:
        """Extent of the printed pattern (width along x, height along y), m."""
        x0, y0, x1, y1 = self.extent
        return (x1 - x0, y1 - y0)

    @property
    def centre(self) -> np.ndarray:
        """The centre of the printed pattern in {T}, m. Shape (3,)."""
        x0, y0, x1, y1 = self.extent
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])

    @property
    def T_board_target(self) -> np.ndarray:
        """{T} in the board frame {B} (origin at the pattern's top-left outer corner seen from
        the front, x right, y down, z into the board), m. Shape (4, 4)."""
        x0, y0, x1, y1 = self.extent
        T = np.eye(4)
        if self.front_z < 0:
            T[:2, 3] = (-x0, -y0)
        else:  # y up the page, z out of it: flip y and z
            T[:3, :3] = np.diag([1.0, -1.0, -1.0])
            T[:2, 3] = (-x0, y1)
        T.setflags(write=False)
        return T

    def outline(self, per_side: int = 8) -> np.ndarray:
        """Points along the pattern's outer edge in {T} (``per_side`` per side, the corners
        included, counter-clockwise from the origin of {B}), m. Shape (4 per_side, 3)."""
        w, h = self.size
        s = np.linspace(0.0, 1.0, per_side, endpoint=False)
        sides = [
            np.stack([s * w, 0 * s], -1),
            np.stack([w + 0 * s, s * h], -1),
            np.stack([w - s * w, h + 0 * s], -1),
            np.stack([0 * s, h - s * h], -1),
        ]
        xy = np.concatenate(sides)
        p_board = np.concatenate([xy, np.zeros((len(xy), 1))], axis=-1)
        T = np.linalg.inv(self.T_board_target)  # T_target_board
        return p_board @ T[:3, :3].T + T[:3, 3]

    def points_of(self, ids: np.ndarray) -> np.ndarray:
        """The coordinates in {T} of the points with these ids, m. Shape (M, 3).

        Raises:
            ValueError: an id that is not one of the target's.
        """
        ids = np.asarray(ids, dtype=int).reshape(-1)
        all_ids = self.point_ids
        if np.array_equal(all_ids, np.arange(len(all_ids))):
            if ids.size and (ids.min() < 0 or ids.max() >= len(all_ids)):
                raise ValueError(f"point id outside 0..{len(all_ids) - 1}")
            return self.points[ids]
        index = np.searchsorted(all_ids, ids)
        index = np.clip(index, 0, len(all_ids) - 1)
        if not np.array_equal(all_ids[index], ids):
            raise ValueError("a point id that is not one of the target's")
        return self.points[index]

    def scaled(self, factor: float) -> PlanarTarget:
        """The same pattern printed ``factor`` times larger (its length fields scaled)."""
        return replace(self, **{k: getattr(self, k) * factor for k in self.LENGTH_FIELDS})


def check_keys(
    data: Any, required: tuple[str, ...], optional: tuple[str, ...], source: str | None
) -> None:
    """Check a ``target.json`` mapping's keys (``type`` among ``required``).

    Raises:
        InputError: not an object, a missing or an unknown key.
    """
    if not isinstance(data, Mapping):
        raise InputError("target description must be a JSON object", source)
    missing = [k for k in required if k not in data]
    if missing:
        raise InputError(f"target lacks key(s) {', '.join(missing)}", source)
    unknown = sorted(set(data) - set(required) - set(optional))
    if unknown:
        raise InputError(
            f"target has unknown key(s) {', '.join(unknown)}; allowed: "
            f"{', '.join(required + optional)}",
            source,
        )


def positive_int(data: Mapping[str, Any], key: str, minimum: int, source: str | None) -> int:
    """``data[key]`` as an integer >= ``minimum``, else InputError."""
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise InputError(f"{key} must be an integer >= {minimum}, got {v!r}", source)
    return v


def positive_length(data: Mapping[str, Any], key: str, source: str | None) -> float:
    """``data[key]`` as a positive finite number (metres), else InputError."""
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise InputError(f"{key} must be a number (metres), got {v!r}", source)
    if v <= 0:
        raise InputError(f"{key} must be positive (metres), got {v!r}", source)
    return float(v)


def dictionary_name(data: Mapping[str, Any], source: str | None, example: str) -> str:
    """The canonical OpenCV dictionary name of ``data["dictionary"]``, else InputError."""
    name = data["dictionary"]
    canonical = _dictionary_name(name) if isinstance(name, str) else None
    if canonical is None:
        raise InputError(
            f"unknown dictionary {name!r}; expected an OpenCV predefined dictionary such as "
            f"{example}",
            source,
        )
    return canonical


@register_target
@dataclass(frozen=True)
class CharucoTarget(PlanarTarget):
    """A ChArUco board (SPEC §2.2), hashable so that OpenCV objects can be cached per target.

    Attributes:
        squares_x: Number of chessboard squares along the board's x axis (>= 2).
        squares_y: Number of chessboard squares along the board's y axis (>= 2).
        square_length: Side of a chessboard square, m.
        marker_length: Side of an ArUco marker (inside the white squares), m; < square_length.
        dictionary: Name of an OpenCV predefined dictionary, e.g. ``"DICT_5X5_100"``.
        legacy_pattern: OpenCV < 4.6 layout for an even number of rows (``setLegacyPattern``).
    """

    squares_x: int
    squares_y: int
    square_length: float
    marker_length: float
    dictionary: str
    legacy_pattern: bool = False

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise ValueError("a ChArUco board needs at least 2 x 2 squares")
        if not (0.0 < self.marker_length < self.square_length):
            raise ValueError("need 0 < marker_length < square_length")
        if self.dictionary not in DICTIONARY_SIZES:
            raise ValueError(f"unknown dictionary {self.dictionary!r}")
        if self.n_markers > DICTIONARY_SIZES[self.dictionary]:
            raise ValueError(
                f"the board needs {self.n_markers} markers, {self.dictionary} has only "
                f"{DICTIONARY_SIZES[self.dictionary]}"
            )

    type: ClassVar[str] = "charuco"
    point_name: ClassVar[str] = "ChArUco corners"
    pitch_name: ClassVar[str] = "square"
    nominal_sigma_px: ClassVar[float | None] = 0.0185  # issue 10: the renderer's corner noise
    not_found: ClassVar[str] = "no marker of the target found"
    LENGTH_FIELDS: ClassVar[tuple[str, ...]] = ("square_length", "marker_length")

    # -- geometry -------------------------------------------------------------------------------

    @property
    def n_corners(self) -> int:
        """Number of inner chessboard (ChArUco) corners, (squares_x - 1) (squares_y - 1)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def n_markers(self) -> int:
        """Number of ArUco markers on the board (one per white square)."""
        return (self.squares_x * self.squares_y) // 2

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """The board (0, 0, squares_x s, squares_y s) in {T}, m."""
        return (0.0, 0.0, self.squares_x * self.square_length, self.squares_y * self.square_length)

    @property
    def pitch(self) -> float:
        """The square length, m."""
        return self.square_length

    @property
    def chessboard_corners(self) -> np.ndarray:
        """Corner positions p_target in {T}, m, indexed by ChArUco corner id. Shape (M, 3)."""
        i, j = np.meshgrid(np.arange(1, self.squares_x), np.arange(1, self.squares_y))
        s = self.square_length
        xyz = np.stack([i.ravel() * s, j.ravel() * s, np.zeros(i.size)], axis=-1)
        xyz.setflags(write=False)
        return xyz

    @property
    def point_ids(self) -> np.ndarray:
        """ChArUco corner ids 0 .. n_corners - 1. Shape (N,)."""
        return np.arange(self.n_corners)

    @property
    def points(self) -> np.ndarray:
        """:attr:`chessboard_corners`. Shape (N, 3)."""
        return self.chessboard_corners

    def black_outline(self) -> np.ndarray:
        """The squares' and markers' black outline (:meth:`~spherical_calib.vision.board.
        BoardTexture.black_outline`). Shape (E, 4)."""
        from spherical_calib.vision.board import BoardTexture

        return BoardTexture.of(self).black_outline()

    def black_rectangles(self) -> np.ndarray:
        """The squares' and markers' black cells, merged along rows (:meth:`~spherical_calib.
        vision.board.BoardTexture.black_rectangles`; {B} = {T}). Shape (R, 4)."""
        from spherical_calib.vision.board import BoardTexture

        return BoardTexture.of(self).black_rectangles()

    def finder(self, options: Any = None) -> Any:
        """A :class:`~spherical_calib.vision.detect.CornerFinder` (markers, interpolated corners,
        the symmetric refinement)."""
        from spherical_calib.vision.detect import CornerFinder

        return CornerFinder(self, options)

    def describe(self) -> list[str]:
        w, h = self.size
        return [
            f"ChArUco {self.squares_x} x {self.squares_y} squares, {self.dictionary}"
            + (", legacy pattern" if self.legacy_pattern else ""),
            f"square {self.square_length * 1e3:.3f} mm, marker {self.marker_length * 1e3:.3f} mm;"
            f" board {w * 1e3:.3f} x {h * 1e3:.3f} mm",
        ]

    # -- files ----------------------------------------------------------------------------------

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str | None = None) -> CharucoTarget:
        """Validate a ``target.json`` mapping (SPEC §2.2).

        Args:
            data: The decoded JSON object.
            source: File name for error messages.

        Raises:
            InputError: not an object, a missing or unknown key, a wrong type, a bad value,
                an unknown dictionary or one too small for the board.
        """
        check_keys(data, _REQUIRED_KEYS, _OPTIONAL_KEYS, source)
        if data["type"] != "charuco":
            raise InputError(f"target type must be 'charuco', got {data['type']!r}", source)
        counts = {key: positive_int(data, key, 2, source) for key in ("squares_x", "squares_y")}
        lengths = {key: positive_length(data, key, source)
                   for key in ("square_length", "marker_length")}  # fmt: skip
        if lengths["marker_length"] >= lengths["square_length"]:
            raise InputError(
                f"marker_length ({lengths['marker_length']}) must be smaller than square_length "
                f"({lengths['square_length']})",
                source,
            )
        canonical = dictionary_name(data, source, "DICT_5X5_100")
        legacy = data.get("legacy_pattern", False)
        if not isinstance(legacy, bool):
            raise InputError(f"legacy_pattern must be true or false, got {legacy!r}", source)
        n_markers = (counts["squares_x"] * counts["squares_y"]) // 2
        if n_markers > DICTIONARY_SIZES[canonical]:
            raise InputError(
                f"the board needs {n_markers} markers but {canonical} has only "
                f"{DICTIONARY_SIZES[canonical]}",
                source,
            )
        return CharucoTarget(
            squares_x=counts["squares_x"],
            squares_y=counts["squares_y"],
            square_length=lengths["square_length"],
            marker_length=lengths["marker_length"],
            dictionary=canonical,
            legacy_pattern=legacy,
        )

    def as_dict(self) -> dict[str, Any]:
        """The ``target.json`` mapping (SPEC §2.2)."""
        return {
            "type": "charuco",
            "squares_x": self.squares_x,
            "squares_y": self.squares_y,
            "square_length": self.square_length,
            "marker_length": self.marker_length,
            "dictionary": self.dictionary,
            "legacy_pattern": self.legacy_pattern,
        }


def target_from_dict(data: Any, source: str | None = None) -> PlanarTarget:
    """The target of a ``target.json`` mapping, by its ``type`` (SPEC §9.2).

    Raises:
        InputError: not an object, no or an unknown ``type`` (the message lists the known
            ones), or an invalid description of that type.
    """
    if not isinstance(data, Mapping):
        raise InputError("target description must be a JSON object", source)
    if "type" not in data:
        raise InputError("target lacks key(s) type", source)
    types = target_types()
    kind = data["type"]
    cls = types.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise InputError(
            f"unknown target type {kind!r}; known types: {', '.join(sorted(types))}", source
        )
    return cls.from_dict(data, source)


def load_target(path: str | os.PathLike) -> PlanarTarget:
    """Read and validate a ``target.json`` file (any registered type).

    Raises:
        InputError: missing or unreadable file, invalid JSON, or an invalid description.
    """
    data = read_json(path)
    return target_from_dict(data, str(path))


def save_target(target: PlanarTarget, path: str | os.PathLike) -> None:
    """Write ``target.json`` atomically."""
    write_json(target.as_dict(), path)
