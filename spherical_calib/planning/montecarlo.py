"""Is the prediction honest? Monte Carlo of calibrations on independently rendered devices.

Each draw is a new device and a new placement: the five-bar's 14 errors are drawn afresh
(:func:`~spherical_calib.simulation.random_errors`, tenths of a mm and of a degree) and the
camera and the board are moved off the planned placement by ``placement_m`` / ``placement_deg``
(normal, per axis) — the planner only knew the nominal one. The planned joints are rendered
with the package's renderer (new picture noise), detected, and calibrated at the corner level
(:func:`~spherical_calib.calibration.calibrate_dataset`). The spread of the estimates about
each draw's truth is then compared with the plan's prediction:

- per parameter, the Monte-Carlo std of (estimate - truth) against the predicted sigma;
- the true pointing error of each calibrated model (the angle between its z_M and the true
  device's at the grid of the pointing RMS), RMS over grid and draws, against the predicted
  pointing RMS;
- the normalised error e^T C^-1 e (chi-square with P degrees of freedom per draw if the
  prediction is right).

The prediction is made for a corner noise sigma_px; the renderer's actual corner noise is
measured per draw by the calibration (pooled PnP residuals), so the prediction is rescaled by
the measured noise (sigma scales linearly with it) before comparing: the check is of the
information's structure, not of a guessed noise level.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.planning.information import RAD_TO_ARCMIN
from spherical_calib.planning.plan import Plan, evaluation_grid


@dataclass(frozen=True)
class HonestyCheck:
    """Monte-Carlo spread of calibrated results against the plan's prediction.

    Attributes:
        names: Parameter names (P).
        errors: Estimate - truth per draw (D, P), rad or m.
        predicted_sigma: Predicted sigma at the measured corner noise (P,).
        pointing_sq_rad2: Mean over the grid of the squared true pointing error, per draw (D,).
        predicted_pointing_rms_rad: Predicted pointing RMS at the measured noise.
        nees: e^T C^-1 e per draw (D,) (chi-square with P dof if honest).
        sigma_px: Measured corner noise per draw (D,). n_detected: pictures used per draw (D,).
        n_pictures: Pictures planned. seconds: wall time.
    """

    names: tuple[str, ...]
    errors: np.ndarray
    predicted_sigma: np.ndarray
    pointing_sq_rad2: np.ndarray
    predicted_pointing_rms_rad: float
    nees: np.ndarray
    sigma_px: np.ndarray
    n_detected: np.ndarray
    n_pictures: int
    seconds: float

    @property
    def n_draws(self) -> int:
        return len(self.errors)

    @property
    def mc_sigma(self) -> np.ndarray:
        """Monte-Carlo std of the errors about the truth (zero-mean, so RMS) (P,)."""
        return np.sqrt(np.mean(self.errors**2, axis=0))

    @property
    def sigma_ratio(self) -> np.ndarray:
        """MC sigma / predicted sigma per parameter (P,); its standard error is about
        1 / sqrt(2 D)."""
        return self.mc_sigma / self.predicted_sigma

    @property
    def pointing_ratio(self) -> float:
        """MC pointing RMS / predicted pointing RMS."""
        return float(np.sqrt(np.mean(self.pointing_sq_rad2)) / self.predicted_pointing_rms_rad)

    @property
    def pointing_ratio_se(self) -> float:
        """Standard error of :attr:`pointing_ratio` from the draws' scatter (delta method)."""
        x = self.pointing_sq_rad2
        if len(x) < 2:
            return float("nan")
        return float(0.5 * np.std(x, ddof=1) / np.sqrt(len(x)) / np.mean(x) * self.pointing_ratio)

    def table(self) -> str:
        se = 1.0 / np.sqrt(2 * self.n_draws)
        lines = [
            f"{self.n_draws} draws (new device and placement each), {self.n_pictures} planned "
            f"pictures, {np.mean(self.n_detected):.1f} detected per draw, measured corner noise "
            f"{np.mean(self.sigma_px):.4f} px, {self.seconds:.0f} s",
            f"{'parameter':<10}{'predicted':>12}{'Monte Carlo':>13}{'ratio':>8}",
        ]
        for n, p, m, r in zip(self.names, self.predicted_sigma, self.mc_sigma, self.sigma_ratio,
                              strict=True):  # fmt: skip
            lines.append(f"{n:<10}{p:12.3e}{m:13.3e}{r:8.2f}")
        lines += [
            f"per-parameter ratio: mean {np.mean(self.sigma_ratio):.3f}, standard error of "
            f"each {se:.3f}, of the mean about {se / np.sqrt(len(self.names)):.3f} "
            "(if uncorrelated)",
            f"pointing RMS: predicted {self.predicted_pointing_rms_rad * RAD_TO_ARCMIN:.4f} "
            f"arcmin, Monte Carlo {np.sqrt(np.mean(self.pointing_sq_rad2)) * RAD_TO_ARCMIN:.4f}"
            f" arcmin, ratio {self.pointing_ratio:.3f} +- {self.pointing_ratio_se:.3f}",
            f"mean NEES / P = {np.mean(self.nees) / len(self.names):.3f} (1 if honest)",
        ]
        return "\n".join(lines)


def _value_vector(result, names) -> np.ndarray:
    params = result.to_json_dict()["error_parameters"]
    return np.array([float(params[n]["value"]) for n in names])


def honesty_check(
    plan: Plan,
    n_draws: int,
    *,
    seed: int = 0,
    placement_m: float = 1e-3,
    placement_deg: float = 0.2,
    workdir: str | Path | None = None,
    workers: int = 2,
    progress: bool = False,
) -> HonestyCheck:
    """Render, detect and calibrate ``n_draws`` independent devices at the plan's joints.

    Only for the five-bar (the renderer's simulated devices are five-bars).

    Args:
        plan: A plan of a five-bar in its scene (camera, board, placement).
        n_draws: Independent draws.
        seed: Seeds devices, placements and picture noise.
        placement_m, placement_deg: Per-axis std of the placement's deviation from the plan's.
        workdir: Where to render (a temporary folder by default; each draw is removed).
        workers: Rendering / detection threads.
        progress: A tqdm bar over the draws.
    """
    from spherical_calib.api import calibrate_dataset
    from spherical_calib.kinematics.geometry import ErrorParameters
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.simulation import Device, random_errors
    from spherical_calib.workflow import simulate_dataset

    scene = plan.scene
    mech = scene.mechanism
    if mech.kind != "five-bar" or not np.all(scene.free):
        raise ValueError("the honesty check renders five-bar devices with all 14 errors free")
    t0 = time.perf_counter()
    names = mech.parameter_names
    C = plan.prediction.covariance[: len(names), : len(names)]
    C_inv = np.linalg.inv(C)
    grid = evaluation_grid(scene, 15)
    tmp = Path(tempfile.mkdtemp(prefix="plan_mc_", dir=workdir))
    errors, point_sq, nees, sig, ndet = [], [], [], [], []
    draws = range(n_draws)
    if progress:
        from tqdm.auto import tqdm

        draws = tqdm(draws, desc="Monte Carlo", unit="draw")
    try:
        for d in draws:
            rng = np.random.default_rng([seed, d])
            truth = random_errors(rng).vector
            r = np.radians(placement_deg)
            X = make_pose(so3_exp(rng.normal(0, r, 3)), rng.normal(0, placement_m, 3))
            Y = make_pose(so3_exp(rng.normal(0, r, 3)), rng.normal(0, placement_m, 3))
            device = Device(ErrorParameters(truth), X @ scene.T_cam_base, scene.T_M_target @ Y,
                            mech.geometry)  # fmt: skip
            root = tmp / f"draw{d}"
            simulate_dataset(root, device=device, q=plan.joints, seed=int(rng.integers(2**31)),
                             camera=scene.camera, target=scene.target, progress=False,
                             workers=workers)  # fmt: skip
            det = detect_dataset(root, workers=workers, progress=False)
            res = calibrate_dataset(root, "factor-graph", level="corner")
            est = _value_vector(res, names)
            data = res.to_json_dict()
            s_px = float(data.get("info", {}).get("sigma_px", scene.sigma_px))
            e = est - truth
            scale = (scene.sigma_px / s_px) ** 2  # the prediction at the measured noise
            errors.append(e)
            nees.append(float(e @ C_inv @ e) * scale)
            sig.append(s_px)
            ndet.append(det.n_ok)
            z_true = mech.pose_and_jacobian(truth, grid)[0][:, :3, 2]
            z_est = mech.pose_and_jacobian(est, grid)[0][:, :3, 2]
            cosang = np.clip(np.sum(z_true * z_est, axis=-1), -1.0, 1.0)
            ang = np.arctan2(np.linalg.norm(np.cross(z_true, z_est), axis=-1), cosang)
            point_sq.append(float(np.mean(ang**2)))
            shutil.rmtree(root, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    s_mean = float(np.sqrt(np.mean(np.square(sig))))
    ratio = s_mean / scene.sigma_px
    pred_sigma = np.sqrt(np.diag(C)) * ratio
    pred_point = plan.prediction.pointing_rms_rad * ratio
    return HonestyCheck(tuple(names), np.array(errors), pred_sigma, np.array(point_sq),
                        pred_point, np.array(nees), np.array(sig), np.array(ndet),
                        len(plan.joints), time.perf_counter() - t0)  # fmt: skip
