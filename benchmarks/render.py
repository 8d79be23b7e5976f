"""Renderer speed: the exact-coverage renderer against the former lattice renderer, one run.

Times :func:`~spherical_calib.vision.render.render_target` with ``method="lattice"`` (the
former renderer, unchanged: inverse mapping, >= 8 lattice samples per fine cell) and
``method="exact"`` (the default: exact area coverage of the projected polygons), side by side
on the same poses, alternating pose by pose so that a change of the machine's load hits both,
with the default :class:`~spherical_calib.vision.render.RenderOptions` (blur 0.7 px, noise 2
grey levels, uneven light 0.2), 1280 x 1024 pictures:

- ``default scene``: the poses of ``simulate`` / ``demo``: the default device, camera and
  board (:func:`spherical_calib.workflow.default_device`, ``default_camera``,
  ``default_target``) over a ``--grid`` x ``--grid`` workspace grid (+-40 deg);
- ``close-up``: the board (with its margin) filling the picture, slightly tilted;
- ``distorting lens``: f = 900 px, k1 = -0.3: boards near the picture's corners, where the
  edges bend (the exact method subdivides them to 1e-4 px chords).

Per case: seconds per picture (mean over poses; the exact renderer repeated ``--repeat`` times
per pose and averaged), the ratio, and the mean |difference| of the two methods' noise-free
pictures on the case's first pose (grey levels; both are the same model, the lattice adds its
sampling error). Then the parts outside the board: the noise and 8-bit rounding of a whole
picture (former: float64 ``rng.normal``, then rint/clip; new: float32 ``standard_normal``, one
OpenCV pass), and the PNG write (``write_image``, unchanged) for scale. Not a timed test.

    python benchmarks/render.py [--grid 4] [--repeat 3] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.parallel import progress_enabled
from spherical_calib.vision.render import (
    RenderOptions,
    add_noise_and_quantise,
    render_with_options,
    write_image,
)
from spherical_calib.vision.target import CharucoTarget
from spherical_calib.workflow import default_device, default_target


def centred_poses(target: CharucoTarget, camera: Camera, distance: float, spots, rng) -> list:
    """Boards at ``distance`` (m) whose centres project near ``spots`` (fractions of the
    picture's half size from its centre), tilted by ~0.15 rad and rolled at random."""
    w, h = camera.image_size
    f = camera.K[0, 0]
    centre = np.array([target.size[0] / 2, target.size[1] / 2, 0.0])
    poses = []
    for sx, sy in spots:
        R = so3_exp(np.r_[rng.normal(0, 0.15, 2), rng.uniform(-np.pi, np.pi)])
        c = np.array([sx * w / (2 * f), sy * h / (2 * f), 1.0]) * distance
        poses.append(make_pose(R, c - R @ centre))
    return poses


def cases(grid: int, seed: int) -> list[tuple[str, CharucoTarget, Camera, list]]:
    """(label, board, camera, poses) of each case."""
    rng = np.random.default_rng(seed)
    target = default_target()
    camera = default_camera()
    device = default_device(seed)
    scene = list(device.T_cam_target(workspace_grid(grid, 40.0)))
    # Board and margin (10 x 8 squares of 4 mm) across the 1280 px width: 2700 * 0.04 / 1280.
    close = centred_poses(target, camera, 0.085, [(0, 0), (0.05, -0.05), (-0.05, 0.05)], rng)
    lens = Camera((1280, 1024), np.array([[900.0, 0, 639.5], [0, 900.0, 511.5], [0, 0, 1]]),
                  np.array([-0.3, 0.1, 2e-3, -1e-3, -0.01]))  # fmt: skip
    spots = [(-0.7, -0.65), (0.7, -0.65), (0.7, 0.65), (-0.7, 0.65)]
    distorted = centred_poses(target, lens, 0.08, spots, rng)
    return [
        (f"default scene ({grid}x{grid} grid)", target, camera, scene),
        ("close-up (board fills it)", target, camera, close),
        ("distorting lens (k1 -0.3)", target, lens, distorted),
    ]


def timed(func, *args) -> float:
    """Wall time of func(*args), s."""
    t0 = time.perf_counter()
    func(*args)
    return time.perf_counter() - t0


def main(grid: int = 4, repeat: int = 3, seed: int = 0) -> None:
    """Run the cases and print the tables."""
    exact = RenderOptions()
    lattice = replace(exact, method="lattice")
    rows = []
    all_cases = cases(grid, seed)
    total = sum(len(poses) for *_, poses in all_cases)
    bar = tqdm(total=total, desc="render", disable=not progress_enabled(True))
    for label, target, camera, poses in all_cases:
        for options in (exact, lattice):  # warm the caches (rays, edges, view planes)
            render_with_options(poses[0], target, camera, options, np.random.default_rng(0))
        former, new = [], []
        for k, T in enumerate(poses):
            rng = np.random.default_rng([seed, k])
            args = (T, target, camera)
            former.append(timed(render_with_options, *args, lattice, rng))
            new.append(np.mean([timed(render_with_options, *args, exact, rng)
                                for _ in range(repeat)]))  # fmt: skip
            bar.update()
        clean = [render_with_options(poses[0], target, camera, replace(o, noise_std=0.0),
                                     np.random.default_rng(1)).astype(float)
                 for o in (lattice, exact)]  # fmt: skip
        rows.append((label, len(poses), np.mean(former), np.mean(new),
                     np.abs(clean[0] - clean[1]).mean()))  # fmt: skip
    bar.close()

    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"1280 x 1024 pictures, default RenderOptions (blur 0.7 px, noise 2, light 0.2); "
          f"exact repeated {repeat}x per pose; load average {load} on {os.cpu_count()} cores "
          f"(a shared machine's load slows both columns alike).")  # fmt: skip
    head = (f"{'case':<30} {'poses':>5} {'former s/pic':>13} {'exact s/pic':>12} {'speed-up':>9}"
            f" {'mean |diff| grey':>17}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for label, n, t_former, t_new, diff in rows:
        print(f"{label:<30} {n:>5} {t_former:>13.3f} {t_new:>12.4f} {t_former / t_new:>8.1f}x"
              f" {diff:>17.4f}")  # fmt: skip

    h, w = default_camera().image_size[::-1]
    picture = np.full((h, w), 120.0)

    def former_noise() -> None:
        rng = np.random.default_rng(0)
        noisy = picture + rng.normal(0.0, 2.0, size=picture.shape)
        np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    n = 10
    t_former = sum(timed(former_noise) for _ in range(n)) / n
    rng = np.random.default_rng(0)
    picture32 = picture.astype(np.float32)
    t_new = sum(timed(add_noise_and_quantise, picture32, 2.0, rng) for _ in range(n)) / n
    image = add_noise_and_quantise(picture32, 2.0, rng)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "picture.png")
        t_png = sum(timed(write_image, path, image) for _ in range(n)) / n
    print(f"\nwhole-picture parts, s: noise + 8-bit rounding former {t_former:.4f}, new "
          f"{t_new:.4f} ({t_former / t_new:.1f}x; included above); PNG write {t_png:.4f} "
          f"(unchanged, not included above)")  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.grid, args.repeat, args.seed)
