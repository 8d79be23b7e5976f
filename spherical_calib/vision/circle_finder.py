"""The finder of the circle-grid targets (OpenCV): the grid, each dot's centroid, and the
correction to the image of its centre (the method: :mod:`spherical_calib.vision.circles`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.vision.circles import (
    CirclesTarget,
    ModifiedCircleGridTarget,
    circle_image_centroid,
)
from spherical_calib.vision.target import TargetNotFound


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
        n_blobs: The dots of the grid OpenCV found (all of them; a failure counts every dark
            blob in :class:`CircleGridNotFound`).
        T_cam_target: The pose from the corrected points (None without a camera).
    """

    points_px: np.ndarray
    ids: np.ndarray
    centroid_px: np.ndarray
    coarse_px: np.ndarray
    weight: np.ndarray
    n_blobs: int
    T_cam_target: np.ndarray | None = None


class CircleGridNotFound(TargetNotFound):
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
        min_area_px, max_area_px: The blob detector's area range, px (a larger maximum lets
            the paper's dark surroundings in at the high thresholds, and OpenCV's grid finder
            then failed on a quarter of tilted 7 x 5 grids).
        correction_rounds: PnP + correction rounds at most (stops when the correction moves no
            dot by more than ``tol_px``).
        tol_px: Convergence of the centroid window and of the correction, px.
    """

    def __init__(
        self,
        target: CirclesTarget | ModifiedCircleGridTarget,
        camera: Any = None,
        min_area_px: float = 9.0,
        max_area_px: float = 20000.0,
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
        """The protocol's call: (points_px (M, 2), ids (M,), n_features = 1, the grid).

        Raises:
            CircleGridNotFound: (a :class:`~spherical_calib.vision.target.TargetNotFound`)
                why the grid is not in the picture.
        """
        found = self.find_grid(gray)
        return found.points_px, found.ids, 1

    def find_grid(self, gray: np.ndarray) -> CircleGridFound:
        """Find the grid, measure every dot, and (with a camera) correct it.

        Raises:
            CircleGridNotFound: OpenCV does not find the grid, the modified grid's large dot
                is not at one of its corners, or the grid is seen mirrored.
        """
        gray = np.ascontiguousarray(gray)
        t = self.target
        ok, coarse = cv2.findCirclesGrid(gray, self._pattern, flags=self._flags,
                                         blobDetector=self._blobs)  # fmt: skip
        if not ok or coarse is None:
            n_blobs = len(self._blobs.detect(gray))  # for the message only
            raise CircleGridNotFound(
                f"circle grid {t.cols} x {t.rows} not found ({n_blobs} dark blobs)", n_blobs
            )
        coarse = np.asarray(coarse, float).reshape(-1, 2)
        n_blobs = len(coarse)  # (the blobs of the grid; all of them are counted on a failure)
        # OpenCV's order as ids of its own (cols, rows) grid; the modified grid reorders below.
        grid_ids = np.arange(len(coarse))
        xy_grid = CirclesTarget(t.cols, t.rows, t.spacing, getattr(t, "asymmetric", False),
                                0.5 * t.spacing)._xy()  # fmt: skip
        if isinstance(t, ModifiedCircleGridTarget):
            ids = self._modified_ids(gray, coarse, xy_grid, n_blobs)
        elif not getattr(t, "asymmetric", False):
            ids = grid_ids[_front_handed(coarse, t.rows, t.cols)]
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
        points, T = centroid, None
        if self.camera is not None:
            T = solve_pnp(xy, centroid, self.camera.K, self.camera.dist)
            points, T = centre_points(self.camera, xy, radii, centroid, T, self.correction_rounds,
                                      self.tol_px)  # fmt: skip
        return CircleGridFound(points, ids, centroid, coarse, weight, n_blobs, T)

    def _modified_ids(self, gray: np.ndarray, coarse: np.ndarray, xy_grid: np.ndarray,
                      n_blobs: int) -> np.ndarray:  # fmt: skip
        """The modified grid's ids of OpenCV's points: the large dot at a corner is id 0, x
        along its row, y up its column as seen from the front (module doc)."""
        t = self.target
        rows, cols = t.rows, t.cols
        G = np.arange(rows * cols).reshape(rows, cols)  # OpenCV's index, [i, j]
        corners = [(0, 0), (0, cols - 1), (rows - 1, 0), (rows - 1, cols - 1)]
        # The corner dots' darkness, measured in windows for the large dot, and a few others'.
        k = np.array([G[c] for c in corners])
        others = np.setdiff1d(np.arange(len(coarse)), k)[:: max(1, (len(coarse) - 4) // 12)]
        radii = np.full(len(coarse), 0.5 * t.diameter)
        radii[k] = 0.5 * t.large_diameter
        _, weight, inside = dot_centroids(gray, coarse, xy_grid, radii, t.spacing,
                                          subset=np.concatenate([k, others]))  # fmt: skip
        corner_weight = np.where(inside[:4], weight[:4], 0.0)
        weight, inside = weight[4:], inside[4:]
        best = int(np.argmax(corner_weight))
        expected = (t.large_diameter / t.diameter) ** 2
        typical = float(np.median(weight[inside])) if inside.any() else math.nan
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


def _front_handed(coarse: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """OpenCV's symmetric grid order made that of a print seen from the front: x along a row
    then y down a column turn clockwise on screen (x right, y down: a positive cross product);
    findCirclesGrid returns either handedness, and the mirrored one has no pose in front of
    the print. Returns the permutation of OpenCV's points, (rows cols,)."""
    index = np.arange(rows * cols).reshape(rows, cols)
    x_dir = coarse[index[0, -1]] - coarse[index[0, 0]]
    y_dir = coarse[index[-1, 0]] - coarse[index[0, 0]]
    if x_dir[0] * y_dir[1] - x_dir[1] * y_dir[0] < 0:
        index = index[::-1]  # the rows in the other order
    return index.ravel()


def centre_points(
    camera: Any,
    xy: np.ndarray,
    radii: np.ndarray,
    centroid_px: np.ndarray,
    T_cam_target: np.ndarray,
    rounds: int = 4,
    tol_px: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Move the dots' area centroids to the images of their centres (the module doc of
    :mod:`spherical_calib.vision.circles`): at the pose, each centroid is moved by (pixel of the
    centre - area centroid of the image of the disc); PnP on the moved points; again until the
    correction changes by less than ``tol_px`` (or ``rounds`` times).

    Args:
        camera: The camera (``K``, ``dist``).
        xy: The dots' centres in the board plane, m. Shape (M, 2).
        radii: Their radii, m. Shape (M,).
        centroid_px: Their measured area centroids, px. Shape (M, 2).
        T_cam_target: A pose to start from (PnP on the centroids). Shape (4, 4).

    Returns:
        (points_px (M, 2), T_cam_target (4, 4)): the corrected points and their PnP pose.
    """
    K, dist = np.asarray(camera.K, float), np.asarray(camera.dist, float)
    T = np.asarray(T_cam_target, float)
    correction = np.zeros_like(centroid_px)
    for _ in range(rounds):
        mean, centre = circle_image_centroid(T, K, dist, xy, radii)
        change = float(np.max(np.abs(centre - mean - correction)))
        correction = centre - mean
        T = solve_pnp(xy, centroid_px + correction, K, dist, T)
        if change < tol_px:
            break
    return centroid_px + correction, T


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


#: The window's margin around the dot, px, and the width of the paper's ring outside it, px.
WINDOW_MARGIN_PX = 2.5
RING_PX = 4.0
#: Farthest a dot's centroid may lie from its start, px.
MAX_SHIFT_PX = 3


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
    window_margin_px: float = WINDOW_MARGIN_PX,
    subset: np.ndarray | None = None,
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
        subset: Indices of the dots to measure (default all); the results are theirs.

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
    Jinv = np.linalg.inv(J)
    sv = np.linalg.svd(J, compute_uv=False)  # px per m, largest and smallest
    # The window: the dot and WINDOW_MARGIN_PX more all round (its blurred edge), at most
    # half-way to the nearest other dot's edge; the ring RING_PX wide outside it, short of that
    # edge by a pixel.
    rho = np.minimum(radii + window_margin_px / sv[:, 1], 0.5 * (radii + clearance))
    ring_out = np.minimum(rho + RING_PX / sv[:, 1], clearance - 1.0 / sv[:, 1])
    ring_out = np.maximum(ring_out, rho + 1.0 / sv[:, 1])
    M = np.transpose(Jinv, (0, 2, 1)) @ Jinv / (rho**2)[:, None, None]  # window: rel^T M rel <= 1
    minor = rho * sv[:, 1]  # the window's semi-minor axis, px
    ring_ratio = ring_out / rho
    extent = ring_out * sv[:, 0]  # the ring's outer radius, px
    if subset is not None:  # measure these dots only (their windows from the whole grid)
        q, M, minor, ring_ratio, extent = (a[subset] for a in (q, M, minor, ring_ratio, extent))
        n = len(q)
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
    ring = valid & (nr > 1.0) & (nr <= ring_ratio[:, None])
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
