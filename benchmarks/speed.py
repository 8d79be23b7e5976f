"""Where the time goes, side by side with a baseline: render, detect, calibrate, demo, tests.

Every figure is measured in this one run, alternating the two sides where they are timed
against each other, because these machines are noisy (the processes' figures are medians
over the repeats, which one stalled run does not move):

- **render**: the exact-coverage renderer against the former lattice renderer (kept as
  ``RenderOptions(method="lattice")``), s a 1280 x 1024 picture in the default scene;
- **detect**: ``detect_dataset`` on 2 threads against a plain OpenCV loop (pictures/s);
- **calibrate**: ``spherical-calib calibrate`` of the same rendered DATASET at the corner and
  the pose level, as processes, this tree against the baseline revision's;
- **demo**: ``spherical-calib demo`` as a process, this tree against the baseline's;
- **tests** (``--suite``): the README's test command, this tree against the baseline's.

The baseline is a git revision (default ``895370e``, the code before the work of issues 13–18)
checked out into a temporary folder and run with ``PYTHONPATH`` pointing at it (the same
installed dependencies). Both trees are byte-compiled first and their processes run with
bytecode caching on, as an installed package runs: where ``PYTHONDONTWRITEBYTECODE`` is set
(some sandboxes set it), every process would otherwise compile every module it imports, which
charges each side for its lines of source rather than its work. Prints a table; asserts
nothing.

Run: ``python benchmarks/speed.py [--baseline REV] [--repeats 2] [--suite]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _baseline_tree(rev: str, where: Path) -> Path:
    """The baseline revision's files in ``where`` (git archive; no checkout of this tree)."""
    where.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                             capture_output=True).stdout  # fmt: skip
    subprocess.run(["tar", "-x", "-C", str(where)], input=archive, check=True)
    return where


def _env(tree: Path) -> dict:
    """The environment a side's processes run in: its sources first, bytecode cached."""
    env = dict(os.environ, PYTHONPATH=str(tree), MPLBACKEND="Agg")
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _compile(tree: Path) -> None:
    """Byte-compile a side's packages (untimed), so neither side's timings include it."""
    dirs = [str(tree / d) for d in ("spherical_calib", "factors") if (tree / d).is_dir()]
    subprocess.run([sys.executable, "-m", "compileall", "-q", *dirs], env=_env(tree),
                   check=True, stdout=subprocess.DEVNULL)  # fmt: skip


def _run(tree: Path, argv: list[str], cwd: Path) -> float:
    """Seconds of ``spherical-calib argv`` run from ``tree``'s sources."""
    env = _env(tree)
    code = f"import sys; from spherical_calib.cli.main import main; sys.exit(main({argv!r}))"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    return time.perf_counter() - t0


def _render(repeats: int) -> tuple[float, float]:
    from spherical_calib.kinematics.scene import workspace_grid
    from spherical_calib.vision.render import RenderOptions, render_with_options
    from spherical_calib.workflow import default_camera, default_device, default_target

    T = default_device(0).T_cam_target(workspace_grid(4, 40.0))
    cam, tgt = default_camera(), default_target()
    times = {"exact": [], "lattice": []}
    for _ in range(repeats):
        for k, Tk in enumerate(T):
            for method in times:
                t0 = time.perf_counter()
                render_with_options(Tk, tgt, cam, RenderOptions(method=method),
                                    np.random.default_rng(k))  # fmt: skip
                times[method].append(time.perf_counter() - t0)
    return float(np.mean(times["lattice"])), float(np.mean(times["exact"]))


def _detect(dataset: Path) -> tuple[float, float]:
    """(detect_dataset's pictures/s on 2 threads, the plain OpenCV loop's of
    ``benchmarks/detect.py``), on the same pictures, best of two each."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from detect import plain_opencv

    from spherical_calib.io.dataset import read_dataset
    from spherical_calib.pipeline import detect_dataset

    ds = read_dataset(dataset)
    paths = [str(ds.image_path(i)) for i in range(len(ds.images))]
    best = {"ours": np.inf, "plain": np.inf}
    for _ in range(2):
        t0 = time.perf_counter()
        detect_dataset(dataset, workers=2, progress=False, write=False)
        best["ours"] = min(best["ours"], time.perf_counter() - t0)
        t0 = time.perf_counter()
        plain_opencv(paths, ds.target, ds.camera.K, ds.camera.dist)
        best["plain"] = min(best["plain"], time.perf_counter() - t0)
    return len(paths) / best["ours"], len(paths) / best["plain"]


def main(baseline: str = "895370e", repeats: int = 2, suite: bool = False) -> None:
    from spherical_calib.workflow import simulate_dataset

    rows = []
    lattice, exact = _render(repeats)
    rows.append(("render, s/picture (1280x1024)", "lattice", lattice, "exact", exact))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = _baseline_tree(baseline, tmp / "baseline")
        here = ROOT
        for tree in (base, here):
            _compile(tree)
        ds = tmp / "ds"
        simulate_dataset(ds, grid=8, seed=0, progress=False)
        ours, plain = _detect(ds)
        rows.append(("detect, pictures/s (64)", "plain OpenCV", plain, "detect_dataset", ours))
        _run(here, ["detect", str(ds), "-q"], tmp)
        for level in ("corner", "pose"):
            t = {"base": [], "here": []}
            for _ in range(repeats):
                for side, tree in (("base", base), ("here", here)):
                    out = tmp / f"r_{side}.json"
                    t[side].append(_run(tree, ["calibrate", str(ds), "--level", level, "-o",
                                               str(out), "-q"], tmp))  # fmt: skip
            label = f"calibrate --level {level}, s (64 pictures)"
            rows.append((label, baseline, float(np.median(t["base"])), "this tree",
                         float(np.median(t["here"]))))  # fmt: skip
        t = {"base": [], "here": []}
        for _ in range(repeats):
            for side, tree in (("base", base), ("here", here)):
                out = tmp / f"demo_{side}"
                shutil.rmtree(out, ignore_errors=True)
                t[side].append(_run(tree, ["demo", str(out), "-q"], tmp))
        rows.append(("demo, s", baseline, float(np.median(t["base"])), "this tree",
                     float(np.median(t["here"]))))  # fmt: skip
        if suite:
            t = {}
            for side, tree in (("base", base), ("here", here)):
                env = _env(tree)
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"],
                               cwd=tree, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)  # fmt: skip
                t[side] = time.perf_counter() - t0
            rows.append(("README test command, s", baseline, t["base"], "this tree", t["here"]))
    print(f"{'':<40}{'baseline':>16}{'':>10}{'this':>16}{'':>10}{'ratio':>8}")
    for name, a_name, a, b_name, b in rows:
        ratio = a / b if "pictures/s" not in name else b / a
        print(f"{name:<40}{a_name:>16}{a:10.3f}{b_name:>16}{b:10.3f}{ratio:8.2f}x")
    print("ratio: baseline time / this time (for pictures/s: this rate / the baseline rate)")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="895370e")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--suite", action="store_true", help="also time the README's test command")
    a = ap.parse_args()
    main(a.baseline, a.repeats, a.suite)
