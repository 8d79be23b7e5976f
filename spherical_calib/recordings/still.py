"""Still periods of a joint stream: where the device stood, and what it read there (numpy).

A recording's joint stream is a reading q_i (J,) at each time t_i. Each joint j has a tolerance
tol_j (``--still-tol`` rad for angles, ``--still-tol-m`` m for lengths; for a known-poses
device the position takes the length tolerance and each quaternion component half the angle
tolerance, since a rotation by a small angle a moves a unit quaternion's components by at
most a / 2). Work in z_ij = q_ij / tol_j, where "within tolerance" is a spread of at most 1.

1. **Steady readings.** Reading i is steady when every reading within ``window_s / 2`` of t_i
   (at least two on each side) lies within tolerance of every other, on every joint:
   max - min of z over that window is at most 1. A reading in motion, or next to one, is not:
   so the slow readings at the end of a deceleration, which already lie close to the stop but
   are still moving, do not pull a period's mean. (Windowed spreads are range minima and
   maxima, from a sparse table: O(N log N) for the whole stream.)
2. **Periods.** A maximal run of steady readings is a candidate. Its readings must lie within
   tolerance of each other as a whole, not only window by window (a slow creep passes every
   window): a run whose spread exceeds 1 is cut greedily, from its start, into the longest
   pieces that do not.
3. **Still periods.** A piece that lasts at least ``still_s`` (from its first reading to its
   last) is a still period. Shorter pieces of at least ``still_s / 4`` are reported as too
   short (a pause, not a stop); shorter ones are part of a motion.

A period's reading is the mean of its readings, with their standard deviation and number
(for a known-poses device the mean quaternion, its signs aligned, normalised). Nothing is
interpolated: a period holds readings of one standstill only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Default width of the window that decides whether a reading is steady, s.
STEADY_WINDOW_S = 0.1
#: Fewest readings on each side of a steady reading's window.
MIN_WINDOW_READINGS = 2
#: Pieces shorter than this fraction of ``still_s`` are motion, not reported.
REPORTED_FRACTION = 0.25


@dataclass(frozen=True)
class JointStream:
    """Joint readings with their times.

    Attributes:
        t: Times, s, non-decreasing (one clock: the joints'). Shape (N,).
        q: Readings, the mechanism's joint columns (rad or m; known poses: position m and
            unit quaternion). Shape (N, J).
        names: The J joint columns.
        quaternion: Start column of a unit quaternion (w, x, y, z) in ``q`` (known poses: 3),
            or None.
        source: Where the readings come from (a topic, a file), for messages.
    """

    t: np.ndarray
    q: np.ndarray
    names: tuple[str, ...]
    quaternion: int | None = None
    source: str = "the joint readings"

    def __post_init__(self) -> None:
        q = np.asarray(self.q, float).reshape(len(self.t), len(self.names))
        if self.quaternion is not None and len(q) > 1:
            c = slice(self.quaternion, self.quaternion + 4)
            flips = np.sign(np.sum(q[1:, c] * q[:-1, c], axis=1))
            flips[flips == 0] = 1.0
            signs = np.concatenate([[1.0], np.cumprod(flips)])
            q = q.copy()
            q[:, c] *= signs[:, None]
        object.__setattr__(self, "t", np.asarray(self.t, float))
        object.__setattr__(self, "q", q)


@dataclass(frozen=True)
class StillPeriod:
    """A run of readings where the device stood within tolerance.

    Attributes:
        first, last: Indices of its first and last reading (inclusive).
        start_s, end_s: Times of those readings, s.
        mean: Mean reading (known poses: normalised quaternion). Shape (J,).
        sd: Standard deviation of the readings (0 for one reading). Shape (J,).
        n: Number of readings.
        spread: Largest max - min of a joint, in tolerances (at most 1).
        still: Whether it lasts at least ``still_s`` (else it is too short).
    """

    first: int
    last: int
    start_s: float
    end_s: float
    mean: np.ndarray
    sd: np.ndarray
    n: int
    spread: float
    still: bool

    @property
    def duration_s(self) -> float:
        """From the first reading to the last, s."""
        return self.end_s - self.start_s

    @property
    def middle_s(self) -> float:
        """The middle of the period, s."""
        return 0.5 * (self.start_s + self.end_s)


def quaternion_column(names: tuple[str, ...]) -> int | None:
    """Where a known-poses device's unit quaternion starts among its columns (``bqw``), or
    None for joints."""
    return names.index("bqw") if "bqw" in names else None


def column_tolerances(
    joint_is_angle: np.ndarray, tol_rad: float, tol_m: float, quaternion: int | None = None
) -> np.ndarray:
    """The tolerance of each joint column (see the module docstring). Shape (J,)."""
    tol = np.where(np.asarray(joint_is_angle, bool), tol_rad, tol_m).astype(float)
    if quaternion is not None:
        tol[quaternion : quaternion + 4] = 0.5 * tol_rad
    return tol


def steady_mask(t: np.ndarray, z: np.ndarray, window_s: float = STEADY_WINDOW_S) -> np.ndarray:
    """Which readings are steady (module docstring, step 1).

    Args:
        t: Times, s. Shape (N,).
        z: Readings over their tolerances. Shape (N, J).
        window_s: Width of the window around each reading, s.

    Returns:
        Shape (N,), bool.
    """
    n = len(t)
    if n == 0:
        return np.zeros(0, bool)
    idx = np.arange(n)
    lo = np.searchsorted(t, t - 0.5 * window_s, side="left")
    hi = np.searchsorted(t, t + 0.5 * window_s, side="right")
    lo = np.minimum(lo, np.maximum(idx - MIN_WINDOW_READINGS, 0))
    hi = np.maximum(hi, np.minimum(idx + MIN_WINDOW_READINGS + 1, n))
    return _range_spread(z, lo, hi) <= 1.0


def _range_spread(z: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """max over joints of (max - min) of z[lo:hi] per query (a sparse table of minima and
    maxima). Shape (Q,)."""
    mx, mn = [z], [z]
    width = 1
    while 2 * width <= len(z):
        mx.append(np.maximum(mx[-1][:-width], mx[-1][width:]))
        mn.append(np.minimum(mn[-1][:-width], mn[-1][width:]))
        width *= 2
    length = hi - lo
    level = np.floor(np.log2(np.maximum(length, 1))).astype(int)
    out = np.zeros(len(lo))
    for k in np.unique(level):
        sel = level == k
        a, b = lo[sel], hi[sel] - (1 << k)
        top = np.maximum(mx[k][a], mx[k][b])
        bottom = np.minimum(mn[k][a], mn[k][b])
        out[sel] = np.max(top - bottom, axis=1)
    return out


def find_still_periods(
    stream: JointStream,
    tolerance: np.ndarray,
    still_s: float,
    window_s: float = STEADY_WINDOW_S,
) -> list[StillPeriod]:
    """The still periods of a joint stream, and the pauses too short to be one (module
    docstring), in time order.

    Args:
        stream: The readings.
        tolerance: Per joint column, rad or m (:func:`column_tolerances`). Shape (J,).
        still_s: Shortest still period, s.
        window_s: Width of the steadiness window, s.
    """
    t, q = stream.t, stream.q
    z = q / np.asarray(tolerance, float)
    steady = steady_mask(t, z, window_s)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], steady.astype(np.int8), [0]])))
    periods = []
    for first, stop in zip(edges[::2], edges[1::2], strict=True):
        for a, b in _split(z, int(first), int(stop) - 1):
            duration = t[b] - t[a]
            if duration < REPORTED_FRACTION * still_s:
                continue
            periods.append(_period(stream, z, a, b, duration >= still_s))
    return periods


def _split(z: np.ndarray, first: int, last: int) -> list[tuple[int, int]]:
    """Cut [first, last] into the longest pieces, from the start, whose spread is at most 1."""
    pieces = []
    a = first
    while a <= last:
        top = bottom = z[a]
        b = a
        while b < last:
            nt, nb = np.maximum(top, z[b + 1]), np.minimum(bottom, z[b + 1])
            if np.max(nt - nb) > 1.0:
                break
            top, bottom, b = nt, nb, b + 1
        pieces.append((a, b))
        a = b + 1
    return pieces


def _period(stream: JointStream, z: np.ndarray, a: int, b: int, still: bool) -> StillPeriod:
    q = stream.q[a : b + 1]
    mean = q.mean(axis=0)
    if stream.quaternion is not None:
        c = slice(stream.quaternion, stream.quaternion + 4)
        mean[c] /= np.linalg.norm(mean[c])
    sd = q.std(axis=0, ddof=1) if len(q) > 1 else np.zeros(q.shape[1])
    spread = float(np.max(np.ptp(z[a : b + 1], axis=0)))
    return StillPeriod(
        a, b, float(stream.t[a]), float(stream.t[b]), mean, sd, len(q), spread, still
    )


def motion_intervals(periods: list[StillPeriod]) -> list[tuple[float, float]]:
    """The motions between consecutive periods (still or too short): (start s, end s), the
    last steady reading before and the first after."""
    return [(p.end_s, n.start_s) for p, n in zip(periods[:-1], periods[1:], strict=True)]
