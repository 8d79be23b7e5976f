"""Mutation testing of the statistical core: do the fast tests fail when the code is wrong?

Run: ``python scripts/mutation.py [--module stats|variance|comparison|holdout ...]
[--sample N] [--workers 2]``. Not a CI step: it prints its throughput and the time a whole
module would take (target: the four modules within an hour on 2 idle cores). It prints,
per module, the mutation score and every surviving mutant, and classifies the survivors that
are not test gaps (below).

**Mutants.** Each is one small change of the module's syntax tree (a hand-written AST
mutator, stdlib only: mutmut 3 copies the tree to ``mutants/``, wants its own configuration
and runs the whole suite to map its tests, which here is 6 minutes and the notebooks):

- an arithmetic operator swapped (``+``/``-``, ``*``/``/``, ``//`` -> ``/``, ``**`` -> ``*``,
  ``&``/``|``, in expressions and augmented assignments);
- a comparison negated (``<`` -> ``>=``, ``<=`` -> ``>``, ``==`` -> ``!=``, ``is`` ->
  ``is not``, ``in`` -> ``not in`` and back). Boundary mutants (``<`` -> ``<=``) are not made:
  on continuous floats nearly all of them are equivalent, which would bury the rest;
- ``and``/``or`` swapped; ``not``, a unary minus or ``~`` removed;
- a number changed (an integer n -> n + 1, a float x -> 2 x, 0.0 -> 1.0), ``True``/``False``
  swapped.

Docstrings, annotations, decorators, ``__all__`` and string constants are not mutated.

**Running one.** The parent process imports the heavy third-party modules (numpy, scipy,
gtsam, OpenCV, matplotlib, pytest) once, not the package. Each mutant runs in a forked child
in which an import hook serves the module compiled from the mutated tree (the file on disk is
never touched), then pytest runs, fastest first and stopping at the first failure, only the
fast tests that execute the mutated line in an unmutated baseline run (per-test line coverage
by ``coverage`` with one dynamic context per test; lines run while a module-scoped fixture is
set up count for every test of that file, and lines run at import for every selected test).
A mutant is *killed* when a test fails or errors (an import that breaks counts) or the run
exceeds 3x its baseline time (measured under coverage, itself 2-3x slower) plus
15 s (*timeout*: an endless loop or a solve that no longer converges), *survives* otherwise;
a line no selected test executes is *not covered* (a survivor). BLAS runs one thread.

**Survivors that are not test gaps**, said in the output with their reason:

- *message*: the change is inside an exception's message or an f-string (text only);
- *guard*: a float constant below 1e-6 in magnitude doubled (a tolerance, a floor against
  division by zero, a rank cut-off): the result moves by rounding only;
- *equivalent*: listed by hand in :data:`EQUIVALENT` with the argument why no input can tell
  the mutant from the code.

The score is killed / (killed + survivors that are none of those), per module. A mutant
excused by these rules whatever it does (a message, a guard, a listed equivalent) is not run:
the score leaves it out either way; ``--run-excused`` runs them too, to check the claims (one
that a test kills then counts as killed).
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib.abc
import importlib.util
import json
import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: module key -> (import name, file, the fast test files that cover it)
MODULES = {
    "stats": ("spherical_calib.stats", "spherical_calib/stats.py",
              ["tests/test_noise_model.py", "tests/test_stats_mutants.py"]),
    "variance": ("spherical_calib.calibration.variance", "spherical_calib/calibration/variance.py",
                 ["tests/test_noise_model.py", "tests/test_variance_mutants.py",
                  "tests/test_per_pose_error.py", "tests/test_validation.py"]),
    "comparison": ("spherical_calib.comparison", "spherical_calib/comparison.py",
                   ["tests/test_compare.py", "tests/test_comparison_mutants.py"]),
    "holdout": ("spherical_calib.validation.holdout", "spherical_calib/validation/holdout.py",
                ["tests/test_validation.py", "tests/test_crossval.py",
                 "tests/test_holdout_mutants.py"]),
}  # fmt: skip

_START = (
    "a Newton start: the iteration that follows converges to the same root (to 1e-13), "
    "only the number of steps changes"
)
_UNDEFINED_STEP = "step = np.where(np.isfinite(step)"
#: Survivors no input can tell from the code (in result), from reading each survivor of the
#: runs: (module, function, the first and the last line of a block by how they start ("*":
#: the whole function), the mutation ("*": any)) -> why.
EQUIVALENT: dict[tuple[str, str, str, str, str], str] = {
    ("stats", "_t_expansion", "*", "*", "*"): _START,
    # _quantiles' starting points (Wilson-Hilferty, Paulson, the large-d2 expansion)
    ("stats", "_quantiles", "x = np.ones(d1.shape)", "x[large] = np.where(a == 1.0", "*"): _START,
    ("stats", "trigamma_inverse", "x = 0.5 + 1.0 / y", "x = 0.5 + 1.0 / y", "*"): _START,
    ("stats", "_quantiles", "outside = ~settled", "np.where(lo_i > 0", "*"): (
        "which step the bracketed search takes (Newton or its fallback where Newton would leave "
        "the bracket, geometric bisection): "
        "the search still converges to the same root"
    ),
    ("stats", "<module>", "LARGE_D2_START = ", "LARGE_D2_START = ", "*"): (
        "which of the starting points Newton takes from (" + _START + ")"
    ),
    **{
        ("stats", f, w, w, "8.0 -> 16.0"): (
            "where the recurrence hands over to the asymptotic series: from 16 the series is as "
            "accurate as from 8 (the recurrence is exact)"
        )
        for f, w in (
            ("digamma", "while np.any(small := x < 8.0)"),
            ("trigamma", "while np.any(small := x < 8.0)"),
            ("_tetragamma", "while x < 8.0:"),
        )
    },
    ("stats", "_quantiles", _UNDEFINED_STEP, _UNDEFINED_STEP, "remove unary -"): (
        "the direction of a step where Newton's is undefined (a tail beyond underflow): a step "
        "that leaves the bracket is replaced by the bisection, which converges to the same root"
    ),
    (
        "holdout",
        "residuals",
        "return Residuals(r=r, mahalanobis2=",
        "return Residuals(r=r,",
        "remove unary -",
    ): "rw is (N, 6): its sum over axis 1 is its sum over axis -1",
    (
        "holdout",
        "validate",
        "names = ([obs.image[k] for k in overlap[:4]]",
        'more = f" and {overlap.size - 4} more"',
        "*",
    ): ("message: which fitted rows the refusal names (the first four, and how many more)"),
    (
        "variance",
        "_fitted_residual_covariance",
        "P = st.WH.reshape(-1, n).T",
        "P = st.WH.reshape(-1, n).T",
        "1 -> 2",
    ): ("reshape(-2, n) is reshape(-1, n): numpy takes a negative size as the one to infer"),
    **{
        ("variance", f, w, w, how): (
            "reshape(..., -2) is reshape(..., -1) (numpy infers a negative size), and axis 2 of "
            "a 4-d array is its axis -2: the same array"
        )
        for f, w, how in (
            ("_state", "N = rows.H.reshape(-1, n).T", "1 -> 2"),
            ("_score_information", "M = st.WH.reshape(-1, n).T", "1 -> 2"),
            ("_score_information", "s1 = Z.reshape(c, -1) @ np.swapaxes(Z, -1, -2)", "1 -> 2"),
            (
                "_score_information",
                "s1 = Z.reshape(c, -1) @ np.swapaxes(Z, -1, -2)",
                "remove unary -",
            ),
            ("_score_information", "s2 = X.reshape(c, -1) @ Y.reshape(c, -1).T", "1 -> 2"),
            ("covariance_correction", "P = st.WH.reshape(-1, n).T", "1 -> 2"),
            ("prediction_dof", "X = Si[None] @ np.asarray(dS, float).reshape(-1", "1 -> 2"),
        )
    },
    **{
        ("variance", f, w, w, how): (
            "how numpy computes the same thing (pinv by eigh or by SVD of a symmetric matrix, "
            "einsum's contraction order, zip's length check on equal lengths): the same values "
            "to rounding"
        )
        for f, w, how in (
            ("_fit_from", "cov[np.ix_(a, a)] = np.linalg.pinv(", "True -> False"),
            ("covariance_correction", '"ij,iab,bc,jcd->ad", W, P, st.Ni, P', "True -> False"),
            ("leave_one_out", 'tr -= np.einsum("ab,kma,ikmn,knb->ki"', "True -> False"),
            ("row_statistics", "for (grp, W, V, W_theta, sign), hnh in zip(", "True -> False"),
            ("row_statistics", "Mi = np.linalg.pinv(M, rcond=1e-10", "True -> False"),
            ("row_statistics", "Mt = np.linalg.pinv(At @ P @ A, rcond=1e-10", "True -> False"),
        )
    },
    **{
        ("variance", "<module>", w, w, how): (
            "a field default no constructor uses (every Reml and CornerNoisePrior is built "
            "with it given)"
        )
        for w, how in (
            ("    lrt: np.ndarray = field(default_factory=lambda: np.zeros(0))", "0 -> 1"),
            ("    trend: np.ndarray = field(default_factory=lambda: np.zeros(0))", "0 -> 1"),
            ("    centre: np.ndarray = field(default_factory=lambda: np.zeros(0))", "0 -> 1"),
        )
    },
    (
        "variance",
        "p_value",
        "return boundary_p_value(self.lrt)",
        "return boundary_p_value(self.lrt)",
        "0 -> 1",
    ): "the branch for an empty lrt, which no fit has (it has one entry a component)",
    (
        "variance",
        "<module>",
        "    extra_constant: float = 0.0",
        "    extra_constant: float = 0.0",
        "0.0 -> 1.0",
    ): (
        "a constant added to every restricted log-likelihood of the rows (documented up to a "
        "constant): estimates, differences and tests are the same"
    ),
    ("variance", "<module>", "STEP_TOLERANCE = ", "STEP_TOLERANCE = ", "1e-06 -> 2e-06"): (
        "Fisher scoring's stop at 1e-6 of each component's sd doubled: the estimate moves by "
        "that (1e-6 sd), below every test's and report's precision"
    ),
    **{
        ("variance", f, w, w, how): (
            "an iteration cap the iteration never reaches (it stops on convergence first)"
        )
        for f, w, how in (
            ("<module>", "MAX_ITERATIONS = ", "200 -> 201"),
            ("reml", "for _ in range(40):", "40 -> 41"),
            ("moderated_variances", "rounds: int = 10, covariates=None", "10 -> 11"),
        )
    },
    (
        "variance",
        "moderated_variances",
        "s0sq, nu0 = float(np.sum(dof * s2) / np.sum(dof))",
        "s0sq, nu0 = float(np.sum(dof * s2) / np.sum(dof))",
        "*",
    ): ("a start the loop's first round overwrites in both of its branches, before any use"),
    **{
        ("variance", "reml", w, w, how): why
        for w, how, why in (
            (
                "act = allowed & ((theta > 0) | rows.required)",
                "& -> |",
                "every allowed component starts active instead of waking by its Kuhn-Tucker "
                "score: one that belongs at 0 is cut back to it by the boundary step (the same "
                "optimum)",
            ),
            (
                "neg = (theta + step < 0) & act & ~rows.required",
                "*",
                "which components leave the active set where the step cut them to 0: only those "
                "with trial == 0 do either way (line 'act = act & ~(neg & (trial == 0))')",
            ),
            (
                "act = act & ~(neg & (trial == 0))",
                "& -> |",
                "a component the step cut to 0 (neg) has trial == 0: deactivating neg or trial == "
                "0 is the same set",
            ),
            (
                "t = 1.0",
                "1.0 -> 2.0",
                "the line search starts from twice Fisher's step and halves: the first step it "
                "accepts is Fisher's or a smaller one, and the iteration ends at the same optimum",
            ),
            (
                "if new is not None and new.loglik >= st.loglik - 1e-10",
                "- -> +",
                "the sign of the acceptance tolerance (1e-10 relative of the log-likelihood): "
                "which of near-equal steps is taken, not where the iteration ends",
            ),
            (
                "if new is not None and new.loglik >= st.loglik - 1e-10",
                "* -> /",
                "the size of the acceptance tolerance (1e-10 relative of the log-likelihood): "
                "which of near-equal steps is taken, not where the iteration ends",
            ),
        )
    },
    (
        "variance",
        "_score_information",
        "score, info = 0.5 * (q - tr_rc)",
        "score, info = 0.5 * (q - tr_rc)",
        "0.5 -> 1.0",
    ): (
        "the score's 1/2 doubled (the information's is killed): Fisher's step doubles and the "
        "line search halves it back, the same optimum; the score is used nowhere else"
    ),
    (
        "comparison",
        "workspace_difference",
        "dR = T_b[:, :3, :3] @",
        "dR = T_b[:, :3, :3] @",
        "3 -> 4",
    ): (
        "a fourth row of T_b's or column of T_a^T's slice: dR's top-left 3 x 3, all so3_log "
        "reads, is the same"
    ),
    ("stats", "chi2_sf", "i = np.arange(kk // 2)", "i = np.arange(kk // 2)", "// -> /"): (
        "kk is even there: arange(kk / 2) has the same values as arange(kk // 2)"
    ),
    ("stats", "chi2_sf", "i = np.arange(1, (kk - 1)", "i = np.arange(1, (kk - 1)", "// -> /"): (
        "kk is odd there: (kk - 1) / 2 is a whole number, and arange gives the same values"
    ),
    **{
        ("stats", f, w, w, "1.0 -> 2.0"): (
            "the result is a probability, at most 1 but for rounding: the clamp at 2 instead of 1 "
            "moves nothing but a rounding excess"
        )
        for f, w in (
            ("chi2_sf", "return np.minimum(out, 1.0)"),
            ("_f_sf_even", "return np.where(x > 0, np.where(np.isinf(x), 0.0, np.min"),
            ("betainc", "return np.clip(np.where(flip, 1.0 - value, value)"),
        )
    },
    **{
        ("stats", f, w, w, "1.0 -> 2.0"): (
            "a placeholder where x is not small (it only avoids a division): the outer where "
            "discards it"
        )
        for f, w in (
            ("digamma", "out = out - np.where(small, 1.0 / np.where(small, x, 1.0)"),
            ("trigamma", "out = out + np.where(small, 1.0 / np.where(small, x, 1.0)"),
        )
    },
    ("stats", "digamma", "series = f * (1 / 12", "series = f * (1 / 12", "132 -> 133"): (
        "the series' last term changed by 1/133: 5e-14 at x = 8, below its stated 1e-12"
    ),
    ("stats", "trigamma", "series = (1.0 + f * (1 / 6", "series = (1.0 + f * (1 / 6", "30 -> 31"): (
        "one of the series' last terms changed by 1/31 (the inner one; the outer is killed): "
        "8e-12 at x = 8, below the series' own truncation error there (1e-11)"
    ),
    **{
        ("stats", "_tetragamma", "*", "*", how): (
            "the derivative Newton's method takes in trigamma_inverse, its only use: a derivative "
            "off by a little changes the number of steps, not the root they converge to"
        )
        for how in ("* -> /", "10 -> 11", "3 -> 4")
    },
    **{
        ("stats", "trigamma_inverse", w, w, how): (
            "where a closed form (relative error below 2e-7 there) replaces Newton's method, "
            "which is at least as accurate: the result moves within that error"
        )
        for w, how in (
            ("if y > 1e7:", "10000000.0 -> 20000000.0"),
            ("if y < 1e-6:", "1e-06 -> 2e-06"),
        )
    },
    **{
        ("stats", f, w, w, how): (
            "an iteration cap the iteration never reaches (it stops on convergence first)"
        )
        for f, w, how in (
            ("trigamma_inverse", "for _ in range(50):", "50 -> 51"),
            ("betainc", "for m in range(1, 400):", "400 -> 401"),
            ("_quantiles", "for _ in range(200):", "200 -> 201"),
        )
    },
    **{
        ("stats", "betainc", "flip = x > (a + 1.0)", "flip = x > (a + 1.0)", how): (
            "which side of the symmetry I_x(a, b) = 1 - I_{1-x}(b, a) the continued fraction "
            "is taken on: both converge to the same value (within 400 steps over the tested a, "
            "b up to 300 on both sides of the mean), the side chosen only converges faster"
        )
        for how in ("1.0 -> 2.0", "2.0 -> 4.0")
    },
    **{
        ("stats", "betainc", "going = np.abs(d * c - 1.0)", "going = np.abs(d * c - 1.0)", how): (
            "the stop of Lentz's continued fraction: a mutant that never stops runs to the cap "
            "on a converged value, and d / c tends to 1 as d c does (each factor does)"
        )
        for how in ("- -> +", "* -> /", "1.0 -> 2.0")
    },
    **{
        ("stats", "<module>", "F_AS_CHI2_DOF = ", "F_AS_CHI2_DOF = ", how): (
            "beyond 1e6 F(d1, d2) is taken as chi2(d1) / d1, within O(1 / d2) (1e-6): moving the "
            "switch to 2e6 computes the exact F for d2 in (1e6, 2e6), as accurate or better"
        )
        for how in ("1000000.0 -> 2000000.0",)
    },
    **{
        ("stats", f, w, w, how): (
            "which of two exact methods (the finite sum or the continued fraction) evaluates "
            "the tail of an even d1: the same value to 1e-13"
        )
        for f, w, how in (
            ("<module>", "F_FINITE_SUM_DOF = ", "2000 -> 2001"),
            ("f_sf", "even = ~inf & (d1 % 2 == 0)", "[0] <= -> >"),
        )
    },
    (
        "stats",
        "_f_sf_even",
        "log_1my = np.where(np.isinf(dx)",
        "log_1my = np.where(np.isinf(dx)",
        "0.0 -> 1.0",
    ): ("the value where x is infinite, which the return's np.isinf(x) sets to 0 whatever it is"),
    (
        "stats",
        "_f_log_pdf",
        "d2f = np.where(chi, 1.0, d2)",
        "d2f = np.where(chi, 1.0, d2)",
        "1.0 -> 2.0",
    ): (
        "a placeholder d2 where F is taken as chi2 (d2 beyond 1e6): the return's np.where(chi, "
        "c, f) discards f there"
    ),
    **{
        (
            "stats",
            "f_as_chi2",
            "out[idx[~ok & (log_sf >= 0)]] = 0.0",
            "out[idx[~ok & (log_sf >= 0)]] = 0.0",
            how,
        ): (
            "the rows with P = 1 are x = 0 (a statistic is never negative), which stay x = 0 "
            "without this line too; elsewhere x is so small that P rounds to 1"
        )
        for how in ("remove ~", "0 -> 1")
    },
    **{
        ("stats", "_normal_upper_quantile", w, w, how): (
            "a starting point of the quantiles' Newton iteration, its only use (" + _START + "); "
            "the clamp at 1 - 1e-16 matters only at P = 1, a quantile no test asks for"
        )
        for w, how in (
            ("out[ok] = [-inv(min(max(", "- -> +"),
            ("out[ok] = [-inv(min(max(", "1.0 -> 2.0"),
            ("out[~ok] = np.sqrt(t - np", "- -> +"),
            ("out[~ok] = np.sqrt(t - np", "* -> /"),
            ("out[~ok] = np.sqrt(t - np", "2.0 -> 4.0"),
        )
    },
    **{
        ("stats", "_f_quantile_log", w, w, how): (
            "which of two paths computes the quantiles (each distinct triple once, or all of "
            "them): the same values"
        )
        for w, how in (
            ("if not np.all(np.isfinite(triples[:, :2])):", "remove not"),
            ("if not np.all(np.isfinite(triples[:, :2])):", "2 -> 3"),
            ("if len(unique) < len(triples):", "[0] < -> >="),
        )
    },
    (
        "stats",
        "_quantiles",
        "beyond = np.log(f_sf(np.full(d1.shape, 1e300)",
        "beyond = np.log(f_sf(np.full(d1.shape, 1e300)",
        "1e+300 -> 2e+300",
    ): (
        "the documented cut-off above which a quantile is taken as infinite, moved from 1e300 "
        "to 2e300: a difference only for a quantile in (1e300, 2e300), of a d2 far below 1 "
        "that no calibration has"
    ),
    **{
        (
            "stats",
            "_quantiles",
            "step = np.clip((log_target[i] - log_sf) / slope",
            "step = np.where(np.isfinite(step)",
            how,
        ): (
            "the Newton step's size limit and direction: a step that leaves the bracket is "
            "replaced by bisection, and the bracket's width ends the search at the same root"
        )
        for how in ("remove unary -", "3.0 -> 6.0", "- -> +")
    },
    **{
        (
            "stats",
            "_quantiles",
            "settled |= hi_i <= lo_i * (1 + 1e-13)",
            "settled |= hi_i <= lo_i * (1 + 1e-13)",
            how,
        ): (
            "one of the search's two stops (the bracket's width): Newton's own stop, a step below "
            "1e-7, ends it at the same root"
        )
        for how in ("| -> &", "* -> /", "+ -> -")
    },
    **{
        ("variance", f, w, w, how): (
            "a size of a square matrix (S is (N, m, m), Cov(theta) (c, c)): shape[-1], "
            "shape[-2], shape[1] and shape[0] of its square part are the same number"
        )
        for f, w, how in (
            (
                "prediction_dof",
                "return _satterthwaite_dof(X, np.asarray(theta_covariance",
                "remove unary -",
            ),
            (
                "prediction_dof",
                "return _satterthwaite_dof(X, np.asarray(theta_covariance",
                "1 -> 2",
            ),
            ("_satterthwaite_dof", "a = cov.shape[0]", "0 -> 1"),
        )
    },
    **{
        ("variance", "select", w, w, "0.0 -> 1.0"): (
            "the start of a refit's held component, which reml sets to 0 (theta[~allowed] = 0) "
            "before anything uses it"
        )
        for w in ("sub = reml(rows, np.where(keep, fit.theta, 0.0), keep)",)
    },
    (
        "variance",
        "row_statistics",
        "active = np.flatnonzero(np.any(theta_covariance != 0.0",
        "active = np.flatnonzero(np.any(theta_covariance != 0.0",
        "0.0 -> 1.0",
    ): (
        "which components enter nu: one whose covariance row is all 0 (not estimated) adds "
        "nothing to it (its terms are multiplied by those zeros)"
    ),
    (
        "variance",
        "moderated_variances",
        "for _ in range(max(rounds, 1)):",
        "for _ in range(max(rounds, 1)):",
        "1 -> 2",
    ): (
        "the floor under the number of rounds, 1 or 2, below the 10 its only caller "
        "(calibration/corners.py) asks for"
    ),
    ("variance", "row_statistics", "elif sign < 0:", "elif sign < 0:", "0 -> 1"): (
        "sign is -1 (fitted rows) or +1 (predictions): sign < 1 tells them apart as sign < 0 does"
    ),
    (
        "variance",
        "project_rows",
        "ssr = np.maximum(np.sum(v * v, axis=-1)",
        "ssr = np.maximum(np.sum(v * v, axis=-1)",
        "remove unary -",
    ): ("axis=1 of a 2-d array is its axis=-1: the same sums"),
    (
        "variance",
        "moderated_variances",
        "slope, centre = np.zeros(0), np.zeros(0)",
        "slope, centre = np.zeros(0), np.zeros(0)",
        "0 -> 1",
    ): (
        "the centre of no trend (the slope's own size is killed): trend_scale returns s0^2 "
        "for every picture when there are no slopes, and the JSON has a centre only with a trend"
    ),
    ("comparison", "<module>", "GRID_POINTS = ", "GRID_POINTS = ", "225 -> 226"): (
        "the default grid's size, at most: 15 x 15 points within 225 or 226 alike"
    ),
    **{
        ("comparison", "compare_series", w, w, how): why
        for w, how, why in (
            (
                "names = models[0].parameter_names",
                "0 -> 1",
                "the second result's parameter names: the same device's (checked), the same names",
            ),
            (
                "np.asarray(models[0].mechanism.parameter_is_length",
                "0 -> 1",
                "the second result's units: the same mechanism's (checked), the same units",
            ),
            (
                "for m, _ in items[1:]:",
                "1 -> 2",
                "the check skips the second result, which compare() then checks against the "
                "first in the first consecutive pair: the same refusal",
            ),
            (
                "check_same_device(items[0][0], m)",
                "0 -> 1",
                "every result checked against the second instead of the first: the same device "
                "or a refusal alike (check_same_device is an equivalence)",
            ),
            (
                "items = list(zip(models, labels, strict=True))",
                "True -> False",
                "zip's length check on lists of equal length (the labels are the models')",
            ),
            (
                "for (x, lx), (y, ly) in zip(items[:-1], items[1:], strict=True)",
                "True -> False",
                "zip's length check on two lists of equal length by construction",
            ),
            (
                "[np.nan if n in m.fixed else v for n, v in zip(names, m.parameters, strict=True)]",
                "True -> False",
                "zip's length check on a result's own names and values",
            ),
            (
                "[np.nan if n in m.fixed else s for n, s in zip(names, m.sigma, strict=True)]",
                "True -> False",
                "zip's length check on a result's own names and sigmas",
            ),
        )
    },
    (
        "comparison",
        "pose_difference",
        "return np.concatenate([D[:3, 3], so3_log(D[:3, :3])])",
        "return np.concatenate([D[:3, 3], so3_log(D[:3, :3])])",
        "3 -> 4",
    ): (
        "a fourth row or column of the rotation block handed to so3_log, which reads its "
        "top-left 3 x 3 only (the translation slice's own mutant is killed)"
    ),
    **{
        ("comparison", f, w, w, how): why
        for f, w, how, why in (
            (
                "workspace_difference",
                "np.linalg.norm(so3_log(dR), axis=-1),",
                "remove unary -",
                "axis=1 of a (G, 3) array is its axis=-1: the same norms",
            ),
            (
                "workspace_difference",
                "np.linalg.norm(T_b[:, :3, 3] - T_a[:, :3, 3], axis=-1),",
                "remove unary -",
                "axis=1 of a (G, 3) array is its axis=-1: the same norms",
            ),
            (
                "_tolerances",
                "sl = slice(3, 6) if rot else slice(0, 3)",
                "6 -> 7",
                "slice(3, 7) of a 6-vector is slice(3, 6): the same entries",
            ),
            (
                "_first_difference",
                "for i, (u, v) in enumerate(zip(x, y, strict=True)):",
                "True -> False",
                "zip's length check on lists whose lengths were compared just above",
            ),
        )
    },
}


def equivalent_lines(module: str, source: str) -> dict[int, list[tuple[str, str]]]:
    """Line number -> [(mutation or "*", why)] for the blocks of :data:`EQUIVALENT`."""
    tree = ast.parse(source)
    lines = source.splitlines()
    out: dict[int, list[tuple[str, str]]] = {}
    for (mod, func, first, last, how), why in EQUIVALENT.items():
        if mod != module:
            continue
        if func == "<module>":
            a = next(k for k, t in enumerate(lines, 1) if t.startswith(first))
            b = next(k for k, t in enumerate(lines, 1) if k >= a and t.startswith(last))
            for k in range(a, b + 1):
                out.setdefault(k, []).append((how, why))
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and node.name == func:
                body = range(node.lineno, node.end_lineno + 1)
                if first == "*":
                    spans = [(node.lineno, node.end_lineno)]
                elif first == last:  # every line of the function that starts so
                    spans = [(k, k) for k in body if lines[k - 1].strip().startswith(first)]
                else:
                    a = next(k for k in body if lines[k - 1].strip().startswith(first))
                    b = next(k for k in body if k >= a and lines[k - 1].strip().startswith(last))
                    spans = [(a, b)]
                if not spans:
                    raise ValueError(f"EQUIVALENT: no line of {func} starts with {first!r}")
                for a, b in spans:
                    for k in range(a, b + 1):
                        out.setdefault(k, []).append((how, why))
    return out


EQUIVALENT_LINES: dict[str, dict[int, list[tuple[str, str]]]] = {}
GUARD_MAGNITUDE = 1e-6
TIMEOUT_FACTOR, TIMEOUT_EXTRA_S = 3.0, 15.0


# ---- mutants ------------------------------------------------------------------------------------
SWAP_BIN = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult,
            ast.FloorDiv: ast.Div, ast.Pow: ast.Mult, ast.BitAnd: ast.BitOr,
            ast.BitOr: ast.BitAnd}  # fmt: skip
SWAP_CMP = {ast.Lt: ast.GtE, ast.GtE: ast.Lt, ast.LtE: ast.Gt, ast.Gt: ast.LtE,
            ast.Eq: ast.NotEq, ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is,
            ast.In: ast.NotIn, ast.NotIn: ast.In}  # fmt: skip
SYMBOL = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.FloorDiv: "//",
          ast.Pow: "**", ast.BitAnd: "&", ast.BitOr: "|", ast.Lt: "<", ast.GtE: ">=",
          ast.LtE: "<=", ast.Gt: ">", ast.Eq: "==", ast.NotEq: "!=", ast.Is: "is",
          ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in", ast.And: "and",
          ast.Or: "or"}  # fmt: skip


@dataclass
class Mutant:
    """One change: the ``index``-th node of the module's walk, changed by ``how``."""

    index: int
    lineno: int
    end_lineno: int
    how: str  # e.g. "< -> >=", "2 -> 3", "remove not"
    kind: str  # "op", "cmp", "bool", "unary", "const"
    context: str = ""  # "message" or ""
    function: str = ""
    source: str = ""
    status: str = ""
    tests_run: int = 0
    seconds: float = 0.0
    reason: str = ""

    @property
    def key(self) -> str:
        return f"{self.index}:{self.how}"


def _parents(tree: ast.AST) -> dict[ast.AST, ast.AST]:
    out = {}
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            out[child] = node
    return out


def _skipped(node: ast.AST, parents) -> bool:
    """Docstrings, annotations, decorators and __all__ are not mutated."""
    p, child = parents.get(node), node
    while p is not None:
        if isinstance(p, ast.AnnAssign) and child is p.annotation:
            return True
        if isinstance(p, ast.arg) and child is p.annotation:
            return True
        if isinstance(p, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            if child in p.decorator_list or child is getattr(p, "returns", None):
                return True
        if isinstance(p, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__all__" for t in p.targets
        ):
            return True
        p, child = parents.get(p), p
    return False


def _context(node: ast.AST, parents) -> tuple[str, str]:
    """("message" if inside a raise's exception or an f-string, the enclosing function)."""
    ctx, func, p, child = "", "", parents.get(node), node
    while p is not None:
        if isinstance(p, ast.JoinedStr) or (isinstance(p, ast.Raise) and child is p.exc):
            ctx = "message"
        if isinstance(p, ast.FunctionDef) and not func:
            func = p.name
        p, child = parents.get(p), p
    return ctx, func


def mutants_of(source: str) -> list[Mutant]:
    """Every mutant of a module's source (module docstring), in walk order."""
    tree = ast.parse(source)
    parents = _parents(tree)
    lines = source.splitlines()
    out = []
    for i, node in enumerate(ast.walk(tree)):
        if _skipped(node, parents):
            continue
        found = []
        if isinstance(node, ast.BinOp | ast.AugAssign) and type(node.op) in SWAP_BIN:
            a, b = type(node.op), SWAP_BIN[type(node.op)]
            found.append((f"{SYMBOL[a]} -> {SYMBOL[b]}", "op"))
        elif isinstance(node, ast.Compare):
            for j, op in enumerate(node.ops):
                if type(op) in SWAP_CMP:
                    a, b = type(op), SWAP_CMP[type(op)]
                    found.append((f"[{j}] {SYMBOL[a]} -> {SYMBOL[b]}", "cmp"))
        elif isinstance(node, ast.BoolOp):
            a = type(node.op)
            found.append((f"{SYMBOL[a]} -> {'or' if a is ast.And else 'and'}", "bool"))
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not | ast.USub | ast.Invert):
            name = {ast.Not: "not", ast.USub: "unary -", ast.Invert: "~"}[type(node.op)]
            found.append((f"remove {name}", "unary"))
        elif isinstance(node, ast.Constant) and not isinstance(node.value, str | bytes):
            v = node.value
            if isinstance(v, bool):
                found.append((f"{v} -> {not v}", "const"))
            elif isinstance(v, int):
                found.append((f"{v} -> {v + 1}", "const"))
            elif isinstance(v, float) and math.isfinite(v):
                found.append((f"{v!r} -> {(2 * v if v else 1.0)!r}", "const"))
        ctx, func = _context(node, parents)
        for how, kind in found:
            src = lines[node.lineno - 1].strip() if hasattr(node, "lineno") else ""
            out.append(Mutant(i, getattr(node, "lineno", 0), getattr(node, "end_lineno", 0),
                              how, kind, ctx, func, src))  # fmt: skip
    return out


def apply(source: str, m: Mutant) -> ast.Module:
    """The module's tree with mutant ``m`` applied."""
    tree = ast.parse(source)
    node = next(n for i, n in enumerate(ast.walk(tree)) if i == m.index)
    if m.kind == "op":
        node.op = SWAP_BIN[type(node.op)]()
    elif m.kind == "cmp":
        j = int(m.how[1 : m.how.index("]")])
        node.ops[j] = SWAP_CMP[type(node.ops[j])]()
    elif m.kind == "bool":
        node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
    elif m.kind == "unary":
        # replace the UnaryOp by its operand in its parent
        for parent in ast.walk(tree):
            for name, value in ast.iter_fields(parent):
                if value is node:
                    setattr(parent, name, node.operand)
                elif isinstance(value, list) and any(v is node for v in value):
                    value[[v is node for v in value].index(True)] = node.operand
    elif m.kind == "const":
        v = node.value
        if isinstance(v, bool):
            node.value = not v
        elif isinstance(v, int):
            node.value = v + 1
        else:
            node.value = 2 * v if v else 1.0
    return ast.fix_missing_locations(tree)


# ---- the classification of survivors ---------------------------------------------------------
def classify(module: str, m: Mutant) -> str | None:
    """Why a survivor is no test gap ("message", "guard", "equivalent"), or None."""
    if m.context == "message":
        m.reason = "text of a message or an f-string only"
        return "message"
    if m.kind == "const":
        try:
            v = float(m.how.split(" -> ")[0])
        except ValueError:  # True / False
            v = math.nan
        if 0 < abs(v) < GUARD_MAGNITUDE:
            m.reason = "a tolerance or floor below 1e-6 doubled: results move by rounding only"
            return "guard"
    why = next((w for how, w in EQUIVALENT_LINES.get(module, {}).get(m.lineno, [])
                if how in ("*", m.how)), None)  # fmt: skip
    if why:
        m.reason = why.removeprefix("message: ")
        return "message" if why.startswith("message: ") else "equivalent"
    return None


def _excused_unseen(module: str, m: Mutant, alike: int) -> bool:
    """Whether ``m`` is excused whatever it does, so need not run: a guard, or a listed
    equivalent whose entry names the mutant alone (its block's every mutant, or the only one
    of its line with that change; two alike on a line are run and told apart by their
    outcome)."""
    what = classify(module, m)
    if what == "guard":
        return True
    if what not in ("equivalent", "message"):
        return False
    hows = [how for how, _ in EQUIVALENT_LINES.get(module, {}).get(m.lineno, [])]
    return "*" in hows or alike == 1


# ---- running ----------------------------------------------------------------------------------
class _MutantLoader(importlib.abc.Loader):
    def __init__(self, code):
        self.code = code

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        exec(self.code, module.__dict__)


class _MutantFinder(importlib.abc.MetaPathFinder):
    def __init__(self, name: str, path: str, code):
        self.name, self.path, self.code = name, path, code

    def find_spec(self, fullname, path=None, target=None):
        if fullname != self.name:
            return None
        return importlib.util.spec_from_file_location(fullname, self.path,
                                                      loader=_MutantLoader(self.code))  # fmt: skip


PYTEST_ARGS = ["-x", "-q", "-p", "no:cacheprovider", "-p", "no:nbmake", "-o", "addopts=",
               "-m", "not slow", "--no-header", "-rN", "--tb=no"]  # fmt: skip


def _quiet():
    fd = os.open(os.devnull, os.O_WRONLY)
    os.dup2(fd, 1)
    os.dup2(fd, 2)


def _child_run(name, path, code, tests) -> int:
    import pytest

    os.chdir(ROOT)
    if code is not None:
        sys.meta_path.insert(0, _MutantFinder(name, path, code))
    _quiet()
    return int(pytest.main([*PYTEST_ARGS, *tests]))


def baseline(key: str, cache: Path) -> dict:
    """Per-test coverage of the module's lines and each test's time, from one clean run in a
    child (cached by the hash of the module and its test files)."""
    name, rel, test_files = MODULES[key]
    files = [ROOT / rel] + [ROOT / t for t in test_files if (ROOT / t).exists()]
    digest = hashlib.sha1(b"".join(f.read_bytes() for f in files)).hexdigest()[:16]
    out = cache / f"{key}-{digest}.json"
    if out.exists():
        return json.loads(out.read_text())
    tmp = cache / f"{key}-{digest}.tmp.json"
    pid = os.fork()
    if pid == 0:
        try:
            os._exit(_baseline_child(name, str(ROOT / rel), [str(f) for f in files[1:]], tmp))
        except BaseException:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    if not tmp.exists():
        sys.exit(f"the baseline run of {key} failed (status {status})")
    tmp.rename(out)
    return json.loads(out.read_text())


def _baseline_child(name, path, tests, out: Path) -> int:
    import coverage
    import pytest

    os.chdir(ROOT)
    cov = coverage.Coverage(data_file=None, include=[path], branch=False)
    durations, outcomes = {}, {}

    class Contexts:
        @pytest.hookimpl(tryfirst=True)
        def pytest_runtest_setup(self, item):
            cov.switch_context(f"setup|{item.nodeid}")

        @pytest.hookimpl(tryfirst=True)
        def pytest_runtest_call(self, item):
            cov.switch_context(f"call|{item.nodeid}")

        @pytest.hookimpl(tryfirst=True)
        def pytest_runtest_teardown(self, item):
            cov.switch_context(f"teardown|{item.nodeid}")

        def pytest_runtest_logreport(self, report):
            durations[report.nodeid] = durations.get(report.nodeid, 0.0) + report.duration
            if report.failed or report.when == "call":
                outcomes[report.nodeid] = outcomes.get(report.nodeid, "passed")
                if report.failed:
                    outcomes[report.nodeid] = "failed"

    cov.start()
    args = [a for a in PYTEST_ARGS if a != "-x"]
    _quiet()
    code = pytest.main([*args, *tests], plugins=[Contexts()])
    cov.stop()
    data = cov.get_data()
    by_line = {}
    for f in data.measured_files():
        for line, ctxs in data.contexts_by_lineno(f).items():
            by_line[line] = sorted(set(ctxs))
    out.write_text(json.dumps({"code": int(code), "durations": durations,
                               "outcomes": outcomes, "lines": by_line}))  # fmt: skip
    return 0


@dataclass
class Plan:
    """Which tests cover which line (from the baseline)."""

    durations: dict
    lines: dict
    passing: set = field(default_factory=set)

    def tests_for(self, m: Mutant) -> list[str]:
        every = sorted(self.passing, key=lambda t: self.durations.get(t, 0.0))
        chosen = set()
        for line in range(m.lineno, max(m.end_lineno, m.lineno) + 1):
            for ctx in self.lines.get(str(line), []):
                phase, _, nodeid = ctx.partition("|")
                if not nodeid:  # run at import or collection: every test may depend on it
                    return every
                if phase == "setup":  # a fixture: every test of that file
                    f = nodeid.split("::")[0]
                    chosen |= {t for t in every if t.split("::")[0] == f}
                chosen.add(nodeid)
        return [t for t in every if t in chosen]


def run_mutants(key: str, mutants: list[Mutant], plan: Plan, workers: int, log,
                run_excused: bool = False) -> None:  # fmt: skip
    name, rel, _ = MODULES[key]
    path = str(ROOT / rel)
    source = (ROOT / rel).read_text()
    same = {}
    for m in mutants:
        same[m.lineno, m.how] = same.get((m.lineno, m.how), 0) + 1
    for m in mutants:
        if m.context == "message":
            m.status = "message"
        elif not run_excused and _excused_unseen(key, m, same[m.lineno, m.how]):
            m.status = "not run"
    queue = [m for m in mutants if m.status not in ("message", "not run")]
    running: dict[int, tuple[Mutant, float, float]] = {}
    done = 0
    while queue or running:
        while queue and len(running) < workers:
            m = queue.pop(0)
            tests = plan.tests_for(m)
            if not tests:
                m.status = "not covered"
                continue
            code = compile(apply(source, m), path, "exec")
            limit = TIMEOUT_FACTOR * sum(plan.durations.get(t, 1.0) for t in tests)
            pid = os.fork()
            if pid == 0:
                try:
                    os._exit(_child_run(name, path, code, tests))
                except BaseException:
                    os._exit(4)
            m.tests_run = len(tests)
            running[pid] = (m, time.monotonic(), limit + TIMEOUT_EXTRA_S)
        time.sleep(0.05)
        for pid, (m, t0, limit) in list(running.items()):
            got, status = os.waitpid(pid, os.WNOHANG)
            elapsed = time.monotonic() - t0
            if got == 0 and elapsed > limit:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                got, m.status = pid, "timeout"
            elif got:
                rc = os.waitstatus_to_exitcode(status)
                m.status = "survived" if rc == 0 else "killed"
            if got:
                m.seconds = elapsed
                del running[pid]
                done += 1
                log(m, done)


# ---- report -------------------------------------------------------------------------------------
def report(key: str, mutants: list[Mutant], total: int, seconds: float, workers: int) -> dict:
    cls = {}
    for m in mutants:
        if m.status in ("survived", "not covered", "message", "not run"):
            cls[m.key] = classify(key, m) if m.status != "message" else "message"
            if m.status == "message":
                m.reason = "text of a message or an f-string only"
    killed = sum(m.status in ("killed", "timeout") for m in mutants)
    gaps = [m for m in mutants if m.status in ("survived", "not covered") and not cls.get(m.key)]
    excused = [m for m in mutants if cls.get(m.key)]
    score = killed / (killed + len(gaps)) if killed + len(gaps) else math.nan
    ran = [m for m in mutants if m.seconds]
    per = sum(m.seconds for m in ran) / max(len(ran), 1)
    full = (per * sum(m.status not in ("message", "not run") for m in mutants) / workers
            * total / len(mutants))  # fmt: skip
    counts = ", ".join(f"{c} {sum(v == c for v in cls.values())}"
                       for c in ("message", "guard", "equivalent"))  # fmt: skip
    print(f"\n== {key}: {MODULES[key][1]} ==")
    print(
        f"mutants: {len(mutants)} of {total}{' (a sample)' if len(mutants) < total else ''}; "
        f"killed {killed} (timeouts {sum(m.status == 'timeout' for m in mutants)}), "
        f"survived {len(gaps)} test gaps, excused {len(excused)} "
        f"({counts}; {sum(m.status == 'not run' for m in mutants)} of them not run: "
        f"excused whatever they do, --run-excused runs them)"
    )
    print(
        f"score: {score:.1%} of the non-equivalent mutants killed ({killed} / {killed + len(gaps)})"
    )
    print(
        f"time: {seconds:.0f} s, {per:.1f} s a mutant run ({workers} workers); the whole "
        f"module: about {full / 60:.0f} min"
    )
    if gaps:
        print("surviving mutants (test gaps):")
        for m in sorted(gaps, key=lambda m: m.lineno):
            print(
                f"  line {m.lineno:4d} {m.function or '<module>'}: {m.how:<20} "
                f"[{m.status}, {m.tests_run} tests]  {m.source[:70]}"
            )
    if excused:
        print("survivors that are no test gap:")
        for m in sorted(excused, key=lambda m: m.lineno):
            print(
                f"  line {m.lineno:4d} {m.function or '<module>'}: {m.how:<20} "
                f"{cls[m.key]}{' (not run)' if m.status == 'not run' else ''}: {m.reason}"
                f"  | {m.source[:60]}"
            )
    return {"module": key, "score": score, "killed": killed, "gaps": len(gaps),
            "excused": len(excused), "n": len(mutants), "total": total}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--module",
        action="append",
        choices=sorted(MODULES),
        help="a module to mutate (repeatable; default all four)",
    )
    ap.add_argument("--sample", type=int, default=0, help="mutants drawn at random a module")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lines", default="", help="only mutants on lines A-B")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/spherical_calib_mutation"))
    ap.add_argument("--list", action="store_true", help="list the mutants and stop")
    ap.add_argument("--run-excused", action="store_true",
                    help="run the mutants excused as equivalent or guards too (to check the "
                    "claims: one that a test kills counts as killed)")  # fmt: skip
    ap.add_argument("--json", type=Path, help="write every mutant's outcome here")
    ap.add_argument(
        "--from-json",
        type=Path,
        help="print the report of an earlier run's --json (classified anew)",
    )
    ap.add_argument("--survivors-of", type=Path,
                    help="run only the survivors of an earlier run's --json again (after new "
                    "tests), and report that run with their new outcome")  # fmt: skip
    args = ap.parse_args(argv)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    os.environ.setdefault("MPLBACKEND", "Agg")
    sys.path.insert(0, str(ROOT / "tests"))
    try:
        import coverage  # noqa: F401  (the baseline's per-test line coverage)
    except ImportError:
        sys.exit("scripts/mutation.py needs coverage: pip install -e '.[dev]' (or coverage)")
    import _hypothesis_pytestplugin  # noqa: F401  (pytest's hook imports hypothesis: 3 s a run)
    import cv2  # noqa: F401  (imported once, shared by the forked runs)
    import gtsam  # noqa: F401
    import hypothesis  # noqa: F401
    import matplotlib  # noqa: F401
    import numpy  # noqa: F401
    import pytest  # noqa: F401
    import scipy.stats  # noqa: F401

    assert "spherical_calib" not in sys.modules
    args.cache.mkdir(parents=True, exist_ok=True)
    summary, dump = [], {}
    earlier = json.loads(args.from_json.read_text()) if args.from_json else None
    for key in args.module or list(MODULES):
        source = (ROOT / MODULES[key][1]).read_text()
        EQUIVALENT_LINES[key] = equivalent_lines(key, source)
        every = mutants_of(source)
        if earlier is not None:
            if key in earlier:
                done = [Mutant(**d) for d in earlier[key]]
                summary.append(report(key, done, len(every), 0.0, args.workers))
            continue
        chosen = every
        again, done = None, []
        if args.survivors_of:
            earlier_run = json.loads(args.survivors_of.read_text()).get(key, [])
            again = {(d["index"], d["how"]): d for d in earlier_run}
            chosen = [m for m in every if (m.index, m.how) in again]
            for m in chosen:
                for f in ("status", "seconds", "tests_run"):
                    setattr(m, f, again[m.index, m.how][f])
            done = [m for m in chosen if m.status not in ("survived", "not covered")]
            chosen = [m for m in chosen if m.status in ("survived", "not covered")]
        if args.lines:
            a, b = (int(x) for x in args.lines.split("-"))
            chosen = [m for m in chosen if a <= m.lineno <= b]
        if args.sample and args.sample < len(chosen):
            chosen = sorted(random.Random(args.seed).sample(chosen, args.sample),
                            key=lambda m: m.index)  # fmt: skip
        if args.list:
            for m in chosen:
                print(f"{key} line {m.lineno} {m.function}: {m.how} {m.context}  {m.source}")
            continue
        t0 = time.monotonic()
        base = baseline(key, args.cache)
        passing = {t for t, o in base["outcomes"].items() if o == "passed"}
        failing = sorted(t for t, o in base["outcomes"].items() if o != "passed")
        if failing:
            print(f"{key}: baseline failures left out: {failing}")
        plan = Plan(base["durations"], base["lines"], passing)
        print(
            f"{key}: {len(chosen)} mutants, baseline {time.monotonic() - t0:.0f} s, "
            f"{len(passing)} tests",
            flush=True,
        )

        def log(m, k, n=len(chosen)):  # noqa: B008
            if k % 10 == 0 or m.status == "survived":
                print(f"  [{k}/{n}] line {m.lineno} {m.how}: {m.status} ({m.seconds:.1f} s)",
                      flush=True)  # fmt: skip

        run_mutants(key, chosen, plan, args.workers, log, args.run_excused)
        chosen = sorted(chosen + done, key=lambda m: m.index)
        summary.append(report(key, chosen, len(every), time.monotonic() - t0, args.workers))
        dump[key] = [m.__dict__ for m in chosen]
    if args.json:
        args.json.write_text(json.dumps(dump, indent=1))
    if summary:
        print("\nmodule       score   killed / non-equivalent   mutants")
        for s in summary:
            kind = "sample" if s["n"] < s["total"] else "all"
            print(
                f"{s['module']:<12} {s['score']:6.1%}   {s['killed']:4d} / "
                f"{s['killed'] + s['gaps']:<4d}              {s['n']} ({kind} of {s['total']})"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
