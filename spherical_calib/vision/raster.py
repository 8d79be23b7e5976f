"""Exact area coverage of polygons on a pixel grid, and clipping of closed edge sets (numpy).

The renderer's forward rasteriser (:mod:`spherical_calib.vision.render`). A region is given by
its boundary: a set of directed straight edges forming closed cycles, each with a weight, in
positive orientation (positive shoelace area: the region lies on the side (-dy, dx) of an edge
(dx, dy); in x-right, y-down image coordinates a rectangle's left edge runs up). The weighted
winding number ``w(p)`` (the sum of the weights of the cycles around p) is what
:func:`edge_coverage` integrates over each cell, exactly.

The accumulation-buffer method of font rasterisers: the winding number at a point is the
signed count of the edges crossing the horizontal ray to its left, so a straight piece of edge
inside one cell, going by dy in y at mean x ``x_m`` (relative to the cell's left side, in
[0, 1]), adds ``-dy (1 - x_m)`` (times its weight: the trapezoid between it and the cell's
right side) to that cell and ``-dy`` to every cell right of it in the row. Writing
``-dy (1 - x_m)`` to the cell and ``-dy x_m`` to its right neighbour and summing the buffer
along each row gives every cell's integral of ``w``: interior cells get exact constants, cut
cells the exact area of the straight pieces through them (no sampling). Every edge is split
at the integer rows it crosses, then each row piece at the integer columns, by ragged ranges
(no sort, no Python loop).
Horizontal edges add nothing and are dropped. Edges above or below the grid are cut off; parts
left of it are moved onto its left side (they still count for every cell right of them), parts
right of it are dropped: the grid may be a window of a larger scene.

:func:`clip_edges` intersects such a region with half-planes (the part of a board in front of
the camera): each edge is cut, and the cut region is closed again along the clip line, where
the winding number between consecutive crossings is the running sum of the crossings' weights.
"""

from __future__ import annotations

import numpy as np


def edge_coverage(
    x0: np.ndarray,
    y0: np.ndarray,
    x1: np.ndarray,
    y1: np.ndarray,
    weight: np.ndarray | float,
    shape: tuple[int, int],
    base: float = 0.0,
) -> np.ndarray:
    """The integral of the weighted winding number over every cell of a grid, plus ``base``.

    Cell (i, j) is the unit square [j, j + 1] x [i, i + 1] (x along columns, y along rows).

    Args:
        x0, y0: Start points of the edges, cells. Shape (N,).
        x1, y1: End points. Shape (N,).
        weight: Weight of each edge (its region's value). Shape (N,) or scalar.
        shape: (rows, columns) of the grid.
        base: Value of a cell outside every region.

    Returns:
        base + the sum over regions of weight x covered area of each cell (exact up to
        rounding, ~1e-13 of the weights). float64, shape ``shape``.
    """
    rows, cols = shape
    x0, y0, x1, y1 = (np.asarray(a, dtype=np.float64).ravel() for a in (x0, y0, x1, y1))
    w = np.broadcast_to(np.asarray(weight, dtype=np.float64), x0.shape)
    # Orient every edge downwards (ya < yb); the sign goes into the weight.
    down = y1 > y0
    keep = (y1 != y0) & (np.maximum(y0, y1) > 0) & (np.minimum(y0, y1) < rows)
    keep &= np.minimum(x0, x1) < cols
    down, x0, y0, x1, y1, w = (a[keep] for a in (down, x0, y0, x1, y1, w))
    xa = np.where(down, x0, x1)
    ya = np.where(down, y0, y1)
    xb = np.where(down, x1, x0)
    yb = np.where(down, y1, y0)
    w = np.where(down, -w, w)  # a downward edge lowers the winding number to its right
    slope = (xb - xa) / (yb - ya)  # dx / dy
    # Clip to 0 <= y <= rows.
    top = np.maximum(ya, 0.0)
    bottom = np.minimum(yb, float(rows))
    xa = np.where(top > ya, xa + (top - ya) * slope, xa)
    xb = np.where(bottom < yb, xa + (bottom - top) * slope, xb)
    ya, yb = top, bottom

    # Split at the integer rows: piece k of an edge spans [max(ya, r), min(yb, r + 1)].
    first_row = np.floor(ya)
    n_rows = np.maximum(np.ceil(yb) - first_row, 1).astype(np.intp)
    owner, k = ragged_range(n_rows)
    row = first_row[owner] + k
    last = k == n_rows[owner] - 1
    py0 = np.where(k == 0, ya[owner], row)
    py1 = np.where(last, yb[owner], row + 1.0)
    px0 = np.where(k == 0, xa[owner], xa[owner] + (py0 - ya[owner]) * slope[owner])
    px1 = np.where(last, xb[owner], xa[owner] + (py1 - ya[owner]) * slope[owner])
    pw = w[owner]
    nonempty = py1 > py0
    row, py0, py1, px0, px1, pw = (a[nonempty] for a in (row, py0, py1, px0, px1, pw))

    # Split each row piece at the integer columns inside [0, cols] (increasing x order).
    left = np.minimum(px0, px1)
    right = np.maximum(px0, px1)
    y_left = np.where(px0 <= px1, py0, py1)
    y_right = np.where(px0 <= px1, py1, py0)
    c_first = np.maximum(np.floor(left) + 1.0, 0.0)  # first integer column > left
    c_last = np.minimum(np.ceil(right) - 1.0, float(cols))  # last integer column < right
    n_cuts = np.maximum(c_last - c_first + 1.0, 0.0).astype(np.intp)
    owner, k = ragged_range(n_cuts + 1)
    n_own = n_cuts[owner]
    cut_lo = c_first[owner] + k - 1.0  # the cut at the start of sub-piece k (k >= 1)
    cut_hi = c_first[owner] + k  # the cut at its end (k < n_cuts)
    dydx = np.divide(y_right - y_left, right - left, out=np.zeros_like(left), where=n_cuts > 0)
    sx0 = np.where(k == 0, left[owner], cut_lo)
    sx1 = np.where(k == n_own, right[owner], cut_hi)
    sy0 = np.where(k == 0, y_left[owner], y_left[owner] + (sx0 - left[owner]) * dydx[owner])
    sy1 = np.where(k == n_own, y_right[owner], y_left[owner] + (sx1 - left[owner]) * dydx[owner])
    dy = np.abs(sy1 - sy0) * pw[owner]
    sx0 = np.clip(sx0, 0.0, float(cols))
    sx1 = np.clip(sx1, 0.0, float(cols))
    mid = 0.5 * (sx0 + sx1)
    col = np.minimum(np.floor(mid), float(cols))
    frac = mid - col
    index = (row[owner] * (cols + 2) + col).astype(np.intp)
    right_part = dy * frac
    acc = np.bincount(np.concatenate([index, index + 1, np.arange(rows) * (cols + 2)]),
                      np.concatenate([dy - right_part, right_part, np.full(rows, base)]),
                      minlength=rows * (cols + 2)).reshape(rows, cols + 2)  # fmt: skip
    np.cumsum(acc, axis=1, out=acc)
    return acc[:, :cols]


def ragged_range(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(owner, k) for the concatenation of range(counts[i]) over i. Shapes (sum(counts),)."""
    counts = np.asarray(counts, dtype=np.intp)
    owner = np.repeat(np.arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    return owner, np.arange(len(owner)) - starts[owner]


def clip_edges(
    p0: np.ndarray, p1: np.ndarray, weight: np.ndarray, planes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intersect a region given by weighted closed edge cycles with half-planes.

    Args:
        p0, p1: Start and end points of the edges (positive orientation). Shape (N, 2).
        weight: Weight of each edge. Shape (N,).
        planes: Half-planes (a, b, c): the kept side is a x + b y + c >= 0. Shape (P, 3).

    Returns:
        (p0, p1, weight) of the clipped region's edges: the kept parts of the edges and new
        edges along the clip lines (closed cycles again). Shapes (M, 2), (M, 2), (M,).
    """
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    weight = np.asarray(weight, dtype=np.float64)
    for a, b, c in np.asarray(planes, dtype=np.float64):
        f0 = p0 @ np.array([a, b]) + c
        f1 = p1 @ np.array([a, b]) + c
        if np.all(f0 >= 0) and np.all(f1 >= 0):
            continue
        in0, in1 = f0 >= 0, f1 >= 0
        cross = in0 != in1
        t = np.divide(f0, f0 - f1, out=np.zeros_like(f0), where=cross)
        q = p0 + t[:, None] * (p1 - p0)
        leaving = cross & in0
        new0 = np.where((cross & ~in0)[:, None], q, p0)
        new1 = np.where(leaving[:, None], q, p1)
        kept = (in0 | in1) & np.any(new0 != new1, axis=1)
        # Close the region along the line: between consecutive crossings (sorted along the
        # line direction (-b, a)) the winding number is the running sum of the crossings'
        # weights (+ leaving, - entering); an edge in the direction (-b, a) carries it.
        qs = q[cross]
        flow = np.where(leaving[cross], weight[cross], -weight[cross])
        order = np.argsort(qs @ np.array([-b, a]), kind="stable")
        qs, flow = qs[order], np.cumsum(flow[order])
        closing = np.abs(flow[:-1]) > 1e-12 * max(1.0, float(np.abs(weight).max()))
        p0 = np.concatenate([new0[kept], qs[:-1][closing]])
        p1 = np.concatenate([new1[kept], qs[1:][closing]])
        weight = np.concatenate([weight[kept], flow[:-1][closing]])
    return p0, p1, weight
