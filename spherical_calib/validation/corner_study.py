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
  mm and tenths of a degree (:func:`~spherical_calib.workflow.robot_scene`);
- ``"platform"``: the five-bar carrying the camera (SPEC §9.1), which sees a fixed board; each
  draw a new camera mount (2 mm, 1° off the nominal) and board placement (its distance 0.4–0.5
  m), the joint grid over the range where the board stays in view
  (:func:`~spherical_calib.workflow.visible_range_deg`);
- ``"platform-pan-tilt"``: the same with a serial two-axis pan-tilt head
  (:data:`PAN_TILT_HEAD`).

The camera-on-platform cases also score, per draw, the pose-level calibration of the same
pictures' PnP poses (its NEES), the mount T_M_cam against the truth in its stated covariance
(chi2 / 6), and, for the five-bar, what compensation buys: the true camera axis's RMS pointing
error over 50 held-out directions with the nominal model (a camera assumed along z_M) against
the calibrated one.

Scores per draw:

- NEES = e^T P^-1 e / n over the mechanism's estimated parameters (the robot: the 12 pose
  unknowns), P the reported covariance: 1 when the sigmas are honest;
- NSE = e^T B^-1 e / n, B the corner-level Cramér–Rao bound at the truth with the detector's
  own corner noise (its RMS against the true projections, per picture) and the true per-pose
  error: 1 for an efficient estimator;
- the pictures named outliers (all are clean: the tests' size is 0.2% a picture);
- each per-pose error term's estimate against the truth, in units of its stated precision on
  the log scale (z = log(sigma_hat / sigma) / relative precision), and whether the truth is in
  the term's stated 95% interval, where the truth has the term;
- the held-out pictures' mean predictive chi2 / 6 (:func:`~.holdout.validate`).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from factors.camera import intrinsics_vector, pixel_from_camera_point

CASES = ("clean", "joint-noise", "lens", "robot", "platform", "platform-pan-tilt")
#: A pan-tilt head (SPEC §5.1 serial chain) for the ``platform-pan-tilt`` case.
PAN_TILT_HEAD = {
    "type": "serial",
    "name": "pan-tilt head",
    "joint": [
        {"type": "revolute", "theta_deg": 0.0, "d_m": 0.05, "a_m": 0.0, "alpha_deg": 90.0,
         "limits_deg": [-60.0, 60.0]},
        {"type": "revolute", "theta_deg": 90.0, "d_m": 0.0, "a_m": 0.03, "alpha_deg": 90.0,
         "limits_deg": [-45.0, 45.0]},
    ],
}  # fmt: skip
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
        per_pose_found: term -> (D,) whether the term's test supports it (found in the data).
        per_pose_within: term -> (D,) whether the truth lies in the term's stated 95% interval
            (:meth:`~spherical_calib.kinematics.per_pose.PerPoseError.interval`; False where
            not found).
        detector_sigma_px: Every calibration picture's RMS corner error against the truth, px
            (all draws).
        n_pictures: Calibration pictures per draw. n_holdout: held-out pictures per draw.
        truth: term -> its true sigma (rad or m).
        false_by_test: test name -> how many of the false outliers it rejected (a row can be
            rejected by several).
        extras: name -> (D,) scores of the camera-on-platform cases (module docstring).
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
    extras: dict = field(default_factory=dict)
    per_pose_within: dict = field(default_factory=dict)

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
        if self.per_pose_found:
            some = np.any(np.stack(list(self.per_pose_found.values())), axis=0)
            lines.append(f"  sets with a per-pose term supported (its test, 1% a set): "
                         f"{int(np.sum(some))} of {d}")  # fmt: skip
        for term in self.per_pose_found:
            found = np.mean(self.per_pose_found[term])
            z = self.per_pose_z.get(term)
            text = f"  per-pose {term}: supported in {100 * found:.0f}% of draws"
            if term in self.truth and z is not None and np.any(np.isfinite(z)):
                zz = z[np.isfinite(z)]
                within = np.mean(self.per_pose_within[term])
                text += (f"; truth {_show(term, self.truth[term])}: z mean {np.mean(zz):+.2f}, "
                         f"RMS {np.sqrt(np.mean(zz**2)):.2f}; truth in the stated 95% "
                         f"interval in {100 * within:.0f}%")  # fmt: skip
            lines.append(text)
        for name, values in self.extras.items():
            v = np.asarray(values, float)
            lines.append(f"  {name}  {np.mean(v):.3f} (median {np.median(v):.3f}, range "
                         f"{np.min(v):.3g}–{np.max(v):.3g})")  # fmt: skip
        gain = self.extras.get("compensation gain (RMS before/after)")
        if gain is not None and len(gain):
            # the smallest gains: a device built close to nominal leaves little to correct
            worst = np.argsort(np.asarray(gain, float))[:3]
            before = np.asarray(self.extras["pointing RMS nominal, arcsec"], float)
            after = np.asarray(self.extras["pointing RMS calibrated, arcsec"], float)
            lines.append("  smallest gains: " + "; ".join(
                f"{gain[i]:.0f}x ({before[i]:.3g} -> {after[i]:.2g} arcsec)" for i in worst)
                + f"; calibrated pointing RMS over all devices median {np.median(after):.2g}, "
                f"largest {np.max(after):.2g} arcsec")  # fmt: skip
        lines.append("targets: NEES in 0.9–1.1, the per-pose error within its stated precision "
                     "(z RMS ~1), <= 0.2 false outliers per set, predictive chi2/6 in "
                     "0.8–1.25")  # fmt: skip
        return "\n".join(lines)


def _show(term: str, value: float) -> str:
    if "translation" in term:
        return f"{value * 1e3:.3g} mm"
    return f"{math.degrees(value) * 3600:.3g} arcsec"


def _true_pixels(root: Path, corners, obs, intrinsics: np.ndarray) -> np.ndarray:
    """True projections of every detected corner, from truth.json and the true
    ``intrinsics`` (independent of the detector)."""
    truth = json.loads((root / "truth.json").read_text())
    T_by_image = {p["image"]: np.array(p["T_cam_target"]) for p in truth["pictures"]}
    T = np.stack([T_by_image[im] for im in obs.image])[corners.picture]
    p_cam = np.einsum("cij,cj->ci", T[:, :3, :3], corners.points_target) + T[:, :3, 3]
    return pixel_from_camera_point(p_cam, intrinsics)


def _scene(case: str, rng: np.random.Generator, grid: int, range_deg: float,
           scene_jitter: float, n_holdout: int, n_robot: int, target=None):  # fmt: skip
    """(device, readings q, true joints, camera, target, truth sigmas, n_fit); the five-bar's
    board ``target`` (default :func:`~spherical_calib.workflow.default_target`) is centred
    where the default board's centre is, its board frame where the default board's is."""
    from spherical_calib.kinematics.scene import workspace_grid
    from spherical_calib.simulation import random_device
    from spherical_calib.vision.camera import Camera
    from spherical_calib.workflow import default_camera, default_target, robot_scene

    if case.startswith("platform"):
        return _platform_scene(case, rng, grid, n_holdout)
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


def _jitter(T: np.ndarray, rng: np.random.Generator, m: float, rad: float) -> np.ndarray:
    from spherical_calib.kinematics.lie import make_pose, so3_exp

    return make_pose(T[:3, :3] @ so3_exp(rng.normal(0.0, rad, 3)),
                     T[:3, 3] + rng.normal(0.0, m, 3))  # fmt: skip


def _platform_scene(case: str, rng: np.random.Generator, grid: int, n_holdout: int):
    """The camera-on-platform draw: a new device, mount and board placement (module doc)."""
    from spherical_calib.kinematics.mechanism import FiveBar, mechanism_from_dict
    from spherical_calib.kinematics.rig import chain_poses
    from spherical_calib.kinematics.scene import default_T_M_cam, joint_grid
    from spherical_calib.workflow import (
        platform_camera,
        platform_device,
        platform_target,
        visible_range_deg,
    )

    mech = (FiveBar() if case == "platform"
            else mechanism_from_dict({"mechanism": PAN_TILT_HEAD}, "PAN_TILT_HEAD"))  # fmt: skip
    camera, target = platform_camera(), platform_target()
    T_M_cam = _jitter(default_T_M_cam(), rng, 2e-3, math.radians(1.0))
    device = platform_device(mech, int(rng.integers(2**31)), target=target, T_M_cam=T_M_cam,
                             distance_m=float(rng.uniform(0.4, 0.5)))  # fmt: skip
    A, B = device.user_poses[1]
    X, Y = chain_poses(device.model, A, _jitter(B, rng, 3e-3, 0.03))
    device = replace(device, T_cam_base=X, T_M_target=Y)
    half = visible_range_deg(device, camera, target, grid, 40.0)
    q_fit = joint_grid(device.model, grid, half, half * 1e-3)
    lim = np.radians(half) * 0.95
    q = np.concatenate([q_fit, rng.uniform(-lim, lim, (n_holdout, q_fit.shape[1]))])
    return device, q, q, camera, target, {}, len(q_fit)


def _platform_scores(res, problem, device, rng: np.random.Generator) -> dict:
    """The camera-on-platform extras of one draw (module docstring)."""
    from spherical_calib.calibration.solve import solve
    from spherical_calib.kinematics.lie import so3_log

    out = {}
    pose = solve(problem, "factor-graph")
    sel = np.flatnonzero(pose.estimated)
    e = pose.errors.vector[sel] - device.errors.vector[sel]
    out["pose-level NEES/n"] = float(e @ np.linalg.solve(pose.covariance[np.ix_(sel, sel)], e)
                                     / max(sel.size, 1))  # fmt: skip
    if res.fixed:  # held parameters are absorbed by the mount: its truth is not comparable
        return out
    true_mount = device.user_poses[1][0]
    est = res.T_M_cam
    d = np.concatenate([est[:3, :3].T @ (true_mount[:3, 3] - est[:3, 3]),
                        so3_log(est[:3, :3].T @ true_mount[:3, :3])])  # fmt: skip
    C = res.user_covariance[res.n_params : res.n_params + 6, res.n_params : res.n_params + 6]
    out["mount chi2/6"] = float(d @ np.linalg.solve(C, d) / 6)
    if "intrinsics_sigma" in res.info:  # refined: how far the data, not the prior, set f
        from spherical_calib.calibration.corners import INTRINSICS_PRIOR

        prior_fx = INTRINSICS_PRIOR[0] * res.info["intrinsics"]["fx"]
        out["fx sigma / its prior"] = float(res.info["intrinsics_sigma"]["fx"] / prior_fx)
    if res.mechanism.kind == "five-bar":
        from spherical_calib.compensation import (
            pointing_sigma,
            pointing_study,
            workspace_directions,
        )

        half = math.degrees(float(np.max(np.abs(problem.q))))
        wanted = workspace_directions(rng, 50, half)
        study = pointing_study(
            wanted, res.calibrated_geometry, device.geometry.with_errors(device.errors.vector),
            model_axis_M=res.pointed_axis_M, true_axis_M=device.pointed_axis_M,
        )  # fmt: skip
        sigma = pointing_sigma(study.q, res.calibrated_geometry, res.covariance, res.T_cam_base)
        # the camera axis's true error after compensation against its stated RMS (the mount's
        # uncertainty counted): 1 when what compensate states is honest
        out["pointing error^2 / its stated sigma^2"] = float(np.mean((study.after_rad / sigma)
                                                                     ** 2))  # fmt: skip
        summary = study.summary()
        out["compensation gain (RMS before/after)"] = float(summary["ratio_rms"])
        out["pointing RMS nominal, arcsec"] = 60.0 * float(summary["before_arcmin"]["rms"])
        out["pointing RMS calibrated, arcsec"] = 60.0 * float(summary["after_arcmin"]["rms"])
    return out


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
    ideal_corners: bool = False,
    refine_intrinsics: bool = False,
    on_fit=None,
    detection=None,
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
        ideal_corners: Replace every detected corner by its true projection plus Gaussian
            noise of its picture's own detector RMS (the same corners, noise and geometry,
            without the detector's coherent error): separates what the model and the solve
            do from what the detector does.
        refine_intrinsics: Estimate the camera's 9 intrinsics in the solve (their prior
            :data:`~spherical_calib.calibration.corners.INTRINSICS_PRIOR` about camera.json's,
            which is the renderer's true camera). The prior centred on the truth is more than
            the solve is told: in the directions it decides, the stated sigmas are wider than
            the errors (NEES below 1). A camera.json off by a draw of that prior is not a
            usable test: its distortion (k1 +- 0.05) leaves 1–3 px of PnP misfit, and the
            detector's IPPE ambiguity test then rejects a third of the pictures.
        on_fit: Called with (problem, corners, result, true pixels) of each draw's
            calibration (its fitted pictures' corners and their true projections), for
            studies of the detector's errors beside the fit (``benchmarks/pose_directions.py``).
        detection: :class:`~spherical_calib.vision.detect.DetectionOptions` of the detector
            (None: the defaults).
    """
    from spherical_calib.calibration import prepare
    from spherical_calib.calibration.corners import solve_corner_level
    from spherical_calib.io.detections import read_corner_data
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.validation.crossval import free_pose_rows
    from spherical_calib.validation.holdout import validate
    from spherical_calib.workflow import simulate_dataset

    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; choose from {', '.join(CASES)}")
    nees, nse, false, pred, det_sigma = [], [], [], [], []
    z: dict[str, list] = {}
    found: dict[str, list] = {}
    truth: dict = {}
    by_test: dict[str, int] = {}
    extras: dict[str, list] = {}
    inside: dict[str, list] = {}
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
        det = detect_dataset(root, workers=workers, progress=False, joint_names=mech.joint_names,
                             options=detection)  # fmt: skip
        obs = det.observations
        corners = read_corner_data(root, obs)
        index = {im: k for k, im in enumerate(_images(root))}
        rows = np.array([index[im] for im in obs.image])
        fit, hold = np.flatnonzero(rows < n_fit), np.flatnonzero(rows >= n_fit)
        k_true = intrinsics_vector(camera.K, camera.dist)
        true_px = _true_pixels(root, corners, obs, k_true)
        err = corners.pixels - true_px
        sig = np.sqrt(np.bincount(corners.picture, np.sum(err**2, axis=-1), corners.n_rows)
                      / (2 * corners.corners_per_picture()))  # fmt: skip
        if ideal_corners:
            noise = rng.normal(0.0, 1.0, true_px.shape) * sig[corners.picture][:, None]
            corners = replace(corners, pixels=true_px + noise)
        problem = prepare(obs.subset(fit), mech, check_identifiability=False)
        fitted = corners.subset(fit)
        res = solve_corner_level(problem, fitted, None,
                                 refine_intrinsics=refine_intrinsics)  # fmt: skip
        det_sigma.append(sig[fit])
        if on_fit is not None:
            on_fit(problem, fitted, res, _true_pixels(root, fitted, obs.subset(fit), k_true))
        sel = np.flatnonzero(res.estimated) if mech.n_params else mech.n_params + np.arange(12)
        n_params = sel.size
        e = _estimation_error(res, device, sel)
        nees.append(float(e @ np.linalg.solve(res.covariance[np.ix_(sel, sel)], e)) / sel.size)
        B = _bound(problem, fitted, device, sig[fit], res, truth, k_true,
                   refine_intrinsics)  # fmt: skip
        nse.append(float(e @ np.linalg.solve(B[np.ix_(sel, sel)], e)) / sel.size)
        false.append(len(res.outliers))
        tests = res.info.get("row_tests")
        for k in res.outliers:
            for j, name in enumerate(t["name"] for t in tests["tests"]):
                if tests["statistic"][k][j] > tests["threshold"][k][j]:
                    by_test[name] = by_test.get(name, 0) + 1
        # the held-out poses at the result's camera (refined or camera.json's), as crossval
        ho, variance, d_k = free_pose_rows(res, obs.subset(hold), corners.subset(hold))
        v = validate(res, ho, corner_variance=variance, intrinsics_jacobian=d_k)
        pred.append(v.mean_chi2_per_dof)
        if case.startswith("platform"):
            for name, value in _platform_scores(res, problem, device, rng).items():
                extras.setdefault(name, []).append(value)
        ppe = res.per_pose_error
        for term, s_hat in zip(ppe.names, ppe.sigmas, strict=True):
            key = term if term.startswith("platform") else f"{term} reading"
            found.setdefault(key, []).append(ppe.supported(term))
            p = ppe.precision.get(term, math.nan)
            s_true = truth.get(key)
            if s_true is not None:
                z.setdefault(key, []).append(math.log(s_hat / s_true) / p if s_hat > 0
                                             else math.nan)  # fmt: skip
                bounds = ppe.interval(term) if ppe.supported(term) else None
                inside.setdefault(key, []).append(bounds is not None
                                                  and bounds[0] <= s_true <= bounds[1])  # fmt: skip
        shutil.rmtree(root, ignore_errors=True)
    return CornerStudy(
        case, n_params, np.array(nees), np.array(nse), np.array(false), np.array(pred),
        {k: np.array(v) for k, v in z.items()}, {k: np.array(v) for k, v in found.items()},
        np.concatenate(det_sigma), n_fit, n_holdout, truth, by_test,
        {k: np.array(v) for k, v in extras.items()},
        {k: np.array(v) for k, v in inside.items()},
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


def _bound(problem, corners, device, sigma_px, res, truth, k_true: np.ndarray,
           refine_intrinsics: bool = False) -> np.ndarray:  # fmt: skip
    """The corner-level Cramér–Rao bound (P + 12 unknowns) at the truth (the true intrinsics
    ``k_true`` among it): each picture's corners with the detector's own noise and the true
    per-pose error; with ``refine_intrinsics`` the 9 intrinsics are unknowns too, with the
    solve's prior (about camera.json's), and the bound is the P + 12 unknowns' marginal."""
    from factors.corner_factor import corner_linearisation
    from spherical_calib.calibration.corners import intrinsics_prior
    from spherical_calib.kinematics.per_pose import PerPoseError

    mech = problem.mechanism
    _, D_de, J, D_cb, D_mt, D_k = corner_linearisation(
        mech, device.errors.vector, device.T_cam_base, device.T_M_target, k_true, problem.q,
        corners.picture, corners.points_target, corners.pixels,
    )  # fmt: skip
    pic = corners.picture
    A = np.concatenate([D_de @ J[pic], D_cb, D_mt] + ([D_k] if refine_intrinsics else []),
                       axis=-1)  # fmt: skip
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
    n = mech.n_params + 12
    free = np.concatenate([res.estimated, np.ones(A.shape[-1] - mech.n_params, bool)])
    if refine_intrinsics:
        F[n:, n:] += np.diag(1.0 / intrinsics_prior(corners.intrinsics) ** 2)
    out = np.zeros_like(F)
    out[np.ix_(free, free)] = np.linalg.inv(F[np.ix_(free, free)])
    return out[:n, :n]
