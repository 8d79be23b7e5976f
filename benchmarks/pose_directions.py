"""Where the rendered detector's corner errors go: the pose directions, split into the common
shift of a picture's corners and the other four, against independent errors (issues 26, 27).

For each calibration picture of ``corner_study`` draws (a new device, placement and sub-pixel
positions each), the detector's errors e = detected - true projection (2 M,) are projected on
an orthonormal basis of the picture's pose directions (the residual's derivative by the
platform error), split into the two directions of a shift of all its corners and the four
others, each in units of the picture's own RMS error s: for independent errors of that RMS each
is N(0, 1) and the within-pose residual's variance over s^2 is 1.

Then, per draw, how much of each direction's error is a smooth function of the joint readings
(R^2 of a quadratic in them over the draw's pictures; about 5 / (N - 1) = 0.10 for noise): an
error that follows the pose is what the kinematic fit absorbs. It moves the estimate but not
the residuals, so no variance component estimated from the residuals (the noise model's
coherent corner error) can see it.

Last, per draw, the parameters' first-order error from these corner errors, e^T B^-1 e / n
with B the bound at each picture's own RMS (1 on average for independent errors): as detected,
and with each picture's errors multiplied by a random sign, which keeps each picture's own
structure and removes what the pictures share. Errors that neighbouring pictures share, in
directions the unknown poses take up, make the first smaller than the second.

What it found (issues 26, 27): the shift was 1.4-2 times its share and a third of it followed
the pose, from the symmetric refinement's assumption that a corner's surroundings are
point-symmetric in the picture, which a tilted board's marker borders are not; the detector's
perspective pass (``DetectionOptions.perspective``, :mod:`spherical_calib.vision.corners`)
removed it. ``--no-perspective`` runs the detector without that pass, for the before.

Run: ``python benchmarks/pose_directions.py [--draws 10] [--cases clean,platform] [--seed 1]
[--ideal-corners] [--no-perspective]`` (the control: independent errors of each picture's RMS).
Prints a table; asserts nothing.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import numpy as np

from spherical_calib.calibration.corners import corner_rows_linearisation
from spherical_calib.validation.corner_study import corner_study
from spherical_calib.vision.detect import DetectionOptions


def _quadratic_r2(q: np.ndarray, y: np.ndarray) -> float:
    X = np.column_stack([np.ones(len(q)), q, q[:, :1] ** 2, q[:, :1] * q[:, 1:2], q[:, 1:2] ** 2])
    b = np.linalg.lstsq(X, y, rcond=None)[0]
    return float(1.0 - np.sum((y - X @ b) ** 2) / np.sum((y - y.mean()) ** 2))


class Directions:
    """Collects each fitted picture's projected errors (the ``on_fit`` of corner_study)."""

    def __init__(self) -> None:
        self.u: list[np.ndarray] = []  # per picture: shift x, shift y, 4 others (in s)
        self.within: list[float] = []
        self.r2: list[np.ndarray] = []  # per draw: R^2 of each of the 6 on the readings
        self.nees: list[tuple[float, float, float]] = []  # per draw: detected, flipped, iid
        self.rng = np.random.default_rng(0)

    def __call__(self, problem, corners, result, true_px) -> None:
        lin = corner_rows_linearisation(problem, corners, result, False)
        m = corners.corners_per_picture()
        draw = []
        for k in range(len(m)):
            sel = corners.picture == k
            e = (corners.pixels[sel] - true_px[sel]).reshape(-1)  # interleaved x, y
            s = math.sqrt(np.mean(e**2))
            Q, _ = np.linalg.qr(lin.D[k, : 2 * m[k]])
            shift = Q.T @ np.tile(np.eye(2), (m[k], 1))  # the shift in the pose coordinates
            basis, _ = np.linalg.qr(np.concatenate([shift, np.eye(6)], axis=1))
            qe = Q.T @ e
            u = basis.T @ qe / s  # the first two span the shift, the other four the rest
            draw.append(u)
            self.within.append(float((e @ e - qe @ qe) / (2 * m[k] - 6) / s**2))
        draw = np.array(draw)
        self.u.extend(draw)
        self.r2.append([_quadratic_r2(problem.q, draw[:, j]) for j in range(6)])
        self.nees.append(self._linear_nees(problem, corners, true_px, lin, m))

    def _linear_nees(self, problem, corners, true_px, lin, m, n_flips: int = 40):
        """The parameters' first-order error from the detector's errors, e^T B^-1 e / n with
        B the bound at each picture's own RMS: as detected; with each picture's errors
        multiplied by a random sign (which keeps every picture's own structure and removes
        what pictures share); and for independent errors of each picture's RMS (1 on average).
        """
        N, width = lin.H.shape[:2]
        E = np.zeros((N, width))
        for k in range(N):
            sel = corners.picture == k
            E[k, : 2 * m[k]] = (corners.pixels[sel] - true_px[sel]).reshape(-1)
        s2 = np.sum(E**2, axis=1) / (2 * m)
        w = 1.0 / s2
        info = np.einsum("k,kwi,kwj->ij", w, lin.H, lin.H) + lin.extra[0]
        nf = problem.n_free
        B_inv = np.linalg.inv(np.linalg.inv(info)[:nf, :nf])

        def score(errors: np.ndarray) -> float:
            d = np.linalg.solve(info, np.einsum("k,kwi,kw->i", w, lin.H, errors))[:nf]
            return float(d @ B_inv @ d / nf)

        mask = np.arange(width)[None] < 2 * m[:, None]
        flips = [score(E * self.rng.choice([-1.0, 1.0], size=(N, 1))) for _ in range(n_flips)]
        iid = [score(self.rng.normal(size=E.shape) * np.sqrt(s2)[:, None] * mask)
               for _ in range(n_flips)]  # fmt: skip
        return score(E), float(np.mean(flips)), float(np.mean(iid))

    def table(self, case: str) -> str:
        u, r2 = np.array(self.u), np.array(self.r2)
        n = len(u)
        se = math.sqrt(2 / n)
        names = ("shift x", "shift y", "other 1", "other 2", "other 3", "other 4")
        lines = [f"case {case}: {n} pictures of {len(r2)} draws; each direction's error "
                 f"variance over the picture's RMS^2 (1 for independent errors; SE {se:.3f}), "
                 f"and its R^2 on a quadratic in the readings (noise ~"
                 f"{5 / (n / len(r2) - 1):.2f})"]  # fmt: skip
        for j, name in enumerate(names):
            lines.append(f"  {name:<8} {np.mean(u[:, j] ** 2):6.3f}   R^2 {np.mean(r2[:, j]):.2f}")
        lines.append(f"  within-pose residual {np.mean(self.within):6.3f}")
        nees = np.array(self.nees)
        d = len(nees)
        se = np.std(nees[:, 0], ddof=1) / math.sqrt(d) if d > 1 else math.nan
        lines.append(
            f"  the parameters' first-order error, e^T B^-1 e / n (B the bound at each picture's "
            f"RMS): as detected {np.mean(nees[:, 0]):.3f} (SE {se:.3f}), each picture's sign "
            f"flipped at random {np.mean(nees[:, 1]):.3f}, independent errors "
            f"{np.mean(nees[:, 2]):.3f}"
        )
        return "\n".join(lines)


def main(draws: int = 10, cases=("clean", "platform"), seed: int = 1,
         ideal_corners: bool = False, perspective: bool = True) -> None:  # fmt: skip
    detection = DetectionOptions(perspective=perspective)
    for case in cases:
        t0 = time.perf_counter()
        collect = Directions()
        with tempfile.TemporaryDirectory() as tmp:
            corner_study(tmp, case=case, n_draws=draws, seed=seed, on_fit=collect,
                         ideal_corners=ideal_corners, detection=detection)  # fmt: skip
        if not perspective:
            print("(the detector without its perspective pass: the former refinement)")
        if ideal_corners:
            print("(ideal corners: the true projections plus independent Gaussian noise of each "
                  "picture's detector RMS: the control)")  # fmt: skip
        print(collect.table(case))
        print(f"  ({time.perf_counter() - t0:.0f} s)\n", flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--cases", default="clean,platform")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--ideal-corners", action="store_true")
    ap.add_argument("--no-perspective", action="store_true")
    a = ap.parse_args()
    main(a.draws, tuple(a.cases.split(",")), a.seed, a.ideal_corners, not a.no_perspective)
