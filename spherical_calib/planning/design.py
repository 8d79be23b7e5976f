"""Choosing N of the candidate pictures: a greedy start, then Fedorov exchange; then the order.

**Greedy start.** From the prior information M_0, add one candidate at a time, each time the
one whose information F_j lowers the criterion most (a candidate is used at most once).

**Exchange** (Fedorov's algorithm, without repeats). For the current set with information M,
evaluate every swap of a chosen picture i for an unused candidate j, M - F_i + F_j, and make
the best one if it lowers the criterion by more than a relative ``tol``; stop when no swap
does. Each pass evaluates N x (candidates) matrices, batched; the criterion only ever
decreases, so the result is never worse than the greedy start. A picture's information has rank
6 (its pixels depend on the unknowns only through the board pose T_C_T), so every candidate
matrix M - F_i + F_j is evaluated by a rank-6 update of (M - F_i)
(:meth:`~.information.Criterion.updated`: Woodbury and the matrix determinant lemma).

**Order.** The pictures are taken in the order that makes the joint travel short: a
nearest-neighbour tour from the pose nearest the middle of the joint ranges, improved by 2-opt
(reverse a stretch while that shortens the path). Travel is the sum of |dq| over the joints
(rad or m), an open path.
"""

from __future__ import annotations

import numpy as np

from spherical_calib.planning.information import Criterion, low_rank_factors


def greedy(F: np.ndarray, M0: np.ndarray, n: int, criterion: Criterion, progress=None) -> list[int]:
    """Indices of ``n`` candidates chosen one at a time (see the module docstring).

    Args:
        F: Candidate information matrices (K, d, d). M0: prior information (d, d).
        n: Number to choose (<= K). criterion: a :class:`~.information.Criterion` (its
            ``updated`` evaluates M + F_j for all j by low-rank updates).
        progress: Optional callable(step) for a progress bar.
    """
    K = len(F)
    if n > K:
        raise ValueError(f"cannot choose {n} of {K} candidates")
    B = low_rank_factors(F)
    chosen: list[int] = []
    M = M0.copy()
    free = np.ones(K, dtype=bool)
    for _ in range(n):
        idx = np.flatnonzero(free)
        values = criterion.updated(M, B[idx])
        j = int(idx[int(np.argmin(values))])
        chosen.append(j)
        free[j] = False
        M = M + F[j]
        if progress is not None:
            progress(1)
    return chosen


def exchange(
    F: np.ndarray,
    M0: np.ndarray,
    start: list[int],
    criterion: Criterion,
    tol: float = 1e-9,
    max_iterations: int = 500,
    progress=None,
) -> tuple[list[int], int]:
    """Fedorov exchange from ``start`` until no swap improves (see the module docstring).

    Returns:
        (chosen indices, number of swaps made).
    """
    chosen = list(start)
    B = low_rank_factors(F)
    M = M0 + F[chosen].sum(axis=0)
    value = float(criterion(M))
    swaps = 0
    for _ in range(max_iterations):
        used = np.zeros(len(F), dtype=bool)
        used[chosen] = True
        idx = np.flatnonzero(~used)
        if idx.size == 0:
            break
        best = (value, -1, -1)
        for pos, i in enumerate(chosen):
            values = criterion.updated(M - F[i], B[idx])
            k = int(np.argmin(values))
            if values[k] < best[0]:
                best = (float(values[k]), pos, int(idx[k]))
        if best[1] < 0 or best[0] >= value * (1.0 - tol):
            break
        _, pos, j = best
        M = M - F[chosen[pos]] + F[j]
        chosen[pos] = j
        value = float(criterion(M))
        swaps += 1
        if progress is not None:
            progress(1)
    return chosen, swaps


def path_length(q: np.ndarray) -> float:
    """Joint travel of an open path through the rows of q (N, J): sum of |dq|."""
    return float(np.abs(np.diff(q, axis=0)).sum()) if len(q) > 1 else 0.0


def order_poses(q: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """An order of the rows of q (N, J) with short joint travel (nearest neighbour + 2-opt).

    Args:
        q: Joint poses. start: where the device stands first (default: the middle of the
            poses' ranges); the tour begins at the pose nearest to it.

    Returns:
        The permutation (N,) of the rows.
    """
    q = np.asarray(q, dtype=float)
    N = len(q)
    if N <= 2:
        return np.arange(N)
    D = np.abs(q[:, None, :] - q[None, :, :]).sum(axis=-1)
    centre = 0.5 * (q.min(axis=0) + q.max(axis=0)) if start is None else np.asarray(start)
    tour = [int(np.argmin(np.abs(q - centre).sum(axis=-1)))]
    left = set(range(N)) - set(tour)
    while left:
        last = tour[-1]
        nxt = min(left, key=lambda j: (D[last, j], j))
        tour.append(nxt)
        left.remove(nxt)
    tour = np.array(tour)
    improved = True
    while improved:
        improved = False
        for i in range(1, N - 1):
            for k in range(i + 1, N):
                # Reverse tour[i..k]: edges (i-1, i) and (k, k+1) become (i-1, k) and (i, k+1).
                a, b, c = tour[i - 1], tour[i], tour[k]
                old = D[a, b] + (D[c, tour[k + 1]] if k + 1 < N else 0.0)
                new = D[a, c] + (D[b, tour[k + 1]] if k + 1 < N else 0.0)
                if new < old - 1e-12:
                    tour[i : k + 1] = tour[i : k + 1][::-1]
                    improved = True
    return tour
