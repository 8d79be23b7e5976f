"""Plan the pictures: predict the accuracy of a pose set, choose the best N, compare set-ups.

:func:`predict` gives the predicted covariance of every unknown for given joint poses (the
corner-level Cramér–Rao bound of :mod:`.information`, plus the prior), the per-parameter sigmas
and the pointing-error RMS and maximum over a uniform grid of the joint limits.

:func:`plan_pictures` builds ~200 candidates on a grid of the joint limits, keeps those that
satisfy the :class:`~.constraints.Constraints` under every perturbed placement, holds parameters
that no candidate set could determine (a serial chain's redundant ones), chooses N by a greedy
start and Fedorov exchange on the criterion (pointing RMS for a pointing device, D-optimality
otherwise; a few exchanges from random starts too, the best kept), and orders them for short
joint travel. With a scene from a first calibration (:func:`~.scene.scene_from_result`) the
prior information is that result's, so the plan is the *next* N pictures, and the placement
uncertainty the constraints allow for comes from that result's covariance
(:func:`~.constraints.resolve_placement`) unless given. A plan that cannot be calibrated —
whose corners, with the information in hand, leave some unknown undetermined
(:func:`~.information.undetermined_unknowns`) — is refused.

:func:`compare_setups` answers the set-up question: grids of several sizes and ranges against
the plan, alternative camera distances, focal lengths and board sizes, and the number of
pictures needed for a target pointing accuracy (:func:`pictures_needed`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg

from spherical_calib.exceptions import InputError
from spherical_calib.planning.constraints import (
    Constraints,
    PlacementMargin,
    Visibility,
    resolve_placement,
    visibility,
)
from spherical_calib.planning.design import exchange, greedy, order_poses, path_length
from spherical_calib.planning.information import (
    RAD_TO_ARCMIN,
    RIDGE,
    Criterion,
    determined_rank,
    make_criterion,
    picture_information,
    pointing_sigma,
    undetermined_unknowns,
)
from spherical_calib.planning.scene import PlanningScene

#: Candidates on the joint-limit grid by default.
DEFAULT_CANDIDATES = 200
#: Grid (per joint) of the pointing RMS, and of the map in the report.
DEFAULT_EVAL_GRID = 15
MAP_GRID = 41
#: Relative eigenvalue below which a parameter combination counts as undetermined.
RANK_RCOND = 1e-10


def default_criterion(scene: PlanningScene) -> str:
    """``"pointing"`` for a pointing device, else ``"D"``."""
    return "pointing" if scene.mechanism.is_pointing else "D"


@dataclass(frozen=True)
class Prediction:
    """The predicted accuracy of a calibration from a set of pictures.

    Attributes:
        joints: Joint values of the pictures (N, J), rad or m.
        names: Names of the unknowns (free parameters, then the 12 pose tangents).
        covariance: Predicted covariance of those unknowns, SI (rad, m). Shape (n, n).
        sigma: Predicted std of every mechanism parameter and pose tangent, by name (held
            parameters 0.0).
        fixed: Names of the held mechanism parameters.
        pointing_rms_rad: RMS over the evaluation grid of the predicted pointing std, rad
            (None for a non-pointing mechanism).
        pointing_max_rad: Its maximum over the grid (None likewise).
        criteria: Criterion name -> value in display units (pointing in arcmin).
    """

    joints: np.ndarray
    names: tuple[str, ...]
    covariance: np.ndarray
    sigma: dict
    fixed: tuple[str, ...]
    pointing_rms_rad: float | None
    pointing_max_rad: float | None
    criteria: dict

    @property
    def pointing_rms_arcmin(self) -> float | None:
        return None if self.pointing_rms_rad is None else self.pointing_rms_rad * RAD_TO_ARCMIN

    @property
    def pointing_max_arcmin(self) -> float | None:
        return None if self.pointing_max_rad is None else self.pointing_max_rad * RAD_TO_ARCMIN


def _scaled(scene: PlanningScene, F: np.ndarray) -> np.ndarray:
    s = scene.unknown_scale()
    return F * np.outer(s, s)


def _prior_scaled(scene: PlanningScene) -> np.ndarray:
    return _scaled(scene, scene.prior()) + RIDGE * np.eye(scene.n_unknowns)


def evaluation_grid(scene: PlanningScene, n: int) -> np.ndarray:
    g = scene.mechanism.workspace_grid(n)
    return g[scene.mechanism.within_limits(g)]


def prediction_from_information(
    scene: PlanningScene, joints: np.ndarray, M_scaled: np.ndarray, n_grid: int = DEFAULT_EVAL_GRID
) -> Prediction:
    """A :class:`Prediction` from the scaled total information (prior included)."""
    s = scene.unknown_scale()
    cov = np.linalg.inv(M_scaled) * np.outer(s, s)
    cov = 0.5 * (cov + cov.T)
    names = scene.unknown_names
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sigma = {n: 0.0 for n in scene.mechanism.parameter_names}
    sigma.update(dict(zip(names, sd.tolist(), strict=True)))
    fixed = tuple(
        n for n, f in zip(scene.mechanism.parameter_names, scene.free, strict=True) if not f
    )
    rms = mx = None
    if scene.mechanism.is_pointing:
        sp = pointing_sigma(scene, evaluation_grid(scene, n_grid), cov)
        rms, mx = float(np.sqrt(np.mean(sp**2))), float(sp.max())
    criteria = {}
    for name in ("pointing", "pose", "D", "A"):
        if name == "pointing" and not scene.mechanism.is_pointing:
            continue
        c = make_criterion(scene, name, n_grid)
        criteria[name] = c.display(c(M_scaled))
    return Prediction(np.asarray(joints, float), names, cov, sigma, fixed, rms, mx, criteria)


def predict(
    scene: PlanningScene, joints: np.ndarray, n_grid: int = DEFAULT_EVAL_GRID
) -> Prediction:
    """Predicted accuracy of a calibration from pictures at ``joints`` (N, J) in ``scene``
    (corner-level information plus the scene's prior; see :mod:`.information`)."""
    q = np.asarray(joints, dtype=float).reshape(-1, len(scene.mechanism.joint_names))
    F = picture_information(scene, q)
    M = _prior_scaled(scene) + _scaled(scene, F.sum(axis=0))
    return prediction_from_information(scene, q, M, n_grid)


def candidate_grid(scene: PlanningScene, n_candidates: int = DEFAULT_CANDIDATES) -> np.ndarray:
    """About ``n_candidates`` joint poses on a uniform grid of the joint limits, (K, J)."""
    J = len(scene.mechanism.joint_names)
    per = max(2, int(round(n_candidates ** (1.0 / J))))
    return scene.mechanism.workspace_grid(per)


def identifiable_subset(scene: PlanningScene, F_total: np.ndarray) -> np.ndarray:
    """The free mask with the parameters held that even all candidates cannot determine.

    The parameters' information given the poses (the Schur complement of the pose block, in
    scaled units) is factorised by pivoted QR; the parameters beyond its numerical rank are
    held at their values (as a calibration holds them, SPEC §5.1).
    """
    M = _scaled(scene, F_total) + _scaled(scene, scene.prior())
    p = int(np.count_nonzero(scene.free))
    if p == 0:
        return np.asarray(scene.free)
    Mpp, Mpx, Mxx = M[:p, :p], M[:p, p:], M[p:, p:]
    S = Mpp - Mpx @ np.linalg.solve(Mxx + RIDGE * np.eye(12), Mpx.T)
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    A = np.sqrt(np.maximum(w, 0.0))[:, None] * V.T  # A^T A = S
    _, R, piv = scipy.linalg.qr(A, pivoting=True)
    d = np.abs(np.diag(R))
    rank = int(np.count_nonzero(d > math.sqrt(RANK_RCOND) * d[0])) if d.size and d[0] > 0 else 0
    keep_free = np.zeros(p, dtype=bool)
    keep_free[piv[:rank]] = True
    free = np.array(scene.free)
    free[np.flatnonzero(free)] = keep_free
    return free


@dataclass(frozen=True)
class Plan:
    """The planned pictures and what they are predicted to give.

    Attributes:
        joints: The pictures' joint values in the order to take them (N, J), rad or m.
        prediction: The predicted accuracy of the calibration from them (plus any prior).
        criterion: Name of the criterion minimised; value and greedy_value: its value
            (display units) of the plan and after the greedy start (the exchange from the greedy
            start, and random restarts, only lower it).
        swaps: Exchanges made in the run kept. travel: joint travel of the ordered path (sum |dq|).
        candidates: The candidate grid (K, J). visibility: its constraint outcome.
        chosen: Indices of the planned pictures into ``candidates``, in order.
        map_joints, map_sigma_rad: the predicted pointing std over a fine grid of the joint
            limits (G, J), (G,) (for J = 2 and a pointing device; else empty).
        scene: The set-up planned for. constraints: the constraints applied (placement
            resolved). placement: which placement margin that is and why.
        seconds: Wall time of the planning.
        undetermined: Unknowns the planned pictures (with the prior) cannot determine; empty
            unless planned with ``require_calibratable=False``.
    """

    joints: np.ndarray
    prediction: Prediction
    criterion: str
    value: float
    greedy_value: float
    swaps: int
    travel: float
    candidates: np.ndarray
    visibility: Visibility
    chosen: np.ndarray
    map_joints: np.ndarray
    map_sigma_rad: np.ndarray
    scene: PlanningScene
    constraints: Constraints
    seconds: float
    placement: PlacementMargin | None = None
    undetermined: tuple[str, ...] = ()
    info: dict = field(default_factory=dict)

    def to_json_dict(self) -> dict:
        """The ``--json`` content (SPEC §6 plus extra keys)."""
        p = self.prediction
        fixed = set(p.fixed)
        params = {}
        for name in self.scene.mechanism.parameter_names:
            entry = {"sigma": float(p.sigma[name])}
            if name in fixed:
                entry["fixed"] = True
            params[name] = entry
        return {
            "joint_names": list(self.scene.mechanism.joint_names),
            "joints": self.joints.tolist(),
            "predicted": {
                "error_parameters": params,
                "poses": {n: {"sigma": float(p.sigma[n])} for n in p.names[-12:]},
                "pointing_rms_arcmin": p.pointing_rms_arcmin,
                "pointing_max_arcmin": p.pointing_max_arcmin,
                "criteria": p.criteria,
                "covariance": {"order": list(p.names), "matrix": p.covariance.tolist()},
            },
            "criterion": {
                "name": self.criterion,
                "value": self.value,
                "greedy_value": self.greedy_value,
                "swaps": self.swaps,
            },
            "sigma_px": self.scene.sigma_px,
            "sigma_px_source": self.scene.sigma_source,
            "placement": self.scene.source,
            "placement_margin": None if self.placement is None else self.placement.to_json_dict(),
            "undetermined": list(self.undetermined),
            "candidates": {
                "n": int(len(self.candidates)),
                "usable": int(np.count_nonzero(self.visibility.ok)),
            },
            "joint_travel": self.travel,
            "seconds": self.seconds,
        }


def plan_pictures(
    scene: PlanningScene,
    n: int = 16,
    *,
    criterion: str | None = None,
    constraints: Constraints | None = None,
    n_candidates: int = DEFAULT_CANDIDATES,
    candidates: np.ndarray | None = None,
    n_grid: int = DEFAULT_EVAL_GRID,
    with_map: bool = True,
    restarts: int = 3,
    seed: int = 0,
    progress: bool = False,
    require_calibratable: bool = True,
) -> Plan:
    """Choose ``n`` pictures (see the module docstring).

    Args:
        scene: The set-up (with a prior for sequential planning).
        n: Number of pictures to plan.
        criterion: ``"pointing"``, ``"pose"``, ``"D"`` or ``"A"`` (default by mechanism).
        constraints: Visibility constraints (default :class:`Constraints`()); a placement
            uncertainty left None comes from the scene (:func:`~.constraints.resolve_placement`).
        n_candidates: Size of the candidate grid (ignored when ``candidates`` is given).
        candidates: Explicit candidate joint poses (K, J).
        n_grid: Grid per joint of the pointing / pose criteria.
        with_map: Compute the pointing-error map for the report.
        restarts: Extra exchange runs from seeded random starts; the best result is kept (the
            greedy-started one unless a restart beats it).
        seed: Seeds those starts.
        progress: Show a tqdm bar on stderr.
        require_calibratable: Refuse a plan whose pictures (with the scene's prior) leave an
            unknown undetermined; when False such a plan is returned with ``undetermined`` set.

    Raises:
        InputError: fewer usable candidates than ``n``, n < 1, or (``require_calibratable``)
            a plan too small to calibrate.
    """
    t0 = time.perf_counter()
    name = criterion or default_criterion(scene)
    if n < 1:
        raise InputError(f"the number of pictures must be at least 1, got {n}")
    cand = (
        candidate_grid(scene, n_candidates)
        if candidates is None
        else np.asarray(candidates, float).reshape(-1, len(scene.mechanism.joint_names))
    )
    c, margin = resolve_placement(scene, constraints or Constraints(), cand)
    vis = visibility(scene, cand, c)
    ok = np.flatnonzero(vis.ok)
    if ok.size < n:
        raise InputError(
            f"only {ok.size} of {len(cand)} candidate poses show the whole board inside the "
            f"image (margin {c.margin_px:g} px, obliqueness <= {c.max_obliqueness_deg:g} deg, "
            f"placement +-{c.placement_m * 1e3:g} mm / {c.placement_deg:g} deg); {n} needed"
        )
    F_all = picture_information(scene, cand[ok])
    free = identifiable_subset(scene, F_all.sum(axis=0))
    if not np.array_equal(free, scene.free):
        reduced = replace(scene, free=free, prior_information=_reduce_prior(scene, free))
        scene = reduced
        F_all = picture_information(scene, cand[ok])
    crit = make_criterion(scene, name, n_grid)
    F = _scaled(scene, F_all)
    M0 = _prior_scaled(scene)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, desc="plan", unit="step", leave=False)
    try:
        chosen, swaps, start = _design(F, M0, n, crit, restarts, seed, bar)
        missing = undetermined_unknowns(scene, cand[ok][chosen])
        if missing:
            # A linear criterion ignores what does not move the axis (or the platform): the
            # vague prior makes such directions look harmless. Design again with a guard that
            # makes an undetermined direction cost far more than any pointing error (see
            # information.make_criterion); the plan's values stay those of the pure criterion.
            guarded = make_criterion(scene, name, n_grid, guard=True)
            if crit.name in ("pointing", "pose"):
                other, k, other_start = _design(F, M0, n, guarded, restarts, seed, None)
                if not undetermined_unknowns(scene, cand[ok][other]):
                    chosen, swaps, start, missing = other, k, other_start, ()
            if missing and require_calibratable:
                least = _least_calibratable(scene, F, M0, guarded, cand[ok], n)
                _refuse_small_batch(scene, cand[ok][chosen], missing, least)
    finally:
        if bar is not None:
            bar.close()
    g_value = float(crit(M0 + F[start].sum(axis=0)))
    M = M0 + F[chosen].sum(axis=0)
    value = float(crit(M))
    q = cand[ok][chosen]
    order = order_poses(q)
    q = q[order]
    chosen_idx = ok[np.asarray(chosen)[order]]
    pred = prediction_from_information(scene, q, M, n_grid)
    map_q, map_s = _pointing_map(scene, pred) if with_map else (np.zeros((0, 2)), np.zeros(0))
    return Plan(
        q,
        pred,
        name,
        crit.display(value),
        crit.display(g_value),
        swaps,
        path_length(q),
        cand,
        vis,
        chosen_idx,
        map_q,
        map_s,
        scene,
        c,
        time.perf_counter() - t0,
        margin,
        missing,
    )


def _design(F, M0, n, crit, restarts, seed, bar) -> tuple[list[int], int, list[int]]:
    """Greedy start, exchange, and exchanges from ``restarts`` seeded random starts: the best
    (chosen indices into F, its swaps, the greedy start)."""
    start = list(greedy(F, M0, n, crit, bar.update if bar else None))
    chosen, swaps = exchange(F, M0, start, crit, progress=bar.update if bar else None)
    best = float(crit(M0 + F[chosen].sum(axis=0)))
    # Exchange finds a local optimum; a few random starts sometimes find a better one.
    rng = np.random.default_rng(seed)
    for _ in range(restarts):
        other, k = exchange(F, M0, list(rng.choice(len(F), n, replace=False)), crit)
        v = float(crit(M0 + F[other].sum(axis=0)))
        if v < best:
            chosen, swaps, best = other, k, v
    return list(chosen), swaps, start


def _least_calibratable(
    scene: PlanningScene, F: np.ndarray, M0: np.ndarray, crit: Criterion, cand: np.ndarray, n: int
) -> int | None:
    """The fewest pictures, above n, whose greedy choice can be calibrated (None: not within
    the usable candidates, or 24 more)."""
    for m in range(n + 1, min(len(cand), n + 24) + 1):
        if not undetermined_unknowns(scene, cand[greedy(F, M0, m, crit)]):
            return m
    return None


def _refuse_small_batch(
    scene: PlanningScene, q: np.ndarray, missing: tuple[str, ...], least: int | None
) -> None:
    """Raise the InputError for planned pictures q (N, J) that cannot be calibrated."""
    k = scene.n_unknowns
    shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
    known = " with the information already in hand" if np.any(scene.prior()) else ""
    rank = determined_rank(scene, q)
    hint = (
        f"plan at least {least} (--pictures {least})"
        if least is not None
        else "no plan of the usable candidates can: add candidates, fix parameters or add priors"
    )
    raise InputError(
        f"{len(q)} pictures cannot be calibrated: their corners{known} determine only {rank} of "
        f"the {k} unknowns (not {shown}); {hint}"
    )


def _reduce_prior(scene: PlanningScene, free: np.ndarray) -> np.ndarray | None:
    """The prior information restricted to the unknowns still free (held ones dropped)."""
    if scene.prior_information is None:
        return None
    keep = np.concatenate([free[scene.free], np.ones(12, bool)])
    return np.asarray(scene.prior_information)[np.ix_(keep, keep)]


def _pointing_map(scene: PlanningScene, pred: Prediction) -> tuple[np.ndarray, np.ndarray]:
    if not scene.mechanism.is_pointing or len(scene.mechanism.joint_names) != 2:
        return np.zeros((0, 2)), np.zeros(0)
    g = evaluation_grid(scene, MAP_GRID)
    return g, pointing_sigma(scene, g, pred.covariance)


def grid_over(scene: PlanningScene, n: int, fraction: float = 1.0) -> np.ndarray:
    """An n-per-joint grid over ``fraction`` of each joint range about its middle, (n**J, J)."""
    lim = np.asarray(scene.mechanism.joint_limits, dtype=float)
    mid, half = lim.mean(axis=1), 0.5 * (lim[:, 1] - lim[:, 0]) * fraction
    axes = [np.linspace(m - h, m + h, n) for m, h in zip(mid, half, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(lim))


def pictures_needed(
    scene: PlanningScene,
    target_arcmin: float,
    *,
    constraints: Constraints | None = None,
    n_candidates: int = DEFAULT_CANDIDATES,
    max_pictures: int = 100,
) -> tuple[int | None, Plan | None]:
    """Fewest planned pictures whose predicted pointing RMS is at most ``target_arcmin``.

    Doubling then bisection on N, each N planned afresh; a plan too small to calibrate
    (:func:`~.information.undetermined_unknowns`) does not reach any target. Returns
    (None, None) if even ``max_pictures`` (or all usable candidates) cannot reach it.
    """
    if not scene.mechanism.is_pointing:
        raise InputError("--target-arcmin needs a pointing device")
    if not (target_arcmin > 0):
        raise InputError(f"the target accuracy must be positive, got {target_arcmin}")
    cand = candidate_grid(scene, n_candidates)
    c, _ = resolve_placement(scene, constraints or Constraints(), cand)
    kw = dict(
        criterion="pointing",
        constraints=c,
        candidates=cand,
        with_map=False,
        require_calibratable=False,
    )
    usable = int(np.count_nonzero(visibility(scene, cand, c).ok))
    hi_cap = min(max_pictures, usable)
    plans: dict[int, Plan] = {}

    def rms(k: int) -> float:
        if k not in plans:
            plans[k] = plan_pictures(scene, k, **kw)
        if plans[k].undetermined:
            return math.inf
        return plans[k].prediction.pointing_rms_arcmin

    lo, hi = 0, 4
    while rms(min(hi, hi_cap)) > target_arcmin:
        if hi >= hi_cap:
            return None, None
        lo, hi = hi, min(2 * hi, hi_cap)
    hi = min(hi, hi_cap)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if rms(mid) <= target_arcmin:
            hi = mid
        else:
            lo = mid
    return hi, plans[hi]


@dataclass(frozen=True)
class SetupRow:
    """One line of the set-up comparison.

    Attributes:
        group: ``"poses"``, ``"set-up"`` or ``"target"``. label: what was tried.
        n_pictures: Pictures used (a grid's: those whose board is inside the image at the
            expected placement). n_requested: pictures asked for (a grid's size).
        n_lost: A grid's pictures whose board leaves the image at the expected placement.
        n_at_risk: A grid's pictures inside at the expected placement that fail the plan's
            constraints (free border, obliqueness, depth of field, placement uncertainty):
            lost if the placement is off by the uncertainty. 0 for a plan by construction.
        pointing_rms_arcmin, pointing_max_arcmin: predicted from the pictures used (None if not
            pointing, or if they cannot be calibrated).
        pointing_rms_safe_arcmin: predicted from the pictures that are neither lost nor at risk
            (None likewise).
        criterion: The plan's criterion value (display units).
    """

    group: str
    label: str
    n_pictures: int
    n_requested: int
    pointing_rms_arcmin: float | None
    pointing_max_arcmin: float | None
    criterion: float
    n_lost: int = 0
    n_at_risk: int = 0
    pointing_rms_safe_arcmin: float | None = None


@dataclass(frozen=True)
class Comparison:
    """The set-up comparison (:func:`compare_setups`).

    Attributes:
        rows: The lines. criterion: criterion name of the plans. needed: pictures needed for
            the target (None if not asked or not reachable). target_arcmin: the target.
        constraints: The plan's constraints (placement resolved) the grids' risk is judged by.
        placement: Which placement margin that is and why.
    """

    rows: tuple[SetupRow, ...]
    criterion: str
    needed: int | None = None
    target_arcmin: float | None = None
    constraints: Constraints | None = None
    placement: PlacementMargin | None = None

    def table(self) -> str:
        """A readable table."""
        unit = "arcmin" if self.criterion == "pointing" else "mm|mrad"
        f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        lines = [
            f"{'set-up':<44} {'pictures':>8} {'lost':>5} {'at risk':>7} {'pointing RMS':>13} "
            f"{'max':>7} {'if at risk lost':>16} {self.criterion + ' (' + unit + ')':>16}"
        ]
        group = None
        for r in self.rows:
            if r.group != group:
                lines.append(f"-- {r.group}")
                group = r.group
            lines.append(
                f"{r.label:<44} {r.n_requested:>8} {r.n_lost:>5} {r.n_at_risk:>7} "
                f"{f(r.pointing_rms_arcmin):>13} {f(r.pointing_max_arcmin):>7} "
                f"{f(r.pointing_rms_safe_arcmin):>16} {r.criterion:16.4g}"
            )
        if self.target_arcmin is not None:
            lines.append(
                f"pictures needed for a pointing RMS <= {self.target_arcmin:g} arcmin: "
                + ("not reachable" if self.needed is None else str(self.needed))
            )
        lines.append(
            "lost: the board leaves the image at the expected placement (the grid's pointing RMS "
            "is of the rest); at risk: inside there, but not under the plan's constraints"
        )
        if self.constraints is not None:
            c = self.constraints
            lines.append(
                f"  ({c.margin_px:g} px free border, obliqueness <= {c.max_obliqueness_deg:g} "
                f"deg, {self.placement.describe() if self.placement else ''}); "
                "'if at risk lost': the pointing RMS of the safe pictures only."
            )
        return "\n".join(lines)


def _range_label(scene: PlanningScene, fraction: float) -> str:
    lim = np.asarray(scene.mechanism.joint_limits, float)
    half = 0.5 * (lim[:, 1] - lim[:, 0]) * fraction
    if np.all(scene.mechanism.joint_is_angle) and np.allclose(half, half[0]):
        return f"+-{np.degrees(half[0]):.0f} deg"
    return f"{fraction * 100:.0f}% of the joint ranges"


#: "Inside the image at the expected placement": no border, no placement error, any tilt
#: short of edge-on.
EXPECTED_ONLY = Constraints(
    margin_px=0.0, placement_m=0.0, placement_deg=0.0, n_random=0, max_obliqueness_deg=89.0
)


def _pointing(scene: PlanningScene, q: np.ndarray) -> tuple[Prediction, bool]:
    """The prediction from pictures q, and whether they (with the prior) can be calibrated."""
    return predict(scene, q), not undetermined_unknowns(scene, q)


def _grid_row(
    scene: PlanningScene, q: np.ndarray, label: str, crit_name: str, c: Constraints
) -> SetupRow:
    """A grid's line: its prediction from the pictures inside the image at the expected
    placement, and how many are lost there or at risk under the constraints ``c``."""
    seen = visibility(scene, q, EXPECTED_ONLY).ok
    safe = visibility(scene, q, c).ok & seen
    p, ok = _pointing(scene, q[seen])
    p_safe, ok_safe = _pointing(scene, q[safe])
    return SetupRow(
        "poses",
        label,
        int(seen.sum()),
        len(q),
        p.pointing_rms_arcmin if ok else None,
        p.pointing_max_arcmin if ok else None,
        p.criteria[crit_name],
        int(np.count_nonzero(~seen)),
        int(np.count_nonzero(seen & ~safe)),
        p_safe.pointing_rms_arcmin if ok_safe else None,
    )


def _plan_row(group: str, label: str, plan: Plan) -> SetupRow:
    p = plan.prediction
    n = len(plan.joints)
    return SetupRow(group, label, n, n, p.pointing_rms_arcmin, p.pointing_max_arcmin,
                    plan.value, 0, 0, p.pointing_rms_arcmin)  # fmt: skip


def compare_setups(
    scene: PlanningScene,
    n: int = 16,
    *,
    criterion: str | None = None,
    constraints: Constraints | None = None,
    n_candidates: int = DEFAULT_CANDIDATES,
    target_arcmin: float | None = None,
    grids: tuple[int, ...] = (4, 6, 8),
    fractions: tuple[float, ...] = (2.0 / 3.0, 8.0 / 9.0, 1.0),
    distance_factors: tuple[float, ...] = (0.8, 1.25),
    focal_factors: tuple[float, ...] = (0.75, 1.5),
    square_factors: tuple[float, ...] = (0.75, 1.5),
    progress: bool = False,
) -> Comparison:
    """The set-up table (see the module docstring).

    Grids count only the pictures whose board is inside the image at the expected placement,
    and show how many of those are at risk: they fail the plan's constraints (with the
    placement uncertainty resolved as the plan's, :func:`~.constraints.resolve_placement`).
    Plans obey the constraints; the set-up alternatives (a moved camera, another lens or
    board) resolve their own placement uncertainty (the rough default unless given: the
    placement of a changed set-up is not known from a first calibration).
    """
    name = criterion or default_criterion(scene)
    c0 = constraints or Constraints()
    c, margin = resolve_placement(scene, c0, candidate_grid(scene, n_candidates))
    kw = dict(criterion=name, n_candidates=n_candidates, with_map=False)
    jobs = [("grid", g, f) for g in grids for f in fractions]
    jobs += [("plan", None, None)]
    jobs += [("distance", k, None) for k in distance_factors]
    jobs += [("focal", k, None) for k in focal_factors]
    jobs += [("square", k, None) for k in square_factors]
    it = jobs
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(jobs, desc="compare", unit="set-up", leave=False)
    rows: list[SetupRow] = []
    d0 = float(np.linalg.norm(scene.T_cam_base[:3, 3]))
    f0 = float(scene.camera.K[0, 0])
    s0, pitch = scene.target.pitch, scene.target.pitch_name
    for kind, a, b in it:
        if kind == "grid":
            q = grid_over(scene, a, b)
            label = f"{a}^{len(q[0])} grid over {_range_label(scene, b)}"
            rows.append(_grid_row(scene, q, label, name, c))
            continue
        if kind == "plan":
            plan = plan_pictures(scene, n, constraints=c, **kw)
            rows.append(_plan_row("poses", f"plan of {n} ({name})", plan))
            continue
        if kind == "distance":
            s, label = scene.with_camera_distance(a), f"camera {d0 * a * 1e3:.0f} mm from O"
        elif kind == "focal":
            s, label = scene.with_focal_length(a), f"focal length {f0 * a:.0f} px"
        else:
            s, label = scene.with_square_length(a), f"board {pitch}s {s0 * a * 1e3:.1f} mm"
        group = f"set-up (plan of {n})"
        try:
            alt = plan_pictures(s, n, constraints=c0, require_calibratable=False, **kw)
        except InputError:  # fewer usable candidates than n
            rows.append(SetupRow(group, label + " (too few usable poses)", 0, n, None, None,
                                 math.inf))  # fmt: skip
            continue
        if alt.undetermined:
            rows.append(SetupRow(group, label + " (cannot be calibrated)", n, n, None, None,
                                 math.inf))  # fmt: skip
        else:
            rows.append(_plan_row(group, label, alt))
    needed = None
    if target_arcmin is not None:
        needed, _ = pictures_needed(scene, target_arcmin, constraints=c, n_candidates=n_candidates)
    return Comparison(tuple(rows), name, needed, target_arcmin, c, margin)


__all__ = [
    "Comparison",
    "Criterion",
    "Plan",
    "Prediction",
    "SetupRow",
    "candidate_grid",
    "compare_setups",
    "default_criterion",
    "grid_over",
    "pictures_needed",
    "plan_pictures",
    "predict",
]
