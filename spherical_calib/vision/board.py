"""OpenCV ChArUco boards, the board's exact texture, and printable boards of any target.

:func:`charuco_board` builds (and caches per process) the ``cv2.aruco.CharucoBoard`` of a
:class:`~spherical_calib.vision.target.CharucoTarget`. :class:`BoardTexture` is the board's
printed face as an exact function of the target-frame position (squares and marker cells as
ideal black/white regions), used by the renderer and for printing. :func:`write_board` writes
any target (:class:`~spherical_calib.vision.target.PlanarTarget`) as a PNG (with its resolution
recorded; each pixel black where its centre is inside the target's ``black_outline``) or a
vector PDF whose page is the physical size (the target's ``black_rectangles`` where it is made
of rectangles, else its outline's cycles filled by the non-zero winding rule).
"""

from __future__ import annotations

import functools
import os
import struct
import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.vision.target import CharucoTarget, PlanarTarget

METRES_PER_INCH = 0.0254
POINTS_PER_INCH = 72.0


@functools.lru_cache(maxsize=16)
def charuco_board(target: CharucoTarget) -> cv2.aruco.CharucoBoard:
    """The OpenCV board of ``target`` (cached per process; treat it as read-only)."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, target.dictionary))
    board = cv2.aruco.CharucoBoard(
        (target.squares_x, target.squares_y),
        float(target.square_length),
        float(target.marker_length),
        dictionary,
    )
    board.setLegacyPattern(bool(target.legacy_pattern))
    return board


@dataclass(frozen=True, eq=False)
class BoardTexture:
    """The printed face of a ChArUco board as an exact black/white function of (x, y) in {T}.

    Attributes:
        target: The board.
        square_is_black: Whether square (iy, ix) is black. Shape (squares_y, squares_x).
        square_marker: Index into the marker arrays of the marker in square (iy, ix), or -1.
            Shape (squares_y, squares_x).
        marker_ids: Dictionary id of each marker. Shape (K,).
        marker_origin: Top-left corner (x, y) of each marker in {T}, m. Shape (K, 2).
        marker_cells: Black cells of each marker, border included, indexed [k, row (y), col (x)].
            Shape (K, n + 2, n + 2) for an n x n dictionary with a one-cell border.
    """

    target: CharucoTarget
    square_is_black: np.ndarray
    square_marker: np.ndarray
    marker_ids: np.ndarray
    marker_origin: np.ndarray
    marker_cells: np.ndarray

    @staticmethod
    @functools.lru_cache(maxsize=16)
    def of(target: CharucoTarget) -> BoardTexture:
        """The texture of ``target``, taken from OpenCV's board layout (cached)."""
        board = charuco_board(target)
        dictionary = board.getDictionary()
        obj = np.array(board.getObjPoints(), dtype=float).reshape(-1, 4, 3)
        ids = np.asarray(board.getIds(), dtype=int).ravel()
        s = target.square_length
        cells_per_side = dictionary.markerSize + 2
        square_marker = np.full((target.squares_y, target.squares_x), -1, dtype=int)
        cells = np.empty((len(ids), cells_per_side, cells_per_side), dtype=bool)
        for k, marker_id in enumerate(ids):
            centre = obj[k].mean(axis=0)
            square_marker[int(centre[1] // s), int(centre[0] // s)] = k
            image = cv2.aruco.generateImageMarker(dictionary, int(marker_id), cells_per_side, 1)
            cells[k] = image < 128
        return BoardTexture(
            target=target,
            square_is_black=square_marker < 0,
            square_marker=square_marker,
            marker_ids=ids,
            marker_origin=obj[:, 0, :2].copy(),
            marker_cells=cells,
        )

    def reflectance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whiteness of the board at (x, y) in {T}: 1 white, 0 black, NaN outside the board.

        Args:
            x: x in {T}, m. Any shape.
            y: y in {T}, m. Same shape as x.

        Returns:
            float32 array of the same shape.
        """
        t = self.target
        s = t.square_length
        fx = np.floor(x / s)
        fy = np.floor(y / s)
        inside = (fx >= 0) & (fx < t.squares_x) & (fy >= 0) & (fy < t.squares_y)
        ix = np.where(inside, fx, 0).astype(np.intp)
        iy = np.where(inside, fy, 0).astype(np.intp)
        out = np.where(self.square_is_black[iy, ix], np.float32(0), np.float32(1))
        k = self.square_marker[iy, ix]
        in_marker_square = inside & (k >= 0)
        if np.any(in_marker_square):
            km = k[in_marker_square]
            n = self.marker_cells.shape[1]
            cell = t.marker_length / n
            cx = np.floor((x[in_marker_square] - self.marker_origin[km, 0]) / cell)
            cy = np.floor((y[in_marker_square] - self.marker_origin[km, 1]) / cell)
            in_cell = (cx >= 0) & (cx < n) & (cy >= 0) & (cy < n)
            cxi = np.where(in_cell, cx, 0).astype(np.intp)
            cyi = np.where(in_cell, cy, 0).astype(np.intp)
            black = in_cell & self.marker_cells[km, cyi, cxi]
            sub = out[in_marker_square]
            sub[black] = 0
            out[in_marker_square] = sub
        out[~inside] = np.nan
        return out

    def black_rectangles(self) -> np.ndarray:
        """Every black region as a rectangle [x0, y0, x1, y1] in {T}, m (rows of cells merged
        horizontally). Shape (R, 4)."""
        t = self.target
        s = t.square_length
        rects = []
        for iy, ix in zip(*np.nonzero(self.square_is_black), strict=True):
            rects.append((ix * s, iy * s, (ix + 1) * s, (iy + 1) * s))
        n = self.marker_cells.shape[1]
        cell = t.marker_length / n
        for k in range(len(self.marker_ids)):
            x0, y0 = self.marker_origin[k]
            for row in range(n):
                col = 0
                while col < n:
                    if not self.marker_cells[k, row, col]:
                        col += 1
                        continue
                    start = col
                    while col < n and self.marker_cells[k, row, col]:
                        col += 1
                    rects.append(
                        (x0 + start * cell, y0 + row * cell, x0 + col * cell, y0 + (row + 1) * cell)
                    )
        return np.array(rects, dtype=float)

    def black_outline(self) -> np.ndarray:
        """The boundary of the black regions as directed straight edges [x0, y0, x1, y1] in {T},
        m: the edges between black and white squares and marker cells (collinear runs merged),
        in positive orientation (positive shoelace area in (x, y): the black side of an edge
        (dx, dy) is (-dy, dx)), forming closed cycles. Shape (E, 4)."""
        t = self.target
        s = t.square_length
        edges = [grid_outline(self.square_is_black, 0.0, 0.0, s)]
        cell = t.marker_length / self.marker_cells.shape[1]
        for k in range(len(self.marker_ids)):
            x0, y0 = self.marker_origin[k]
            edges.append(grid_outline(self.marker_cells[k], x0, y0, cell))
        return np.concatenate(edges)


def grid_outline(black: np.ndarray, x0: float, y0: float, cell: float) -> np.ndarray:
    """Directed boundary edges [x0, y0, x1, y1] of the black cells of a grid (cell (r, c) is
    [x0 + c cell, x0 + (c + 1) cell] x [y0 + r cell, ...]), positive orientation, collinear
    runs merged. Shape (E, 4)."""
    b = np.pad(np.asarray(black, dtype=np.int8), 1)
    out = []
    # Vertical lines x = x0 + c cell: black on the right (+1) runs towards -y.
    vertical = b[1:-1, 1:] - b[1:-1, :-1]  # (rows, cols + 1)
    # Horizontal lines y = y0 + r cell: black below (+1) runs towards +x.
    horizontal = b[1:, 1:-1] - b[:-1, 1:-1]  # (rows + 1, cols)
    for line, values in enumerate(vertical.T):
        for start, stop, sign in _runs(values):
            ya, yb = y0 + start * cell, y0 + stop * cell
            x = x0 + line * cell
            out.append((x, yb, x, ya) if sign > 0 else (x, ya, x, yb))
    for line, values in enumerate(horizontal):
        for start, stop, sign in _runs(values):
            xa, xb = x0 + start * cell, x0 + stop * cell
            y = y0 + line * cell
            out.append((xa, y, xb, y) if sign > 0 else (xb, y, xa, y))
    return np.array(out, dtype=float).reshape(-1, 4)


def _runs(values: np.ndarray) -> list[tuple[int, int, int]]:
    """Maximal runs [start, stop) of equal non-zero values: (start, stop, value)."""
    runs = []
    start = 0
    for i in range(1, len(values) + 1):
        if i == len(values) or values[i] != values[start]:
            if values[start] != 0:
                runs.append((start, i, int(values[start])))
            start = i
    return runs


@dataclass(frozen=True)
class BoardImageResult:
    """A printable board written to disk.

    Attributes:
        path: The file written (PNG or PDF).
        page_size_m: Physical page size (width, height), m.
        pixels: Raster size (width, height) for a PNG, None for a PDF.
        dpi: Raster resolution, dots per inch (PNG); None for a PDF (vector).
        pitch_m: The target's pitch (a ChArUco board's square side), m (for checking the print).
        pitch_name: What the pitch is ("square", "spacing", ...).
    """

    path: Path
    page_size_m: tuple[float, float]
    pixels: tuple[int, int] | None
    dpi: float | None
    pitch_m: float
    pitch_name: str = "square"


def board_image(target: PlanarTarget, dpi: float = 600.0, margin: float = 0.005) -> np.ndarray:
    """Raster the target at true scale: white margin around it, each pixel black where its
    centre is inside the target's black regions (:func:`inside_outline`).

    Args:
        target: The target.
        dpi: Resolution, dots per inch.
        margin: White margin around the pattern, m.

    Returns:
        uint8 grayscale image (0 black, 255 white), seen from the front (the board frame {B}:
        x right, y down). Shape (H, W) with W = round((pattern width + 2 margin) * dpi /
        0.0254).
    """
    ppm = dpi / METRES_PER_INCH
    width_m, height_m = target.size
    w = int(round((width_m + 2 * margin) * ppm))
    h = int(round((height_m + 2 * margin) * ppm))
    edges = board_frame_edges(target)
    # Pixel (i, j)'s centre is at ((j + 1/2) / ppm - margin, (i + 1/2) / ppm - margin) in {B}.
    px = (edges + margin) * ppm - 0.5
    black = inside_outline(px, (h, w))
    return np.where(black, 0, 255).astype(np.uint8)


def board_frame_edges(target: PlanarTarget) -> np.ndarray:
    """The target's ``black_outline`` in the board frame {B} (x right, y down seen from the
    front, origin at the pattern's top-left outer corner), positive orientation in {B}: edges
    reversed where {T} -> {B} flips the orientation. Shape (E, 4), m."""
    edges = np.asarray(target.black_outline(), dtype=float).reshape(-1, 4)
    T = target.T_board_target
    A, b = T[:2, :2], T[:2, 3]
    p0 = edges[:, :2] @ A.T + b
    p1 = edges[:, 2:] @ A.T + b
    if np.linalg.det(A) < 0:
        p0, p1 = p1, p0
    return np.concatenate([p0, p1], axis=1)


def inside_outline(edges_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Whether each pixel centre (i, j) (at x = j, y = i) has a positive winding number of the
    directed edges (positive orientation in x-right, y-down coordinates, as
    :meth:`PlanarTarget.black_outline`): the signed count of the edges crossing the
    horizontal ray to its left. Shape ``shape`` bool.

    Args:
        edges_px: [x0, y0, x1, y1] per edge, in pixel coordinates. Shape (E, 4).
        shape: (rows, columns).
    """
    rows, cols = shape
    x0, y0, x1, y1 = np.asarray(edges_px, dtype=float).T
    up = y1 < y0  # in positive orientation (y down) the region's left edge runs up: +1
    ya, yb = np.minimum(y0, y1), np.maximum(y0, y1)
    # Rows whose centre y = i lies in [ya, yb) (half-open: a vertex is counted once).
    first = np.clip(np.ceil(ya), 0, rows).astype(np.intp)
    stop = np.clip(np.ceil(yb), 0, rows).astype(np.intp)
    count = np.maximum(stop - first, 0)
    from spherical_calib.vision.raster import ragged_range

    owner, k = ragged_range(count)
    i = first[owner] + k
    t = (i - y0[owner]) / (y1[owner] - y0[owner])
    x = x0[owner] + t * (x1[owner] - x0[owner])
    # The crossing counts for every centre j > x: from column floor(x) + 1 on.
    j = np.clip(np.floor(x).astype(np.intp) + 1, 0, cols)
    buffer = np.zeros((rows, cols + 1), dtype=np.int64)
    np.add.at(buffer, (i, j), np.where(up[owner], 1, -1))
    return np.cumsum(buffer, axis=1)[:, :cols] > 0


def write_board(
    target: PlanarTarget,
    path: str | os.PathLike,
    dpi: float = 600.0,
    margin: float = 0.005,
) -> BoardImageResult:
    """Write a printable board at true scale, as PNG (raster) or PDF (vector), by extension.

    The PNG records its resolution (pHYs chunk) so that printing at that resolution gives the
    true size. The PDF page is the board plus margins in physical units, with a caption stating
    the target and its sizes (:meth:`PlanarTarget.describe`), and a 10 mm scale bar for checking
    the print.

    Args:
        target: The target (any type).
        path: Output file, ``.png`` or ``.pdf``.
        dpi: PNG resolution, dots per inch (ignored for PDF).
        margin: White margin around the board, m.

    Raises:
        InputError: an unsupported extension, a non-positive dpi or a negative margin.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".png", ".pdf"):
        raise InputError("board output must end in .png or .pdf", str(path))
    if not dpi > 0:
        raise InputError(f"dpi must be positive, got {dpi}")
    if margin < 0:
        raise InputError(f"margin must not be negative, got {margin}")
    if suffix == ".png":
        image = board_image(target, dpi, margin)
        ok, encoded = cv2.imencode(".png", image)
        if not ok:
            raise InputError("could not encode the board image", str(path))
        data = _png_with_resolution(encoded.tobytes(), dpi / METRES_PER_INCH)
        h, w = image.shape
        result = BoardImageResult(
            path,
            (w / dpi * METRES_PER_INCH, h / dpi * METRES_PER_INCH),
            (w, h),
            dpi,
            target.pitch,
            target.pitch_name,
        )
    else:
        data, page = _board_pdf(target, margin)
        result = BoardImageResult(path, page, None, None, target.pitch, target.pitch_name)
    _write_bytes_atomically(data, path)
    return result


def _write_bytes_atomically(data: bytes, path: Path) -> None:
    try:
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".part", dir=path.parent)
    except FileNotFoundError:
        raise InputError("output folder does not exist", str(path)) from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _png_with_resolution(png: bytes, pixels_per_metre: float) -> bytes:
    """Insert a pHYs chunk (pixels per metre) after IHDR in an encoded PNG."""
    ppm = int(round(pixels_per_metre))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    ihdr_end = 8 + 4 + 4 + 13 + 4  # signature, length, type, IHDR data, CRC
    return png[:ihdr_end] + chunk + png[ihdr_end:]


def _board_pdf(target: PlanarTarget, margin: float) -> tuple[bytes, tuple[float, float]]:
    """A one-page vector PDF of the board; returns (bytes, page size (w, h) in m)."""
    pt = POINTS_PER_INCH / METRES_PER_INCH  # points per metre
    width_m, height_m = target.size
    caption_m = 0.016
    page_w = width_m + 2 * margin
    page_w = max(page_w, 0.09)  # room for the caption
    page_h = height_m + 2 * margin + caption_m
    x_off = (page_w - width_m) / 2
    top = page_h - margin  # PDF y grows upwards; the board's y grows downwards.

    def to_pdf(x: float, y: float) -> tuple[float, float]:
        return (x_off + x) * pt, (top - y) * pt

    ops = ["0 g"]
    rects = target.black_rectangles()
    if rects is not None:  # in {B}
        for x0, y0, x1, y1 in rects:
            px, py = to_pdf(x0, y1)
            ops.append(f"{px:.4f} {py:.4f} {(x1 - x0) * pt:.4f} {(y1 - y0) * pt:.4f} re")
        ops.append("f")
    else:
        for cycle in _cycles(board_frame_edges(target)):
            (x, y), rest = cycle[0], cycle[1:]
            ops.append("{:.4f} {:.4f} m".format(*to_pdf(x, y)))
            ops += ["{:.4f} {:.4f} l".format(*to_pdf(x, y)) for x, y in rest]
            ops.append("h")
        ops.append("f")  # the non-zero winding rule: holes are cycles of the other sense
    # 10 mm scale bar and the caption below the board.
    bar_y = (caption_m - 0.004) * pt
    ops.append(f"{x_off * pt:.4f} {bar_y:.4f} {0.010 * pt:.4f} {0.0008 * pt:.4f} re f")
    lines = [*target.describe(), "Print at 100 % (no scaling). The bar above is 10.000 mm."]
    ops.append("BT /F1 6 Tf")
    for i, line in enumerate(lines):
        y = (caption_m - 0.0075 - i * 0.0027) * pt
        text = line.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)")
        ops.append(f"1 0 0 1 {x_off * pt:.4f} {y:.4f} Tm ({text}) Tj")
    ops.append("ET")
    content = "\n".join(ops).encode("ascii")
    objects = [
        b"<< /Type /Catalog /Pages 2 0 R >>",
        b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
        (
            f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {page_w * pt:.4f} {page_h * pt:.4f}] "
            "/Resources << /Font << /F1 5 0 R >> >> /Contents 4 0 R >>"
        ).encode("ascii"),
        b"<< /Length " + str(len(content)).encode() + b" >>\nstream\n" + content + b"\nendstream",
        b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica >>",
    ]
    out = bytearray(b"%PDF-1.4\n")
    offsets = []
    for i, body in enumerate(objects, start=1):
        offsets.append(len(out))
        out += f"{i} 0 obj\n".encode() + body + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objects) + 1}\n0000000000 65535 f \n".encode()
    for off in offsets:
        out += f"{off:010d} 00000 n \n".encode()
    out += (
        f"trailer\n<< /Size {len(objects) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n"
    ).encode()
    return bytes(out), (page_w, page_h)


def _cycles(edges: np.ndarray) -> list[np.ndarray]:
    """Chain directed edges (E, 4) into closed polygons (each (n, 2), its start not repeated):
    each edge is followed by one that starts where it ends (ends matched to 1e-12 m)."""
    key = [tuple(np.round(e, 12)) for e in np.asarray(edges, dtype=float)]
    starts: dict[tuple[float, float], list[int]] = {}
    for k, e in enumerate(key):
        starts.setdefault((e[0], e[1]), []).append(k)
    used = np.zeros(len(key), dtype=bool)
    cycles = []
    for k0 in range(len(key)):
        if used[k0]:
            continue
        cycle, k = [], k0
        while not used[k]:
            used[k] = True
            cycle.append(edges[k, :2])
            candidates = [c for c in starts.get((key[k][2], key[k][3]), []) if not used[c]]
            if not candidates:
                break
            k = candidates[0]
        cycles.append(np.array(cycle))
    return cycles
