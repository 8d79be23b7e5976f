"""The corner-level Monte Carlo study: is the corner noise model honest? (issue 8)

Every draw is an independent sample: a **new device** (random errors), a **new placement**
(the camera and the board jittered, which also moves every corner to new sub-pixel
positions), rendered with fresh picture noise, detected, and calibrated. Noise-only draws of
one device would share its fixed detection pattern and count as one sample.

For each draw and each corner noise model (:mod:`~spherical_calib.calibration.corners`:
``"per-picture"`` and ``"pooled"``), the 14-error estimation error e against the truth is
scored:

- NEES/14 = e^T P^-1 e / 14 with P the reported covariance (1 when the sigmas are honest);
- NSE/14 = e^T B^-1 e / 14 with B the corner-level Cramér–Rao bound at the truth with the
  detector's own corner noise (the RMS of the detected corners against their true
  projections, per picture): 1 for an efficient estimator;
- the number of pictures named outliers (all are clean: a 99.9% test should name 0.05 of 49).

The pose-level solve with the full PnP covariances is scored beside them for reference.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factors.camera import pixel_from_camera_point

SOLVES = ("corner, per-picture noise", "corner, pooled noise", "pose, full PnP covariance")


@dataclass(frozen=True)
class CornerStudy:
    """Per-draw scores of each solve.

    Attributes:
        nees: solve -> (D,) NEES/14. nse: solve -> (D,) NSE/14.
        false_outliers: solve -> (D,) clean pictures named outliers.
        detector_sigma_px: (D, N) per-picture RMS corner error against the truth, px.
        n_pictures: Pictures per draw.
    """

    nees: dict
    nse: dict
    false_outliers: dict
    detector_sigma_px: np.ndarray
    n_pictures: int

    def table(self) -> str:
        d = len(self.detector_sigma_px)
        se = np.sqrt(2 / 14 / d)  # standard error of a mean of D chi2_14 / 14 draws
        lines = [
            f"{d} independent devices and placements, {self.n_pictures} clean pictures each; "
            f"detector corner noise {np.mean(self.detector_sigma_px):.4f} px RMS "
            f"(per picture {np.min(self.detector_sigma_px):.4f}–"
            f"{np.max(self.detector_sigma_px):.4f})",
            f"{'solve':<28} {'NEES/14':>9} {'NSE/14':>8} {'false outliers / set':>21}",
        ]
        for k in self.nees:
            lines.append(
                f"{k:<28} {np.mean(self.nees[k]):9.3f} {np.mean(self.nse[k]):8.3f} "
                f"{np.mean(self.false_outliers[k]):21.2f}"
            )
        k0 = SOLVES[0]
        lines.append(
            f"{k0}: NEES/14 median {np.median(self.nees[k0]):.3f}, largest "
            f"{np.max(self.nees[k0]):.2f}; the same without the largest draw "
            f"{np.mean(np.sort(self.nees[k0])[:-1]):.3f}"
        )
        lines.append(
            f"a mean NEES/14 or NSE/14 of D draws has standard error {se:.3f} when honest "
            f"(efficient); targets: NEES/14 in 0.9–1.1, NSE/14 <= 1.2, <= 0.2 false outliers"
        )
        return "\n".join(lines)


def _true_pixels(root: Path, corners, obs) -> np.ndarray:
    """True projections of every detected corner, from truth.json (independent of the
    detector)."""
    truth = json.loads((root / "truth.json").read_text())
    T_by_image = {p["image"]: np.array(p["T_cam_target"]) for p in truth["pictures"]}
    T = np.stack([T_by_image[im] for im in obs.image])[corners.picture]
    p_cam = np.einsum("cij,cj->ci", T[:, :3, :3], corners.points_target) + T[:, :3, 3]
    return pixel_from_camera_point(p_cam, corners.intrinsics)


def corner_study(
    workdir: str | Path,
    *,
    n_draws: int = 30,
    grid: int = 7,
    range_deg: float = 40.0,
    seed: int = 0,
    render=None,
    scene_jitter: float = 0.03,
    progress: bool = False,
    workers: int = 2,
) -> CornerStudy:
    """Run the study (module docstring); each draw's pictures are deleted once scored."""
    from spherical_calib.calibration import prepare, solve
    from spherical_calib.calibration.corners import corner_fisher, solve_corner_level
    from spherical_calib.io.detections import read_corner_data
    from spherical_calib.kinematics.scene import workspace_grid
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.simulation import random_device
    from spherical_calib.workflow import simulate_dataset

    q = workspace_grid(grid, range_deg)
    nees = {k: [] for k in SOLVES}
    nse = {k: [] for k in SOLVES}
    false = {k: [] for k in SOLVES}
    det_sigma = []
    draws = range(n_draws)
    if progress:
        from tqdm.auto import tqdm

        draws = tqdm(draws, desc="corner study", unit="device")
    for d in draws:
        rng = np.random.default_rng([seed, d])
        device = random_device(rng, scene_jitter=scene_jitter)
        root = Path(workdir) / f"draw{d}"
        simulate_dataset(root, device=device, q=q, seed=seed * 100_000 + d, render=render,
                         progress=False, workers=workers)  # fmt: skip
        det = detect_dataset(root, workers=workers, progress=False)
        obs = det.observations
        problem = prepare(obs)
        pose = solve(problem, "factor-graph")
        corners = read_corner_data(root, obs)
        err = corners.pixels - _true_pixels(root, corners, obs)
        sig = np.sqrt(
            np.bincount(corners.picture, np.sum(err**2, axis=-1), corners.n_rows)
            / (2 * corners.corners_per_picture())
        )
        det_sigma.append(sig)
        truth = device.errors.vector
        F = corner_fisher(problem, corners, truth, device.T_cam_base, device.T_M_target, sig)
        bound = np.linalg.inv(F)[:14, :14]
        results = {
            SOLVES[0]: solve_corner_level(problem, corners, pose, noise_model="per-picture"),
            SOLVES[1]: solve_corner_level(problem, corners, pose, noise_model="pooled"),
            SOLVES[2]: pose,
        }
        for k, res in results.items():
            e = res.errors.vector - truth
            nees[k].append(float(e @ np.linalg.solve(res.covariance[:14, :14], e)) / 14)
            nse[k].append(float(e @ np.linalg.solve(bound, e)) / 14)
            false[k].append(len(res.outliers))
        shutil.rmtree(root, ignore_errors=True)
    return CornerStudy(
        {k: np.array(v) for k, v in nees.items()},
        {k: np.array(v) for k, v in nse.items()},
        {k: np.array(v) for k, v in false.items()},
        np.array(det_sigma),
        len(q),
    )
