"""The corner-level Monte Carlo study: is the noise model honest, on rendered pictures?

Every draw is an independent sample: a **new device** (random errors), a **new placement**
(the camera and the board jittered, which also moves every corner to new sub-pixel
positions), rendered with fresh picture noise, detected, and calibrated at the corner level.
Noise-only draws of one device would share its fixed detection pattern and count as one
sample. Each draw also renders ``n_holdout`` pictures at other poses that the calibration does
not see, to judge its predictions.

Cases (:data:`CASES`):

- ``"clean"``: the five-bar, readings exact;
- ``"joint-noise"``: the five-bar whose joint readings carry noise, coherent per picture
  (0.003° per actuated joint by default): the pictures show the true joints, joints.csv the
  readings;
- ``"lens"``: the five-bar seen through a strongly distorting lens (known in camera.json);
- ``"robot"``: a robot reporting its flange poses (known poses) with a per-pose error of a few
  mm and tenths of a degree (:func:`~spherical_calib.workflow.robot_scene`).

Scores per draw:

- NEES = e^T P^-1 e / n over the mechanism's estimated parameters (the robot: the 12 pose
  unknowns), P the reported covariance: 1 when the sigmas are honest;
- NSE = e^T B^-1 e / n, B the corner-level Cramér–Rao bound at the truth with the detector's
  own corner noise (its RMS against the true projections, per picture) and the true per-pose
  error: 1 for an efficient estimator;
- the pictures named outliers (all are clean: the tests' size is 0.2% a picture);
- each per-pose error term's estimate against the truth, in units of its stated precision
  (z = (sigma_hat - sigma) / (sigma_hat * relative precision)), where the truth has the term;
- the held-out pictures' mean predictive chi2 / 6 (:func:`~.holdout.validate`).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from factors.camera import pixel_from_camera_point

CASES = ("clean", "joint-noise", "lens", "robot")
#: The joint-noise case's reading noise, per actuated joint (rad).
JOINT_NOISE_RAD = math.radians(0.003)
#: The lens case's distortion (k1, k2, p1, p2, k3).
STRONG_LENS = (-0.35, 0.15, 5e-4, -3e-4, 0.0)


@dataclass(frozen=True)
class CornerStudy:
    """Per-draw scores (module docstring).

    Attributes:
        case: Which case. n_params: the unknowns NEES and NSE are over.
        nees, nse: (D,). false_outliers: (D,) clean pictures named outliers.
        predictive: (D,) mean chi2 / 6 of the held-out pictures.
        per_pose_z: term -> (D,) z of the estimate against the truth (NaN where not found).
        per_pose_found: term -> (D,) whether the term was estimated (found in the data).
        detector_sigma_px: Every calibration picture's RMS corner error against the truth, px
            (all draws).
        n_pictures: Calibration pictures per draw. n_holdout: held-out pictures per draw.
        truth: term -> its true sigma (rad or m).
        false_by_test: test name -> how many of the false outliers it rejected (a row can be
            rejected by several).
    """

    case: str
    n_params: int
    nees: np.ndarray
    nse: np.ndarray
    false_outliers: np.ndarray
    predictive: np.ndarray
    per_pose_z: dict
    per_pose_found: dict
    detector_sigma_px: np.ndarray
    n_pictures: int
    n_holdout: int
    truth: dict = field(default_factory=dict)
    false_by_test: dict = field(default_factory=dict)

    def table(self) -> str:
        d = len(self.nees)
        se = math.sqrt(2 / self.n_params / d)  # standard error of a mean of chi2_n / n draws
        lines = [
            f"case {self.case}: {d} independent devices and placements, {self.n_pictures} "
            f"clean pictures each and {self.n_holdout} held out; detector corner noise "
            f"{np.mean(self.detector_sigma_px):.4f} px RMS",
            f"  NEES/{self.n_params}  {np.mean(self.nees):.3f} (median {np.median(self.nees):.3f}, "
            f"largest {np.max(self.nees):.2f}; SE of the mean when honest {se:.3f})",
            f"  NSE/{self.n_params}   {np.mean(self.nse):.3f}",
            f"  false outliers per set  {np.mean(self.false_outliers):.2f}"
            + (
                " (rejected by "
                + ", ".join(f"{n} {c}" for n, c in self.false_by_test.items())
                + ")"
                if self.false_by_test
                else ""
            ),
            f"  held-out predictive chi2/6  {np.mean(self.predictive):.3f} ± "
            f"{np.std(self.predictive, ddof=1) / math.sqrt(d) if d > 1 else math.nan:.3f}",
        ]
        for term in self.per_pose_found:
            found = np.mean(self.per_pose_found[term])
            z = self.per_pose_z.get(term)
            text = f"  per-pose {term}: found in {100 * found:.0f}% of draws"
            if term in self.truth and z is not None and np.any(np.isfinite(z)):
                zz = z[np.isfinite(z)]
                text += (f"; truth {_show(term, self.truth[term])}: z mean {np.mean(zz):+.2f}, "
                         f"RMS {np.sqrt(np.mean(zz**2)):.2f}")  # fmt: skip
            lines.append(text)
        lines.append("targets: NEES in 0.9–1.1, the per-pose error within its stated precision "
                     "(z RMS ~1), <= 0.2 false outliers per set, predictive chi2/6 in "
                     "0.8–1.25")  # fmt: skip
        return "\n".join(lines)


def _show(term: str, value: float) -> str:
    if "translation" in term:
        return f"{value * 1e3:.3g} mm"
    return f"{math.degrees(value) * 3600:.3g} arcsec"


def _true_pixels(root: Path, corners, obs) -> np.ndarray:
    """True projections of every detected corner, from truth.json (independent of the
    detector)."""
    truth = json.loads((root / "truth.json").read_text())
    T_by_image = {p["image"]: np.array(p["T_cam_target"]) for p in truth["pictures"]}
    T = np.stack([T_by_image[im] for im in obs.image])[corners.picture]
    p_cam = np.einsum("cij,cj->ci", T[:, :3, :3], corners.points_target) + T[:, :3, 3]
    return pixel_from_camera_point(p_cam, corners.intrinsics)


def _scene(case: str, rng: np.random.Generator, grid: int, range_deg: float,
           scene_jitter: float, n_holdout: int, n_robot: int, target=None):  # fmt: skip
    """(device, readings q, true joints, camera, target, truth sigmas, n_fit); the five-bar's
    board ``target`` (default :func:`~spherical_calib.workflow.default_target`) is centred
    where the default board's centre is, its board frame where the default board's is."""
    from spherical_calib.kinematics.scene import workspace_grid
    from spherical_calib.simulation import random_device
    from spherical_calib.vision.camera import Camera
    from spherical_calib.workflow import default_camera, default_target, robot_scene

    if case == "robot":
        scene = robot_scene(rng, n_robot + n_holdout)
        truth = {"platform translation": scene.sigma_t_m, "platform rotation": scene.sigma_r_rad}
        return (scene.device, scene.q_reported, scene.q_true, scene.camera, scene.target, truth,
                n_robot)  # fmt: skip
    device = random_device(rng, scene_jitter=scene_jitter)
    if target is not None:
        from dataclasses import replace

        from spherical_calib.kinematics.lie import make_pose

        centre_board = (target.T_board_target @ np.r_[target.centre, 1.0])[:3]
        shift = make_pose(np.eye(3), default_target().centre - centre_board)  # in {B}
        device = replace(device, T_M_target=device.T_M_target @ shift @ target.T_board_target)
    lim = math.radians(range_deg)
    q = np.concatenate([workspace_grid(grid, range_deg), rng.uniform(-lim, lim, (n_holdout, 2))])
    camera = default_camera()
    truth = {}
    q_true = q
    if case == "joint-noise":
        q_true = q + rng.normal(0.0, JOINT_NOISE_RAD, q.shape)
        truth = {"q1 reading": JOINT_NOISE_RAD, "q5 reading": JOINT_NOISE_RAD}
    elif case == "lens":
        camera = Camera(camera.image_size, camera.K, np.array(STRONG_LENS))
    return device, q, q_true, camera, target or default_target(), truth, grid * grid


def corner_study(
    workdir: str | Path,
    *,
    case: str = "clean",
    n_draws: int = 30,
    grid: int = 7,
    n_holdout: int = 10,
    n_robot: int = 16,
    range_deg: float = 40.0,
    seed: int = 0,
    render=None,
    scene_jitter: float = 0.03,
    progress: bool = False,
    workers: int = 2,
    target=None,
) -> CornerStudy:
    """Run the study of one case (module docstring); each draw's pictures are deleted once
    scored.

    Args:
        workdir: Where the draws' data sets are rendered.
        case: One of :data:`CASES`.
        n_draws: Independent draws. grid: the five-bar's grid x grid calibration poses.
        n_holdout: Held-out pictures per draw. n_robot: the robot's calibration pictures.
        range_deg: The five-bar's joint range. seed: seeds everything.
        render: :class:`~spherical_calib.vision.render.RenderOptions`.
        scene_jitter: The placement's random change per draw (rad; 1/100 of it in m).
        target: The five-bar cases' board (any target type; default the 8 x 6 ChArUco board).
    """
    from spherical_calib.calibration import prepare
    from spherical_calib.calibration.corners import solve_corner_level
    from spherical_calib.io.detections import read_corner_data
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.validation.holdout import validate
    from spherical_calib.workflow import simulate_dataset

    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; choose from {', '.join(CASES)}")
    nees, nse, false, pred, det_sigma = [], [], [], [], []
    z: dict[str, list] = {}
    found: dict[str, list] = {}
    truth: dict = {}
    by_test: dict[str, int] = {}
    n_fit = n_params = 0
    draws = range(n_draws)
    if progress:
        from tqdm.auto import tqdm

        draws = tqdm(draws, desc=f"corner study ({case})", unit="device")
    for d in draws:
        rng = np.random.default_rng([seed, d, CASES.index(case)])
        device, q, q_true, camera, target, truth, n_fit = _scene(
            case, rng, grid, range_deg, scene_jitter, n_holdout, n_robot, target)  # fmt: skip
        root = Path(workdir) / f"{case}{d}"
        simulate_dataset(root, device=device, q=q, q_true=q_true, camera=camera, target=target,
                         seed=seed * 100_000 + d, render=render, progress=False,
                         workers=workers)  # fmt: skip
        mech = device.model
        det = detect_dataset(root, workers=workers, progress=False, joint_names=mech.joint_names)
        obs = det.observations
        corners = read_corner_data(root, obs)
        index = {im: k for k, im in enumerate(_images(root))}
        rows = np.array([index[im] for im in obs.image])
        fit, hold = np.flatnonzero(rows < n_fit), np.flatnonzero(rows >= n_fit)
        problem = prepare(obs.subset(fit), mech, check_identifiability=False)
        res = solve_corner_level(problem, corners.subset(fit), None)
        err = corners.pixels - _true_pixels(root, corners, obs)
        sig = np.sqrt(np.bincount(corners.picture, np.sum(err**2, axis=-1), corners.n_rows)
                      / (2 * corners.corners_per_picture()))  # fmt: skip
        det_sigma.append(sig[fit])
        sel = np.flatnonzero(res.estimated) if mech.n_params else mech.n_params + np.arange(12)
        n_params = sel.size
        e = _estimation_error(res, device, sel)
        nees.append(float(e @ np.linalg.solve(res.covariance[np.ix_(sel, sel)], e)) / sel.size)
        B = _bound(problem, corners.subset(fit), device, sig[fit], res, truth)
        nse.append(float(e @ np.linalg.solve(B[np.ix_(sel, sel)], e)) / sel.size)
        false.append(len(res.outliers))
        tests = res.info.get("row_tests")
        for k in res.outliers:
            for j, name in enumerate(t["name"] for t in tests["tests"]):
                if tests["statistic"][k][j] > tests["threshold"][k][j]:
                    by_test[name] = by_test.get(name, 0) + 1
        held = corners.subset(hold)
        v = validate(res, obs.subset(hold), corner_variance=(held.pnp_ssr_px2 / held.pnp_dof,
                                                             held.pnp_dof))  # fmt: skip
        pred.append(v.mean_chi2_per_dof)
        ppe = res.per_pose_error
        for term, s_hat in zip(ppe.names, ppe.sigmas, strict=True):
            key = term if term.startswith("platform") else f"{term} reading"
            found.setdefault(key, []).append(bool(s_hat > 0))
            p = ppe.precision.get(term, math.nan)
            s_true = truth.get(key)
            if s_true is not None:
                z.setdefault(key, []).append((s_hat - s_true) / (s_hat * p) if s_hat > 0
                                             else math.nan)  # fmt: skip
        shutil.rmtree(root, ignore_errors=True)
    return CornerStudy(
        case, n_params, np.array(nees), np.array(nse), np.array(false), np.array(pred),
        {k: np.array(v) for k, v in z.items()}, {k: np.array(v) for k, v in found.items()},
        np.concatenate(det_sigma), n_fit, n_holdout, truth, by_test,
    )  # fmt: skip


def _images(root: Path) -> list[str]:
    truth = json.loads((root / "truth.json").read_text())
    return [p["image"] for p in truth["pictures"]]


def _estimation_error(res, device, sel: np.ndarray) -> np.ndarray:
    """Estimate minus truth over the unknowns ``sel`` (parameters, then the pose tangents
    [dt; dr] in the body frame, the result's convention)."""
    from spherical_calib.kinematics.lie import pose_inverse, so3_log

    P = res.n_params
    out = np.zeros(P + 12)
    out[:P] = res.errors.vector - device.errors.vector
    for k, (est, true) in enumerate(((res.T_cam_base, device.T_cam_base),
                                     (res.T_M_target, device.T_M_target))):  # fmt: skip
        D = pose_inverse(est) @ true  # true = est . Exp(d): d in the estimate's body frame
        out[P + 6 * k : P + 6 * k + 3] = est[:3, :3].T @ (true[:3, 3] - est[:3, 3])
        out[P + 6 * k + 3 : P + 6 * k + 6] = so3_log(D[:3, :3])
    return out[sel]


def _bound(problem, corners, device, sigma_px, res, truth) -> np.ndarray:
    """The corner-level Cramér–Rao bound (P + 12 unknowns) at the truth: each picture's
    corners with the detector's own noise and the true per-pose error."""
    from factors.corner_factor import corner_linearisation
    from spherical_calib.kinematics.per_pose import PerPoseError

    mech = problem.mechanism
    _, D_de, J, D_cb, D_mt, _ = corner_linearisation(
        mech, device.errors.vector, device.T_cam_base, device.T_M_target, corners.intrinsics,
        problem.q, corners.picture, corners.points_target, corners.pixels,
    )  # fmt: skip
    pic = corners.picture
    A = np.concatenate([D_de @ J[pic], D_cb, D_mt], axis=-1)
    joints = tuple(mech.joint_names) if mech.joint_parameter_index else ()
    truth_ppe = PerPoseError(
        joints, [truth.get(f"{j} reading", 0.0) for j in joints],
        truth.get("platform translation", 0.0), truth.get("platform rotation", 0.0),
    )  # fmt: skip
    S = truth_ppe.covariance_de(J, mech.joint_parameter_index if joints else ())
    F = np.zeros((A.shape[-1],) * 2)
    for k in range(corners.n_rows):
        m = pic == k
        Ak = A[m].reshape(-1, A.shape[-1])
        Dk = D_de[m].reshape(-1, 6)
        V = sigma_px[k] ** 2 * np.eye(len(Ak)) + Dk @ S[k] @ Dk.T
        F += Ak.T @ np.linalg.solve(V, Ak)
    free = np.concatenate([res.estimated, np.ones(12, bool)])
    out = np.zeros_like(F)
    out[np.ix_(free, free)] = np.linalg.inv(F[np.ix_(free, free)])
    return out
