"""The noise model of a calibration, estimated with the solve, and the rows' outlier tests.

**The model.** Row k (a pose observation, or a picture's corners) has the residual covariance

    V_k = M_k + D_k Sigma_de,k D_k^T

- M_k, the **measurement's** noise: at the pose level the row's given covariance (its
  ``cov_ij`` columns, its sigmas, or ``--sigma-t/--sigma-r``), or, when nothing gives it, an
  isotropic translation and an isotropic rotation variance in the camera frame, estimated; at
  the corner level sigma_k^2 I, sigma_k the picture's corner noise from its own within-pose
  residual shrunk towards the other pictures' (:func:`~.variance.moderated_variances`);
- D_k Sigma_de,k D_k^T, the **device's per-pose error** (:mod:`spherical_calib.kinematics
  .per_pose`): D_k is the residual's derivative by the platform error de (6) and Sigma_de,k
  holds one variance per joint reading (through the parameter the reading adds to) and an
  isotropic platform translation and rotation error. With the measurement noise estimated at
  the pose level the platform term is left out: both are 6-DoF errors of a row, which the data
  cannot tell apart, and the estimated "measurement" noise then holds both.

**The solve** alternates Levenberg–Marquardt (or the first-order method) at fixed V_k and a
REML estimate of the variance components at its solution (:mod:`.variance`: Fisher scoring;
every term of the device's per-pose error, a joint reading's or the platform's, kept only
where its likelihood-ratio test supports it, the solve's per-pose terms one family at 1%
(:func:`~.variance.select`); the coherent corner error always estimated; a term at 0, whether
REML or its test holds it there, keeps the uncertainty the information at 0 gives it, for the
tests' and the predictions' nu), with V_k re-linearised at each solution, until the
components settle (every change below 1% of its standard error and the corner noise below
0.1%), at most :data:`NOISE_ROUNDS` rounds; hitting the cap is ``converged: false`` with
the reason. The solve of the round whose estimate settles is the reported one (its noise is
within the tolerances of the settled noise). A solve that stopped short (its iteration cap,
at a noise too small for a nearly degenerate set) still gives the noise at where it stopped,
and the loop goes on from there, once; from round :data:`RELAX_FROM_ROUND` a round that did not
halve the last change is followed by a solve halfway between the two noises
(:func:`halfway`), which breaks the two-cycles such sets give.

At the corner level every per-pose term acts in the span of D_k (the picture's pose
directions), so each picture reduces exactly to its 6 pose coordinates plus a fixed
within-pose part (:func:`~.variance.project_rows`). The within-pose residual that gives the
picture's corner noise and its corner test is the picture's own free-pose fit at the current
intrinsics (Gauss–Newton from its detection pose, :func:`~.corners.free_pose_fit`; its PnP
residual at those intrinsics), which makes the fits nested also when the intrinsics are
refined, and does not depend on where the rows are linearised: the residual orthogonal to
the pose directions at the solution is that minimum to first order only, and a robot's
per-pose error (mm, tenths of a degree) leaves a second-order part as large as a sharp
picture's corner noise, which moved with the solution and made the rounds cycle.

**Outlier tests**, each at its stated size, on the linearised model at the solution
(:func:`~.variance.row_statistics`), each row under the variance components estimated without
it (:func:`~.variance.leave_one_out`: a bad row does not get to inflate the noise that judges
it):

- *the row's pose against the model*, under the per-pose error: the pose shift of the row
  (d = 6), and each joint reading's offset (d = 1, Baarda's w-test), at 99.9% jointly
  (Bonferroni: each of the 1 + J tests at 0.1% / (1 + J)); T / d against F(d, nu_k), nu_k
  the Satterthwaite degrees of freedom of the estimated variances (chi2(d) when the noise is
  given), at the corner level with the picture's own corner variance among them (its
  2 M_k - 6 dof plus the prior's nu0: against chi2 the pose test with nu = 173 would reject
  1.8 times its size);
- *a picture's corners against its own pose* (corner level): s_k^2 / s0^2 against
  F(2 M_k - 6, nu0) at 99.9%, s0 and nu0 the corner noise prior (fitted to every picture the
  tests do not reject, the tested one included: a little conservative for a bad picture).

A row is an outlier when one of its tests rejects. Rows the estimate was not fitted to (named
outliers of a robust solve) are tested as predictions.

**Robust solves** settle the noise first (Gaussian, all rows), then run the kernel at that noise
to name outliers, and refit without them with the noise settled again; then, one row at a time
(Baarda's iterative data snooping), the fitted row its test rejects most is left out and the
noise settled again, and left-out rows that pass as predictions come back, until no fitted row
fails. The kernel never works at the starting noise (which the device's own error can make far
too small, so that every row fails), and an outlier hidden by the others' inflation of the
noise shows once they are gone. On clean data the answer is the Gaussian one.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from spherical_calib.calibration.variance import (
    TERM_TEST_SIZE,
    CornerNoisePrior,
    Reml,
    Rows,
    boundary_p_value,
    leave_one_out,
    orthogonal_terms,
    project_rows,
    row_statistics,
)
from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.per_pose import PerPoseError
from spherical_calib.stats import f_quantile

NOISE_ROUNDS = 12
#: From this round on, a round that has not at least halved the last one's change is followed
#: by a solve halfway between the noise it used and the noise its solution gave.
RELAX_FROM_ROUND = 2
#: A round has settled when each component moved less than this fraction of its sd.
SETTLE_FRACTION = 0.01
#: ... and the corner noise less than this relative change.
SETTLE_CORNER = 1e-3
#: Outlier sets are re-examined at most this many times in a robust solve.
OUTER_ROUNDS = 25
#: Size of each row's family of pose tests and of its corner test.
TEST_SIZE = 1e-3
PER_POSE_MODES = ("estimate", "none")

PLATFORM_T, PLATFORM_R = "platform translation", "platform rotation"
#: The kinds of the device's per-pose error terms (each tested, :class:`Terms`).
PER_POSE_KINDS = ("joint", "platform t", "platform r")
COHERENT = "coherent corner error"
SCALE = "measurement covariance scale"
MEASUREMENT_T, MEASUREMENT_R = "measurement translation", "measurement rotation"


# ---- which components ------------------------------------------------------------------------
@dataclass(frozen=True)
class Terms:
    """The variance components of a solve.

    Attributes:
        names: Component names (c,): "<joint> reading", the two platform terms, the two
            measurement terms.
        kinds: "joint", "platform t", "platform r", "measurement t", "measurement r",
            "coherent" or "scale" (c,).
        parameter_index: For a joint reading, the parameter it adds to; -1 otherwise (c,).
        required: Components that are always estimated (c,).
        tested: Components kept only where a likelihood-ratio test supports them: a chain's
            per-pose terms (its joint readings, the platform's two beyond them) (c,).
        reported: Components whose test is reported but which keep their REML estimate (0
            at the boundary) whatever it says: a known pose's 6-DoF error, the only model a
            robot's reported flange pose has of its own error (its repeatability, what its
            controller's model lacks), which is never absent; with a few pictures its test
            has little power, and holding it at 0 there moves the fit (on the real hand-eye
            set a left-out picture is then predicted to 3.9 mm instead of 2.5). Tested and
            reported terms are one family at :data:`~.variance.TERM_TEST_SIZE`; the other
            components (the measurement's terms, the coherent corner error, which every
            detector has in some measure, the covariance scale) keep their REML estimate.
        joint_names: The mechanism's joint readings (none for known poses), tested for
            offsets whether or not their noise is a component.
        joint_index: The parameter each reading adds to.
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    parameter_index: tuple[int, ...]
    required: np.ndarray
    tested: np.ndarray
    joint_names: tuple[str, ...]
    joint_index: tuple[int, ...]
    reported: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @staticmethod
    def of(mechanism, *, per_pose: bool, platform: bool, measurement: bool,
           coherent: bool = False, scale: bool = False) -> Terms:  # fmt: skip
        """The components of a solve: the mechanism's joint readings and the platform's two
        terms (``per_pose``, ``platform``), the estimated measurement noise's two
        (``measurement``), the corner level's coherent corner error (``coherent``) and the
        pose level's scale of the rows' own (PnP) covariances (``scale``)."""
        names, kinds, index, req = [], [], [], []
        jidx = tuple(int(i) for i in mechanism.joint_parameter_index)
        joint_names = tuple(mechanism.joint_names) if jidx else ()
        if per_pose:
            for name, idx in zip(joint_names, jidx, strict=True):
                names.append(f"{name} reading")
                kinds.append("joint")
                index.append(int(idx))
                req.append(False)
            if platform:
                names += [PLATFORM_T, PLATFORM_R]
                kinds += ["platform t", "platform r"]
                index += [-1, -1]
                req += [False, False]
        if measurement:
            names += [MEASUREMENT_T, MEASUREMENT_R]
            kinds += ["measurement t", "measurement r"]
            index += [-1, -1]
            req += [True, True]
        if coherent:
            names.append(COHERENT)
            kinds.append("coherent")
            index.append(-1)
            req.append(False)
        if scale:
            names.append(SCALE)
            kinds.append("scale")
            index.append(-1)
            req.append(False)
        # Every term of the device's per-pose error is tested. A chain's is kept only where
        # its test supports it: "q5 reading 12 arcsec" says the encoder has that noise, which
        # clean data must not say more often than the test's size; a known pose's is kept
        # and its test reported (see the attributes).
        per_pose_kind = np.array([k in PER_POSE_KINDS for k in kinds], bool)
        chain = bool(jidx)
        tested, reported = per_pose_kind & chain, per_pose_kind & (not chain)
        return Terms(tuple(names), tuple(kinds), tuple(index), np.array(req, bool), tested,
                     joint_names, jidx, reported)  # fmt: skip

    @property
    def n(self) -> int:
        return len(self.names)

    def matrices(self, D: np.ndarray, J: np.ndarray, sigma2: np.ndarray | None = None,
                 M: np.ndarray | None = None):  # fmt: skip
        """Unit covariances C_i (c, N, m, m) of the components in rows whose residual moves by
        D (N, m, 6) per platform error de, at poses with parameter Jacobians J (N, 6, P); the
        coherent corner error's is sigma_k^2 times the projector onto the span of D_k (the
        picture's pose directions), sigma2 (N,) the pictures' corner variances; the scale's is
        the rows' own covariance M (N, m, m)."""
        N, m = D.shape[:2]
        out = np.zeros((self.n, N, m, m))
        for i, (kind, idx) in enumerate(zip(self.kinds, self.parameter_index, strict=True)):
            if kind == "scale":
                out[i] = M
            elif kind == "coherent":
                Q, _ = np.linalg.qr(D)
                out[i] = sigma2[:, None, None] * (Q @ np.swapaxes(Q, -1, -2))
            elif kind == "joint":
                a = np.einsum("kmd,kd->km", D, J[:, :, idx])
                out[i] = a[:, :, None] * a[:, None, :]
            elif kind in ("platform t", "platform r"):
                B = D[..., :3] if kind == "platform t" else D[..., 3:]
                out[i] = B @ np.swapaxes(B, -1, -2)
            else:  # measurement: the pose residual's own translation or rotation part
                sel = slice(0, 3) if kind == "measurement t" else slice(3, 6)
                out[i, :, np.arange(6)[sel], np.arange(6)[sel]] = 1.0
        return out

    def alternatives(self, D: np.ndarray, J: np.ndarray) -> list[tuple[str, np.ndarray]]:
        """The pose tests' alternatives: the row's pose shift (d = 6), each joint reading's
        offset (d = 1)."""
        out = [("pose", D)]
        for name, idx in zip(self.joint_names, self.joint_index, strict=True):
            out.append((f"{name} reading", np.einsum("kmd,kd->km", D, J[:, :, idx])[..., None]))
        return out

    def per_pose_error(self, theta: np.ndarray, fit: Reml | None) -> PerPoseError:
        sig = np.sqrt(np.maximum(theta, 0.0))
        prec = fit.relative_precision if fit is not None else np.full(self.n, np.nan)
        joint = {n: (s, p) for n, k, s, p in zip(self.names, self.kinds, sig, prec, strict=True)
                 if k == "joint"}  # fmt: skip
        js = np.array([joint.get(f"{j} reading", (0.0, np.nan))[0] for j in self.joint_names])
        st = next((s for k, s in zip(self.kinds, sig, strict=True) if k == "platform t"), 0.0)
        sr = next((s for k, s in zip(self.kinds, sig, strict=True) if k == "platform r"), 0.0)
        lrt = fit.lrt if fit is not None and fit.lrt.size else np.full(self.n, np.nan)
        pval = boundary_p_value(lrt)
        precision, estimated, tests = {}, [], {}
        for i, (n, k, s, p) in enumerate(zip(self.names, self.kinds, sig, prec, strict=True)):
            if k not in PER_POSE_KINDS:
                continue
            key = n[: -len(" reading")] if k == "joint" else n
            if (self.tested[i] or self.reported[i]) and math.isfinite(lrt[i]):
                tests[key] = (float(lrt[i]), float(pval[i]))
            if s > 0:
                estimated.append(key)
                if math.isfinite(p):
                    precision[key] = float(p)
        size = fit.test_size if fit is not None else math.nan
        return PerPoseError(self.joint_names, js, float(st), float(sr), precision,
                            tuple(estimated), tests, float(size),
                            family_size=TERM_TEST_SIZE)  # fmt: skip

    def covariance_de(self, theta: np.ndarray, J: np.ndarray) -> np.ndarray:
        """Sigma_de (N, 6, 6) of the per-pose terms at poses with Jacobians J (N, 6, P)."""
        return self.per_pose_error(theta, None).covariance_de(J, self.joint_index)

    def covariance_factor(self, theta: np.ndarray) -> float:
        """1 + the coherent corner error's or the covariance scale's variance (relative to the
        rows' own noise): how much more a row's pose varies than its own noise says (1
        without them)."""
        return 1.0 + sum(float(t) for k, t in zip(self.kinds, theta, strict=True)
                         if k in ("coherent", "scale"))  # fmt: skip

    def measurement_covariance(self, theta: np.ndarray, n: int) -> np.ndarray:
        """The estimated measurement part (n, 6, 6) (zero without measurement terms)."""
        out = np.zeros((n, 6, 6))
        for kind, th in zip(self.kinds, theta, strict=True):
            if kind == "measurement t":
                out[:, [0, 1, 2], [0, 1, 2]] += th
            elif kind == "measurement r":
                out[:, [3, 4, 5], [3, 4, 5]] += th
        return out


# ---- the state of the noise model --------------------------------------------------------------
@dataclass(frozen=True)
class NoiseState:
    """The noise model at one round: component variances and the rows' covariances.

    Attributes:
        theta: Component variances (c,) (in ``terms`` order).
        fit: The REML fit that gave them (None for the start).
        covariances: Each row's total covariance V_k at the last linearisation (pose level
            (N, 6, 6); corner level a list of (2 M_k, 2 M_k) arrays).
        corner_sigma2: Corner level: each picture's corner variance, px^2 (N,).
        corner_prior: Corner level: the corner noise prior, when estimated.
        correction: Kenward and Roger's correction of the estimate's covariance for the
            estimated components (:func:`~.variance.covariance_correction`) over the rows'
            unknowns (free parameters, T_cam_base, T_M_target, ...), or None.
    """

    theta: np.ndarray
    fit: Reml | None
    covariances: object
    corner_sigma2: np.ndarray | None = None
    corner_prior: CornerNoisePrior | None = None
    correction: np.ndarray | None = None


@dataclass(frozen=True)
class Linearisation:
    """The rows linearised at a solution (everything the noise model and the tests need).

    Attributes:
        v: Residuals (N, m) (pose: m = 6; corners: 2 max M_k, padded).
        H: Jacobians over the unknowns (N, m, n).
        D: Residual per platform error de (N, m, 6).
        J: Full parameter Jacobian of each row's platform (N, 6, P).
        M: The known measurement covariance (N, m, m) (pose level; None at the corner level).
        extra: (information (n, n), gradient (n,), constant) of the priors.
        within_ssr: Corner level: each picture's residual sum of squares at its own best pose
            (N,), px^2, which the corner noise and the corner test use (not the residual
            orthogonal to the pose directions at this point, its first-order value); None at
            the pose level.
    """

    v: np.ndarray
    H: np.ndarray
    D: np.ndarray
    J: np.ndarray
    M: np.ndarray | None
    extra: tuple[np.ndarray, np.ndarray, float]
    within_ssr: np.ndarray | None = None


def pose_rows(lin: Linearisation, terms: Terms, rows: np.ndarray) -> Rows:
    """The REML model of some pose-level rows."""
    D, J = lin.D[rows], lin.J[rows]
    info, grad, const = lin.extra
    C = terms.matrices(D, J, M=lin.M[rows])
    return Rows(lin.v[rows], lin.H[rows], lin.M[rows], C, terms.names,
                terms.required, info, grad, const)  # fmt: skip


@dataclass(frozen=True)
class CornerRows:
    """Corner-level rows reduced to their pose coordinates (see :func:`project_rows`)."""

    v: np.ndarray  # (N, 6)
    H: np.ndarray  # (N, 6, n)
    R: np.ndarray  # (N, 6, 6)
    J: np.ndarray  # (N, 6, P)
    ssr: np.ndarray  # (N,) within-pose residual sum of squares, px^2
    HtH: np.ndarray  # (N, n, n)
    Htv: np.ndarray  # (N, n)

    @staticmethod
    def of(lin: Linearisation) -> CornerRows:
        vr, Hr, R, _, HtH, Htv = project_rows(lin.v, lin.H, lin.D)
        return CornerRows(vr, Hr, R, lin.J, lin.within_ssr, HtH, Htv)

    def rows(self, terms: Terms, sigma2: np.ndarray, rows: np.ndarray, extra) -> Rows:
        info, grad, const = orthogonal_terms(self.ssr[rows], self.HtH[rows], self.Htv[rows],
                                             sigma2[rows])  # fmt: skip
        V0 = sigma2[rows, None, None] * np.eye(6)
        C = terms.matrices(self.R[rows], self.J[rows], sigma2[rows])
        return Rows(self.v[rows], self.H[rows], V0, C,
                    terms.names, terms.required, info + extra[0], grad + extra[1],
                    const + extra[2])  # fmt: skip


# ---- tests -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RowTests:
    """Every row's outlier tests (module docstring).

    Attributes:
        names: Test names, e.g. ("pose", "q1 reading", "q5 reading", "corners").
        statistic: Each row's statistic per test (N, t).
        threshold: Its critical value (N, t).
        dof: Degrees of freedom, in words per test (t,) (e.g. "chi2(6)", "F(2M-6, 12.3)").
        level: Size of each test (t,).
    """

    names: tuple[str, ...]
    statistic: np.ndarray
    threshold: np.ndarray
    dof: tuple[str, ...]
    level: np.ndarray

    @property
    def failing(self) -> np.ndarray:
        """Rows where some test rejects, sorted. Shape (k,)."""
        return np.flatnonzero(np.any(self.statistic > self.threshold, axis=1))

    @property
    def ratio(self) -> np.ndarray:
        """Each row's largest statistic / critical value (> 1: rejected). Shape (N,)."""
        return np.max(self.statistic / self.threshold, axis=1)

    def rule(self) -> str:
        """The rule in words, with each test's critical value."""

        def limit(j: int) -> str:
            lo, hi = np.min(self.threshold[:, j]), np.max(self.threshold[:, j])
            return f"{lo:.4g}" if np.isclose(lo, hi, rtol=1e-6) else f"{lo:.4g}–{hi:.4g}"

        pose = [j for j, n in enumerate(self.names) if n != "corners"]
        parts = []
        if pose:
            family = 100 * (1 - float(np.sum(self.level[pose])))
            tests = ", ".join(f"{self.names[j]} {self.dof[j]} > {limit(j)}" for j in pose)
            parts.append(f"its pose against the model under the per-pose error, at {family:.4g}% "
                         f"jointly ({tests})")  # fmt: skip
        for j, n in enumerate(self.names):
            if n == "corners":
                parts.append(f"its corners against its own pose, s_k²/s0_k² ~ {self.dof[j]} at "
                             f"{100 * (1 - self.level[j]):.4g}% (> {limit(j)})")  # fmt: skip
        return "a row is an outlier when one of its tests rejects: " + "; ".join(parts)

    def rejections(self, row: int) -> list[str]:
        """The tests that reject ``row``, as "name statistic > limit"."""
        return [f"{n} {self.statistic[row, j]:.4g} > {self.threshold[row, j]:.4g}"
                for j, n in enumerate(self.names)
                if self.statistic[row, j] > self.threshold[row, j]]  # fmt: skip

    def to_json_dict(self) -> dict:
        return {
            "tests": [{"name": n, "distribution": d, "size": float(lv)}
                      for n, d, lv in zip(self.names, self.dof, self.level, strict=True)],
            "statistic": self.statistic.tolist(),
            "threshold": self.threshold.tolist(),
            "rule": self.rule(),
        }  # fmt: skip


def pose_tests(terms: Terms, fitted: Rows, others: Rows | None, D: np.ndarray, J: np.ndarray,
               theta: np.ndarray, fit: Reml | None = None,
               scale_dof: np.ndarray | None = None) -> RowTests:  # fmt: skip
    """The pose tests of every row (fitted rows first, then ``others``; D, J in that order);
    with ``fit`` (the noise estimated), each fitted row under the variance components
    estimated without it (:func:`~.variance.leave_one_out`) and each statistic against
    d F(d, nu_k), nu_k the Satterthwaite degrees of freedom of those estimates
    (:func:`~.variance.row_statistics`); without, chi2(d).

    ``scale_dof`` (same order): the degrees of freedom of each row's own variance estimate
    (a picture's corner variance, which ``V0`` and the coherent term scale with), when it is
    estimated; they enter nu_k too."""
    alts = terms.alternatives(D, J)
    own = leave_one_out(fitted, fit) if fit is not None else None
    own_scale = None
    if scale_dof is not None:
        coherent = [i for i, k in enumerate(terms.kinds) if k == "coherent"]
        dV = [r.V0 + np.einsum("i,ikab->kab", theta[coherent], r.C[coherent])
              for r in (fitted, others) if r is not None and len(r.v)]  # fmt: skip
        own_scale = (np.concatenate(dV), 2.0 / np.asarray(scale_dof, float))
    rs = row_statistics(fitted, theta, [a for _, a in alts], others, own,
                        None if fit is None else fit.covariance, own_scale)  # fmt: skip
    k = len(alts)
    level = TEST_SIZE / k
    dofs = [a.shape[-1] if a.ndim == 3 else 1 for _, a in alts]
    limits, words = [], []
    for d, nu in zip(dofs, rs.dof, strict=True):
        limits.append(d * f_quantile(1 - level, d, nu))
        fin = nu[np.isfinite(nu)]
        words.append(f"chi2({d})" if fin.size == 0 else
                     f"{d}·F({d}, ν {np.min(fin):.3g}–{np.max(fin):.3g})")  # fmt: skip
    return RowTests(
        tuple(nm for nm, _ in alts),
        np.stack(rs.statistic, axis=1),
        np.stack(limits, axis=1),
        tuple(words),
        np.full(k, level),
    )


# ---- the driver --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Settled:
    """What :func:`settle` gives: the final solve, its noise and tests.

    Attributes:
        result: The last solve (at ``state``), fitted to ``rows``.
        state: The settled noise.
        tests: The rows' outlier tests at the solution.
        rows: The rows the estimate is fitted to. excluded: rows a robust solve left out.
        history: One entry per round. converged: the noise settled before the cap.
        reason: In words.
        robust: The kernel's own solve (None without a kernel).
        iterations: Solver iterations over every solve.
        seconds: Wall time of the whole (every solve, the noise model and the tests).
    """

    result: object
    state: NoiseState
    tests: RowTests
    rows: np.ndarray
    excluded: np.ndarray
    history: list = field(default_factory=list)
    converged: bool = True
    reason: str = ""
    robust: object = None
    iterations: int = 0
    seconds: float = 0.0


def halfway(old: NoiseState, new: NoiseState) -> NoiseState:
    """The noise midway between ``old`` (what a solve used) and ``new`` (what its solution
    gave): the components' mean, each row's covariance the mean of the two (V_k is linear in
    the components, so at one linearisation that is V_k at their mean), the rest from ``new``.

    Where a small change of the noise moves the solution enough to move the noise back (a
    nearly degenerate set: three pictures of a hand-eye scene, whose weak direction is
    weighted by the per-pose error itself), the rounds cycle between two states; the fixed
    point lies between them, and the solve at their midpoint lands near it."""
    if isinstance(new.covariances, np.ndarray):
        cov = 0.5 * (np.asarray(old.covariances) + new.covariances)
    else:
        cov = [0.5 * (a + b) for a, b in zip(old.covariances, new.covariances, strict=True)]
    s2 = new.corner_sigma2
    if s2 is not None and old.corner_sigma2 is not None:
        s2 = 0.5 * (old.corner_sigma2 + s2)
    return dataclasses.replace(new, theta=0.5 * (old.theta + new.theta), covariances=cov,
                               corner_sigma2=s2)  # fmt: skip


def settled_change(old: NoiseState, new: NoiseState) -> float:
    """How far the noise moved, in units of the settle tolerances (< 1: settled)."""
    if np.array_equal(old.theta, new.theta) and (
        old.corner_sigma2 is None or np.array_equal(old.corner_sigma2, new.corner_sigma2)
    ):
        return 0.0  # nothing moved: the rows' covariances are the same
    change = 0.0
    if new.fit is not None:
        if old.fit is not None and not np.array_equal(old.fit.active, new.fit.active):
            return math.inf
        sd = np.sqrt(np.maximum(np.diag(new.fit.covariance), 0.0))
        d = np.abs(new.theta - old.theta)
        scale = np.where(sd > 0, SETTLE_FRACTION * sd, 1e-300)
        act = new.fit.active | (old.theta > 0)
        if np.any(act):
            change = float(np.max(np.where(act, d / scale, 0.0)))
    if new.corner_sigma2 is not None and old.corner_sigma2 is not None:
        rel = np.max(np.abs(np.sqrt(new.corner_sigma2 / old.corner_sigma2) - 1.0))
        change = max(change, float(rel) / SETTLE_CORNER)
    return change


def settle(
    fit: Callable[[NoiseState, np.ndarray, str, object], object],
    estimate: Callable[[object, np.ndarray, NoiseState], NoiseState],
    test: Callable[[object, NoiseState, np.ndarray], RowTests],
    state0: NoiseState,
    n_rows: int,
    robust_kernel: str = "none",
    refit: bool = True,
    estimate_noise: bool = True,
    min_rows: int = 3,
) -> Settled:
    """The solve with its noise (module docstring).

    Args:
        fit: fit(state, rows, kernel, start) -> a result over all rows, fitted to ``rows``.
        estimate: estimate(result, rows, previous) -> the noise at that solution.
        test: test(result, state, rows) -> the rows' tests (``rows`` fitted, the rest not).
        state0: The start. n_rows: N.
        robust_kernel: "none", "huber" or "cauchy". refit: Gaussian refit without the
            outliers (False: report the kernel's own solve, for studies of the kernels).
        estimate_noise: False: keep ``state0`` (nothing to estimate).
        min_rows: Fewest rows a refit may keep.
    """
    t0 = time.perf_counter()
    everything = np.arange(n_rows)
    excluded = np.zeros(0, int)
    state, start, history = state0, None, []
    converged, reason = True, "the noise settled"
    result = tests = robust = None
    iterations = 0

    def run(*args):
        nonlocal iterations
        out = fit(*args)
        iterations += int(out.iterations)
        return out

    change = math.inf
    seen: set[tuple] = set()
    for outer in range(OUTER_ROUNDS):
        rows = np.setdiff1d(everything, excluded)
        if rows.size < min_rows:
            raise InputError(
                f"the outlier tests named {excluded.size} of {n_rows} rows outliers, leaving "
                f"too few to fit: the data do not follow the model; check the noise settings "
                f"and the data"
            )
        reported = False  # the last round's solve is the one to report
        last_change = math.inf
        stopped_short = False  # a solve that stops short is continued once (below)
        if estimate_noise:
            for rnd in range(NOISE_ROUNDS):
                result = run(state, rows, "none", start)
                # A solve that stopped short (its iteration cap) at a noise too small for the
                # data, e.g. the start's zero per-pose error on a nearly degenerate set, where
                # the stiff fit crawls along its weak direction, still gives the noise its
                # residuals need: REML re-solves the linearised rows at each theta, so its
                # estimate does not need the solve's stationarity; the next solve, at that
                # noise and from where this one stopped, goes on (once: a second solve that
                # stops short is reported as it is, its cap being the caller's).
                if not result.converged:
                    if stopped_short or rnd == NOISE_ROUNDS - 1:
                        reported = True  # stopped short again, or in the last round: say so
                        break
                    stopped_short = True
                try:
                    new = estimate(result, rows, state)
                except ValueError as exc:
                    if result.converged:
                        raise
                    reported, converged = True, False
                    reason = (f"the solve stopped short and the noise could not be estimated "
                              f"where it stopped ({exc})")  # fmt: skip
                    break
                change = settled_change(state, new)
                history.append({"outer": outer, "round": rnd, "theta": new.theta.tolist(),
                                "change": change,
                                "solve_converged": bool(result.converged)})  # fmt: skip
                if change < 1.0 and result.converged:
                    # settled: this solve's noise is within the tolerances of the estimate at
                    # its solution, so it is the solve to report; a last one at the new
                    # estimate would move it by a small part of its own sigmas
                    state, start = new, result
                    reported = True
                    break
                slow = rnd >= RELAX_FROM_ROUND and change > 0.5 * last_change
                last_change = change
                state, start = (halfway(state, new) if slow else new), result
            else:
                converged = False
                reason = (f"the noise model did not settle in {NOISE_ROUNDS} rounds "
                          f"(last change {change:.3g} of the tolerance)")  # fmt: skip
        if not reported:
            result = run(state, rows, "none", start)
        start = result
        tests = test(result, state, rows)
        if robust_kernel == "none":
            break
        if robust is None:
            # The kernel at the settled noise, from the method's own start (outliers pull the
            # Gaussian solve): the rows its estimate's tests reject are left out of the refit.
            robust = run(state, everything, robust_kernel, None)
            robust_tests = test(robust, state, everything)
            if not refit:
                return Settled(robust, state, robust_tests, everything, excluded, history,
                               converged, reason, robust, iterations,
                               time.perf_counter() - t0)  # fmt: skip
            named = robust_tests.failing
        else:
            # Then one row at a time (Baarda's iterative data snooping): the fitted row its
            # test rejects most is left out and the noise settled again, so an outlier that the
            # others' inflation of the noise hid shows once they are gone; left-out rows that
            # now pass as predictions come back.
            ratio = tests.ratio
            inside = [k for k in rows if ratio[k] > 1.0]
            if inside:
                named = np.union1d(excluded, [max(inside, key=lambda k: ratio[k])])
            else:
                named = np.array([k for k in excluded if ratio[k] > 1.0], int)
        if np.array_equal(named, excluded) or tuple(named) in seen:
            break
        seen.add(tuple(excluded))
        excluded = named
    return Settled(result, state, tests, np.setdiff1d(everything, excluded), excluded,
                   history, converged, reason, robust, iterations,
                   time.perf_counter() - t0)  # fmt: skip


def with_noise_info(result, settled: Settled, terms: Terms, extra: dict | None = None):
    """The result with the noise model, the tests and the convergence verdict in it."""
    from spherical_calib.calibration.result import with_tests

    state = settled.state
    ppe = terms.per_pose_error(state.theta, state.fit)
    comps = []
    fit = state.fit
    for i, name in enumerate(terms.names):
        entry = {"name": name, "sigma": float(math.sqrt(max(state.theta[i], 0.0)))}
        if fit is not None:
            entry["estimated"] = bool(fit.active[i])
            p = fit.relative_precision[i]
            if math.isfinite(p):
                entry["relative_precision"] = float(p)
            if i < len(fit.lrt) and math.isfinite(fit.lrt[i]):
                entry["likelihood_ratio"] = float(fit.lrt[i])
                entry["p_value"] = float(fit.p_value[i])
                entry["supported"] = bool(fit.p_value[i] < fit.test_size)
        comps.append(entry)
    info = {
        "components": comps,
        "rounds": settled.history,
        "converged": settled.converged,
        "reason": settled.reason,
        "lrt_threshold": ppe.test_rule(),
    }
    if fit is not None:
        # What a prediction's reference distribution needs (validate: F(6, nu) per new row).
        info["covariance"] = {
            "names": list(terms.names),
            "matrix": np.asarray(fit.covariance, float).tolist(),
            "convention": "Cov(theta) of the components' variances theta = sigma^2 (rad^2, "
            "m^2; relative for the coherent corner error and the scale)",
        }
    info.update(extra or {})
    out = with_tests(result, settled.tests, settled.rows)
    new_info = dict(out.info, noise_model=info)
    # The whole solve's time (every round's solve, the noise model, the tests), the last
    # marginals apart.
    new_info["time_solve_s"] = settled.seconds - float(out.info.get("time_marginals_s", 0.0))
    rob = settled.robust
    if rob is not None:
        new_info["robust_stage"] = {"kernel": rob.robust, "iterations": rob.iterations,
                                    "cost_final": rob.cost_final, "converged": rob.converged,
                                    "convergence": rob.convergence}  # fmt: skip
        if settled.result is not rob:
            new_info["refit"] = ("Gaussian refit on the rows not named outliers, the noise "
                                 "settled again")  # fmt: skip
    converged = out.converged and settled.converged
    convergence = out.convergence if settled.converged else (
        f"{out.convergence}; {settled.reason}")  # fmt: skip
    if settled.state.correction is not None and settled.state.fit is not None:
        out = _corrected(out, settled.state.correction)
        info["covariance_correction"] = (
            "Kenward-Roger: the estimate's covariance includes the effect of the estimated "
            "variance components")  # fmt: skip
        new_info["noise_model"] = info
    if rob is not None and settled.result is not rob and not rob.converged:
        converged = False
        convergence = f"{convergence}; robust stage {rob.convergence}"
    return dataclasses.replace(out, info=new_info, per_pose_error=ppe, converged=converged,
                               convergence=convergence, iterations=settled.iterations)  # fmt: skip


def _corrected(result, correction: np.ndarray):
    """The result with ``correction`` (over the free parameters and the two poses first, the
    refined intrinsics last) added to its covariance and to the intrinsics' blocks."""
    P = result.n_params
    idx = np.concatenate([np.flatnonzero(result.estimated), P + np.arange(12)])
    cov = result.covariance.copy()
    cov[np.ix_(idx, idx)] += correction[: idx.size, : idx.size]
    shared = result.intrinsics_covariance
    n = idx.size
    if shared is not None and correction.shape[0] >= n + 9:  # the refined intrinsics: last 9
        C_kk = shared[0] + correction[n : n + 9, n : n + 9]
        C_uk = shared[1].copy()
        C_uk[idx] += correction[:n, n : n + 9]
        shared = (0.5 * (C_kk + C_kk.T), C_uk)
    return dataclasses.replace(result, covariance=0.5 * (cov + cov.T),
                               intrinsics_covariance=shared)  # fmt: skip


__all__ = [
    "NOISE_ROUNDS",
    "RELAX_FROM_ROUND",
    "PER_POSE_MODES",
    "CornerRows",
    "Linearisation",
    "NoiseState",
    "RowTests",
    "Settled",
    "Terms",
    "pose_rows",
    "pose_tests",
    "settle",
    "halfway",
    "settled_change",
    "with_noise_info",
]
