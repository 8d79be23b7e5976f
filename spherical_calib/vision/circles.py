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

**Where a dot is** (:class:`~spherical_calib.vision.circle_finder.CircleGridFinder`).
``cv2.findCirclesGrid`` (a blob detector for dark blobs) finds the grid and OpenCV's order; its
blob centres come from thresholded contours (on the renderer's pictures 0.012-0.03 px per axis
from the truth, besides the perspective bias below). Each dot is then measured by its intensity
centroid in a window: ``w = 1 - I / b`` over the pixels of an ellipse around it (the dot's
image stretched by the grid's local scale: the dot and 2.5 px all round, at most half-way to
the nearest other dot's edge; each pixel weighted by its share of the window, so the centroid
moves continuously with it), with b the paper's brightness fitted as a plane on a 4 px ring
outside the window (trimmed of dark pixels). Blur (a symmetric PSF) and the pixel box do not
move a centroid, and a window centred on a point-symmetric image cuts its blurred edge
symmetrically, so this measures the *area centroid of the dot's image*; the window is
re-centred until it stops moving. A wider window only adds the background's noise (6 rendered
placements per type: a 5 px margin gave 0.0062-0.0087 px per axis, 2.5 px 0.0042-0.0052).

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

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from factors.camera import distort
from spherical_calib.exceptions import InputError
from spherical_calib.vision.target import (
    PlanarTarget,
    check_keys,
    positive_int,
    positive_length,
    register_target,
)

#: Sides of the regular polygon that draws a dot (its area made the circle's).
DOT_POLYGON_SIDES = 256
#: Quadrature of :func:`circle_image_centroid`: Gauss-Legendre nodes in r^2, angles.
_QUAD_RADIAL, _QUAD_ANGULAR = 5, 24


# -- the targets ----------------------------------------------------------------------------------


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


class _CircleGrid(PlanarTarget):
    """What the circle targets share (their geometry from :meth:`_xy` and :attr:`radii`)."""

    type: ClassVar[str]
    #: Which side of the board plane the printed face looks into: -1 for z < 0 (the camera
    #: that sees the print is at negative z in {T}), +1 for z > 0.
    front_z: ClassVar[int]
    point_name: ClassVar[str] = "dots"
    pitch_name: ClassVar[str] = "spacing"
    #: The corrected dots' noise per image axis on the renderer's pictures (0.0044-0.0052 px
    #: over 30 placements per type, ``benchmarks/circle_bias.py``), px.
    nominal_sigma_px: ClassVar[float | None] = 0.005
    LENGTH_FIELDS: ClassVar[tuple[str, ...]]

    @property
    def point_ids(self) -> np.ndarray:
        """Point ids 0 .. N - 1. Shape (N,)."""
        return np.arange(self.rows * self.cols)

    @property
    def points(self) -> np.ndarray:
        """Dot centres p_target in {T}, m, indexed by id. Shape (N, 3)."""
        xy = self._xy()
        out = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
        out.setflags(write=False)
        return out

    @property
    def pitch(self) -> float:
        """The spacing, m (the unit of the renderer's paper margin)."""
        return self.spacing

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """The printed pattern's bounding box [x0, y0, x1, y1] in {T}: the dots' outer edges,
        m."""
        xy, r = self._xy(), self.radii[:, None]
        lo, hi = (xy - r).min(axis=0), (xy + r).max(axis=0)
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    def black_outline(self) -> np.ndarray:
        """The dots as directed edges [x0, y0, x1, y1] in {T}, m: regular polygons of
        :data:`DOT_POLYGON_SIDES` sides with the circles' areas (their centroids the circles'
        centres), positive orientation, closed cycles. Shape (N sides, 4)."""
        return dot_polygons(self._xy(), self.radii)

    def finder(self, options: Any = None, camera: Any = None) -> Any:
        """A :class:`~spherical_calib.vision.circle_finder.CircleGridFinder` (``camera``:
        correct each dot to the image of its centre; without it, the dots' area centroids)."""
        from spherical_calib.vision.circle_finder import CircleGridFinder

        return CircleGridFinder(self, camera)

    def centred_points(
        self, camera: Any, ids: np.ndarray, points_px: np.ndarray, T_cam_target: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The finder's points (the dots' area centroids) moved to the images of the dots'
        centres, with the pose they give: PnP and the correction in turn from
        ``T_cam_target`` (see :func:`~spherical_calib.vision.circle_finder.centre_points`).
        Returns (points_px (M, 2), T_cam_target (4, 4))."""
        from spherical_calib.vision.circle_finder import centre_points

        ids = np.asarray(ids, int)
        return centre_points(camera, self.points[ids, :2], self.radii[ids], points_px,
                             T_cam_target)  # fmt: skip


@register_target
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
    not_found: ClassVar[str] = "the circle grid was not found"
    LENGTH_FIELDS: ClassVar[tuple[str, ...]] = ("spacing", "diameter")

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
        check_keys(data, ("type", "cols", "rows", "spacing"), ("asymmetric", "diameter"), source)
        cols = positive_int(data, "cols", 2, source)
        rows = positive_int(data, "rows", 2, source)
        spacing = positive_length(data, "spacing", source)
        asym = data.get("asymmetric", False)
        if not isinstance(asym, bool):
            raise InputError(f"asymmetric must be true or false, got {asym!r}", source)
        diameter = positive_length(data, "diameter", source) if "diameter" in data else None
        try:
            return CirclesTarget(cols, rows, spacing, asym, diameter)
        except ValueError as exc:
            raise InputError(str(exc), source) from None

    def as_dict(self) -> dict[str, Any]:
        """The ``target.json`` mapping (SPEC §9.2)."""
        return {"type": self.type, "cols": self.cols, "rows": self.rows,
                "spacing": self.spacing, "asymmetric": self.asymmetric,
                "diameter": self.diameter}  # fmt: skip

    def describe(self) -> list[str]:
        """The printed board's caption."""
        kind = "asymmetric" if self.asymmetric else "symmetric"
        w, h = self.size
        return [f"OpenCV {kind} circle grid, {self.cols} x {self.rows} (cols x rows)",
                f"spacing {self.spacing * 1e3:.3f} mm, dots {self.diameter * 1e3:.3f} mm; "
                f"pattern {w * 1e3:.3f} x {h * 1e3:.3f} mm"]  # fmt: skip


@register_target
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
    not_found: ClassVar[str] = "the modified circle grid was not found"
    LENGTH_FIELDS: ClassVar[tuple[str, ...]] = ("spacing", "diameter", "large_diameter")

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
        check_keys(data, ("type", "rows", "cols", "spacing"), ("diameter", "large_diameter"),
                   source)  # fmt: skip
        rows = positive_int(data, "rows", 2, source)
        cols = positive_int(data, "cols", 2, source)
        spacing = positive_length(data, "spacing", source)
        d = positive_length(data, "diameter", source) if "diameter" in data else None
        big = positive_length(data, "large_diameter", source) if "large_diameter" in data else None
        try:
            return ModifiedCircleGridTarget(rows, cols, spacing, d, big)
        except ValueError as exc:
            raise InputError(str(exc), source) from None

    def as_dict(self) -> dict[str, Any]:
        """The ``target.json`` mapping (SPEC §9.2)."""
        return {"type": self.type, "rows": self.rows, "cols": self.cols,
                "spacing": self.spacing, "diameter": self.diameter,
                "large_diameter": self.large_diameter}  # fmt: skip

    def describe(self) -> list[str]:
        """The printed board's caption."""
        w, h = self.size
        return [f"modified circle grid (ros-industrial), {self.rows} x {self.cols} (rows x cols)",
                f"spacing {self.spacing * 1e3:.3f} mm, dots {self.diameter * 1e3:.3f} mm, large "
                f"dot {self.large_diameter * 1e3:.3f} mm; pattern {w * 1e3:.3f} x "
                f"{h * 1e3:.3f} mm"]  # fmt: skip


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
