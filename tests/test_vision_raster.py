"""The exact-coverage rasteriser against closed forms and an independent polygon clipper."""

from __future__ import annotations

import numpy as np
import pytest

from spherical_calib.vision.board import BoardTexture
from spherical_calib.vision.raster import clip_edges, edge_coverage
from spherical_calib.vision.target import CharucoTarget


def polygon_edges(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p0, p1) of the closed polygon through ``vertices`` (N, 2)."""
    v = np.asarray(vertices, dtype=float)
    return v, np.roll(v, -1, axis=0)


def coverage(vertices: np.ndarray, shape: tuple[int, int], weight: float = 1.0) -> np.ndarray:
    p0, p1 = polygon_edges(vertices)
    return edge_coverage(p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1], weight, shape)


def shoelace(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) / 2)


def clip_polygon(v: list, a: float, b: float, c: float) -> list:
    """Sutherland-Hodgman: the part of a closed polygon where a x + b y + c >= 0."""
    out = []
    for i, p in enumerate(v):
        q = v[(i + 1) % len(v)]
        fp, fq = a * p[0] + b * p[1] + c, a * q[0] + b * q[1] + c
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def cell_areas(vertices: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Signed area of the polygon inside each cell, by clipping it against the cell's four
    sides one cell at a time (an independent, slow reference)."""
    out = np.zeros(shape)
    sign = np.sign(shoelace(vertices))
    for i in range(shape[0]):
        for j in range(shape[1]):
            v = [tuple(p) for p in vertices]
            for plane in ((1, 0, -j), (-1, 0, j + 1), (0, 1, -i), (0, -1, i + 1)):
                v = clip_polygon(v, *plane)
                if not v:
                    break
            if len(v) >= 3:
                out[i, j] = sign * abs(shoelace(np.array(v)))
    return out


def interval_overlap(a0: float, a1: float, n: int) -> np.ndarray:
    """Length of [a0, a1] inside each unit interval [k, k + 1], k = 0 .. n - 1."""
    k = np.arange(n)
    return np.clip(np.minimum(a1, k + 1) - np.maximum(a0, k), 0.0, None)


def test_rectangle_coverage_is_the_product_of_overlaps():
    """An axis-aligned rectangle at sub-cell offsets, inside, across and beyond each side of
    the grid: each cell's coverage is the product of the 1-D overlaps, to rounding."""
    rng = np.random.default_rng(1)
    shape = (9, 12)
    for _ in range(30):
        x0, x1 = np.sort(rng.uniform(-4, 16, 2))
        y0, y1 = np.sort(rng.uniform(-4, 13, 2))
        rect = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])  # positive orientation
        expected = np.outer(interval_overlap(y0, y1, 9), interval_overlap(x0, x1, 12))
        np.testing.assert_allclose(coverage(rect, shape), expected, atol=1e-12)
        np.testing.assert_allclose(coverage(rect[::-1], shape, 2.5), -2.5 * expected, atol=1e-12)


def test_half_plane_coverage_has_the_closed_form():
    """The half-plane above the line y = m x + c (as a polygon far beyond the grid): the
    covered area of cell [j, j + 1] x [i, i + 1] is the integral over x of
    clamp(i + 1 - (m x + c), 0, 1), in closed form (G(z) = z^2 / 2 on [0, 1], z - 1/2 above)."""

    def G(z):
        return np.where(z <= 0, 0.0, np.where(z >= 1, z - 0.5, 0.5 * z * z))

    rng = np.random.default_rng(2)
    shape = (10, 14)
    i, j = np.indices(shape, dtype=float)
    for m in [*rng.uniform(-3, 3, 12), 1e-3, -2e-4, 40.0]:
        c = rng.uniform(2, 8) - m * 7
        far = 1e4
        left, right = -far, 14 + far
        poly = np.array([[left, -far], [left, m * left + c], [right, m * right + c],
                         [right, -far]])  # fmt: skip
        # Above the line (smaller y) in positive orientation: down the left, ...
        poly = poly[::-1] if shoelace(poly) < 0 else poly
        expected = (G(i + 1 - (m * j + c)) - G(i + 1 - (m * (j + 1) + c))) / m
        expected = np.clip(expected, 0.0, 1.0)
        np.testing.assert_allclose(1.0 - coverage(poly, shape), expected, atol=2e-10)


def test_triangle_coverage_matches_polygon_clipping():
    """Random triangles of both orientations, some crossing the grid's sides: each cell's
    signed area equals the clipped triangle's shoelace area, and the total is the triangle's
    area (when it lies inside)."""
    rng = np.random.default_rng(3)
    shape = (7, 8)
    for k in range(25):
        tri = rng.uniform([-2, -2], [10, 9], (3, 2)) if k % 3 else rng.uniform(0, 7, (3, 2))
        np.testing.assert_allclose(coverage(tri, shape), cell_areas(tri, shape), atol=1e-11)
        if np.all((tri >= 0) & (tri <= [8, 7])):
            assert coverage(tri, shape).sum() == pytest.approx(shoelace(tri), abs=1e-11)


def test_clipping_keeps_the_weighted_region_inside_the_half_planes():
    """Two overlapping polygons with different weights, cut by random half-planes: the
    coverage of the clipped edge set is that of each polygon clipped on its own (closed
    Sutherland-Hodgman) and rasterised."""
    rng = np.random.default_rng(4)
    shape = (12, 12)
    square = np.array([[1.0, 1.0], [9.0, 1.0], [9.0, 9.0], [1.0, 9.0]])
    for _ in range(20):
        tri = rng.uniform(0, 12, (3, 2))
        planes = []
        for _ in range(rng.integers(1, 4)):
            normal = rng.normal(size=2)
            point = rng.uniform(2, 10, 2)
            planes.append((normal[0], normal[1], -normal @ point))
        p0a, p1a = polygon_edges(square)
        p0b, p1b = polygon_edges(tri)
        weights = np.r_[np.full(4, 2.0), np.full(3, -1.5)]
        p0, p1, w = clip_edges(np.r_[p0a, p0b], np.r_[p1a, p1b], weights, np.array(planes))
        got = edge_coverage(p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1], w, shape)
        expected = np.zeros(shape)
        for poly, weight in ((square, 2.0), (tri, -1.5)):
            v = [tuple(p) for p in poly]
            for plane in planes:
                v = clip_polygon(v, *plane) if v else v
            if len(v) >= 3:
                expected += coverage(np.array(v), shape, weight)
        np.testing.assert_allclose(got, expected, atol=1e-10)


def test_black_outline_is_the_black_texture():
    """The board's black outline covers each cell of a fine grid exactly as much as the
    black rectangles (rasterised one by one) do, and cells far from an edge as the texture
    says (BoardTexture.reflectance at their centre)."""
    target = CharucoTarget(5, 4, 0.004, 0.003, "DICT_4X4_50")
    texture = BoardTexture.of(target)
    scale = 1 / 0.0002  # cells per metre: 0.2 mm cells
    shape = (int(target.size[1] * scale) + 2, int(target.size[0] * scale) + 2)
    e = texture.black_outline() * scale + 1.0
    got = edge_coverage(e[:, 0], e[:, 1], e[:, 2], e[:, 3], 1.0, shape)
    expected = np.zeros(shape)
    for x0, y0, x1, y1 in texture.black_rectangles() * scale + 1.0:
        expected += coverage(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), shape)
    np.testing.assert_allclose(got, expected, atol=1e-9)
    i, j = np.indices(shape)
    refl = texture.reflectance((j + 0.5 - 1.0) / scale, (i + 0.5 - 1.0) / scale)
    solid = (got < 1e-9) | (got > 1 - 1e-9)
    assert solid.mean() > 0.5
    np.testing.assert_array_equal(got[solid & ~np.isnan(refl)] > 0.5,
                                  refl[solid & ~np.isnan(refl)] == 0)  # fmt: skip
