"""Variance components by REML, the rows' tests at their stated size, and the corner noise prior.

**The model** (linearised at a solution). Rows k = 1..N (a pose observation, or a picture's
corners) are independent; row k has the residual v_k (m_k,) and the Jacobian H_k (m_k, n) over
the n unknowns, and covariance

    V_k(theta) = V0_k + sum_i theta_i C_ik ,       theta_i >= 0,

V0_k the part that is known (a picture's corner noise, a row's given pose covariance) and
C_ik the covariance of component i per unit variance (for a joint reading's error
a_k a_k^T, a_k the residual's derivative by that reading; for the platform's translation error
B_k B_k^T, B_k the residual's derivative by the platform's displacement). Priors on the
unknowns enter as pseudo-observations with information Lambda (known, no component).

**REML.** The variances theta maximise the restricted likelihood (the likelihood of the
residuals after the unknowns are estimated, which counts the degrees of freedom the estimate
uses up; plain maximum likelihood would under-state every variance)

    l_R(theta) = -1/2 [ sum_k log |V_k| + log |N| + y^T R y ],   N = sum_k H_k^T W_k H_k + Lambda,

W_k = V_k^-1 and R = W - W H N^-1 H^T W (over all rows). :func:`reml` uses Fisher scoring,
score_i = 1/2 (y^T R C_i R y - tr(R C_i)), information I_ij = 1/2 tr(R C_i R C_j), both
computed block by block (R couples the rows only through N^-1), with a line search on l_R and
the constraint theta_i >= 0 kept by an active set (a component whose update would go negative
is held at 0 while its score there is negative: the Kuhn–Tucker condition). The covariance of
the estimate is I^-1 over the estimated components, those held at 0 included (a variance at
its boundary is still an estimate, as uncertain as the information says: a new row's
predicted covariance that leaves it out is itself uncertain, and its nu says so); a sigma's
relative precision is sd(theta_i) / (2 theta_i).

**Which components the data support** (:func:`select`): each tested component is kept only
when its likelihood-ratio statistic 2 (l_R(all) - l_R(without it)) is significant against its
null distribution, the 50:50 mixture of chi2(0) and chi2(1) (a variance tested at its
boundary, Self & Liang 1987; :func:`boundary_p_value`). The k tested components of a fit are
one family at :data:`TERM_TEST_SIZE` (1%), each at 1% / k (Bonferroni), so that on data with
none of those error terms a fit keeps one in at most 1% of data sets (k = 1: the mixture's 99%
point, :data:`LRT_THRESHOLD`). The weakest is dropped first and the others refitted. A
component the test does not support is **held at 0, not removed**: the rows are weighted as if
it were absent (so the estimate's covariance is the one without it), but, as for a variance
REML holds at its boundary, its row of Cov(theta) is the information's at 0, which the tests'
and the predictions' nu count. The data cannot tell a small variance from none; leaving it out
of nu would predict a new row as if it were known to be absent (on a one-way model of six
groups whose effect the test drops in 61% of the data sets, a new group's 5% prediction test
rejects 4.9% of those with the rule and 6.6% with the term removed;
``tests/test_per_pose_terms.py``).

**Row tests** (:func:`row_statistics`). For an alternative in which row k has an extra error
A_k nabla (A_k (m_k, d): a pose shift, a joint reading offset), the generalised likelihood ratio
statistic is

    T_k = b^T (A^T W Q_vv W A)^-1 b,   b = A^T W v_k,   Q_vv,k = V_k - H_k N^-1 H_k^T

(Teunissen's test of a specified alternative; Baarda's w-test when d = 1). In the linear
Gaussian model T_k ~ chi2(d) exactly under the null, with the variances known. With them
estimated, the row is judged under the variances estimated without it (:func:`leave_one_out`,
the externally studentised statistic: otherwise a bad row inflates the noise that judges it
and its test loses power, while against chi2(d) the deletion estimate's own scatter makes the
test too liberal); Q_vv,k is then the covariance of the fitted residual when every row's noise
is that of the deletion estimate while the fit weighted it at theta (a sandwich, positive
semi-definite: :func:`_fitted_residual_covariance`), and T_k / d is referred to F(d, nu_k),
nu_k Satterthwaite's degrees of freedom of the estimated scale (:func:`row_statistics`; on a
one-way model with 12 groups the 1% test rejects 1.1%, against 2.4% with chi2 and 0.3% with
the variances fitted to the row too).

**Corner noise prior** (:func:`moderated_variances`). A picture's own free-pose residual gives
its corner variance s_k^2 with nu_k = 2 M_k - 6 degrees of freedom. The pictures' true
variances differ (a head-on board and a tilted one differ by 2x), so they are modelled as draws
from a scaled inverse-chi-square prior, 1 / sigma_k^2 ~ chi2(nu0) / (nu0 s0_k^2), whose
hyper-parameters come from all the pictures (Smyth's moment estimates on log s_k^2). Its scale
follows the pictures' geometry where there are :data:`TREND_MIN_PICTURES` or more: log s0_k^2
is linear in the log cosine of the board's tilt and the log of its distance (the slopes by
least squares on log s_k^2, Smyth's limma-trend; nu0 from the scatter about that line), so that
a tilted board is expected to be noisier rather than judged an outlier for it (on rendered
five-bars: nu0 rises from about 200 to 1000, and clean pictures the corner test named
outliers, 6 and 4 in two sets of 30 devices against 1.5 expected, fall to 2 and 1). Each
picture is then weighted by its posterior variance (nu0 s0_k^2 + nu_k s_k^2) / (nu0 + nu_k)
(shrunk towards the others': not fitted to the picture alone) and tested against the prior:
s_k^2 / s0_k^2 ~ F(nu_k, nu0) exactly under the model (nu0 = inf: the pictures share one
variance, or the trend's, chi2(nu_k) / nu_k). The hyper-parameters are re-estimated without
the pictures the test rejects until the set settles, so a picture with misdetected corners does
not widen the prior that judges it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from spherical_calib.measurements import trend_scale
from spherical_calib.stats import (
    chi2_quantile,
    chi2_sf,
    digamma,
    f_sf,
    trigamma,
    trigamma_inverse,
)

#: Size of the test of a fit's optional components, as a family (each of k at 1% / k).
TERM_TEST_SIZE = 0.01


def boundary_threshold(size: float) -> float:
    """The (1 - size) point of 1/2 chi2(0) + 1/2 chi2(1), the null distribution of the
    likelihood-ratio statistic of one variance tested at its boundary (0)."""
    return float(chi2_quantile(1, 1.0 - 2.0 * size))


def boundary_p_value(lr) -> np.ndarray:
    """P(1/2 chi2(0) + 1/2 chi2(1) >= lr): 1/2 P(chi2(1) >= lr) for lr > 0, 1 at lr = 0 (NaN
    stays NaN: not tested)."""
    lr = np.asarray(lr, float)
    with np.errstate(invalid="ignore"):
        p = np.where(lr > 0, 0.5 * chi2_sf(np.maximum(lr, 0.0), 1), 1.0)
    return np.where(np.isnan(lr), np.nan, p)


#: 99% point of 1/2 chi2(0) + 1/2 chi2(1): one tested component alone is kept above it.
LRT_THRESHOLD = boundary_threshold(TERM_TEST_SIZE)
#: The threshold :func:`select` applies to a single tested component (see its docstring).
SELECTION_THRESHOLD = LRT_THRESHOLD
#: Fisher scoring stops when every step is below this fraction of the component's sd.
STEP_TOLERANCE = 1e-6
MAX_ITERATIONS = 200
#: A component keeping less than this fraction of its information once the unknowns are fitted
#: has none (:func:`_score_information`): rounding is all that is left of it.
ABSORBED = 1e-9


@dataclass(frozen=True)
class Rows:
    """A linearised model of independent rows with variance components (module docstring).

    Rows of different sizes are padded to m = max m_k: padded entries have v = 0, H = 0,
    V0 = I and C = 0, which leave every sum unchanged.

    Attributes:
        v: Residuals at the linearisation point. Shape (N, m).
        H: Their Jacobians over the unknowns. Shape (N, m, n).
        V0: Known covariance part. Shape (N, m, m).
        C: Unit covariance of each component. Shape (c, N, m, m).
        names: Component names (c,).
        required: Components that cannot be dropped (e.g. a measurement noise estimated
            because nothing gives it). Shape (c,).
        extra_information: Information Lambda of what else the unknowns are fitted to and no
            component scales: their priors, and at the corner level each picture's
            within-pose residual (see :func:`project_rows`). Shape (n, n).
        extra_gradient: Its gradient g at the linearisation point: the extra cost of a step
            delta is c + 2 g^T delta + delta^T Lambda delta. Shape (n,).
        extra_constant: Its value c at the linearisation point.
    """

    v: np.ndarray
    H: np.ndarray
    V0: np.ndarray
    C: np.ndarray
    names: tuple[str, ...]
    required: np.ndarray
    extra_information: np.ndarray
    extra_gradient: np.ndarray
    extra_constant: float = 0.0

    @property
    def n_components(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class Reml:
    """A REML fit of the variance components.

    Attributes:
        theta: Variance of each component (0 where not active). Shape (c,).
        active: Components estimated (the others held at 0). Shape (c,).
        covariance: Covariance of theta: the inverse information over the components
            estimated, the active ones and those held at 0 by the boundary (0 for components
            not estimated). Shape (c, c).
        loglik: The restricted log-likelihood at theta (up to a constant).
        iterations: Fisher scoring iterations. converged: the step tolerance was met.
        lrt: Likelihood-ratio statistic of each tested component against the fit without it
            (for a component the test dropped, against the fit it was dropped from; 0 for one
            REML holds at 0; NaN for components not tested), filled by :func:`select`.
            Shape (c,).
        test_size: The size each tested component's test has (the family's size / k); NaN
            when nothing was tested.
    """

    theta: np.ndarray
    active: np.ndarray
    covariance: np.ndarray
    loglik: float
    iterations: int
    converged: bool
    lrt: np.ndarray = field(default_factory=lambda: np.zeros(0))
    test_size: float = math.nan

    @property
    def p_value(self) -> np.ndarray:
        """Each tested component's p-value against 1/2 chi2(0) + 1/2 chi2(1) (NaN where not
        tested): it is supported (kept) where p < ``test_size``. Shape (c,)."""
        return boundary_p_value(self.lrt) if self.lrt.size else np.zeros(0)

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviation of each component, sqrt(theta). Shape (c,)."""
        return np.sqrt(np.maximum(self.theta, 0.0))

    @property
    def relative_precision(self) -> np.ndarray:
        """sd(sigma_i) / sigma_i = sd(theta_i) / (2 theta_i) (NaN where theta_i = 0)."""
        sd = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.theta > 0, sd / (2 * self.theta), np.nan)


@dataclass(frozen=True)
class _State:
    """Everything the score, the information and the tests need at one theta."""

    W: np.ndarray  # (N, m, m)
    WH: np.ndarray  # (N, m, n)
    Ni: np.ndarray  # (n, n)
    Wv: np.ndarray  # (N, m): W_k v'_k with v' the residual re-solved at this theta
    v: np.ndarray  # (N, m): v'
    loglik: float


def _state(rows: Rows, theta: np.ndarray) -> _State | None:
    V = rows.V0 + np.einsum("i,ikab->kab", theta, rows.C)
    try:
        L = np.linalg.cholesky(V)
    except np.linalg.LinAlgError:
        return None
    W = np.linalg.inv(V)
    WH = W @ rows.H
    Lam = rows.extra_information
    n = rows.H.shape[-1]
    N = rows.H.reshape(-1, n).T @ WH.reshape(-1, n) + Lam
    sign, logdet_n = np.linalg.slogdet(N)
    if sign <= 0:
        return None
    Ni = np.linalg.inv(N)
    g = np.einsum("kma,km->a", WH, rows.v) + rows.extra_gradient
    delta = -Ni @ g
    v = rows.v + np.einsum("kma,a->km", rows.H, delta)
    Wv = np.einsum("kab,kb->ka", W, v)
    extra = rows.extra_constant + 2.0 * rows.extra_gradient @ delta + delta @ Lam @ delta
    quad = float(np.sum(v * Wv) + extra)
    logdet_v = 2.0 * float(np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1))))
    return _State(W, WH, Ni, Wv, v, -0.5 * (logdet_v + logdet_n + quad))


def _score_information(rows: Rows, st: _State) -> tuple[np.ndarray, np.ndarray]:
    C = rows.C
    Z = st.W[None] @ C  # W_k C_ik
    tr_wc = np.einsum("ikaa->i", Z)
    X = C @ st.WH[None]  # C_ik W_k H_k
    n = st.WH.shape[-1]
    M = st.WH.reshape(-1, n).T @ X.reshape(len(C), -1, n)  # sum_k H^T W C_i W H
    tr_rc = tr_wc - np.einsum("ab,iba->i", st.Ni, M)
    q = np.einsum("km,ikmn,kn->i", st.Wv, C, st.Wv)
    c = len(C)
    s1 = Z.reshape(c, -1) @ np.swapaxes(Z, -1, -2).reshape(c, -1).T  # tr(Z_i Z_j)
    Y = st.W[None] @ X @ st.Ni
    s2 = X.reshape(c, -1) @ Y.reshape(c, -1).T
    NM = st.Ni[None] @ M
    s3 = np.einsum("iab,jba->ij", NM, NM)
    score, info = 0.5 * (q - tr_rc), 0.5 * (s1 - 2.0 * s2 + s3)
    # A component the unknowns absorb (C_i in what they fit, P C_i P = 0) has no information
    # and no score: what the subtractions leave of them is rounding, of either sign, and would
    # wake it and spoil the others' covariance. Judged against tr((W C_i)^2), its information
    # before the unknowns take their share (scale-free).
    absorbed = np.diag(info) <= ABSORBED * 0.5 * np.diag(s1)
    score[absorbed] = 0.0
    info[absorbed, :] = 0.0
    info[:, absorbed] = 0.0
    return score, info


def _fit_from(theta: np.ndarray, active: np.ndarray, allowed: np.ndarray, info: np.ndarray,
              st: _State, iterations: int, converged: bool) -> Reml:  # fmt: skip
    """The fit at ``theta``; its covariance is the inverse information over every estimated
    component, those REML holds at 0 included: at the boundary the estimate is still an
    estimate (from these data the variance could as well be the information's sd), so what
    uses Cov(theta) (the tests' and predictions' nu) counts its uncertainty too. Components
    not ``allowed`` (held out, or dropped by :func:`select`) have none, nor has one without
    information (:data:`ABSORBED`): the data say nothing of it."""
    c = len(theta)
    cov = np.zeros((c, c))
    a = np.flatnonzero((allowed | active) & (np.diag(info) > 0))
    if a.size:
        # inverted at unit diagonal: the components' units (rad^2, m^2, relative) spread the
        # information over many decades, where a plain pseudo-inverse's cut is not
        # scale-free and would drop the small ones
        block = info[np.ix_(a, a)]
        d = np.sqrt(np.maximum(np.diag(block), 1e-300))
        cov[np.ix_(a, a)] = np.linalg.pinv(block / np.outer(d, d), hermitian=True) / np.outer(d, d)
    return Reml(theta, active, cov, st.loglik, iterations, converged, np.full(c, np.nan))


def reml(
    rows: Rows,
    theta0: np.ndarray,
    active: np.ndarray | None = None,
    max_iterations: int = MAX_ITERATIONS,
) -> Reml:
    """REML estimate of the variance components by Fisher scoring (module docstring).

    Args:
        rows: The linearised model.
        theta0: Start (c,); must give positive definite covariances.
        active: Components to estimate (default all); the others are held at 0.
        max_iterations: Iteration cap.

    Raises:
        ValueError: the start does not give positive definite row covariances.
    """
    c = rows.n_components
    theta = np.array(theta0, dtype=float)
    allowed = np.ones(c, bool) if active is None else np.asarray(active, bool).copy()
    theta[~allowed] = 0.0
    act = allowed & ((theta > 0) | rows.required)
    # A component starting at 0 is activated by the Kuhn-Tucker check below.
    st = _state(rows, theta)
    if st is None:
        raise ValueError("the start of the variance components is not positive definite")
    converged = False
    iterations = 0
    info = np.zeros((c, c))
    while iterations < max_iterations:
        iterations += 1
        score, info = _score_information(rows, st)
        # Kuhn-Tucker: a component held at 0 with a positive score wants to grow.
        wake = allowed & ~act & (score > 0)
        act = act | wake
        a = np.flatnonzero(act)
        if a.size == 0:
            converged = True
            break
        step = np.zeros(c)
        step[a] = np.linalg.lstsq(info[np.ix_(a, a)], score[a], rcond=1e-12)[0]
        # Keep theta >= 0: cut the step at the boundary of the first component to reach it.
        neg = (theta + step < 0) & act & ~rows.required
        t = 1.0
        for _ in range(40):
            trial = theta + t * step
            hit = trial < 0
            if np.any(hit & rows.required):
                t *= 0.5
                continue
            trial = np.where(hit, 0.0, trial)
            new = _state(rows, trial)
            if new is not None and new.loglik >= st.loglik - 1e-10 * abs(st.loglik):
                break
            t *= 0.5
        else:
            converged = True  # no step improves: at the optimum to working precision
            break
        act = act & ~(neg & (trial == 0))
        sd = np.sqrt(np.maximum(np.diag(np.linalg.pinv(info[np.ix_(a, a)])), 1e-300))
        small = np.all(np.abs(t * step[a]) <= STEP_TOLERANCE * sd)
        theta, st = trial, new
        if small and not np.any(wake):
            converged = True
            break
    score, info = _score_information(rows, st)
    return _fit_from(theta, act, allowed, info, st, iterations, converged)


def select(rows: Rows, theta0: np.ndarray, size: float = TERM_TEST_SIZE,
           tested: np.ndarray | None = None,
           reported: np.ndarray | None = None) -> Reml:  # fmt: skip
    """REML with only the components the data support (module docstring).

    The ``tested`` components (default: every one that is not required) and the ``reported``
    ones (default none) are one family of tests at ``size``, each at size / k, k their number.
    A tested component is kept only while its likelihood-ratio statistic against the fit
    without it reaches the (1 - size / k) point of 1/2 chi2(0) + 1/2 chi2(1) (the weakest
    dropped first, the others refitted after each drop); a dropped one is held at 0 with its
    information's uncertainty in Cov(theta), as REML's own boundary estimates are. A reported
    component keeps its REML estimate (0 at the boundary) whatever its test says, which is
    only reported; so do the components in neither.

    Returns:
        The fit, with ``lrt`` (every tested and reported component's statistic; the reported
        ones' against the final fit) and ``test_size``.
    """
    tested = ~rows.required if tested is None else np.asarray(tested, bool) & ~rows.required
    reported = (np.zeros(rows.n_components, bool) if reported is None
                else np.asarray(reported, bool) & ~rows.required & ~tested)  # fmt: skip
    k = int(np.sum(tested | reported))
    level = size / k if k else math.nan
    threshold = boundary_threshold(level) if k else math.inf
    fit = reml(rows, theta0)
    lrt = np.full(rows.n_components, np.nan)
    allowed = np.ones(rows.n_components, bool)  # estimated (active, or held at 0 by REML)
    while True:
        candidates = [i for i in np.flatnonzero(fit.active & allowed) if tested[i]]
        if not candidates:
            break
        trials = {}
        for i in candidates:
            keep = allowed.copy()
            keep[i] = False
            sub = reml(rows, np.where(keep, fit.theta, 0.0), keep)
            lrt[i] = max(2.0 * (fit.loglik - sub.loglik), 0.0)
            trials[i] = sub
        weakest = min(candidates, key=lambda i: lrt[i])
        if lrt[weakest] >= threshold:
            break
        fit = trials[weakest]
        allowed[weakest] = False  # its statistic stays the one it was dropped on
    for i in np.flatnonzero(reported & fit.active):
        keep = allowed.copy()
        keep[i] = False
        sub = reml(rows, np.where(keep, fit.theta, 0.0), keep)
        lrt[i] = max(2.0 * (fit.loglik - sub.loglik), 0.0)
    # a component REML holds at 0 has likelihood ratio 0
    lrt[(tested | reported) & allowed & ~fit.active] = 0.0
    if not np.all(allowed):
        # the dropped components are held at 0, their uncertainty counted (docstring)
        st = _state(rows, fit.theta)
        _, info = _score_information(rows, st)
        fit = _fit_from(fit.theta, fit.active, np.ones(rows.n_components, bool), info, st,
                        fit.iterations, fit.converged)  # fmt: skip
    return Reml(fit.theta, fit.active, fit.covariance, fit.loglik, fit.iterations,
                fit.converged, lrt, level)  # fmt: skip


def covariance_correction(rows: Rows, fit: Reml) -> np.ndarray:
    """Kenward and Roger's small-sample correction of the estimate's covariance, 2 Lambda.

    The covariance of the unknowns at the estimated variances, Phi = N^-1, understates their
    error when the variances are themselves estimated from few rows: the estimate's weights
    vary with theta_hat, and Phi(theta_hat) is a biased estimate of Phi(theta). To first
    order in Cov(theta_hat) = W (the REML information's inverse) the covariance is
    Phi + 2 Lambda with (components linear in theta)

        Lambda = Phi [ sum_ij W_ij (Q_ij - P_i Phi P_j) ] Phi,
        P_i = sum_k H^T W C_i W H,   Q_ij = sum_k H^T W C_i W C_j W H

    (Kenward & Roger 1997). It vanishes as the rows grow (W -> 0) and without estimated
    components. Returns 2 Lambda over the unknowns (n, n).
    """
    n = rows.H.shape[-1]
    active = np.flatnonzero(fit.active)
    if active.size == 0:
        return np.zeros((n, n))
    st = _state(rows, fit.theta)
    if st is None:
        raise ValueError("the variance components do not give positive definite covariances")
    C = rows.C[active]
    W = fit.covariance[np.ix_(active, active)]
    X = C @ st.WH[None]  # C_i W H
    P = st.WH.reshape(-1, n).T @ X.reshape(len(C), -1, n)
    Q = np.einsum("ikma,jkmb->ijab", X, st.W[None] @ X)
    inner = np.einsum("ij,ijab->ab", W, Q) - np.einsum(
        "ij,iab,bc,jcd->ad", W, P, st.Ni, P, optimize=True
    )
    return 2.0 * st.Ni @ inner @ st.Ni


def leave_one_out(rows: Rows, fit: Reml) -> np.ndarray:
    """Each row's variance components estimated without it, to first order (the one-step
    deletion update of the REML estimate, theta_(-k) = theta - I^-1 s_k, s_k the row's share
    of the score; clipped at 0). A row then is not judged by a noise level it inflated itself:
    one reading off by 6 sigma among 36 pictures doubles that reading's estimated variance.

    Returns:
        (N, c) variances, one row per row of ``rows``.
    """
    theta = fit.theta
    N = len(rows.v)
    active = np.flatnonzero(fit.active)
    if active.size == 0:
        return np.tile(theta, (N, 1))
    st = _state(rows, theta)
    C = rows.C[active]
    WCW = st.W[None] @ C @ st.W[None]  # (a, N, m, m)
    q = np.einsum("km,ikmn,kn->ki", st.v, WCW, st.v)
    tr = np.einsum("ikaa->ki", st.W[None] @ C)
    tr -= np.einsum("ab,kma,ikmn,knb->ki", st.Ni, rows.H, WCW, rows.H, optimize=True)
    score = 0.5 * (q - tr)  # (N, a)
    _, info = _score_information(rows, st)
    step = score @ np.linalg.pinv(info[np.ix_(active, active)]).T
    out = np.tile(theta, (N, 1))
    out[:, active] = np.maximum(theta[active] - step, 0.0)
    return out


def _fitted_residual_covariance(rows: Rows, st: _State, delta: np.ndarray, V: np.ndarray,
                                hnh: np.ndarray) -> np.ndarray:  # fmt: skip
    """Each fitted row's residual covariance (N, m, m) when the rows' true covariances are
    those at its own variance components, theta + delta_k (delta (N, c): its deletion
    estimate's change), while the fit weighted them at theta.

    The residuals are v = (I - H N^-1 H^T W) y (the priors' rows too), so under
    Cov(y_j) = V_j(theta + delta_k) row k's is the sandwich

        V_k - h_k W_k V_k - V_k W_k h_k + G_k S_k G_k^T,   h_k = H_k N^-1 H_k^T, G_k = H_k N^-1,
        S_k = sum_j H_j^T W_j V_j W_j H_j + Lambda = N + sum_i delta_ki P_i,
        P_i = sum_j H_j^T W_j C_ij W_j H_j,

    with V_k = V_k(theta + delta_k). It is V_k - h_k when delta_k = 0, and positive
    semi-definite whatever delta_k >= -theta: V_k - h_k with a row's smaller deletion variance
    and the fit's larger leverage is not (a gross outlier inflates the per-pose error that
    the fit weighted every row by, and its statistic came out negative, the outlier unseen)."""
    n = st.WH.shape[-1]
    X = rows.C @ st.WH[None]  # C_ij W_j H_j (c, N, m, n)
    P = st.WH.reshape(-1, n).T @ X.reshape(len(rows.C), -1, n)  # (c, n, n)
    dS = np.einsum("ki,iab->kab", delta, P)  # S_k - N (N, n, n)
    G = rows.H @ st.Ni  # (N, m, n); G_k N G_k^T = h_k
    hWV = hnh @ st.W @ V
    return V - hWV - np.swapaxes(hWV, -1, -2) + hnh + G @ dS @ np.swapaxes(G, -1, -2)


@dataclass(frozen=True)
class RowStatistics:
    """What :func:`row_statistics` gives, one entry per alternative.

    Attributes:
        statistic: (N,) statistics T_k, chi2(d) under the null with the variances known.
        dof: (N,) Satterthwaite degrees of freedom nu_k of the variances the statistic is
            scaled by (inf when they are known): T_k / d ~ F(d, nu_k) under the null.
    """

    statistic: list[np.ndarray]
    dof: list[np.ndarray]


def row_statistics(rows: Rows, theta: np.ndarray, alternatives: list[np.ndarray],
                   others: Rows | None = None, theta_rows: np.ndarray | None = None,
                   theta_covariance: np.ndarray | None = None,
                   own_scale: tuple[np.ndarray, np.ndarray] | None = None,
                   ) -> RowStatistics:  # fmt: skip
    """The test statistic T_k of each alternative for every row (module docstring), and the
    degrees of freedom of its reference distribution.

    Args:
        rows: The fitted rows, linearised at the estimate: their residuals are the estimate's
            (a GLS solution's, or a robust kernel's, which are not re-solved here).
        theta: The variance components.
        alternatives: Each (N, m, d) (N the rows of ``rows``, then of ``others``): the
            directions of the extra error in every row.
        others: Rows linearised at the same point that the estimate was not fitted to (e.g.
            named outliers): they are tested as predictions, with Q = V + H N^-1 H^T.
        theta_rows: Each fitted row's own variance components (N, c) (e.g.
            :func:`leave_one_out`); default ``theta`` for every row.
        theta_covariance: Covariance of the estimated components (c, c) (``Reml.covariance``;
            None: known). With it each statistic's scale S_k = (A^T W Q W A)^-1 is an
            estimate, and nu_k = 2 d / sum_ij Cov(theta)_ij tr(M^-1 dM_i M^-1 dM_j),
            M = S_k^-1, dM_i its derivative by theta_i (Satterthwaite's match of the
            variance of S_k to a scaled chi-square's; d = 1 gives 2 S^2 / Var(S)). The
            deletion estimates of ``theta_rows`` are independent of their row, so T_k / d is
            then F(d, nu_k) to that order: the statistic is externally studentised.
        own_scale: (dV (N + N_o, m, m), r (N + N_o,)): each row's covariance also scales with
            a variance estimated from that row's own data, independently of its residual
            (a picture's corner variance, from the residual orthogonal to its pose): V_k
            moves by dV_k per unit relative change of that estimate, whose relative variance
            is r_k (2 / its dof). It enters nu_k as one more independent term,
            r_k tr((M^-1 dM)^2) / d.

    Returns:
        The statistics and their degrees of freedom.
    """
    st = _state(rows, theta)
    if st is None:
        raise ValueError("the variance components do not give positive definite covariances")
    if theta_rows is None:
        W, V = st.W, None
    else:
        V = rows.V0 + np.einsum("ki,ikab->kab", theta_rows, rows.C)
        W = np.linalg.inv(V)
    groups = [(rows, W, V, st.W, -1.0)]
    if others is not None and len(others.v):
        Vo = others.V0 + np.einsum("i,ikab->kab", theta, others.C)
        Wo = np.linalg.inv(Vo)
        groups.append((others, Wo, Vo, Wo, 1.0))
    active, cov = np.zeros(0, int), np.zeros((0, 0))
    if theta_covariance is not None:
        active = np.flatnonzero(np.any(theta_covariance != 0.0, axis=1))
        cov = theta_covariance[np.ix_(active, active)]
    if own_scale is not None:
        own_dV, own_r = (np.asarray(a, float) for a in own_scale)
        if own_dV.shape[0] != own_r.shape[0]:
            raise ValueError("own_scale: dV and r must have one entry per row")
    scaled = active.size > 0 or own_scale is not None
    stats, dofs = [[] for _ in alternatives], [[] for _ in alternatives]
    start = 0
    HNH = [g[0].H @ st.Ni @ np.swapaxes(g[0].H, -1, -2) for g in groups]
    for (grp, W, V, W_theta, sign), hnh in zip(groups, HNH, strict=True):
        Wv = np.einsum("kab,kb->ka", W, grp.v)
        if V is None:
            V = grp.V0 + np.einsum("i,ikab->kab", theta, grp.C)
            Q = V + sign * hnh
        elif sign < 0:
            Q = _fitted_residual_covariance(rows, st, theta_rows - theta, V, hnh)
        else:
            Q = V + hnh
        n = len(grp.v)
        if scaled:
            # The degrees of freedom are the design's, at theta (not at a row's own deletion
            # estimate, which a large residual lowers). d(W Q W)/d theta_i with N held (its
            # change is O(1/N) of the row's): W C W - W C P - P C W, P = W Q W (the same for
            # fitted rows and predictions).
            Wt = W_theta
            Qt = grp.V0 + np.einsum("i,ikab->kab", theta, grp.C) + sign * hnh
            P = Wt @ Qt @ Wt
            dV = grp.C[active]  # (a, n, m, m)
            if own_scale is not None:
                dV = np.concatenate([dV, own_dV[None, start : start + n]])
            WC = Wt[None] @ dV
            dP = WC @ Wt[None] - WC @ P[None] - np.swapaxes(WC @ P[None], -1, -2)
            if own_scale is not None and sign < 0:
                # a fitted row's own scale also moves N through that row alone, exactly:
                # dQ = dV - h W dV W h, h = H N^-1 H^T (a row that carries much of the fit's
                # weight needs it)
                WhW = Wt @ hnh @ Wt
                dP[-1] = dP[-1] - WhW @ dV[-1] @ WhW
        for j, A_all in enumerate(alternatives):
            A = A_all[start : start + n]
            WA = W @ A  # (n, m, d)
            b = np.einsum("kmd,km->kd", A, Wv)
            M = np.swapaxes(WA, -1, -2) @ Q @ WA
            Mi = np.linalg.pinv(M, rcond=1e-10, hermitian=True)
            stats[j].append(np.einsum("kd,kd->k", b, np.einsum("kde,ke->kd", Mi, b)))
            if not scaled:
                dofs[j].append(np.full(n, np.inf))
                continue
            At = np.swapaxes(A, -1, -2)
            Mt = np.linalg.pinv(At @ P @ A, rcond=1e-10, hermitian=True)
            X = Mt[None] @ (At[None] @ dP @ A[None])  # M^-1 dM_i (a [+ 1], n, d, d)
            r = None if own_scale is None else own_r[start : start + n]
            dofs[j].append(_satterthwaite_dof(X, cov, r, A.shape[-1]))
        start += n
    return RowStatistics([np.concatenate(o) for o in stats], [np.concatenate(o) for o in dofs])


def prediction_dof(
    S: np.ndarray,
    dS: np.ndarray,
    theta_covariance: np.ndarray,
    own_scale: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Degrees of freedom nu_k of a new row's statistic r_k^T S_k^-1 r_k / m under estimated
    variance components: the row's own case of :func:`row_statistics` (a prediction tested for
    a shift in every direction, d = m), for rows the estimate never saw.

    S_k = S_0 + sum_i theta_i dS_i,k is the predicted covariance. With the components'
    covariance Cov(theta), Satterthwaite's match of Var(S_k) to a scaled Wishart's gives
    nu_k = 2 m / (sum_ij Cov_ij tr(S^-1 dS_i S^-1 dS_j) + r_k tr((S^-1 dV_k)^2)); the estimates
    are independent of the new row, so the statistic / m is then F(m, nu_k) to that order
    (inf: nothing in S_k is estimated, chi2(m) / m).

    Args:
        S: Predicted covariances (N, m, m).
        dS: dS_k / dtheta_i (c, N, m, m).
        theta_covariance: Cov(theta) (c, c).
        own_scale: (dV (N, m, m), r (N,)): a part of S_k that scales with a variance estimated
            from the row's own data (a picture's corner variance), dV its derivative by that
            estimate's relative change, r its relative variance (2 / its dof).
    """
    S = np.asarray(S, float)
    Si = np.linalg.inv(S)
    X = Si[None] @ np.asarray(dS, float).reshape(-1, *S.shape)  # (c, N, m, m)
    r = None
    if own_scale is not None:
        dV, r = (np.asarray(a, float) for a in own_scale)
        X = np.concatenate([X, (Si @ dV)[None]])
    return _satterthwaite_dof(X, np.asarray(theta_covariance, float), r, S.shape[-1])


def _satterthwaite_dof(X: np.ndarray, cov: np.ndarray, own_r: np.ndarray | None,
                       d: int) -> np.ndarray:  # fmt: skip
    """nu_k = 2 d / (sum_ij Cov_ij tr(X_i X_j) + r_k tr(X_o X_o)) with X (c [+ 1], n, d, d) a
    scale's relative derivatives (M^-1 dM_i), the last one by the row's own variance estimate
    when ``own_r`` (its relative variance, (n,)) is given; inf where nothing is estimated."""
    G = np.einsum("ikab,jkba->kij", X, X)
    a = cov.shape[0]
    rel = np.einsum("kij,ij->k", G[:, :a, :a], cov) if a else np.zeros(X.shape[1])
    if own_r is not None:
        rel = rel + G[:, a, a] * own_r
    rel = rel / d  # 2 / nu
    with np.errstate(divide="ignore"):
        return np.where(rel > 1e-12, 2.0 / np.maximum(rel, 1e-300), np.inf)


def project_rows(v: np.ndarray, H: np.ndarray, B: np.ndarray):
    """Reduce rows whose covariance is sigma_k^2 I + B_k S_k B_k^T to the span of B_k, exactly.

    With the thin QR factorisation B_k = Q_k R_k, the residual splits into Q_k^T v_k (d,), whose
    covariance sigma_k^2 I + R_k S_k R_k^T carries every component, and the part orthogonal to
    B_k, whose covariance sigma_k^2 I no component changes: that part only adds fixed
    information, gradient and cost over the unknowns (``Rows.extra_*``, weighted by
    1 / sigma_k^2 with :func:`orthogonal_terms`), and the restricted likelihood of the
    components is the same in both forms (up to a constant).

    Args:
        v: Residuals (N, m). H: Jacobians (N, m, n).
        B: The directions every component acts in (N, m, d) (padded rows 0), rank d.

    Returns:
        (v_r (N, d), H_r (N, d, n), R (N, d, d), ssr (N,), HtH (N, n, n), Htv (N, n)): the
        reduced rows, and each row's orthogonal part: its residual sum of squares (the
        within-pose residual at the corner level) and its normal-equation terms.
    """
    Q, R = np.linalg.qr(B)
    vr = np.einsum("kmd,km->kd", Q, v)
    Hr = np.swapaxes(Q, -1, -2) @ H
    ssr = np.maximum(np.sum(v * v, axis=-1) - np.sum(vr * vr, axis=-1), 0.0)
    HtH = np.swapaxes(H, -1, -2) @ H - np.swapaxes(Hr, -1, -2) @ Hr
    Htv = np.einsum("kma,km->ka", H, v) - np.einsum("kda,kd->ka", Hr, vr)
    return vr, Hr, R, ssr, HtH, Htv


def orthogonal_terms(ssr, HtH, Htv, sigma2) -> tuple[np.ndarray, np.ndarray, float]:
    """(extra_information, extra_gradient, extra_constant) of the orthogonal parts of
    :func:`project_rows`, each row weighted by 1 / sigma_k^2."""
    w = 1.0 / np.asarray(sigma2, dtype=float)
    return (np.einsum("k,kab->ab", w, HtH), np.einsum("k,ka->a", w, Htv),
            float(np.sum(w * ssr)))  # fmt: skip


# ---- the corner noise prior -----------------------------------------------------------------
#: Fewest pictures (not rejected) whose variances fit the prior's trend (two slopes, an
#: intercept and the spread): below, the prior has one scale for every picture.
TREND_MIN_PICTURES = 10


@dataclass(frozen=True)
class CornerNoisePrior:
    """Per-picture corner variances under the empirical-Bayes prior (module docstring).

    Attributes:
        s2: Each picture's own residual variance, px^2. Shape (N,).
        dof: Its degrees of freedom nu_k = 2 M_k - 6. Shape (N,).
        s0_px: The prior's scale s0, px, at the pictures' mean covariates. prior_dof: nu0
            (inf: the variances differ by the trend alone).
        posterior_var_px2: The moderated variance each picture is weighted with. Shape (N,).
        p_value: P(F(nu_k, nu0) > s_k^2 / s0_k^2) of each picture's corner test. Shape (N,).
        rejected: Pictures the test rejected at the prior's estimation (not used for it).
        trend: The slopes of log s0_k^2 on the covariates (empty: no trend). Shape (p,).
        centre: The covariates' mean, where the scale is s0_px. Shape (p,).
        s0sq_px2: Each picture's prior scale s0_k^2 = s0^2 exp(trend . (x_k - centre)). (N,).
    """

    s2: np.ndarray
    dof: np.ndarray
    s0_px: float
    prior_dof: float
    posterior_var_px2: np.ndarray
    p_value: np.ndarray
    rejected: np.ndarray
    trend: np.ndarray = field(default_factory=lambda: np.zeros(0))
    centre: np.ndarray = field(default_factory=lambda: np.zeros(0))
    s0sq_px2: np.ndarray | None = None

    def to_json_dict(self) -> dict:
        out = {"s0_px": self.s0_px,
               "prior_dof": self.prior_dof if math.isfinite(self.prior_dof) else "inf",
               "sigma_px": np.sqrt(self.posterior_var_px2).tolist(),
               "own_sigma_px": np.sqrt(self.s2).tolist(), "dof": self.dof.tolist(),
               "p_value": self.p_value.tolist()}  # fmt: skip
        if self.trend.size:
            out["trend"] = self.trend.tolist()
            out["centre"] = self.centre.tolist()
            out["prior_sigma_px"] = np.sqrt(self.s0sq_px2).tolist()
        return out


def moderated_variances(s2, dof, probability: float = 0.999, pooled: bool = False,
                        rounds: int = 10, covariates=None) -> CornerNoisePrior:  # fmt: skip
    """The corner noise prior from the pictures' own variances (module docstring).

    Args:
        s2: Each picture's residual variance, px^2 (N,). dof: its degrees of freedom (N,).
        probability: The corner test's level; pictures it rejects do not shape the prior.
        pooled: One variance for every picture (nu0 = inf, no trend).
        covariates: (N, p) what the pictures' noise may scale with (e.g. the board's tilt
            and distance, :func:`spherical_calib.measurements.corner_noise_covariates`):
            log s0_k^2 is then linear in them (fitted with the scale, by least squares on
            log s_k^2), where at least :data:`TREND_MIN_PICTURES` pictures are kept.
    """
    s2 = np.asarray(s2, dtype=float)
    dof = np.asarray(dof, dtype=float)
    if not (np.all(s2 > 0) and np.all(dof > 0)):
        raise ValueError("every picture needs a positive residual variance and dof")
    n = len(s2)
    X = np.zeros((n, 0)) if covariates is None or pooled else np.asarray(covariates, float)
    if X.shape[0] != n or not np.all(np.isfinite(X)):
        raise ValueError("covariates need one finite row per picture")
    keep = np.ones(n, bool)
    s0sq, nu0 = float(np.sum(dof * s2) / np.sum(dof)), math.inf
    p = np.ones(n)
    for _ in range(max(rounds, 1)):
        k = keep
        slope, centre = np.zeros(0), np.zeros(0)
        if pooled or k.sum() < 3:
            s0sq, nu0 = float(np.sum(dof[k] * s2[k]) / np.sum(dof[k])), math.inf
        else:
            z = np.log(s2[k]) - digamma(dof[k] / 2) + np.log(dof[k] / 2)
            level, resid, used = float(np.mean(z)), z - np.mean(z), 1
            if X.shape[1] and k.sum() >= TREND_MIN_PICTURES:
                centre = np.mean(X[k], axis=0)
                Xc = X[k] - centre
                slope, _, rank, _ = np.linalg.lstsq(Xc, resid, rcond=None)
                resid, used = resid - Xc @ slope, 1 + int(rank)
            excess = float(np.sum(resid**2) / (k.sum() - used) - np.mean(trigamma(dof[k] / 2)))
            if excess > 1e-12:
                nu0 = 2.0 * trigamma_inverse(excess)
                s0sq = float(np.exp(level + digamma(nu0 / 2) - np.log(nu0 / 2)))
            else:
                nu0 = math.inf
                s0sq = float(np.exp(level))
        each = trend_scale(s0sq, slope, centre, X)
        p = f_sf(s2 / each, dof, nu0)
        new_keep = p >= 1.0 - probability
        if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    post = (each.copy() if not math.isfinite(nu0)
            else (nu0 * each + dof * s2) / (nu0 + dof))  # fmt: skip
    return CornerNoisePrior(s2, dof, math.sqrt(s0sq), nu0, post, p, np.flatnonzero(~keep),
                            slope, centre, each)  # fmt: skip


__all__ = [
    "LRT_THRESHOLD",
    "TERM_TEST_SIZE",
    "boundary_p_value",
    "boundary_threshold",
    "TREND_MIN_PICTURES",
    "CornerNoisePrior",
    "Reml",
    "Rows",
    "covariance_correction",
    "leave_one_out",
    "RowStatistics",
    "row_statistics",
    "moderated_variances",
    "orthogonal_terms",
    "prediction_dof",
    "project_rows",
    "reml",
    "select",
]
