"""Which mechanism parameters the observations can estimate, and why the others cannot.

For a general mechanism (SPEC §5.1) some error parameters move the target exactly as a change
of T_cam_base or T_M_target does (a serial chain's first joint offset is a rotation of the base,
its last joint's four errors are a change of the target's mounting), or exactly as a
combination of other parameters. Such parameters are held at zero and reported with a reason;
the rest are estimated. This module finds them from the whitened stacked Jacobian of the
observation residual, A (rows, P + K): its first P columns are the parameters, the last K the
pose tangents (``T_cam_base.tx`` ... ``T_M_target.rz``), which are always estimated.

Method (rank-revealing QR, the pose columns taken first):

1. Normalise every column to unit length, so that the decisions below do not depend on units or
   on the noise level (a whitened column's length is its information, not its direction).
2. Take an orthonormal basis Q of the pose columns and project it out of the parameter
   columns: B = (I - Q Q^T) A_par. Column j of B is the part of parameter j's effect that no
   pose change can imitate; its length (<= 1) is the fraction that remains.
3. QR with column pivoting of B: each step takes the parameter with the largest part left
   unexplained by the poses and the parameters already taken, and |R_kk| is that part. The
   parameters with |R_kk| > ``rtol`` are identifiable; once the largest left falls below
   ``rtol`` every remaining parameter is explained by the kept unknowns to that precision.
4. For each dropped parameter, the least-squares combination of the unknowns that reproduces
   its column names the reason: ``"absorbed by T_M_target"`` when the pose columns alone
   explain it (to ``rtol``), else ``"collinear with da2"`` listing the kept parameters of the
   combination (terms of at least ``REASON_FRACTION`` of the largest, in unit-normalised
   columns).

``rtol`` is relative to a unit column: exact absorption leaves round-off (about 1e-14 with an
analytic Jacobian, 1e-9 or so with central differences), a merely weak parameter leaves far
more (its |R_kk| times its whitened column length is 1 / its standard deviation).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from spherical_calib.kinematics.identifiability import (
    POSE_UNKNOWN_NAMES,
    stacked_jacobian,
    unknown_names,
    whitening,
)

#: Default threshold on the unexplained fraction of a unit-normalised parameter column.
DEFAULT_RTOL = 1e-6
#: A term enters a reason if its coefficient is at least this fraction of the largest one.
REASON_FRACTION = 0.1
#: Names of the 12 pose tangent columns of the fixed camera, after the parameters (the rig's:
#: :func:`~spherical_calib.kinematics.identifiability.unknown_names`).
POSE_NAMES: tuple[str, ...] = POSE_UNKNOWN_NAMES


@dataclass(frozen=True)
class IdentifiableSet:
    """The identifiable parameters of a mechanism at a set of poses.

    Attributes:
        names: All parameter names (the first P columns of A), in order.
        kept: The identifiable parameters, in the order of ``names``.
        fixed: Dropped parameter -> reason (``"absorbed by T_cam_base"``,
            ``"collinear with da2"``), in the order of ``names``.
        unexplained: Per parameter, the fraction of its unit-normalised column that the pose
            columns cannot explain, ||(I - Q Q^T) a|| / ||a||. Shape (P,).
        pivots: |R_kk| of the pivoted QR of the projected parameter columns, in pivot order
            (the fraction left unexplained by the poses and the earlier pivots). Shape (P,).
        pivot_order: Parameter names in pivot order. Shape (P,).
        combinations: Dropped parameter -> ((unknown name, coefficient), ...): the least-squares
            combination of the kept unknowns reproducing its unit-normalised column.
    """

    names: tuple[str, ...]
    kept: tuple[str, ...]
    fixed: dict[str, str]
    unexplained: np.ndarray
    pivots: np.ndarray
    pivot_order: tuple[str, ...]
    combinations: dict[str, tuple[tuple[str, float], ...]]

    @property
    def free(self) -> np.ndarray:
        """Boolean mask (P,) over ``names``, True where the parameter is estimated."""
        return np.array([n in self.kept for n in self.names], dtype=bool)


def pivoted_qr(M: np.ndarray, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """QR with column pivoting (Businger–Golub), by Gram–Schmidt with reorthogonalisation.

    Each step takes the column with the largest norm left after projecting out the columns
    taken so far. Numpy only (the kinematics layer does not import scipy).

    Args:
        M: Matrix (m, n).
        tol: Stop once the largest remaining norm is <= tol.

    Returns:
        (Q (m, k) orthonormal basis of the k columns taken, diag (n,) the |R_jj| in pivot
        order (zeros after the stop), order (n,) the column indices in pivot order).
    """
    W = np.array(M, dtype=float, copy=True)
    m, n = W.shape
    order = np.arange(n)
    diag = np.zeros(n)
    Q = np.zeros((m, 0))
    for k in range(min(m, n)):
        norms = np.linalg.norm(W[:, k:], axis=0)
        j = k + int(np.argmax(norms))
        if norms[j - k] <= tol or norms[j - k] == 0.0:
            break
        W[:, [k, j]] = W[:, [j, k]]
        order[[k, j]] = order[[j, k]]
        diag[k] = norms[j - k]
        q = W[:, k] / diag[k]
        q -= Q @ (Q.T @ q)  # reorthogonalise against round-off
        q /= np.linalg.norm(q)
        Q = np.column_stack([Q, q])
        rest = W[:, k + 1 :]
        for _ in range(2):  # "twice is enough"
            rest -= np.outer(q, q @ rest)
    return Q, diag, order


def _group(name: str) -> str:
    """``"T_M_target.rz"`` -> ``"T_M_target"``; a parameter name stays as it is."""
    return name.split(".", 1)[0]


def identifiable_parameters(
    A: np.ndarray,
    names: Sequence[str],
    n_params: int,
    rtol: float = DEFAULT_RTOL,
) -> IdentifiableSet:
    """The identifiable subset of the parameters, the pose unknowns always estimated.

    Args:
        A: Whitened stacked Jacobian of the residuals, (rows, P + K) (or (N, 6, P + K), which is
            flattened), columns in the order of ``names``.
        names: Column names (P + K): the P parameter names, then the K pose tangent names, the
            latter as ``"<pose>.<component>"`` (e.g. ``"T_cam_base.rz"``).
        n_params: P, the number of leading parameter columns.
        rtol: Threshold on the unexplained fraction of a unit-normalised column (see the
            module docstring).

    Returns:
        An :class:`IdentifiableSet`.

    Raises:
        ValueError: on inconsistent shapes. (A parameter whose column is identically zero is
            reported as ``"no effect"``.)
    """
    A = np.asarray(A, dtype=float)
    A = A.reshape(-1, A.shape[-1])
    names = tuple(str(n) for n in names)
    P = int(n_params)
    if len(names) != A.shape[1] or not 0 <= P <= A.shape[1]:
        raise ValueError(f"{A.shape[1]} columns, {len(names)} names, {P} parameters")
    norms = np.linalg.norm(A, axis=0)
    no_effect = norms[:P] == 0.0
    An = A / np.where(norms > 0.0, norms, 1.0)
    par, poses = An[:, :P], An[:, P:]
    pose_names = names[P:]

    # Orthonormal basis of the pose columns (rank-revealing, in case they are degenerate).
    Qp, _, _ = pivoted_qr(poses, rtol)
    B = par - Qp @ (Qp.T @ par)
    B -= Qp @ (Qp.T @ B)  # twice is enough
    unexplained = np.linalg.norm(B, axis=0)
    _, pivots, piv = pivoted_qr(B)
    n_kept = int(np.sum(pivots > rtol))
    kept_idx = sorted(int(i) for i in piv[:n_kept])
    kept = tuple(names[i] for i in kept_idx)

    fixed: dict[str, str] = {}
    combos: dict[str, tuple[tuple[str, float], ...]] = {}
    basis = np.concatenate([poses, par[:, kept_idx]], axis=1)
    basis_names = pose_names + kept
    for j in range(P):
        if names[j] in kept:
            continue
        if no_effect[j]:
            fixed[names[j]] = "no effect"
            combos[names[j]] = ()
            continue
        absorbed = unexplained[j] <= rtol
        cols, cols_names = (poses, pose_names) if absorbed else (basis, basis_names)
        c = np.linalg.lstsq(cols, par[:, j], rcond=None)[0]
        order = np.argsort(-np.abs(c))
        combos[names[j]] = tuple(
            (cols_names[i], float(c[i]))
            for i in order
            if abs(c[i]) >= REASON_FRACTION * abs(c[order[0]])
        )
        if absorbed:
            groups = dict.fromkeys(_group(n) for n, _ in combos[names[j]])
            fixed[names[j]] = "absorbed by " + " and ".join(groups)
        else:
            cp = np.abs(c[len(pose_names) :])
            others = [kept[i] for i in np.argsort(-cp) if cp[i] >= REASON_FRACTION * cp.max()]
            fixed[names[j]] = "collinear with " + ", ".join(others)
    return IdentifiableSet(
        names=names[:P],
        kept=kept,
        fixed=fixed,
        unexplained=unexplained,
        pivots=pivots,
        pivot_order=tuple(names[int(i)] for i in piv),
        combinations=combos,
    )


def identifiable_for(
    mechanism,
    joints,
    T_cam_base,
    T_M_target,
    sigma_t: float | np.ndarray,
    sigma_r: float | np.ndarray,
    params=None,
    covariance: np.ndarray | None = None,
    rtol: float = DEFAULT_RTOL,
) -> IdentifiableSet:
    """:func:`identifiable_parameters` of a mechanism at the given joints and placement.

    Args:
        mechanism: A mechanism. joints: Readings (N, J). T_cam_base, T_M_target: (4, 4).
        sigma_t: Translation noise std, m (scalar or (N,)). sigma_r: rotation noise, rad.
        params: Linearisation point (P,) or None. covariance: Optional (N, 6, 6) over [t; r].
        rtol: See :func:`identifiable_parameters`.
    """
    D = stacked_jacobian(joints, T_cam_base, T_M_target, params, mechanism=mechanism)
    A = whitening(sigma_t, sigma_r, covariance, len(D)) @ D
    return identifiable_parameters(A, unknown_names(mechanism), mechanism.n_params, rtol)


__all__ = [
    "DEFAULT_RTOL",
    "IdentifiableSet",
    "POSE_NAMES",
    "identifiable_for",
    "identifiable_parameters",
    "pivoted_qr",
]
