"""Point finders of the grid targets: the chessboard and Kalibr's AprilGrid (OpenCV).

Each finder holds the OpenCV settings of one target and returns, from an 8-bit grayscale
picture, ``(points_px (M, 2), ids (M,), n_features)``: the points sorted by id in OpenCV's pixel
convention, their ids (the target's ``point_ids``) and the number of features found (grids or
tags; 0 when the target is not seen), the contract of
:meth:`~spherical_calib.vision.target.PlanarTarget.finder`.

Both end with the refinement the ChArUco corners get (``refinement="symmetric"``, the default
of :class:`~spherical_calib.vision.detect.DetectionOptions`): each point is moved to the
picture's centre of point symmetry (:func:`~spherical_calib.vision.corners.
refine_corners_symmetric`) within a disc where the printed pattern is point-symmetric about
it; ``refinement="opencv"`` keeps OpenCV's own sub-pixel positions.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from spherical_calib.vision.corners import refine_corners_symmetric

if TYPE_CHECKING:
    from spherical_calib.vision.aprilgrid import AprilGridTarget
    from spherical_calib.vision.chessboard import ChessboardTarget
    from spherical_calib.vision.detect import DetectionOptions

#: ``findChessboardCornersSB`` flags: a normalised histogram.
CHESSBOARD_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE
#: Largest symmetric window radius of a chessboard corner, px: the ChArUco corners' scale
#: (their markers bound them to ~10 px in the default scene). With 20 px windows the
#: chessboard's points are a little better (0.0063 px RMS against 0.0069 px at 10 px, 30
#: placements), but the errors of neighbouring corners are anticorrelated (-0.3; a residual
#: sub-pixel bias on a regular grid) and the calibrations' NEES/14 over 12 rendered devices
#: falls to 0.58 (10 px: 0.71, 6 px: 0.75, with a per-axis noise of 0.0048, 0.0052 and
#: 0.0065 px; benchmarks/targets.py).
CHESSBOARD_MAX_RADIUS_PX = 10.0
#: Shortest picture side searched at half size first, px (:class:`ChessboardFinder`).
HALF_SIZE_MIN_PX = 720
#: Symmetric window radius = clip(FACTOR x zone - MARGIN_PX, *LIMITS_PX), zone in px.
RADIUS_FACTOR = 0.85
RADIUS_MARGIN_PX = 1.5
RADIUS_LIMITS_PX = (3.0, 20.0)


def _options(options: DetectionOptions | None) -> DetectionOptions:
    from spherical_calib.vision.detect import DetectionOptions

    return options or DetectionOptions()


def symmetric_radius_px(zone_px: np.ndarray) -> np.ndarray:
    """Window radius of the symmetric refinement for a point-symmetric zone of ``zone_px``
    (the distance out to which the pattern is symmetric, in the picture), px. Shape as given."""
    zone = np.asarray(zone_px, dtype=float)
    return np.clip(RADIUS_FACTOR * zone - RADIUS_MARGIN_PX, *RADIUS_LIMITS_PX)


class ChessboardFinder:
    """The corners of a chessboard: ``findChessboardCornersSB`` then the symmetric refinement.

    With the symmetric refinement, a picture of at least :data:`HALF_SIZE_MIN_PX` on its short
    side is searched at half size first (``INTER_AREA``; 4x faster, and within ~0.2 px of the
    full-size corners, well inside the refinement's reach); the full picture only when that
    fails.

    The refinement's zone is each corner's distance to its nearest grid neighbour (one square:
    a chessboard is point-symmetric about an inner corner out to its four squares), its
    radius at most :data:`CHESSBOARD_MAX_RADIUS_PX`.

    Args:
        target: The board.
        options: Detection settings (``refinement``, ``interpolation``).
    """

    def __init__(self, target: ChessboardTarget, options: DetectionOptions | None = None) -> None:
        self.target = target
        self.options = _options(options)
        self.pattern = (target.inner_x, target.inner_y)

    def find(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Corners of an 8-bit grayscale picture (all of them or none); see :meth:`find_windows`."""
        return self.find_windows(gray)[:3]

    def find_windows(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, Any]:
        """Corners of an 8-bit grayscale picture (all of them or none), and the symmetric
        refinement's window radius per corner (px, shape (M,); None without that refinement:
        the detector's second, perspective pass uses the same windows).

        A grid is kept only if it is one: no two corners closer than half the median spacing
        and, with the symmetric refinement, every corner's refinement converged (SB has been
        seen to return a grid with a column repeated, near a 45 degree turn); else the full
        picture is tried, then nothing is returned.

        Returns:
            (corners, ids, n_grids, radius): corners in OpenCV's order (= id), px, shape
            (M, 2); ids, shape (M,); 1 if the grid was found, else 0 (and no corners).
        """
        symmetric = self.options.refinement == "symmetric"
        h, w = gray.shape
        tries = [1.0] if not symmetric or min(h, w) < HALF_SIZE_MIN_PX else [0.5, 1.0]
        for scale in tries:
            if scale == 1.0:
                corners = self._grid(gray)
            else:
                even = gray[: 2 * (h // 2), : 2 * (w // 2)]
                corners = self._grid(cv2.resize(even, (w // 2, h // 2),
                                                interpolation=cv2.INTER_AREA))  # fmt: skip
                if corners is not None:  # half-size pixel i covers full-size 2i, 2i + 1
                    corners = 2.0 * corners + 0.5
            if corners is None:
                continue
            spacing = self._spacing(corners)
            ok = np.ones(len(corners), dtype=bool)
            radius = None
            if symmetric:
                radius = np.minimum(symmetric_radius_px(spacing), CHESSBOARD_MAX_RADIUS_PX)
                corners, ok = refine_corners_symmetric(
                    gray, corners, radius, interpolation=self.options.interpolation
                )
            gaps = np.linalg.norm(corners[:, None] - corners[None], axis=-1)
            np.fill_diagonal(gaps, np.inf)
            if ok.all() and gaps.min() > 0.5 * np.median(spacing):
                return corners, np.arange(len(corners)), 1, radius
        return np.zeros((0, 2)), np.zeros(0, dtype=int), 0, None

    def _spacing(self, corners: np.ndarray) -> np.ndarray:
        """Each corner's distance to its nearest grid neighbour (along a row or a column), px.
        Shape (N,)."""
        nx, ny = self.pattern
        grid = corners.reshape(ny, nx, 2)
        d = np.full((ny, nx), np.inf)
        dx = np.linalg.norm(np.diff(grid, axis=1), axis=-1)  # (ny, nx - 1)
        dy = np.linalg.norm(np.diff(grid, axis=0), axis=-1)  # (ny - 1, nx)
        d[:, :-1] = np.minimum(d[:, :-1], dx)
        d[:, 1:] = np.minimum(d[:, 1:], dx)
        d[:-1, :] = np.minimum(d[:-1, :], dy)
        d[1:, :] = np.minimum(d[1:, :], dy)
        return d.ravel()

    def _grid(self, gray: np.ndarray) -> np.ndarray | None:
        """``findChessboardCornersSB``'s corners (N, 2) float64 in the target's order, or None
        when not found.

        SB starts next to a white outer square, but not always: near a 45 degree turn it can
        return the grid turned by 180 degrees (seen on rendered pictures). The order is
        therefore checked on the picture: the square between corners 0, 1, nx, nx + 1 is white
        and its neighbour between corners 1, 2, nx + 1, nx + 2 black; where the picture says
        the opposite, the order is reversed (the grid turned by 180 degrees)."""
        found, corners = cv2.findChessboardCornersSB(gray, self.pattern, flags=CHESSBOARD_FLAGS)
        if not found or corners is None:
            return None
        corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
        nx = self.pattern[0]
        white = corners[[0, 1, nx, nx + 1]].mean(axis=0)
        black = corners[[1, 2, nx + 1, nx + 2]].mean(axis=0)
        if _mean_around(gray, white) < _mean_around(gray, black):
            corners = corners[::-1].copy()
        return corners


@functools.lru_cache(maxsize=8)
def marker_cells(dictionary: str, n: int, border_bits: int) -> np.ndarray:
    """Black cells of markers 0 .. n - 1 of an OpenCV dictionary as ``generateImageMarker``
    draws them (one pixel a cell, row 0 at the top), border included. Shape (n, k, k) bool,
    k = marker size + 2 border_bits; read-only."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    k = d.markerSize + 2 * border_bits
    cells = np.stack([
        cv2.aruco.generateImageMarker(d, i, k, borderBits=border_bits) < 128 for i in range(n)
    ])  # fmt: skip
    cells.setflags(write=False)
    return cells


def make_aprilgrid_detector(target: AprilGridTarget, subpix: bool) -> cv2.aruco.ArucoDetector:
    """OpenCV's marker detector for the grid's dictionary with Kalibr's 2-bit tag border;
    ``subpix``: ``CORNER_REFINE_SUBPIX`` (else OpenCV's default, no corner refinement)."""
    from spherical_calib.vision.aprilgrid import BORDER_BITS

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, target.dictionary))
    params = cv2.aruco.DetectorParameters()
    params.markerBorderBits = BORDER_BITS
    if subpix:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(dictionary, params)


def detect_tags(
    detector: cv2.aruco.ArucoDetector, gray: np.ndarray, n_tags: int
) -> tuple[np.ndarray, np.ndarray]:
    """The grid's tags in a picture: (ids (K,), corners (K, 4, 2) px in OpenCV's order).

    Tags whose id is not on the grid are dropped, and so is every copy of an id seen twice (a
    stray tag of the same family: its corners cannot be told from the grid's)."""
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return np.zeros(0, dtype=int), np.zeros((0, 4, 2))
    ids = np.asarray(ids).reshape(-1).astype(int)
    xy = np.concatenate([np.asarray(c, dtype=np.float64).reshape(-1, 4, 2) for c in corners])
    values, counts = np.unique(ids, return_counts=True)
    keep = (ids < n_tags) & np.isin(ids, values[counts == 1])
    order = np.argsort(ids[keep], kind="stable")
    return ids[keep][order], xy[keep][order]


class AprilGridFinder:
    """The tag corners of Kalibr's AprilGrid: ``cv2.aruco`` (2-bit border) finds the tags,
    ``cornerSubPix`` moves each corner to the saddle point, then the symmetric refinement.

    Each tag corner touches a corner square, so the picture is point-symmetric about it out to
    min(gap, 2 bits) on the board (:func:`symmetric_zone_fraction` of the tag's side): the
    windows follow from the tag's shorter side at that corner in the picture. OpenCV's own
    marker corners are off by ~3 px here (the blurred corner squares join the tag's contour;
    ``CORNER_REFINE_SUBPIX`` with its 5 px window barely moves them on a rendered 65 px tag):
    ``cornerSubPix`` with a window of 3/4 of the symmetric zone brings them to ~0.05 px, inside
    the symmetric refinement's reach. A corner whose symmetric refinement does not converge is
    dropped.

    Args:
        target: The grid.
        options: Detection settings (``refinement``, ``interpolation``, ``aruco3``).
    """

    def __init__(self, target: AprilGridTarget, options: DetectionOptions | None = None) -> None:
        self.target = target
        self.options = _options(options)
        self._detector = make_aprilgrid_detector(target, subpix=False)
        if self.options.aruco3:
            params = self._detector.getDetectorParameters()
            params.useAruco3Detection = True
            self._detector.setDetectorParameters(params)

    def find(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Tag corners of an 8-bit grayscale picture; see :meth:`find_windows`."""
        return self.find_windows(gray)[:3]

    def find_windows(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, Any]:
        """Tag corners of an 8-bit grayscale picture, and the symmetric refinement's window
        radius per point (px, shape (M,); None without that refinement).

        Returns:
            (points, ids, n_tags, radius): points sorted by id (4 t + j, Kalibr's corner j of
            tag t), px, shape (M, 2); ids, shape (M,); the number of the grid's tags found.
        """
        from spherical_calib.vision.aprilgrid import KALIBR_FROM_OPENCV

        tag_ids, xy = detect_tags(self._detector, gray, self.target.n_tags)
        if len(tag_ids) == 0:
            return np.zeros((0, 2)), np.zeros(0, dtype=int), 0, None
        sides = np.linalg.norm(xy - np.roll(xy, 1, axis=1), axis=-1)  # side k-1 -> k
        shorter = np.minimum(sides, np.roll(sides, -1, axis=1))  # both sides at corner k
        zone = (symmetric_zone_fraction(self.target) * shorter).ravel()
        points = saddle_points(gray, xy.reshape(-1, 2), zone)
        ids = (4 * tag_ids[:, None] + KALIBR_FROM_OPENCV[None, :]).ravel()
        radius = None
        if self.options.refinement == "symmetric":
            radius = symmetric_radius_px(zone)
            points, ok = refine_corners_symmetric(
                gray, points, radius, interpolation=self.options.interpolation
            )
            points, ids, radius = points[ok], ids[ok], radius[ok]  # a failed corner is dropped
        order = np.argsort(ids, kind="stable")
        return points[order], ids[order], len(tag_ids), None if radius is None else radius[order]


def symmetric_zone_fraction(target: AprilGridTarget) -> float:
    """How far out, as a fraction of the tag's side, the grid is point-symmetric about a tag
    corner: min(gap, the 2-bit border) / tag_size."""
    from spherical_calib.vision.aprilgrid import BORDER_BITS

    return min(target.tag_spacing, BORDER_BITS / target.bits)


def _mean_around(gray: np.ndarray, xy: np.ndarray) -> float:
    """Mean grey level of the 3 x 3 pixels around a point (clipped to the picture)."""
    h, w = gray.shape
    u, v = int(round(xy[0])), int(round(xy[1]))
    patch = gray[max(v - 1, 0) : min(v + 2, h), max(u - 1, 0) : min(u + 2, w)]
    return float(patch.mean()) if patch.size else 0.0


def saddle_points(gray: np.ndarray, points_px: np.ndarray, zone_px: np.ndarray) -> np.ndarray:
    """``cornerSubPix`` of each point with a window of 3/4 of its symmetric zone (half-width
    clipped to 4 .. 10 px: OpenCV's marker corners start up to ~4 px off; one call per window
    size). (M, 2) px -> (M, 2) px float64."""
    half = np.clip(np.round(0.75 * np.asarray(zone_px, dtype=float)), 4, 10).astype(int)
    out = np.asarray(points_px, dtype=np.float64).reshape(-1, 2).copy()
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
    for w in np.unique(half):
        k = half == w
        start = np.ascontiguousarray(out[k], dtype=np.float32).reshape(-1, 1, 2)
        out[k] = cv2.cornerSubPix(gray, start, (int(w), int(w)), (-1, -1), criteria).reshape(-1, 2)
    return out
