"""The ChArUco target: ``target.json`` (SPEC §2.2) as an immutable value object (numpy only).

The target frame {T} is OpenCV's board frame, the frame of ``CharucoBoard.getChessboardCorners()``:
origin at the outer corner of square (0, 0), x along the ``squares_x`` squares, y along the
``squares_y`` squares (downwards on the printed board as seen from the front), z = x × y, i.e.
pointing *into* the board, away from a camera that sees its printed face. Chessboard (ChArUco)
corner ``id = j * (squares_x - 1) + i`` sits at ``((i + 1) s, (j + 1) s, 0)`` with ``s`` the
square length. Metres throughout.

This module does not import cv2, so the kinematics, factors and file layers can use the corner
geometry; :mod:`spherical_calib.vision.board` builds the OpenCV board from it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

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


@dataclass(frozen=True)
class CharucoTarget:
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
    def size(self) -> tuple[float, float]:
        """Board extent (width along x, height along y), m."""
        return (self.squares_x * self.square_length, self.squares_y * self.square_length)

    def outline(self, per_side: int = 8) -> np.ndarray:
        """Points along the board's outer edge in {T} (``per_side`` per side, the corners
        included, counter-clockwise from the origin), m. Shape (4 per_side, 3)."""
        w, h = self.size
        s = np.linspace(0.0, 1.0, per_side, endpoint=False)
        sides = [
            np.stack([s * w, 0 * s], -1),
            np.stack([w + 0 * s, s * h], -1),
            np.stack([w - s * w, h + 0 * s], -1),
            np.stack([0 * s, h - s * h], -1),
        ]
        xy = np.concatenate(sides)
        return np.concatenate([xy, np.zeros((len(xy), 1))], axis=-1)

    @property
    def chessboard_corners(self) -> np.ndarray:
        """Corner positions p_target in {T}, m, indexed by ChArUco corner id. Shape (M, 3)."""
        i, j = np.meshgrid(np.arange(1, self.squares_x), np.arange(1, self.squares_y))
        s = self.square_length
        xyz = np.stack([i.ravel() * s, j.ravel() * s, np.zeros(i.size)], axis=-1)
        xyz.setflags(write=False)
        return xyz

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
        if not isinstance(data, Mapping):
            raise InputError("target description must be a JSON object", source)
        missing = [k for k in _REQUIRED_KEYS if k not in data]
        if missing:
            raise InputError(f"target lacks key(s) {', '.join(missing)}", source)
        unknown = sorted(set(data) - set(_REQUIRED_KEYS) - set(_OPTIONAL_KEYS))
        if unknown:
            raise InputError(
                f"target has unknown key(s) {', '.join(unknown)}; allowed: "
                f"{', '.join(_REQUIRED_KEYS + _OPTIONAL_KEYS)}",
                source,
            )
        if data["type"] != "charuco":
            raise InputError(f"target type must be 'charuco', got {data['type']!r}", source)
        counts = {}
        for key in ("squares_x", "squares_y"):
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < 2:
                raise InputError(f"{key} must be an integer >= 2, got {v!r}", source)
            counts[key] = v
        lengths = {}
        for key in ("square_length", "marker_length"):
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise InputError(f"{key} must be a number (metres), got {v!r}", source)
            if v <= 0:
                raise InputError(f"{key} must be positive (metres), got {v!r}", source)
            lengths[key] = float(v)
        if lengths["marker_length"] >= lengths["square_length"]:
            raise InputError(
                f"marker_length ({lengths['marker_length']}) must be smaller than square_length "
                f"({lengths['square_length']})",
                source,
            )
        name = data["dictionary"]
        canonical = _dictionary_name(name) if isinstance(name, str) else None
        if canonical is None:
            raise InputError(
                f"unknown dictionary {name!r}; expected an OpenCV predefined dictionary such as "
                "DICT_5X5_100",
                source,
            )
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


def load_target(path: str | os.PathLike) -> CharucoTarget:
    """Read and validate a ``target.json`` file.

    Raises:
        InputError: missing or unreadable file, invalid JSON, or an invalid description.
    """
    data = read_json(path)
    return CharucoTarget.from_dict(data, str(path))


def save_target(target: CharucoTarget, path: str | os.PathLike) -> None:
    """Write ``target.json`` atomically."""
    write_json(target.as_dict(), path)
