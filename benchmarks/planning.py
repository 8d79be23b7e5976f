"""Planning the pictures (issue 10): the plan against grids, detection, honesty, speed.

Two scenes: the package's default (1280 x 1024 camera, f = 2700 px, 0.25 m from O) and the
issue's (the same with f = 4000 px); both with the 8 x 6 board of 4 mm squares and a corner
noise of 0.0185 px per axis. For each:

- the predicted pointing RMS (over a 15 x 15 grid of the +-45 deg workspace) of 4 x 4 and
  8 x 8 grids over +-40 deg and of a 4 x 4 grid over +-45 deg, and of the 16-picture plan
  (targets: plan <= 0.6 x the 4 x 4 grid over +-40 deg, and <= the 8 x 8 grid);
- the time to plan 16 of the ~200 candidates (target <= 10 s);
- every planned picture rendered (a device with random errors, the placement off by ~1 mm and
  0.2 deg) and detected (target: all).

Then the honesty of the prediction: ``--draws`` independent devices and placements rendered at
the plan's joints, detected and calibrated at the corner level; the Monte-Carlo spread against
the prediction (target: within 15%), with the standard errors the number of draws allows.

The issue's reference figures for its scene: 0.42 (4 x 4, +-40), 0.31 (8 x 8, +-40),
0.27 (4 x 4, +-45) and 0.24 arcmin (exchange design of 16).

**Sequential planning (issue 15)**, in the issue scene whose placement is known only to
2 mm / 0.5 deg (the true camera and board are each off the scene.json given to ``plan`` by
2 mm and 0.5 deg, in seeded random directions; with ``--seq-seed 0`` they push the workspace
towards an image edge, so that a rough margin costs edge poses):

- 8 pictures planned from the given scene (rough default margin), rendered at the truth,
  detected and calibrated at the corner level; then 8 more from ``plan --model`` (the library's
  :func:`scene_from_result` + :func:`plan_pictures`, no placement options: the margin comes
  from the first result's covariance, the corner noise the one it measured), and, for
  comparison, 8 more with the rough default, with the issue's hand-given 0.2 mm / 0.05 deg, and
  as ``plan --model`` did before (the rough default and the default 0.0185 px corner noise for
  the new pictures while the first result's information is at its measured noise);
- the pointing RMS of each 8 + 8 set by an independent corner-level bound at the truth (true
  placement and errors, no prior: not the planner's own prediction) against a 4 x 4 grid over
  +-40 deg at the truth, all of whose pictures are inside the image (target: <= 0.70x);
- every board of the 8 + 8 inside the image at the truth (rendered and detected);
- the plan's prediction for the 8 + 8 against a Monte Carlo of ``--seq-draws`` independent
  devices (new errors and a placement deviation within the plan's margin) rendered at those 16
  joints and calibrated at the corner level (target: within 15%).

**The smallest first batch** (``--first-draws``; the lead engineer's target, run once the
corner-level calibration of small batches lands): ``plan`` refuses a first batch whose
corner-level information cannot determine every unknown; for the five-bar the rank of N >= 3
pictures is 12 + 2 N, so 6 pictures never can (24 of 26) and 7 is the smallest. The smallest
accepted plan is calibrated at the corner level over independent devices; its NEES against
the plan's prediction.

Measured (seed 0, 20 draws): the 8 + 8 from ``plan --model`` 0.539x the grid (rough default
0.615x, hand-given 0.2 mm / 0.05 deg 0.539x, as ``plan --model`` did before 0.633x), every board
inside; Monte Carlo / predicted pointing RMS 0.92 +- 0.13; the 6-picture first batch refused,
the 7-picture one calibrated with NEES 246 in the 99% band [223, 345].

Run: ``python benchmarks/planning.py [--draws 40] [--mc-scene default|issue] [--seq-draws 20]
[--first-draws 20]``. Asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.planning import (
    Constraints,
    default_scene,
    grid_over,
    plan_pictures,
    predict,
    scene_from_result,
    visibility,
)
from spherical_calib.planning.montecarlo import honesty_check
from spherical_calib.planning.plan import EXPECTED_ONLY
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.workflow import default_target

#: The sequential scene's focal length (the issue scene's), px, and how far off the given
#: placement is (m, deg).
SEQ_FOCAL_PX = 4000.0
OFF_M, OFF_DEG = 2e-3, 0.5


def camera_with_focal(f_px: float) -> Camera:
    cam = default_camera()
    K = np.array(cam.K)
    K[0, 0] = K[1, 1] = f_px
    return Camera(cam.image_size, K, cam.dist)


def scenes() -> dict:
    return {
        "default": default_scene(default_camera(), default_target()),
        "issue": default_scene(camera_with_focal(4000.0), default_target()),
    }


def detection_check(plan, seed: int = 0) -> tuple[int, int]:
    """Render the plan once on a random device with a placement error; (detected, min corners)."""
    from spherical_calib.kinematics.geometry import ErrorParameters
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.simulation import Device, random_errors
    from spherical_calib.workflow import simulate_dataset

    rng = np.random.default_rng(seed)
    s = plan.scene
    X = make_pose(so3_exp(rng.normal(0, np.radians(0.2), 3)), rng.normal(0, 1e-3, 3))
    device = Device(
        ErrorParameters(random_errors(rng).vector),
        X @ s.T_cam_base,
        s.T_M_target,
        s.mechanism.geometry,
    )
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        simulate_dataset(
            root,
            device=device,
            q=plan.joints,
            seed=seed,
            camera=s.camera,
            target=s.target,
            progress=False,
        )
        det = detect_dataset(root, progress=False)
        corners = [len(d.corner_ids) for d in det.detections if d.ok]
    return det.n_ok, min(corners) if corners else 0


# -- sequential planning (issue 15) -----------------------------------------------------------


def _unit(rng: np.random.Generator) -> np.ndarray:
    u = rng.normal(size=3)
    return u / np.linalg.norm(u)


def off_placement(scene, seed: int, off_m: float = OFF_M, off_deg: float = OFF_DEG):
    """The true scene: the given one's camera and board each moved by off_m and turned by
    off_deg in seeded random directions, and a device with random errors."""
    from spherical_calib.simulation import random_errors

    rng = np.random.default_rng([seed, 15])
    r = np.radians(off_deg)
    X = make_pose(so3_exp(_unit(rng) * r), _unit(rng) * off_m) @ scene.T_cam_base
    Y = scene.T_M_target @ make_pose(so3_exp(_unit(rng) * r), _unit(rng) * off_m)
    errors = random_errors(rng)
    return replace(scene, T_cam_base=X, T_M_target=Y, params=errors.vector, source="truth")


def shoot(truth, q: np.ndarray, root: Path, seed: int):
    """Render the truth at joints q into DATASET ``root`` and detect; the detection result."""
    from spherical_calib.kinematics.geometry import ErrorParameters
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.simulation import Device
    from spherical_calib.workflow import simulate_dataset

    device = Device(ErrorParameters(np.asarray(truth.params)), np.asarray(truth.T_cam_base),
                    np.asarray(truth.T_M_target), truth.mechanism.geometry)  # fmt: skip
    simulate_dataset(root, device=device, q=q, seed=seed, camera=truth.camera,
                     target=truth.target, progress=False)  # fmt: skip
    return detect_dataset(root, progress=False)


def sequential(seed: int = 0, focal_px: float = SEQ_FOCAL_PX, n1: int = 8, n2: int = 8,
               mc_draws: int = 0, verbose: bool = True) -> dict:  # fmt: skip
    """Plan, shoot, calibrate, plan again (see the module docstring); the figures by name."""
    from spherical_calib.api import calibrate_dataset
    from spherical_calib.io.result_json import write_json

    given = default_scene(camera_with_focal(focal_px), default_target())
    truth = off_placement(given, seed)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        first = plan_pictures(given, n1)
        out["first_seconds"] = time.perf_counter() - t0
        out["first_margin"] = first.placement.describe()
        det = shoot(truth, first.joints, tmp / "batch1", seed)
        out["first_detected"] = det.n_ok
        result = calibrate_dataset(tmp / "batch1", level="corner")
        write_json(result.to_json_dict(), tmp / "result.json")
        scene2 = scene_from_result(tmp / "result.json", given.camera, given.target)
        t0 = time.perf_counter()
        nxt = plan_pictures(scene2, n2)  # what `plan --model result.json` does
        out["next_seconds"] = time.perf_counter() - t0
        out["next_margin"] = nxt.placement.describe()
        out["next_margin_mm_deg"] = (nxt.placement.placement_m * 1e3, nxt.placement.placement_deg)
        variants = {"from the covariance (plan --model)": nxt}
        for label, (mm, deg) in (("rough default 3 mm / 0.5 deg", (3.0, 0.5)),
                                 ("hand-given 0.2 mm / 0.05 deg", (0.2, 0.05))):  # fmt: skip
            c = Constraints(placement_m=mm * 1e-3, placement_deg=deg)
            variants[label] = plan_pictures(scene2, n2, constraints=c)
        # The bounds at the truth use the corner noise the plan does (the first calibration's
        # measured one): ratios to the grid do not depend on it, the predicted-vs-bound does.
        truth = replace(truth, sigma_px=scene2.sigma_px)
        out["sigma_px"] = (scene2.sigma_px, scene2.sigma_source)
        from spherical_calib.planning import DEFAULT_SIGMA_PX

        old = scene_from_result(tmp / "result.json", given.camera, given.target,
                                sigma_px=DEFAULT_SIGMA_PX)  # fmt: skip
        variants["before: rough margin, default noise"] = plan_pictures(
            old, n2, constraints=Constraints(placement_m=3e-3, placement_deg=0.5)
        )
        grid = grid_over(given, 4, 40 / 45)
        g_in = visibility(truth, grid, EXPECTED_ONLY).ok
        out["grid_rms"] = predict(truth, grid).pointing_rms_arcmin
        out["grid_inside"] = int(g_in.sum())
        rows = []
        for label, p in variants.items():
            q = np.concatenate([first.joints, p.joints])
            inside = visibility(truth, q, EXPECTED_ONLY)
            rows.append((label, len(q), int(inside.ok.sum()), float(inside.margin_px.min()),
                         p.prediction.pointing_rms_arcmin,
                         predict(truth, q).pointing_rms_arcmin))  # fmt: skip
        out["rows"] = rows
        q16 = np.concatenate([first.joints, nxt.joints])
        det2 = shoot(truth, nxt.joints, tmp / "batch2", seed + 1)
        out["next_detected"] = det2.n_ok
        if mc_draws > 0:
            # The plan's prediction covers all 16 (the first result's information + 8): check
            # it on independent devices rendered at the 16 joints, the placement off by the
            # plan's margin / n_sigma per axis (the margin is n_sigma sigma).
            m = nxt.placement
            h = honesty_check(replace(nxt, joints=q16), mc_draws, seed=2026 + seed,
                              placement_m=m.placement_m / m.n_sigma,
                              placement_deg=m.placement_deg / m.n_sigma,
                              workdir=tmp, progress=verbose)  # fmt: skip
            out["honesty"] = h
    return out


def print_sequential(out: dict, focal_px: float = SEQ_FOCAL_PX) -> None:
    print(f"== sequential planning (issue 15): f = {focal_px:.0f} px, placement "
          f"given {OFF_M * 1e3:g} mm / {OFF_DEG:g} deg off")  # fmt: skip
    print(f"first batch: {out['first_detected']} of 8 detected; {out['first_margin']}; planned "
          f"in {out['first_seconds']:.2f} s")  # fmt: skip
    print(f"next batch (plan --model): {out['next_detected']} of 8 detected; "
          f"{out['next_margin']}; planned in {out['next_seconds']:.2f} s")  # fmt: skip
    print(f"corner noise {out['sigma_px'][0]:.4g} px ({out['sigma_px'][1]})")
    g = out["grid_rms"]
    print(f"4x4 grid over +-40 deg at the truth: {out['grid_inside']} of 16 inside the image, "
          f"bound {g:.3f} arcmin")  # fmt: skip
    print(f"{'8 + 8, second batch planned with':<36}{'inside':>8}{'least px':>10}{'predicted':>11}"
          f"{'bound':>8}{'/ grid':>8}")  # fmt: skip
    for label, n, k, mpx, pred, bound in out["rows"]:
        print(f"{label:<36}{f'{k}/{n}':>8}{mpx:10.1f}{pred:11.3f}{bound:8.3f}{bound / g:8.3f}")
    print("target: plan --model <= 0.70 x the grid, every board inside the image")
    h = out.get("honesty")
    if h is not None:
        print(h.table())
        print("target: predicted pointing RMS within 15% of the Monte Carlo")


def first_batch(draws: int = 20, n_try: int = 6, seed: int = 0) -> None:
    """The smallest first batch (see the module docstring): the lead engineer's target."""
    scene = scenes()["issue"]
    print(f"== smallest first batch (issue scene, {draws} independent draws)")
    try:
        plan_pictures(scene, n_try)
        n = n_try
        print(f"plan of {n_try}: accepted")
    except InputError as e:
        print(f"plan of {n_try}: refused: {e}")
        n = next(k for k in range(n_try + 1, n_try + 10) if _accepted(scene, k))
        print(f"smallest accepted plan: {n} pictures")
    plan = plan_pictures(scene, n)
    print(f"plan of {n}: predicted pointing RMS {plan.prediction.pointing_rms_arcmin:.3f} arcmin")
    if draws <= 0:
        return
    try:
        h = honesty_check(plan, draws, seed=seed + 77, progress=True)
    except InputError as e:  # the calibration side refusing the small batch
        print(f"corner-level calibration of the {n}-picture plan failed: {e}")
        return
    print(h.table())
    lo, hi = _chi2_band(h.n_draws * len(h.names))
    print(f"NEES sum {h.nees.sum():.1f}, 99% band for {h.n_draws} draws x {len(h.names)} dof: "
          f"[{lo:.1f}, {hi:.1f}]")  # fmt: skip


def _accepted(scene, n: int) -> bool:
    try:
        plan_pictures(scene, n, with_map=False)
    except InputError:
        return False
    return True


def _chi2_band(dof: int, level: float = 0.99) -> tuple[float, float]:
    from scipy.stats import chi2

    a = (1 - level) / 2
    return float(chi2.ppf(a, dof)), float(chi2.ppf(1 - a, dof))


def main(draws: int = 40, mc_scene: str = "default", detect: bool = True, seq_draws: int = 20,
         first_draws: int = 20, seq_seed: int = 0) -> None:  # fmt: skip
    plans = {}
    for name, scene in scenes().items():
        print(
            f"== {name} scene: f = {scene.camera.K[0, 0]:.0f} px, camera "
            f"{np.linalg.norm(scene.T_cam_base[:3, 3]) * 1e3:.0f} mm from O, sigma "
            f"{scene.sigma_px} px"
        )
        rows = []
        for n, r in ((4, 40.0), (8, 40.0), (4, 45.0)):
            p = predict(scene, grid_over(scene, n, r / 45.0))
            rows.append(
                (
                    f"{n}x{n} grid over +-{r:.0f} deg",
                    n * n,
                    p.pointing_rms_arcmin,
                    p.pointing_max_arcmin,
                )
            )
        t0 = time.perf_counter()
        plan = plan_pictures(scene, 16)
        dt = time.perf_counter() - t0
        plans[name] = plan
        rows.append(
            (
                "plan of 16 (greedy + exchange)",
                16,
                plan.prediction.pointing_rms_arcmin,
                plan.prediction.pointing_max_arcmin,
            )
        )
        print(f"{'pose set':<34}{'pictures':>9}{'RMS arcmin':>12}{'max':>8}")
        for label, k, rms, mx in rows:
            print(f"{label:<34}{k:>9}{rms:12.3f}{mx:8.3f}")
        g44, g88 = rows[0][2], rows[1][2]
        pr = plan.prediction.pointing_rms_arcmin
        print(
            f"plan / 4x4(+-40): {pr / g44:.3f} (target <= 0.6); plan / 8x8(+-40): "
            f"{pr / g88:.3f} (target <= 1)"
        )
        print(
            f"planning 16 of {len(plan.candidates)} candidates ({int(plan.visibility.ok.sum())}"
            f" usable): {dt:.2f} s (target <= 10 s); greedy start {plan.greedy_value:.4f} -> "
            f"plan {plan.value:.4f} arcmin (exchange, best of 4 starts)"
        )
        if detect:
            n_ok, m = detection_check(plan)
            print(
                f"rendered and detected: {n_ok} of 16 planned pictures (fewest corners {m} of "
                f"{scene.target.n_corners}) (target: all)"
            )
        print()
    if draws > 0:
        print(f"== honesty of the prediction ({mc_scene} scene, plan of 16)")
        h = honesty_check(plans[mc_scene], draws, seed=2026, progress=True)
        print(h.table())
        print(
            f"target: within 15%; the standard error of one parameter's ratio with {draws} "
            f"draws is {1 / np.sqrt(2 * draws):.3f}"
        )
    print()
    if seq_draws >= 0:
        print_sequential(sequential(seq_seed, mc_draws=seq_draws))
        print()
    if first_draws >= 0:
        first_batch(first_draws)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--draws", type=int, default=40, help="Monte Carlo draws (0: skip)")
    ap.add_argument("--mc-scene", choices=("default", "issue"), default="default")
    ap.add_argument("--no-detect", action="store_true", help="skip the rendering check")
    ap.add_argument(
        "--seq-draws",
        type=int,
        default=20,
        help="Monte Carlo draws of the sequential 8 + 8 (0: no MC, -1: skip it all)",
    )
    ap.add_argument("--seq-seed", type=int, default=0, help="seeds the sequential scene")
    ap.add_argument("--seq-focal", type=float, default=SEQ_FOCAL_PX, help="its focal length")
    ap.add_argument(
        "--first-draws",
        type=int,
        default=20,
        help="draws of the smallest first batch (0: no MC, -1: skip it all)",
    )
    ap.add_argument("--only", choices=("all", "sequential", "first"), default="all")
    a = ap.parse_args()
    if a.only == "sequential":
        print_sequential(sequential(a.seq_seed, a.seq_focal, mc_draws=a.seq_draws), a.seq_focal)
    elif a.only == "first":
        first_batch(a.first_draws)
    else:
        main(a.draws, a.mc_scene, not a.no_detect, a.seq_draws, a.first_draws, a.seq_seed)
