"""Predicted accuracy from the pictures: corner-level Fisher information and the criteria.

**Information of a picture.** A picture at joints q shows the M board corners P_j at pixels
u_j = pi(T_C_0 T_0_M(q; params) T_M_T P_j) + n_j with n_j ~ N(0, sigma_px^2 I). Its
Fisher information about the unknowns x (free mechanism parameters, then T_cam_base and
T_M_target tangents [dt; dr]) is F(q) = A^T A / sigma_px^2, with A (2M, n) the Jacobian
d u / d x — taken from :func:`factors.corner_factor.corner_residuals`, the same Jacobians the
corner-level solve linearises. The Jacobian does not depend on the measurement, so the
predicted pixels stand in for it. Pictures are independent: the information of a set is the
sum of its pictures' plus the prior (a first calibration's inverted covariance, parameter
priors). Its inverse is the Cramér–Rao bound, the covariance a corner-level calibration attains
to first order.

**Pointing error.** The calibrated axis z_M at joints g moves by d z = dphi x z, dphi the
rotation rows of the mechanism Jacobian times the parameter error. So the expected squared
angle between the calibrated and the true axis is trace(S_g C S_g^T) with S_g = -[z_g]x
J_rot(g) and C the parameters' covariance; averaged over a uniform grid of the joint limits it
is trace(W C), W = mean_g S_g^T S_g. The pointing RMS is its square root (an L-optimality
criterion, linear in C).

**Criteria** (all minimised; computed in scaled units, lengths in mm and angles in mrad):

- ``"pointing"``: the pointing RMS, rad (the default for a pointing device);
- ``"pose"``: RMS over the grid of the platform pose error, sqrt(mean trace(J C J^T)), mm and
  mrad mixed (a serial chain's alternative);
- ``"D"``: (det C)^(1/(2 P)), the geometric mean parameter sigma (D-optimality on the
  parameters, the default for other mechanisms);
- ``"A"``: sqrt(trace C / P), the RMS parameter sigma (A-optimality).

**Can a batch be calibrated at all?** (:func:`undetermined_unknowns`) Only if its corners
(plus the information already in hand) determine every free unknown: the whitened corner
Jacobian, its columns in mm and mrad, with the square root of the prior information appended,
must have full numerical rank, with the relative threshold of the package's identifiability
(:data:`~spherical_calib.kinematics.identifiability.UNOBSERVABLE_RCOND` on the singular values).
A picture's pixels depend on the unknowns only through the board pose T_C_T, so its
information has rank at most 6 and a first batch needs at least ceil(n / 6) pictures; the
mechanism's structure may need more. For the five-bar the rank of N >= 3 pictures is at most
12 + 2 N (each picture after the third adds two combinations, at the corner level as at the
pose level), so its 26 unknowns need at least 7 pictures.

A vague prior (:data:`RIDGE`, i.e. 1 m or 1 rad on every unknown) keeps the information of a
few pictures invertible during the greedy start; on a determined unknown (sigma of microns or
microradians) it changes the prediction by less than one part in 10^9.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.camera import intrinsics_vector
from factors.corner_factor import corner_jacobian
from factors.mechanism import FreeSubset
from spherical_calib.kinematics.identifiability import UNOBSERVABLE_RCOND, scaled_rank
from spherical_calib.kinematics.lie import skew
from spherical_calib.kinematics.observation import axis_sigma
from spherical_calib.planning.scene import PlanningScene

#: Vague prior information in scaled units (unknowns in mm / mrad): sigma 1000 mm or mrad.
RIDGE = 1e-6
CRITERIA = ("pointing", "pose", "D", "A")
RAD_TO_ARCMIN = 60.0 * 180.0 / np.pi


def free_model(scene: PlanningScene) -> FreeSubset:
    """The mechanism over its free parameters, the held ones at the scene's values."""
    return FreeSubset(scene.mechanism, np.asarray(scene.free), np.array(scene.params, float))


def board_points(scene: PlanningScene) -> np.ndarray:
    """The board's corners in {T}, m. Shape (M, 3)."""
    return np.asarray(scene.target.points, dtype=float)


def corner_jacobians(scene: PlanningScene, joints: np.ndarray) -> np.ndarray:
    """d pixel / d unknowns of every corner of every picture, SI units. Shape (N, 2M, n).

    Args:
        scene: The set-up (placement, camera, board, mechanism at its parameter values).
        joints: Joint values of the pictures (N, J), rad or m.
    """
    q = np.asarray(joints, dtype=float).reshape(-1, len(scene.mechanism.joint_names))
    P = board_points(scene)
    M = len(P)
    N = len(q)
    if N == 0:
        return np.zeros((0, 2 * M, scene.n_unknowns))
    picture = np.repeat(np.arange(N), M)
    points = np.tile(P, (N, 1))
    k = intrinsics_vector(scene.camera.K, scene.camera.dist)
    params = np.asarray(scene.params)[scene.free]
    A = corner_jacobian(
        free_model(scene), params, np.asarray(scene.T_cam_base), np.asarray(scene.T_M_target),
        k, q, picture, points,
    )  # fmt: skip
    return A.reshape(N, M, 2, -1).reshape(N, 2 * M, -1)


def picture_information(scene: PlanningScene, joints: np.ndarray) -> np.ndarray:
    """Corner-level Fisher information of each picture, SI units. Shape (N, n, n)."""
    A = corner_jacobians(scene, joints)
    return np.einsum("kri,krj->kij", A, A) / scene.sigma_px**2


#: An unknown is named undetermined when its unit vector's projection on the undetermined
#: subspace is at least this fraction of the largest one's (as identifiability names terms).
PARTICIPATION = 0.15


def _rank_and_participation(
    A: np.ndarray, n: int, scales: np.ndarray, rcond: float
) -> tuple[int, np.ndarray]:
    """Numerical rank of A (.., n) with scaled columns, and each unknown's projection on the
    null space (n,)."""
    A = np.asarray(A, dtype=float).reshape(-1, n)
    if A.shape[0] == 0:
        return 0, np.ones(n)
    rank, _, Vt = scaled_rank(A, scales, rcond)
    # Projection of each unit vector on the null space, the complement of the row space.
    part = np.sqrt(np.maximum(1.0 - np.sum(Vt[:rank] ** 2, axis=0), 0.0))
    return rank, part


def undetermined(
    A: np.ndarray, names: tuple[str, ...], scales: np.ndarray, rcond: float = UNOBSERVABLE_RCOND
) -> tuple[str, ...]:
    """The unknowns that whitened Jacobian rows cannot determine (empty: full rank).

    Numpy only and independent of the planning scene, so that a calibration can apply the
    same rule to its own Jacobian.

    Args:
        A: Whitened Jacobian rows (or any square root of the information), SI columns; any
            leading shape, last axis the n unknowns.
        names: The n unknowns' names. scales: their units for the rank test (n,), e.g. 1 mm
            and 1 mrad.
        rcond: Singular values at or below ``rcond`` times the largest count as zero.

    Returns:
        The names taking part in the undetermined directions (their projection on the null
        space at least :data:`PARTICIPATION` of the largest), most involved first.
    """
    rank, part = _rank_and_participation(A, len(names), scales, rcond)
    if rank == len(names):
        return ()
    order = np.argsort(-part, kind="stable")
    return tuple(names[i] for i in order if part[i] >= PARTICIPATION * part[order[0]])


def information_square_root(M: np.ndarray) -> np.ndarray:
    """Rows R (r, n) with R^T R = M for a symmetric PSD matrix M (n, n) (eigen-decomposition;
    zero directions dropped)."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    keep = w > 0
    return np.sqrt(w[keep])[:, None] * V[:, keep].T


def _whitened_rows(scene: PlanningScene, joints: np.ndarray) -> np.ndarray:
    """The corner Jacobian whitened by sigma_px, then the prior's square root; SI (R, n)."""
    A = corner_jacobians(scene, joints).reshape(-1, scene.n_unknowns) / scene.sigma_px
    s = scene.unknown_scale()
    prior = information_square_root(scene.prior() * np.outer(s, s)) / s  # back to SI columns
    return np.concatenate([A, prior])


def undetermined_unknowns(scene: PlanningScene, joints: np.ndarray) -> tuple[str, ...]:
    """The free unknowns that pictures at ``joints`` (N, J), with the information already in
    hand (the scene's prior), cannot determine; empty when the batch can be calibrated.

    The corner-level Jacobian (:func:`corner_jacobians`) whitened by ``sigma_px``, with the
    square root of :meth:`PlanningScene.prior` appended, in mm and mrad, must have full
    numerical rank (:func:`undetermined`; see the module docstring).
    """
    return undetermined(_whitened_rows(scene, joints), scene.unknown_names, scene.unknown_scale())


def determined_rank(scene: PlanningScene, joints: np.ndarray) -> int:
    """How many combinations of the unknowns those pictures (and the prior) determine."""
    rows = _whitened_rows(scene, joints)
    rank, _ = _rank_and_participation(rows, scene.n_unknowns, scene.unknown_scale(),
                                      UNOBSERVABLE_RCOND)  # fmt: skip
    return rank


def batch_is_calibratable(scene: PlanningScene, joints: np.ndarray) -> bool:
    """Whether pictures at ``joints`` (with the scene's prior) determine every free unknown."""
    return not undetermined_unknowns(scene, joints)


def grid_weights(scene: PlanningScene, n_grid: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """The pointing and pose weights over a uniform n_grid-per-joint grid of the limits.

    Returns:
        (W_pointing (P_free, P_free) in rad^2 per (unit^2), W_pose (P_free, P_free) in scaled
        units: translation in mm, rotation in mrad), both SI-parameter based.
    """
    grid = scene.mechanism.workspace_grid(n_grid)
    grid = grid[scene.mechanism.within_limits(grid)]
    S, J = pointing_rows(scene, grid)
    W_point = np.einsum("gri,grj->ij", S, S) / len(grid)
    D = np.array([1e3] * 3 + [1e3] * 3)  # m -> mm, rad -> mrad
    Js = J * D[:, None]
    W_pose = np.einsum("gri,grj->ij", Js, Js) / len(grid)
    return W_point, W_pose


def pointing_rows(scene: PlanningScene, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """S = d z_M / d params = -[z_M]x J_rot (G, 3, P_free) and J (G, 6, P_free) at joints."""
    T, J = free_model(scene).pose_and_jacobian(np.asarray(scene.params)[scene.free], joints)
    z = T[:, :3, 2]
    return -skew(z) @ J[:, 3:, :], J


def pointing_sigma(scene: PlanningScene, joints: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """Predicted std of the angle between the calibrated and the true z_M, rad. Shape (G,).

    Args:
        joints: Where to evaluate (G, J). covariance: covariance of the unknowns (n, n), SI
            (its leading free-parameter block is used).
    """
    T, J = free_model(scene).pose_and_jacobian(np.asarray(scene.params)[scene.free], joints)
    return axis_sigma(T, J, covariance)


@dataclass(frozen=True)
class Criterion:
    """A design criterion on scaled information matrices (unknowns in mm / mrad).

    Attributes:
        name: One of :data:`CRITERIA`.
        n_params: Number of free mechanism parameters (the leading block).
        weight: (P, P) weight of the linear criteria in scaled units (None for D and A).
    """

    name: str
    n_params: int
    weight: np.ndarray | None = None

    def __call__(self, M: np.ndarray) -> np.ndarray:
        """Criterion value of scaled information matrices (..., n, n) -> (...).

        By Cholesky factors, M = L L^T, without forming the inverse: the linear criteria are
        trace(G^T M^-1 G) = ||L^-1 G||^2 with W = G G^T (A: G = [I; 0]); D uses
        det(C_pp) = det(M_xx) / det(M), M_xx the pose block. Non-positive-definite: inf.
        """
        M = np.asarray(M, dtype=float)
        p = self.n_params
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            return self._fallback(M)
        if self.name == "D":
            try:
                Lx = np.linalg.cholesky(M[..., p:, p:])
            except np.linalg.LinAlgError:
                return self._fallback(M)
            logdet_c = 2.0 * (
                np.log(np.diagonal(Lx, axis1=-2, axis2=-1)).sum(-1)
                - np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(-1)
            )
            return np.exp(logdet_c / (2 * p))
        if self.name in ("pointing", "pose"):
            G = self._factor()
        elif self.name == "A":
            G = np.eye(p)
        else:
            raise ValueError(f"unknown criterion {self.name!r}")
        Y = _forward_substitution(L, G)
        v = np.sum(Y**2, axis=(-2, -1))
        return np.sqrt(np.maximum(v, 0.0) / (p if self.name == "A" else 1))

    def updated(self, N: np.ndarray, B: np.ndarray) -> np.ndarray:
        """Values at N + B_k B_k^T for every k, by low-rank updates (Woodbury, determinant
        lemma): N (n, n) positive definite, B (K, n, r) -> (K,). A picture's information has
        rank <= 6 (its pixels depend on the unknowns only through the board pose T_C_T), so
        this costs r x r solves instead of n x n ones.
        """
        p = self.n_params
        Ninv = np.linalg.inv(N)
        Ninv = 0.5 * (Ninv + Ninv.T)
        I_r = np.eye(B.shape[-1])
        Bt = np.swapaxes(B, -1, -2)
        P = Ninv @ B  # N^-1 B (matmul: BLAS, unlike einsum)
        K = Bt @ P  # B^T N^-1 B
        if self.name == "D":
            _, ld_n = np.linalg.slogdet(N)
            _, ld_k = np.linalg.slogdet(I_r + K)
            Nx = N[p:, p:]
            Bx = B[:, p:, :]
            Nx_inv = np.linalg.inv(Nx)
            Kx = np.swapaxes(Bx, -1, -2) @ (Nx_inv @ Bx)
            _, ld_nx = np.linalg.slogdet(Nx)
            _, ld_kx = np.linalg.slogdet(I_r + Kx)
            logdet_c = (ld_nx + ld_kx) - (ld_n + ld_k)
            return np.exp(logdet_c / (2 * p))
        G = self._factor() if self.name in ("pointing", "pose") else np.eye(p)
        G = np.concatenate([G, np.zeros((N.shape[0] - p, G.shape[1]))])
        base = np.sum(G * (Ninv @ G))
        H = np.swapaxes(P, -1, -2) @ G  # B^T N^-1 G
        X = np.linalg.solve(I_r + K, H)
        v = base - np.einsum("krc,krc->k", X, H)
        return np.sqrt(np.maximum(v, 0.0) / (p if self.name == "A" else 1))

    def _factor(self) -> np.ndarray:
        """G with W = G G^T (cached)."""
        G = self.__dict__.get("_G")
        if G is None:
            w, U = np.linalg.eigh(0.5 * (self.weight + self.weight.T))
            G = U * np.sqrt(np.maximum(w, 0.0))
            object.__setattr__(self, "_G", G)
        return G

    def _fallback(self, M: np.ndarray) -> np.ndarray:
        """Matrix by matrix, inf where one is not positive definite."""
        flat = M.reshape(-1, *M.shape[-2:])
        out = np.empty(len(flat))
        for k, m in enumerate(flat):
            try:
                out[k] = float(self(m[None])[0]) if np.all(np.linalg.eigvalsh(m) > 0) else np.inf
            except np.linalg.LinAlgError:
                out[k] = np.inf
        return out.reshape(M.shape[:-2])

    @property
    def unit(self) -> str:
        return {"pointing": "arcmin", "pose": "mm|mrad", "D": "mm|mrad", "A": "mm|mrad"}[self.name]

    def display(self, value: float) -> float:
        """The value in its display unit (arcmin for pointing)."""
        return float(value) * RAD_TO_ARCMIN if self.name == "pointing" else float(value)


def low_rank_factors(F: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """B (K, n, r) with F_k = B_k B_k^T for PSD matrices F (K, n, n); r the largest numerical
    rank (eigenvalues above ``rcond`` times each matrix's largest), smaller ones zero-padded."""
    w, U = np.linalg.eigh(0.5 * (F + np.swapaxes(F, -1, -2)))
    keep = w > rcond * w[..., -1:]
    r = max(int(keep.sum(axis=-1).max()), 1)
    w, U, keep = w[..., -r:], U[..., -r:], keep[..., -r:]
    return U * np.sqrt(np.where(keep, w, 0.0))[..., None, :]


def _forward_substitution(L: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Y = L^-1 [G; 0] for lower-triangular L (..., n, n) and G (p, k), p <= n. (..., n, k)."""
    n = L.shape[-1]
    p, k = G.shape
    Y = np.zeros(L.shape[:-2] + (n, k))
    for r in range(n):
        rhs = G[r] if r < p else 0.0
        acc = np.einsum("...j,...jk->...k", L[..., r, :r], Y[..., :r, :]) if r else 0.0
        Y[..., r, :] = (rhs - acc) / L[..., r, r, None]
    return Y


#: Weight of the guard, relative to the mean diagonal of a linear criterion's weight.
GUARD = 1e-6


def make_criterion(
    scene: PlanningScene, name: str, n_grid: int = 15, guard: bool = False
) -> Criterion:
    """The criterion ``name`` for a scene, its weights in scaled units.

    ``guard`` (linear criteria only) adds ``GUARD * mean(diag W)`` times the identity to the
    weight: each parameter's variance counts a little. A direction the pictures leave
    undetermined has the vague prior's variance, 1 / :data:`RIDGE` = 10^6 (mm or mrad)^2, so it
    costs about as much as a parameter error of 1 mm or mrad in the criterion itself, far
    above any plan's (a pointing RMS of tenths of an arcmin is below 0.1 mrad); a determined
    one of sigma <= 0.1 mm or mrad changes the criterion by under 10^-8 of that. The planner uses
    it only when the pure criterion picked a set that cannot be calibrated.
    """
    if name not in CRITERIA:
        raise ValueError(f"unknown criterion {name!r}; choose from {', '.join(CRITERIA)}")
    p = int(np.count_nonzero(scene.free))
    if name in ("D", "A"):
        return Criterion(name, p)
    W_point, W_pose = grid_weights(scene, n_grid)
    s = scene.unknown_scale()[:p]
    W = (W_point if name == "pointing" else W_pose) * np.outer(s, s)  # C_SI = s C_scaled s
    if guard:
        W = W + GUARD * np.mean(np.diag(W)) * np.eye(p)
    return Criterion(name, p, W)
