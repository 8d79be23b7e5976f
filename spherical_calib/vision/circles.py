"""Circle-grid targets (OpenCV's and ros-industrial's) and the centre of a projected circle.

**The targets** (SPEC §9.2), frozen value objects with the target protocol's members:

- :class:`CirclesTarget` (``"circles"``): OpenCV's symmetric or asymmetric circle grid, with
  OpenCV's pattern size ``(cols, rows)``, point order and object points (those of
  ``cv2.findCirclesGrid`` and OpenCV's calibration sample): point ``id = i cols + j`` at
  ``(j s, i s, 0)`` (symmetric) or ``((2 j + i mod 2) s, i s, 0)`` (asymmetric), s the
  spacing. As in OpenCV, x runs along a row, y down the printed page, z = x × y into it. A
  symmetric grid looks the same turned by 180 degrees (90 when square), so its order, OpenCV's,
  can flip between pictures; the asymmetric and the modified grids cannot.
- :class:`ModifiedCircleGridTarget` (``"modified-circle-grid"``, ros-industrial's
  industrial_calibration): dark dots on white, the dot at one corner larger. Seen from the
  front with the large dot at the bottom left, ``id = r cols + c`` is the dot in row r
  (counted upwards from the large dot's row) and column c (rightwards), at ``(c s, r s, 0)``:
  x along the large dot's row, y up its column, z = x × y *out of* the printed face, towards a
  camera that sees it (the opposite of the ChArUco and OpenCV frames: :attr:`front_z` says
  which side of {T} the print faces).

The dot diameters are optional keys (``diameter``, and ``large_diameter`` for the modified
grid), defaulting to the patterns' generators: OpenCV's ``gen_pattern.py`` draws radius s / 5,
ros-industrial's draws diameter s / 2 and a large dot of twice that (the real set's dots
measure so).

**Where a dot is** (:class:`CircleGridFinder`). ``cv2.findCirclesGrid`` (a blob detector for
dark blobs) finds the grid and OpenCV's order; its blob centres come from thresholded
contours and are coarse (~0.05-0.1 px). Each dot is then measured by its intensity centroid
in a window: ``w = 1 - I / b`` over the pixels of an ellipse around it (the dot's image
stretched by the grid's local scale, reaching half-way to the nearest neighbour's edge), with
b the paper's brightness fitted as a plane on a ring outside the window (trimmed of dark
pixels). Blur (a symmetric PSF) and the pixel box do not move a centroid, so this measures
the *area centroid of the dot's image* wherever the window holds the blurred dot and nothing
else; the window is re-centred until it stops moving.

**The centre of the projected circle is not that centroid.** The image of a circle under
perspective is an ellipse, and its centre is not the image of the circle's centre. In closed
form (:func:`circle_image_centre`): a circle of radius rho about c in the board plane is the
conic with the dual C* = c~ c~^T - rho^2 diag(1, 1, 0) (c~ = (c, 1)); the board plane maps to
normalised image coordinates by H = [r1 r2 t], so the image's dual conic is H C* H^T =
P P^T - rho^2 (r1 r1^T + r2 r2^T), with P = H c~ the circle's centre in {C}. The centre of a
conic is the pole of the line at infinity, C* (0, 0, 1)^T:

    e = (Z P_xy - rho^2 (r13 r1_xy + r23 r2_xy)) / (Z^2 - rho^2 (r13^2 + r23^2))

(r13, r23 the z components of r1, r2; Z = P_z), against the projected centre P_xy / Z. A 4 mm
dot at 0.3 m tilted by 40 degrees seen at f = 1400 px is off by 0.12 px. With lens
distortion the dot's image is the distorted ellipse, and its area centroid (what the window
measures) is ``∫ pi(x) |det D pi(x)| dx / ∫ |det D pi(x)| dx`` over the undistorted ellipse
(pi: distortion and K), computed by a Gauss quadrature on the ellipse
(:func:`circle_image_centroid`: exact for a polynomial lens up to rounding, the closed form
``K e`` without distortion). Both are tested against a dense projection of the circle's
boundary.

The finder with a camera then corrects: PnP (IPPE, then Levenberg-Marquardt with the lens
distortion) on the measured centroids, each centroid moved by (image of the centre - area
centroid of the dot's image) at that pose, PnP again, until the pose stops changing (the
correction is second order in the pose error: 3 rounds). ``benchmarks/circle_bias.py`` prints
the bias before and after against the board's tilt.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from factors.camera import distort
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, so3_exp

#: Sides of the regular polygon that draws a dot (its area made the circle's).
DOT_POLYGON_SIDES = 256
#: Quadrature of :func:`circle_image_centroid`: Gauss-Legendre nodes in r^2, angles.
_QUAD_RADIAL, _QUAD_ANGULAR = 5, 24


# -- the targets ----------------------------------------------------------------------------------


def _positive_int(data: Mapping[str, Any], key: str, least: int, source: str | None) -> int:
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < least:
        raise InputError(f"{key} must be an integer >= {least}, got {v!r}", source)
    return v


def _length(data: Mapping[str, Any], key: str, source: str | None) -> float:
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise InputError(f"{key} must be a positive number (metres), got {v!r}", source)
    return float(v)


def _check_keys(data: Any, kind: str, required: tuple, optional: tuple, source: str | None):
    if not isinstance(data, Mapping):
        raise InputError("target description must be a JSON object", source)
    missing = [k for k in required if k not in data]
    if missing:
        raise InputError(f"{kind} target lacks key(s) {', '.join(missing)}", source)
    unknown = sorted(set(data) - set(required) - set(optional))
    if unknown:
        raise InputError(
            f"{kind} target has unknown key(s) {', '.join(unknown)}; allowed: "
            f"{', '.join(required + optional)}",
            source,
        )
    if data["type"] != kind:
        raise InputError(f"target type must be {kind!r}, got {data['type']!r}", source)


def dot_polygons(centres: np.ndarray, radii: np.ndarray, sides: int = DOT_POLYGON_SIDES):
    """Regular polygons of the dots' areas, as directed edges [x0, y0, x1, y1], positive
    orientation (counter-clockwise in (x, y)), one closed cycle per dot. (N, 2) m, (N,) m ->
    (N sides, 4) m."""
    # circumradius of the regular polygon whose area is the circle's
    scale = math.sqrt(2.0 * math.pi / (sides * math.sin(2.0 * math.pi / sides)))
    a = 2.0 * math.pi * np.arange(sides + 1) / sides
    ring = np.stack([np.cos(a), np.sin(a)], -1)  # (sides + 1, 2)
    pts = centres[:, None, :] + scale * radii[:, None, None] * ring[None]
    return np.concatenate([pts[:, :-1], pts[:, 1:]], axis=-1).reshape(-1, 4)


class _CircleGrid:
    """What the circle targets share (geometry from :meth:`_xy` and :attr:`radii`)."""

    type: ClassVar[str]
    #: Which side of the board plane the printed face looks into: -1 for z < 0 (the camera
    #: that sees the print is at negative z in {T}), +1 for z > 0.
    front_z: ClassVar[int]

    @property
    def n_points(self) -> int:
        """Number of dots."""
        return self.rows * self.cols

    @property
    def point_ids(self) -> np.ndarray:
        """Point ids 0 .. N - 1. Shape (N,)."""
        return np.arange(self.n_points)

    @property
    def points(self) -> np.ndarray:
        """Dot centres p_target in {T}, m, indexed by id. Shape (N, 3)."""
        xy = self._xy()
        out = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
        out.setflags(write=False)
        return out

    @property
    def paper(self) -> tuple[float, float, float, float]:
        """The paper's extent [x0, y0, x1, y1] in {T}, m: the dots' centres plus one spacing
        (more than the largest dot) on every side."""
        xy = self._xy()
        pad = self.spacing
        lo, hi = xy.min(axis=0) - pad, xy.max(axis=0) + pad
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    @property
    def size(self) -> tuple[float, float]:
        """The paper's size (width along x, height along y), m."""
        x0, y0, x1, y1 = self.paper
        return (x1 - x0, y1 - y0)

    def outline(self, per_side: int = 8) -> np.ndarray:
        """Points along the paper's edge in {T} (``per_side`` per side, corners included,
        counter-clockwise in (x, y) from (x0, y0)), m. Shape (4 per_side, 3)."""
        x0, y0, x1, y1 = self.paper
        s = np.linspace(0.0, 1.0, per_side, endpoint=False)
        w, h = x1 - x0, y1 - y0
        sides = [
            np.stack([x0 + s * w, y0 + 0 * s], -1),
            np.stack([x1 + 0 * s, y0 + s * h], -1),
            np.stack([x1 - s * w, y1 + 0 * s], -1),
            np.stack([x0 + 0 * s, y1 - s * h], -1),
        ]
        xy = np.concatenate(sides)
        return np.concatenate([xy, np.zeros((len(xy), 1))], axis=-1)

    def black_outline(self) -> np.ndarray:
        """The dots as directed edges [x0, y0, x1, y1] in {T}, m: regular polygons of
        :data:`DOT_POLYGON_SIDES` sides with the circles' areas (their centroids the circles'
        centres), positive orientation, closed cycles. Shape (N sides, 4)."""
        return dot_polygons(self._xy(), self.radii)

    def finder(self, options: Any = None, camera: Any = None) -> CircleGridFinder:
        """A :class:`CircleGridFinder` for this target (``camera``: correct each dot to the
        image of its centre; without it, the dots' area centroids)."""
        return CircleGridFinder(self, camera)


@dataclass(frozen=True)
class CirclesTarget(_CircleGrid):
    """OpenCV's circle grid (SPEC §9.2), symmetric or asymmetric.

    Attributes:
        cols: Circles per row, OpenCV's pattern width (>= 2; >= 1 asymmetric... see from_dict).
        rows: Rows, OpenCV's pattern height (>= 2).
        spacing: OpenCV's square size s, m (see the module doc for the object points).
        asymmetric: OpenCV's asymmetric grid (odd rows shifted by s).
        diameter: Dot diameter, m (default 0.4 s, OpenCV's ``gen_pattern.py``).
    """

    type: ClassVar[str] = "circles"
    front_z: ClassVar[int] = -1

    cols: int
    rows: int
    spacing: float
    asymmetric: bool = False
    diameter: float | None = None

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2:
            raise ValueError("a circle grid needs at least 2 x 2 circles")
        if self.diameter is None:
            object.__setattr__(self, "diameter", 0.4 * self.spacing)
        nearest = self.spacing * (math.sqrt(2.0) if self.asymmetric else 1.0)
        if not 0.0 < self.diameter < nearest:
            raise ValueError("the dots must be smaller than their spacing")

    def _xy(self) -> np.ndarray:
        i, j = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        x = (2 * j + i % 2) if self.asymmetric else j
        return np.stack([x.ravel(), i.ravel()], -1) * self.spacing

    @property
    def radii(self) -> np.ndarray:
        """Dot radii by id, m. Shape (N,)."""
        return np.full(self.n_points, 0.5 * self.diameter)

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str | None = None) -> CirclesTarget:
        """Validate a ``target.json`` mapping of type ``circles``.

        Raises:
            InputError: a missing or unknown key, a wrong type or value.
        """
        _check_keys(data, "circles", ("type", "cols", "rows", "spacing"),
                    ("asymmetric", "diameter"), source)  # fmt: skip
        cols = _positive_int(data, "cols", 2, source)
        rows = _positive_int(data, "rows", 2, source)
        spacing = _length(data, "spacing", source)
        asym = data.get("asymmetric", False)
        if not isinstance(asym, bool):
            raise InputError(f"asymmetric must be true or false, got {asym!r}", source)
        diameter = _length(data, "diameter", source) if "diameter" in data else None
        try:
            return CirclesTarget(cols, rows, spacing, asym, diameter)
        except ValueError as exc:
            raise InputError(str(exc), source) from None

    def as_dict(self) -> dict[str, Any]:
        """The ``target.json`` mapping (SPEC §9.2)."""
        return {"type": self.type, "cols": self.cols, "rows": self.rows,
                "spacing": self.spacing, "asymmetric": self.asymmetric,
                "diameter": self.diameter}  # fmt: skip

    @property
    def description(self) -> str:
        """One line for captions and reports."""
        kind = "asymmetric" if self.asymmetric else "symmetric"
        return (f"OpenCV {kind} circle grid {self.cols} x {self.rows}, spacing "
                f"{self.spacing * 1e3:.3f} mm, dots {self.diameter * 1e3:.3f} mm")  # fmt: skip


@dataclass(frozen=True)
class ModifiedCircleGridTarget(_CircleGrid):
    """ros-industrial's modified circle grid (SPEC §9.2): the large dot is id 0 at the origin.

    Attributes:
        rows: Rows of dots (>= 2), counted along y from the large dot.
        cols: Dots per row (>= 2), along x.
        spacing: Distance between neighbouring dot centres, m.
        diameter: Diameter of the dots, m (default s / 2).
        large_diameter: Diameter of the large dot, m (default twice ``diameter``).
    """

    type: ClassVar[str] = "modified-circle-grid"
    front_z: ClassVar[int] = 1

    rows: int
    cols: int
    spacing: float
    diameter: float | None = None
    large_diameter: float | None = None

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2:
            raise ValueError("a circle grid needs at least 2 x 2 circles")
        if self.diameter is None:
            object.__setattr__(self, "diameter", 0.5 * self.spacing)
        if self.large_diameter is None:
            object.__setattr__(self, "large_diameter", 2.0 * self.diameter)
        if not 0.0 < self.diameter < self.large_diameter:
            raise ValueError("the large dot must be larger than the others")
        if 0.5 * (self.diameter + self.large_diameter) >= self.spacing:
            raise ValueError("the large dot must not touch its neighbours")

    def _xy(self) -> np.ndarray:
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        return np.stack([c.ravel(), r.ravel()], -1) * self.spacing

    @property
    def radii(self) -> np.ndarray:
        """Dot radii by id (id 0 the large dot), m. Shape (N,)."""
        out = np.full(self.n_points, 0.5 * self.diameter)
        out[0] = 0.5 * self.large_diameter
        return out

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str | None = None) -> ModifiedCircleGridTarget:
        """Validate a ``target.json`` mapping of type ``modified-circle-grid``.

        Raises:
            InputError: a missing or unknown key, a wrong type or value.
        """
        _check_keys(data, "modified-circle-grid", ("type", "rows", "cols", "spacing"),
                    ("diameter", "large_diameter"), source)  # fmt: skip
        rows = _positive_int(data, "rows", 2, source)
        cols = _positive_int(data, "cols", 2, source)
        spacing = _length(data, "spacing", source)
        d = _length(data, "diameter", source) if "diameter" in data else None
        big = _length(data, "large_diameter", source) if "large_diameter" in data else None
        try:
            return ModifiedCircleGridTarget(rows, cols, spacing, d, big)
        except ValueError as exc:
            raise InputError(str(exc), source) from None

    def as_dict(self) -> dict[str, Any]:
        """The ``target.json`` mapping (SPEC §9.2)."""
        return {"type": self.type, "rows": self.rows, "cols": self.cols,
                "spacing": self.spacing, "diameter": self.diameter,
                "large_diameter": self.large_diameter}  # fmt: skip

    @property
    def description(self) -> str:
        """One line for captions and reports."""
        return (f"modified circle grid {self.rows} x {self.cols}, spacing "
                f"{self.spacing * 1e3:.3f} mm, dots {self.diameter * 1e3:.3f} mm, large dot "
                f"{self.large_diameter * 1e3:.3f} mm")  # fmt: skip


#: The circle targets by their ``type``.
CIRCLE_TARGETS = {"circles": CirclesTarget, "modified-circle-grid": ModifiedCircleGridTarget}


# -- the centre of a projected circle -------------------------------------------------------------


def circle_image_centre(
    T_cam_target: np.ndarray, centres: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The centre of the image of each circle, and the image of its centre, in normalised
    (undistorted) coordinates (closed form, see the module doc).

    Args:
        T_cam_target: Pose of {T} in {C}. Shape (4, 4).
        centres: Circle centres (x, y) in the board plane z = 0 of {T}, m. Shape (N, 2).
        radii: Circle radii, m. Shape (N,).

    Returns:
        (ellipse_centre, projected_centre): each (N, 2), normalised coordinates (X/Z, Y/Z).
    """
    T = np.asarray(T_cam_target, float)
    r1, r2, t = T[:3, 0], T[:3, 1], T[:3, 3]
    P = np.asarray(centres, float) @ np.stack([r1, r2]) + t  # (N, 3) centres in {C}
    rho2 = np.asarray(radii, float) ** 2
    Z = P[:, 2]
    num = Z[:, None] * P[:, :2] - rho2[:, None] * (r1[2] * r1[:2] + r2[2] * r2[:2])
    den = Z**2 - rho2 * (r1[2] ** 2 + r2[2] ** 2)
    return num / den[:, None], P[:, :2] / Z[:, None]


def circle_image_ellipse(
    T_cam_target: np.ndarray, centres: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each circle's image as an ellipse {x : (x - e)^T Q (x - e) <= 1} in normalised
    coordinates. Returns (e (N, 2), Q (N, 2, 2))."""
    T = np.asarray(T_cam_target, float)
    H = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])
    c = np.concatenate([np.asarray(centres, float), np.ones((len(centres), 1))], axis=1)
    P = c @ H.T
    hh = np.outer(H[:, 0], H[:, 0]) + np.outer(H[:, 1], H[:, 1])
    dual = P[:, :, None] * P[:, None, :] - np.asarray(radii, float)[:, None, None] ** 2 * hh
    C = np.linalg.inv(dual)
    C = C / C[:, 2:3, 2:3]  # scale: any; fix c33 = 1 for conditioning
    A, b, c33 = C[:, :2, :2], C[:, :2, 2], C[:, 2, 2]
    e = -np.linalg.solve(A, b[..., None])[..., 0]
    k = -np.einsum("ni,ni->n", b, e) - c33  # (x - e)^T A (x - e) = k on the conic
    Q = A / k[:, None, None]
    # The ellipse's sign: a real ellipse has Q positive definite.
    sign = np.sign(Q[:, 0, 0])
    return e, Q * sign[:, None, None]


def _quadrature() -> tuple[np.ndarray, np.ndarray]:
    """Nodes on the unit disc and weights (summing to 1) of the area mean: Gauss-Legendre in
    u = r^2 (the area's measure) times equally spaced angles."""
    u, wu = np.polynomial.legendre.leggauss(_QUAD_RADIAL)
    u, wu = 0.5 * (u + 1.0), 0.5 * wu
    a = 2.0 * math.pi * (np.arange(_QUAD_ANGULAR) + 0.5) / _QUAD_ANGULAR
    r = np.sqrt(u)[:, None]
    nodes = np.stack([r * np.cos(a)[None], r * np.sin(a)[None]], -1).reshape(-1, 2)
    weights = np.repeat(wu, _QUAD_ANGULAR) / _QUAD_ANGULAR
    return nodes, weights


_NODES, _WEIGHTS = _quadrature()


def circle_image_centroid(
    T_cam_target: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Area centroid of each circle's image in pixels, and the pixel of its centre.

    The image is the distorted ellipse; its area centroid is the mean of pi(x) weighted by
    |det D pi(x)| over the undistorted ellipse (pi: distortion then K), by Gauss quadrature
    (exact without distortion: then K e, e from :func:`circle_image_centre`).

    Args:
        T_cam_target: Pose of {T} in {C}. Shape (4, 4).
        K: Camera matrix. Shape (3, 3).
        dist: [k1, k2, p1, p2, k3]. Shape (5,).
        centres: Circle centres in the board plane, m. Shape (N, 2).
        radii: Radii, m. Shape (N,).

    Returns:
        (centroid_px, centre_px): each (N, 2).
    """
    K = np.asarray(K, float)
    dist = np.asarray(dist, float)
    e, Q = circle_image_ellipse(T_cam_target, centres, radii)
    _, projected = circle_image_centre(T_cam_target, centres, radii)
    L = np.linalg.cholesky(np.linalg.inv(Q))  # x = e + L n maps the unit disc onto the ellipse
    x = e[:, None, :] + np.einsum("nij,qj->nqi", L, _NODES)
    d, J = distort(x, dist)
    jac = np.abs(J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]) * _WEIGHTS
    mean = np.einsum("nq,nqi->ni", jac, d) / jac.sum(axis=1)[:, None]
    A = K[:2, :2]
    return mean @ A.T + K[:2, 2], distort(projected, dist)[0] @ A.T + K[:2, 2]


# -- finding the grid ------------------------------------------------------------------------------


@dataclass(frozen=True)
class CircleGridFound:
    """What :meth:`CircleGridFinder.find_grid` measured in one picture.

    Attributes:
        points_px: Each dot's measured position, px (the area centroid of its image,
            corrected to the image of its centre when a camera is given). Shape (M, 2).
        ids: The dots' ids. Shape (M,).
        centroid_px: The area centroids before the correction. Shape (M, 2).
        coarse_px: OpenCV's blob centres, px. Shape (M, 2).
        weight: Each dot's summed darkness sum(w) (~ its image's area in px times its
            contrast). Shape (M,).
        n_blobs: Dark blobs the blob detector found.
        T_cam_target: The pose of the last correction round (None without a camera).
        correction_rounds: PnP + correction rounds done.
    """

    points_px: np.ndarray
    ids: np.ndarray
    centroid_px: np.ndarray
    coarse_px: np.ndarray
    weight: np.ndarray
    n_blobs: int
    T_cam_target: np.ndarray | None = None
    correction_rounds: int = 0


class CircleGridNotFound(Exception):
    """The grid was not found in a picture (the message says why; ``n_blobs``: the dark blobs
    the blob detector found)."""

    def __init__(self, message: str, n_blobs: int = 0) -> None:
        super().__init__(message)
        self.n_blobs = n_blobs


class CircleGridFinder:
    """Finds the dots of a circle target in 8-bit grayscale pictures (see the module doc).

    Args:
        target: A :class:`CirclesTarget` or :class:`ModifiedCircleGridTarget`.
        camera: A :class:`~spherical_calib.vision.camera.Camera` (K, dist): correct each dot
            to the image of its centre by PnP. None: report the area centroids.
        min_area_px, max_area_px: The blob detector's area range, px.
        correction_rounds: PnP + correction rounds at most (stops when the correction moves no
            dot by more than ``tol_px``).
        tol_px: Convergence of the centroid window and of the correction, px.
    """

    def __init__(
        self,
        target: CirclesTarget | ModifiedCircleGridTarget,
        camera: Any = None,
        min_area_px: float = 9.0,
        max_area_px: float = 1e5,
        correction_rounds: int = 4,
        tol_px: float = 1e-4,
    ) -> None:
        self.target = target
        self.camera = camera
        self.correction_rounds = int(correction_rounds)
        self.tol_px = float(tol_px)
        params = cv2.SimpleBlobDetector_Params()
        params.minArea = float(min_area_px)
        params.maxArea = float(max_area_px)
        params.minDistBetweenBlobs = 3.0
        self._blobs = cv2.SimpleBlobDetector_create(params)
        asym = getattr(target, "asymmetric", False)
        self._flags = cv2.CALIB_CB_ASYMMETRIC_GRID if asym else cv2.CALIB_CB_SYMMETRIC_GRID
        self._pattern = (target.cols, target.rows)

    def find(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """The protocol's call: (points_px (M, 2), ids (M,), n_features = the blobs found);
        nothing (M = 0) when the grid is not found."""
        try:
            found = self.find_grid(gray)
        except CircleGridNotFound as exc:
            return np.zeros((0, 2)), np.zeros(0, dtype=int), exc.n_blobs
        return found.points_px, found.ids, found.n_blobs

    def find_grid(self, gray: np.ndarray) -> CircleGridFound:
        """Find the grid, measure every dot, and (with a camera) correct it.

        Raises:
            CircleGridNotFound: OpenCV does not find the grid, the modified grid's large dot
                is not at one of its corners, or the grid is seen mirrored.
        """
        gray = np.ascontiguousarray(gray)
        keypoints = self._blobs.detect(gray)
        n_blobs = len(keypoints)
        t = self.target
        ok, coarse = cv2.findCirclesGrid(gray, self._pattern, flags=self._flags,
                                         blobDetector=self._blobs)  # fmt: skip
        if not ok or coarse is None:
            raise CircleGridNotFound(
                f"circle grid {t.cols} x {t.rows} not found ({n_blobs} dark blobs)", n_blobs
            )
        coarse = np.asarray(coarse, float).reshape(-1, 2)
        # OpenCV's order as ids of its own (cols, rows) grid; the modified grid reorders below.
        grid_ids = np.arange(len(coarse))
        xy_grid = CirclesTarget(t.cols, t.rows, t.spacing, getattr(t, "asymmetric", False),
                                0.5 * t.spacing)._xy()  # fmt: skip
        if isinstance(t, ModifiedCircleGridTarget):
            ids = self._modified_ids(gray, coarse, xy_grid, n_blobs)
        else:
            ids = grid_ids
        xy = t.points[ids, :2]
        radii = t.radii[ids]
        centroid, weight, inside = dot_centroids(gray, coarse, xy, radii, t.spacing)
        if not inside.all():
            centroid, weight, coarse, ids, xy, radii = (
                a[inside] for a in (centroid, weight, coarse, ids, xy, radii))  # fmt: skip
        order = np.argsort(ids)
        centroid, weight, coarse, ids, xy, radii = (
            a[order] for a in (centroid, weight, coarse, ids, xy, radii))  # fmt: skip
        if len(ids) < 4:
            raise CircleGridNotFound("fewer than 4 dots lie wholly inside the picture", n_blobs)
        points = centroid.copy()
        T = None
        rounds = 0
        if self.camera is not None:
            K = np.asarray(self.camera.K, float)
            dist = np.asarray(self.camera.dist, float)
            correction = np.zeros_like(points)
            for rounds in range(1, self.correction_rounds + 1):  # noqa: B007
                T = solve_pnp(xy, points, K, dist, T)
                mean, centre = circle_image_centroid(T, K, dist, xy, radii)
                new = centre - mean
                change = float(np.max(np.abs(new - correction)))
                correction = new
                points = centroid + correction
                if change < self.tol_px:
                    break
            T = solve_pnp(xy, points, K, dist, T)
        return CircleGridFound(points, ids, centroid, coarse, weight, len(keypoints), T, rounds)

    def _modified_ids(self, gray: np.ndarray, coarse: np.ndarray, xy_grid: np.ndarray,
                      n_blobs: int) -> np.ndarray:  # fmt: skip
        """The modified grid's ids of OpenCV's points: the large dot at a corner is id 0, x
        along its row, y up its column as seen from the front (module doc)."""
        t = self.target
        rows, cols = t.rows, t.cols
        G = np.arange(rows * cols).reshape(rows, cols)  # OpenCV's index, [i, j]
        corners = [(0, 0), (0, cols - 1), (rows - 1, 0), (rows - 1, cols - 1)]
        # Every dot's darkness, measured with the small dots' windows (which hold the large
        # dot's inner part only: 4x a small dot's area for the default sizes).
        _, weight, inside = dot_centroids(gray, coarse, xy_grid, np.full(len(coarse),
                                          0.5 * t.diameter), t.spacing)  # fmt: skip
        corner_weight = np.array([weight[G[c]] if inside[G[c]] else 0.0 for c in corners])
        best = int(np.argmax(corner_weight))
        expected = min((t.large_diameter / t.diameter) ** 2, 4.0)
        typical = float(np.median(weight[inside])) if inside.any() else 0.0
        if not corner_weight[best] > math.sqrt(expected) * typical:
            raise CircleGridNotFound(
                f"no large dot at a corner of the {cols} x {rows} circle grid (the corner dots "
                f"are {', '.join(f'{w / typical:.2f}' for w in corner_weight)} times as dark "
                f"as the median dot)", n_blobs
            )  # fmt: skip
        i0, j0 = corners[best]
        di = 1 if i0 == 0 else -1
        dj = 1 if j0 == 0 else -1
        # c along OpenCV's j (cols dots), r along its i; then the handedness seen from the front
        x_dir = coarse[G[i0, j0 + dj]] - coarse[G[i0, j0]]
        y_dir = coarse[G[i0 + di, j0]] - coarse[G[i0, j0]]
        cross = x_dir[0] * y_dir[1] - x_dir[1] * y_dir[0]
        ii, jj = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
        steps_i = np.abs(ii - i0)
        steps_j = np.abs(jj - j0)
        if cross < 0:  # image x right, y down: x to y turns clockwise on screen as seen in front
            r, c = steps_i, steps_j
        elif rows == cols:
            r, c = steps_j, steps_i
        else:
            raise CircleGridNotFound(
                "the modified circle grid is seen mirrored (from its back?)", n_blobs
            )
        ids = np.empty(rows * cols, dtype=int)
        ids[G.ravel()] = (r * cols + c).ravel()
        return ids


def solve_pnp(
    xy: np.ndarray,
    pixels: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    T_start: np.ndarray | None = None,
) -> np.ndarray:
    """The board pose from points of the board plane: IPPE's better solution (or
    ``T_start``) refined by Levenberg-Marquardt with the lens distortion. (N, 2) m, (N, 2) px
    -> (4, 4)."""
    obj = np.ascontiguousarray(np.column_stack([xy, np.zeros(len(xy))]), dtype=np.float64)
    img = np.ascontiguousarray(pixels, dtype=np.float64)
    K = np.ascontiguousarray(K, dtype=np.float64)
    dist = np.ascontiguousarray(dist, dtype=np.float64)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-12)
    if T_start is None:
        _, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
        best = int(np.argmin(np.asarray(errs).ravel()))
        rvec, tvec = rvecs[best], tvecs[best]
    else:
        rvec = cv2.Rodrigues(np.ascontiguousarray(T_start[:3, :3]))[0]
        tvec = T_start[:3, 3].reshape(3, 1).copy()
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec.astype(np.float64),
                                      tvec.astype(np.float64), criteria)  # fmt: skip
    return make_pose(so3_exp(rvec.ravel()), tvec.ravel())


@functools.lru_cache(maxsize=4)
def _offsets(half: int) -> np.ndarray:
    g = np.arange(-half, half + 1)
    return np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)


def dot_centroids(
    gray: np.ndarray,
    start_px: np.ndarray,
    xy: np.ndarray,
    radii: np.ndarray,
    spacing: float,
    max_iterations: int = 20,
    tol_px: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each dot's intensity centroid in an elliptical window that follows it (module doc).

    The window of dot k is {x : |J_k^-1 (x - q_k)| <= rho_k}, J_k the local px-per-metre
    Jacobian of the homography fitted to ``start_px``, rho_k half-way between the dot's edge
    and its nearest neighbour's (in the board plane); the paper's brightness b is a plane
    fitted on the ring rho_k .. 1.25 rho_k (trimmed of dark pixels); w = 1 - I / b.

    Args:
        gray: The picture. Shape (H, W).
        start_px: Initial dot positions (within a fraction of a dot), px. Shape (N, 2).
        xy: The dots' centres in the board plane, m. Shape (N, 2).
        radii: Their radii, m. Shape (N,).
        spacing: The grid's spacing, m (for the neighbours).

    Returns:
        (centroid (N, 2) px, weight (N,) sum of w, inside (N,) whether the window and its ring
        lie inside the picture; where not, the start is returned).
    """
    img = np.asarray(gray, dtype=np.float64)
    h, w = img.shape
    q = np.array(start_px, dtype=float).reshape(-1, 2)
    xy = np.asarray(xy, float)
    radii = np.asarray(radii, float)
    n = len(q)
    # the local scale of the board in the picture, from a homography of the start points
    if n >= 4:
        Hm, _ = cv2.findHomography(xy, q, 0)
    else:
        Hm = None
    if Hm is None:
        scale = np.median(np.linalg.norm(np.diff(q, axis=0), axis=1)) / spacing
        J = np.broadcast_to(np.eye(2) * scale, (n, 2, 2)).copy()
    else:
        ph = np.column_stack([xy, np.ones(n)]) @ Hm.T
        J = (Hm[:2, :2][None] - ph[:, :2, None] / ph[:, 2:3, None] * Hm[2, :2][None, None]) / ph[
            :, 2, None, None
        ]
    # window radius in the board plane: half-way between the dot's edge and the nearest edge of
    # another dot
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) - radii[None, :]
    np.fill_diagonal(d, np.inf)
    clearance = d.min(axis=1)
    rho = 0.5 * (radii + clearance)
    Jinv = np.linalg.inv(J)
    M = np.transpose(Jinv, (0, 2, 1)) @ Jinv / (rho**2)[:, None, None]  # window: rel^T M rel <= 1
    sv = np.linalg.svd(J, compute_uv=False)
    minor = rho * sv[:, 1]  # the window's semi-minor axis, px
    extent = rho * sv[:, 0] * RING  # the ring's outer radius, px
    half = int(math.ceil(extent.max())) + MAX_SHIFT_PX + 1
    off = _offsets(half)  # (P, 2)
    base = np.round(q).astype(np.intp)
    pix = base[:, None, :] + off[None]  # (N, P, 2) integer pixel centres, one patch per dot
    valid = (pix[..., 0] >= 0) & (pix[..., 0] < w) & (pix[..., 1] >= 0) & (pix[..., 1] < h)
    values = img[np.clip(pix[..., 1], 0, h - 1), np.clip(pix[..., 0], 0, w - 1)]
    pix = pix.astype(float)

    def window_radius(centre: np.ndarray) -> np.ndarray:
        dx = pix[..., 0] - centre[:, 0, None]
        dy = pix[..., 1] - centre[:, 1, None]
        r2 = M[:, 0, 0, None] * dx * dx + 2 * M[:, 0, 1, None] * dx * dy + M[:, 1, 1, None] * dy**2
        return np.sqrt(r2)

    start = q.copy()
    nr = window_radius(q)
    ring = valid & (nr > 1.0) & (nr <= RING)
    darkness = 1.0 - values / _paper_plane(values, pix - q[:, None, :], ring)
    weight = np.zeros(n)
    for _ in range(max_iterations):
        # each pixel's share of the window (a ramp one pixel wide across its edge), so that
        # the centroid moves continuously with the window
        nr = window_radius(q)
        share = np.clip(0.5 + (1.0 - nr) * minor[:, None], 0.0, 1.0)
        wgt = share * darkness
        weight = wgt.sum(axis=1)
        good = weight > 0
        c = np.einsum("np,npi->ni", wgt, pix) / np.where(good, weight, 1.0)[:, None]
        c = np.where(good[:, None], c, q)
        step = np.max(np.abs(c - q), axis=1)
        q = c
        if np.all(step < tol_px):
            break
    inside = np.all(valid | (share == 0), axis=1) & (ring.sum(axis=1) >= 8)
    inside &= (np.max(np.abs(q - start), axis=1) <= MAX_SHIFT_PX) & (weight > 0)
    q[~inside] = start[~inside]
    return q, weight, inside


#: The paper's ring around a window, relative to its size.
RING = 1.25
#: Farthest a dot's centroid may lie from its start, px.
MAX_SHIFT_PX = 3


def _paper_plane(values: np.ndarray, rel: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """The paper's brightness over each patch: a plane a + g . rel fitted to the ring's pixels
    by least squares, three times trimmed of pixels darker than 3 sigmas of the fit (a
    neighbouring dot's edge). (N, P) -> (N, P)."""
    use = ring.astype(float)
    X = np.concatenate([np.ones(values.shape + (1,)), rel], axis=-1)  # (N, P, 3)
    for _ in range(3):
        Xw = X * use[..., None]
        A = np.transpose(Xw, (0, 2, 1)) @ X + 1e-9 * np.eye(3)
        rhs = np.transpose(Xw, (0, 2, 1)) @ values[..., None]
        fit = (X @ np.linalg.solve(A, rhs))[..., 0]
        res = (values - fit) * use
        sigma = np.sqrt(np.sum(res**2, axis=1) / np.maximum(use.sum(axis=1) - 3, 1))
        use = (ring & (values - fit > -3.0 * np.maximum(sigma, 0.5)[:, None])).astype(float)
    return np.maximum(fit, 1.0)
