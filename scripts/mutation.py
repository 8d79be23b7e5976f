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
exceeds 5x its baseline time plus 30 s (*timeout*: an endless loop), *survives* otherwise;
a line no selected test executes is *not covered* (a survivor). BLAS runs one thread.

**Survivors that are not test gaps**, said in the output with their reason:

- *message*: the change is inside an exception's message or an f-string (text only);
- *guard*: a float constant below 1e-6 in magnitude doubled (a tolerance, a floor against
  division by zero, a rank cut-off): the result moves by rounding only;
- *equivalent*: listed by hand in :data:`EQUIVALENT` with the argument why no input can tell
  the mutant from the code.

The score is killed / (killed + survivors that are none of those), per module.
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
                 ["tests/test_noise_model.py",
                  "tests/test_per_pose_error.py", "tests/test_validation.py"]),
    "comparison": ("spherical_calib.comparison", "spherical_calib/comparison.py",
                   ["tests/test_compare.py"]),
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
                a, b = node.lineno, node.end_lineno
                if first != "*":
                    body = range(node.lineno, node.end_lineno + 1)
                    a = next(k for k in body if lines[k - 1].strip().startswith(first))
                    b = next(k for k in body if k >= a and lines[k - 1].strip().startswith(last))
                for k in range(a, b + 1):
                    out.setdefault(k, []).append((how, why))
    return out


EQUIVALENT_LINES: dict[str, dict[int, list[tuple[str, str]]]] = {}
GUARD_MAGNITUDE = 1e-6
TIMEOUT_FACTOR, TIMEOUT_EXTRA_S = 5.0, 30.0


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


def run_mutants(key: str, mutants: list[Mutant], plan: Plan, workers: int, log) -> None:
    name, rel, _ = MODULES[key]
    path = str(ROOT / rel)
    source = (ROOT / rel).read_text()
    queue = [m for m in mutants if m.context != "message"]
    for m in mutants:
        if m.context == "message":
            m.status = "message"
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
        if m.status in ("survived", "not covered", "message"):
            cls[m.key] = classify(key, m) if m.status != "message" else "message"
            if m.status == "message":
                m.reason = "text of a message or an f-string only"
    killed = sum(m.status in ("killed", "timeout") for m in mutants)
    gaps = [m for m in mutants if m.status in ("survived", "not covered") and not cls.get(m.key)]
    excused = [m for m in mutants if cls.get(m.key)]
    score = killed / (killed + len(gaps)) if killed + len(gaps) else math.nan
    ran = [m for m in mutants if m.seconds]
    per = sum(m.seconds for m in ran) / max(len(ran), 1)
    full = per * sum(m.context != "message" for m in mutants) / workers * total / len(mutants)
    counts = ", ".join(f"{c} {sum(v == c for v in cls.values())}"
                       for c in ("message", "guard", "equivalent"))  # fmt: skip
    print(f"\n== {key}: {MODULES[key][1]} ==")
    print(
        f"mutants: {len(mutants)} of {total}{' (a sample)' if len(mutants) < total else ''}; "
        f"killed {killed} (timeouts {sum(m.status == 'timeout' for m in mutants)}), "
        f"survived {len(gaps)} test gaps, excused {len(excused)} "
        f"({counts})"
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
                f"{cls[m.key]}: {m.reason}  | {m.source[:60]}"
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
    import cv2  # noqa: F401  (imported once, shared by the forked runs)
    import gtsam  # noqa: F401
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

        run_mutants(key, chosen, plan, args.workers, log)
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
