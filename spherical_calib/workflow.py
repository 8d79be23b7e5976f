"""Whole jobs built from the layers below: simulating a DATASET with its truth.

``simulate_dataset`` draws (or is given) a device with errors in the default scene, picks the
joint poses (a grid over the workspace by default), renders the pictures and writes a DATASET
(SPEC §2.2) plus ``truth.json`` with every true value.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError, KinematicsError
from spherical_calib.io.result_json import dumps_json, write_json
from spherical_calib.kinematics.geometry import PARAMETER_NAMES, Geometry
from spherical_calib.kinematics.rig import rig_of
from spherical_calib.kinematics.scene import (
    PLATFORM_BOARD_DISTANCE_M,
    default_T_cam_base,
    default_T_M_target,
    workspace_grid,
)
from spherical_calib.outputs import StagedOutputs, check_output_dir, check_outputs
from spherical_calib.simulation import Device, random_errors
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.target import CharucoTarget, PlanarTarget

TRUTH_FILE = "truth.json"


def default_target() -> CharucoTarget:
    """The SPEC's example board: 8 x 6 squares of 4 mm, 3 mm markers, DICT_5X5_100."""
    return CharucoTarget.from_dict({
        "type": "charuco", "squares_x": 8, "squares_y": 6, "square_length": 0.004,
        "marker_length": 0.003, "dictionary": "DICT_5X5_100", "legacy_pattern": False,
    })  # fmt: skip


@dataclass(frozen=True)
class SimulatedDataset:
    """A rendered DATASET with its truth.

    Attributes:
        root: The folder. device: the true device and scene.
        q: Joints of the pictures, rad (N, 2). T_cam_target: true poses (N, 4, 4).
        images: Picture names relative to root.
    """

    root: Path
    device: Device
    q: np.ndarray
    T_cam_target: np.ndarray
    images: tuple[str, ...]


def default_device(
    seed: int = 0,
    length_m: float = 3e-4,
    angle_deg: float = 0.3,
    target: PlanarTarget | None = None,
) -> Device:
    """A device with seeded random errors (tenths of a mm and of a degree) in the default
    scene, its board (default :func:`default_target`) centred on the platform axis."""
    target = target or default_target()
    return Device(
        errors=random_errors(np.random.default_rng(seed), length_m, angle_deg),
        T_cam_base=default_T_cam_base(),
        T_M_target=default_T_M_target(target.size) @ target.T_board_target,
    )


def mechanism_device(
    mechanism,
    q: np.ndarray,
    seed: int = 0,
    length_m: float = 3e-4,
    angle_deg: float = 0.3,
    camera: Camera | None = None,
    target: PlanarTarget | None = None,
) -> tuple[Device, PlanarTarget]:
    """A device of any mechanism with seeded random errors, and a board, in a scene that sees
    the board at the poses ``q`` (:func:`~spherical_calib.kinematics.scene.scene_facing`).

    The board is ``target`` (default the 8 x 6 one), scaled so that it spans at least a third of
    the reach of its centre over the poses (a long arm needs a bigger board to be seen)."""
    from spherical_calib.kinematics.scene import scene_facing
    from spherical_calib.simulation import random_parameters

    camera = camera or default_camera()
    errors = random_parameters(mechanism, np.random.default_rng(seed), length_m, angle_deg)
    T_base_M = mechanism.pose_and_jacobian(np.zeros(mechanism.n_params), np.asarray(q))[0]
    p = T_base_M[:, :3, 3]
    reach = float(np.max(np.linalg.norm(p - p.mean(axis=0), axis=-1)))
    target = target or default_target()
    scale = max(1.0, reach / 3 / target.size[0])
    if scale > 1.0:
        target = target.scaled(scale)
    X, Y = scene_facing(T_base_M, target.size, float(camera.K[0, 0]), float(camera.width))
    Y = Y @ target.T_board_target
    return Device(errors=errors, T_cam_base=X, T_M_target=Y, mechanism=mechanism), target


# ---- the camera on the platform (SPEC §9.1) ---------------------------------------------------
def platform_camera() -> Camera:
    """The camera a pointing device carries: 1280 x 1024 px, f = 600 px (a 94 x 81 deg view,
    so that the fixed board stays in view over +-24 deg of the five-bar's joints: a narrower
    range leaves the device's errors so weakly determined that the estimate is no longer
    Gaussian, NEES/14 1.5 at +-15 deg), a mild barrel distortion (k1 = -0.05: a stronger one
    at this field, k2 = 0.1 at 47 deg off axis, bends the board's image within a corner's
    refinement window and biases the corners, NEES/14 5)."""
    return Camera(
        image_size=(1280, 1024),
        K=np.array([[600.0, 0.0, 639.5], [0.0, 600.0, 511.5], [0.0, 0.0, 1.0]]),
        dist=np.array([-0.05, 0.0, 0.0, 0.0, 0.0]),
    )


def platform_target() -> CharucoTarget:
    """The fixed board the platform's camera sees: 8 x 6 squares of 20 mm, 15 mm markers."""
    return CharucoTarget.from_dict(default_target().as_dict()
                                   | {"square_length": 0.02, "marker_length": 0.015})  # fmt: skip


def platform_device(
    mechanism=None,
    seed: int = 0,
    length_m: float = 3e-4,
    angle_deg: float = 0.3,
    target: PlanarTarget | None = None,
    T_M_cam: np.ndarray | None = None,
    distance_m: float | None = None,
) -> Device:
    """A device with seeded random errors whose camera rides its platform (SPEC §9.1): the
    camera looks out along the platform axis (:func:`~spherical_calib.kinematics.scene.
    default_T_M_cam` unless ``T_M_cam`` is given) at a board fixed ``distance_m`` ahead of it
    at home (:func:`~spherical_calib.kinematics.scene.default_T_base_target`).

    Args:
        mechanism: The device (default the five-bar); its rig is set to ``platform``.
        seed, length_m, angle_deg: Its random errors (std of lengths, m, and angles, deg).
        target: The board (default :func:`platform_target`), for its size.
    """
    from spherical_calib.kinematics.mechanism import FiveBar, Parameters
    from spherical_calib.kinematics.rig import with_rig
    from spherical_calib.kinematics.scene import default_platform_placement
    from spherical_calib.simulation import random_parameters

    distance_m = PLATFORM_BOARD_DISTANCE_M if distance_m is None else distance_m

    mech = with_rig(mechanism if mechanism is not None else FiveBar(), "platform")
    rng = np.random.default_rng(seed)
    if mech.kind == "five-bar":
        errors = Parameters(mech.parameter_names, random_errors(rng, length_m, angle_deg).vector)
    else:
        errors = random_parameters(mech.device, rng, length_m, angle_deg)
    target = target or platform_target()
    X, Y = default_platform_placement(mech, target.size, T_M_cam, distance_m)
    Y = Y @ target.T_board_target  # the placement is of the canonical board frame
    geometry = getattr(mech, "geometry", None) or Geometry.nominal()
    return Device(errors=errors, T_cam_base=X, T_M_target=Y, geometry=geometry, mechanism=mech)


#: Smallest free border, px, that :func:`visible_range_deg` leaves around the whole board.
VISIBLE_MARGIN_PX = 20.0


def visible_range_deg(
    device: Device,
    camera: Camera,
    target: PlanarTarget,
    grid: int,
    max_deg: float,
    margin_px: float = VISIBLE_MARGIN_PX,
) -> float:
    """The largest half range (deg, at most ``max_deg``) of a ``grid``-per-joint grid around
    home over which the whole board stays inside the image, ``margin_px`` from the border, at
    every pose (the camera on the platform sees the fixed board only near home).

    Raises:
        InputError: the board is not fully in view even at home.
    """
    from spherical_calib.kinematics.scene import joint_grid

    mech = device.model

    def inside(half_deg: float) -> bool:
        q = joint_grid(mech, grid, half_deg, half_deg * 1e-3)
        try:
            T = device.T_cam_target(q)
        except KinematicsError:
            return False
        outline = np.asarray(target.outline(), float)
        p = np.einsum("nij,kj->nki", T[:, :3, :3], outline) + T[:, None, :3, 3]
        if np.any(p[..., 2] <= 0):
            return False
        uv = camera.pixel_from_camera_point(p.reshape(-1, 3))
        w, h = camera.image_size
        return bool(np.all((uv >= margin_px) & (uv <= np.array([w, h]) - 1 - margin_px)))

    if not inside(0.0):
        raise InputError("the board is not fully in view of the platform's camera at home")
    if inside(max_deg):
        return float(max_deg)
    lo, hi = 0.0, float(max_deg)
    while hi - lo > 0.05:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside(mid) else (lo, mid)
    return lo


def robot_target() -> CharucoTarget:
    """The simulated robot's board: 5 x 7 squares of 36.195 mm, DICT_6X6_250 (as the real
    hand-eye set's)."""
    return CharucoTarget.from_dict({
        "type": "charuco", "squares_x": 5, "squares_y": 7, "square_length": 0.036195,
        "marker_length": 0.018256, "dictionary": "DICT_6X6_250", "legacy_pattern": False,
    })  # fmt: skip


def robot_camera() -> Camera:
    """The simulated robot's camera: 1600 x 1200 px, f 1355 px (as the real hand-eye set's),
    a mild barrel distortion."""
    return Camera(image_size=(1600, 1200),
                  K=np.array([[1352.0, 0.0, 799.5], [0.0, 1356.0, 599.5], [0.0, 0.0, 1.0]]),
                  dist=np.array([-0.1, 0.1, 0.0, 0.0, 0.0]))  # fmt: skip


@dataclass(frozen=True)
class RobotScene:
    """A simulated robot that reports its own flange poses (known poses, SPEC §5.2), seen by a
    fixed camera, with the robot's per-pose error (its reported poses are off the true ones).

    Attributes:
        device: The truth (known-poses mechanism, T_cam_base, T_M_target).
        q_reported: The reported flange poses, joints.csv's columns bx..bqz (N, 7).
        q_true: The true flange poses the pictures show (N, 7).
        camera, target: For rendering.
        sigma_t_m, sigma_r_rad: The per-pose error's standard deviations (the truth).
    """

    device: Device
    q_reported: np.ndarray
    q_true: np.ndarray
    camera: Camera
    target: PlanarTarget
    sigma_t_m: float
    sigma_r_rad: float


def robot_scene(rng: np.random.Generator, n: int = 16, sigma_t_m: float = 2e-3,
                sigma_r_rad: float = math.radians(0.2), distance_m: tuple = (0.6, 0.9),
                tilt_deg: float = 35.0) -> RobotScene:  # fmt: skip
    """A hand-eye scene like the real robot data set's (:func:`robot_camera`,
    :func:`robot_target`): n board poses at ``distance_m`` from the camera, tilted by up to
    ``tilt_deg`` about random axes and turned about the board normal, whole boards inside the
    image; a random robot base and hand-eye pose; the reported flange poses carry an isotropic
    per-pose error (SPEC §1.4's de = [dp; dphi], base frame) of sigma_t_m and sigma_r_rad."""
    from spherical_calib.kinematics.lie import make_pose, pose_inverse, so3_exp
    from spherical_calib.kinematics.mechanism import KnownPoses, Parameters

    camera, target = robot_camera(), robot_target()
    w, h = target.size
    centre = np.array([w / 2, h / 2, 0.0])
    T_C0 = make_pose(
        so3_exp(rng.normal(0, 0.5, 3)), np.array([0.1, -0.2, 1.2]) + rng.normal(0, 0.1, 3)
    )
    T_MT = make_pose(so3_exp(rng.normal(0, 0.5, 3)), rng.normal(0, 0.05, 3) + [0, 0, 0.08])
    outline = np.array([[0, 0, 0], [w, 0, 0], [0, h, 0], [w, h, 0]], float)
    poses = []
    while len(poses) < n:
        d = rng.uniform(*distance_m)
        axis = rng.normal(size=3)
        axis[2] = 0.0
        tilt = so3_exp(axis / np.linalg.norm(axis) * math.radians(rng.uniform(0, tilt_deg)))
        R = tilt @ so3_exp(np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)]))
        p = np.array([rng.uniform(-0.25, 0.25) * d, rng.uniform(-0.2, 0.2) * d, d])
        T = make_pose(R, p - R @ centre)
        corners = outline @ T[:3, :3].T + T[:3, 3]
        uv = camera.pixel_from_normalized(corners[:, :2] / corners[:, 2:])
        if np.all((uv > 40) & (uv < np.array(camera.image_size) - 40)):
            poses.append(T)
    T_CT = np.stack(poses)
    T_0M_true = pose_inverse(T_C0) @ T_CT @ pose_inverse(T_MT)
    dp = rng.normal(0, sigma_t_m, (n, 3))
    dphi = rng.normal(0, sigma_r_rad, (n, 3))
    T_0M_rep = make_pose(so3_exp(-dphi) @ T_0M_true[:, :3, :3], T_0M_true[:, :3, 3] - dp)
    device = Device(errors=Parameters((), np.zeros(0)), T_cam_base=T_C0, T_M_target=T_MT,
                    mechanism=KnownPoses("simulated robot"))  # fmt: skip
    return RobotScene(device, _pose_columns(T_0M_rep), _pose_columns(T_0M_true), camera,
                      target, sigma_t_m, sigma_r_rad)  # fmt: skip


def _pose_columns(T: np.ndarray) -> np.ndarray:
    """bx, by, bz, bqw, bqx, bqy, bqz of poses (N, 4, 4) (scalar-first, qw >= 0)."""
    from spherical_calib.kinematics.lie import matrix_to_quat

    q = matrix_to_quat(T[:, :3, :3])
    q = np.where(q[:, :1] < 0, -q, q)
    return np.concatenate([T[:, :3, 3], q], axis=1)


def truth_dict(device: Device, q: np.ndarray, images, T_cam_target, camera: Camera,
               target: PlanarTarget, render: dict) -> dict:  # fmt: skip
    """The content of ``truth.json``."""
    mech = device.model
    names = mech.joint_names
    (key_a, key_b), (A, B) = device.user_poses
    out = {
        "error_parameters": dict(zip(mech.parameter_names, device.errors.vector.tolist(),
                                     strict=True)),  # fmt: skip
        "units": "rad and m",
        "mechanism": mech.to_toml_dict()["mechanism"],
        "rig": {"camera": rig_of(mech)},
        key_a: {"matrix": A.tolist()},
        key_b: {"matrix": B.tolist()},
        "camera": camera.as_dict(),
        "target": target.as_dict(),
        "render": render,
        "pictures": [
            {"image": im, **dict(zip(names, map(float, qk), strict=True)),
             "T_cam_target": T.tolist()}
            for im, qk, T in zip(images, q, T_cam_target, strict=True)
        ],
    }  # fmt: skip
    if device.mechanism is None:
        out["nominal_geometry"] = device.geometry.to_toml_dict()
    return out


def check_simulate_outputs(outdir: str | Path) -> Path:
    """Check, before any rendering, that :func:`simulate_dataset` can write ``outdir``.

    Raises:
        InputError: ``outdir`` is a file or cannot be created, or one of the files it will
            write there (joints.csv, camera.json, target.json, truth.json) cannot be written.
    """
    from spherical_calib.io.dataset import CAMERA_FILE, IMAGES_DIR, JOINTS_FILE, TARGET_FILE

    root = check_output_dir(outdir, "the data set folder")
    if root.exists():
        check_output_dir(root / IMAGES_DIR, "the pictures folder")
        names = (JOINTS_FILE, CAMERA_FILE, TARGET_FILE, TRUTH_FILE)
        check_outputs([(root / name, name) for name in names])
    return root


def check_demo_outputs(outdir: str | Path) -> Path:
    """Check, before any work, that :func:`run_demo` can write ``outdir``.

    Raises:
        InputError: ``outdir`` (or its dataset/, holdout/ folders, result.json, report.html)
            cannot be written.
    """
    root = check_output_dir(outdir, "the demo folder")
    if root.exists():
        for sub in ("dataset", "holdout"):
            check_simulate_outputs(root / sub)
        check_outputs([(root / "result.json", "the result"), (root / "report.html", "the report")])
    return root


def simulate_dataset(
    outdir: str | Path,
    *,
    device: Device | None = None,
    q: np.ndarray | None = None,
    grid: int = 8,
    range_deg: float = 40.0,
    seed: int = 0,
    camera: Camera | None = None,
    target: PlanarTarget | None = None,
    render=None,
    progress: bool = True,
    workers: int = 2,
    q_true: np.ndarray | None = None,
    joint_noise_deg: float = 0.0,
) -> SimulatedDataset:
    """Render a synthetic DATASET of a device and write its truth (see the module docstring).

    For a mechanism other than the five-bar, give a ``device`` built with
    :func:`mechanism_device` and its joint poses ``q``.

    Args:
        outdir: Folder to write (created).
        device: The truth (default: :func:`default_device` with ``seed``).
        q: Joint readings written to joints.csv, rad (N, 2) (default: a ``grid`` x ``grid``
            grid over +-range_deg).
        q_true: The joints the device really has at each picture, where they differ from the
            readings (a device's per-pose error: joint-reading noise, or for known poses the
            true flange poses); the pictures show these. Default ``q``.
        joint_noise_deg: Without ``q_true``: the revolute joints' readings are off the
            joints the pictures show by independent N(0, joint_noise_deg^2) errors, per
            picture (a device's joint-reading noise; drawn from ``seed``).
        seed: Seeds the device (when drawn) and the picture noise.
        camera, target, render: Camera (default 1280x1024, f 2700 px), board (default
            :func:`default_target`) and :class:`~spherical_calib.vision.render.RenderOptions`.
        progress: Progress bar. workers: rendering processes.
    """
    from spherical_calib.pipeline import write_dataset
    from spherical_calib.vision.render import RenderOptions

    check_simulate_outputs(outdir)
    device = device or default_device(seed)
    names = device.model.joint_names
    if q is None:
        if device.mechanism is not None:
            raise ValueError("give the joint poses q for a mechanism other than the five-bar")
        q = workspace_grid(grid, range_deg)
    q = np.asarray(q, float).reshape(-1, len(names))
    camera = camera or default_camera()
    target = target or default_target()
    render = render or RenderOptions()
    if q_true is None and joint_noise_deg > 0:
        angle = np.asarray(device.model.joint_is_angle, bool)
        noise = np.random.default_rng([seed, 3]).normal(0.0, math.radians(joint_noise_deg), q.shape)
        q_true = q + noise * angle
    q_true = q if q_true is None else np.asarray(q_true, float).reshape(q.shape)
    T = device.T_cam_target(q_true)
    rng = np.random.default_rng([seed, 1])
    written = write_dataset(outdir, q, T, camera, target, render, rng, progress, workers,
                            joint_names=names)  # fmt: skip
    render_dict = {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                   for k, v in vars(render).items()}  # fmt: skip
    truth = truth_dict(device, q, written.images, T, camera, target, render_dict)
    if q_true is not q:
        for entry, qk in zip(truth["pictures"], q_true, strict=True):
            entry["joints_true"] = qk.tolist()
    write_json(truth, Path(outdir) / TRUTH_FILE, "the truth")
    return SimulatedDataset(Path(outdir), device, q, T, written.images)


def measurement_summary(detected) -> dict:
    """The report's measurement-system summary from a detection result."""
    return measurement_summary_from_pictures([d.as_json() for d in detected.detections])


def measurement_summary_from_pictures(pictures: list[dict]) -> dict:
    """The same from the per-picture entries of ``detections.json``."""
    ok = [p for p in pictures if p["status"] == "ok"]
    rms = [float(p["rms_px"]) for p in ok]
    return {
        "corner_rms_px": float(np.median(rms)) if rms else None,
        "n_images": len(pictures),
        "n_used": len(ok),
        "rejected": [{"image": p["image"], "reason": p["reason"]} for p in pictures
                     if p["status"] != "ok"],
        "reprojection_rms_px": rms,
    }  # fmt: skip


@dataclass(frozen=True)
class DemoResult:
    """Everything the demo produced.

    Attributes:
        outdir: Output folder. device: the truth.
        factor_graph, first_order: the two calibrations (CalibrationResult).
        validation, validation_first_order: held-out validation of each (ValidationResult).
        compensation: true pointing errors on held-out wanted directions, commanded by the
            nominal IK (before) and by compensation with the calibrated model (after).
        result_path, report_path: written files. seconds: wall time per stage.
    """

    outdir: Path
    device: Device
    factor_graph: object
    first_order: object
    validation: object
    validation_first_order: object
    measurement: dict
    compensation: object
    result_path: Path
    report_path: Path | None
    seconds: dict


def run_demo(
    outdir: str | Path = "demo_output",
    *,
    seed: int = 0,
    grid: int = 8,
    n_holdout: int = 16,
    range_deg: float = 40.0,
    progress: bool = True,
    workers: int = 2,
    log=print,
    camera_on: str = "fixed",
    joint_noise_deg: float = 0.0,
) -> DemoResult:
    """The whole job on a simulated device: simulate, detect, calibrate (both methods),
    validate on held-out poses, write result.json and the HTML report.

    Args:
        outdir: Where to write (``dataset/``, ``holdout/``, ``result.json``, ``report.html``).
        seed: Seeds the device's errors and all noise.
        grid: grid x grid calibration poses over +-range_deg. n_holdout: random held-out poses.
        progress: Progress bars. workers: processes for rendering and detection.
        log: Where stage messages go (``print`` by default; a no-op to silence).
        camera_on: ``"fixed"`` (the camera sees the board on the platform) or ``"platform"``
            (SPEC §9.1: the camera rides the platform and sees a fixed board; the grid then
            spans the joint range where the board stays in view, at most ``range_deg``, and
            compensation points the camera's optical axis).
        joint_noise_deg: The device's joint-reading noise per picture (0: none), in the
            calibration and the held-out pictures alike.
    """
    import time

    from spherical_calib.api import calibrate_dataset
    from spherical_calib.compensation import pointing_study, workspace_directions
    from spherical_calib.pipeline import detect_dataset
    from spherical_calib.validation import validate

    out = check_demo_outputs(outdir)
    out.mkdir(parents=True, exist_ok=True)
    camera = target = None
    if camera_on == "platform":
        camera, target = platform_camera(), platform_target()
        device = platform_device(seed=seed, target=target)
        range_deg = visible_range_deg(device, camera, target, grid, range_deg)
    else:
        device = default_device(seed)
    rng = np.random.default_rng([seed, 2])
    lim = np.radians(range_deg)
    q_hold = rng.uniform(-lim, lim, (n_holdout, 2))
    t = {}
    t0 = time.perf_counter()
    where = (f" (camera on the platform, the board in view over +-{range_deg:.1f} deg)"
             if camera_on == "platform" else "")  # fmt: skip
    log(f"[1/5] simulating a device with random errors: {grid * grid} calibration and "
        f"{n_holdout} held-out pictures{where}")  # fmt: skip
    simulate_dataset(out / "dataset", device=device, q=workspace_grid(grid, range_deg),
                     seed=seed, progress=progress, workers=workers, camera=camera,
                     target=target, joint_noise_deg=joint_noise_deg)  # fmt: skip
    simulate_dataset(out / "holdout", device=device, q=q_hold, seed=seed + 1000,
                     progress=progress, workers=workers, camera=camera,
                     target=target, joint_noise_deg=joint_noise_deg)  # fmt: skip
    t["simulate"] = time.perf_counter() - t0
    log("[2/5] detecting the ChArUco board and solving PnP")
    t0 = time.perf_counter()
    detected = detect_dataset(out / "dataset", workers=workers, progress=progress)
    held = detect_dataset(out / "holdout", workers=workers, progress=progress)
    t["detect"] = time.perf_counter() - t0
    log("[3/5] calibrating: factor graph (corner level) and first-order method (pose level)")
    t0 = time.perf_counter()
    mech = device.model
    fg = calibrate_dataset(out / "dataset", "factor-graph", level="corner", mechanism=mech)
    fo = calibrate_dataset(out / "dataset", "first-order", level="pose", mechanism=mech)
    t["calibrate"] = time.perf_counter() - t0
    log(f"[4/5] validating on {held.n_ok} held-out poses; compensating 50 held-out directions")
    t0 = time.perf_counter()
    val = validate(fg, held.observations, corner_variance=held.corner_variance())
    val_fo = validate(fo, held.observations)
    # Compensation: drive the TRUE device with joint commands from the calibrated model.
    wanted = workspace_directions(rng, 50, range_deg)
    comp = pointing_study(
        wanted, fg.calibrated_geometry, device.geometry.with_errors(device.errors),
        model_axis_M=fg.pointed_axis_M, true_axis_M=device.pointed_axis_M,
    )  # fmt: skip
    t["validate"] = time.perf_counter() - t0
    log("[5/5] writing result.json and report.html")
    t0 = time.perf_counter()
    measurement = measurement_summary(detected)
    data = fg.to_json_dict()
    data["comparison"] = fo.to_json_dict()
    data["validation"] = val.to_json_dict()
    data["validation_first_order"] = val_fo.to_json_dict()
    data["measurement"] = measurement
    data["compensation"] = comp.summary()
    (key_a, key_b), (A, B) = device.user_poses
    data["truth"] = {
        "error_parameters": dict(zip(PARAMETER_NAMES, device.errors.vector.tolist(), strict=True)),
        key_a: {"matrix": A.tolist()},
        key_b: {"matrix": B.tolist()},
    }
    from spherical_calib.report.html import build_report

    result_path, report_path = out / "result.json", out / "report.html"
    text = dumps_json(data)
    report = build_report(json.loads(text))
    with StagedOutputs() as staged:  # both files or neither
        staged.write_text(result_path, text, "the result")
        staged.write_text(report_path, report, "the report")
    t["report"] = time.perf_counter() - t0
    return DemoResult(
        out, device, fg, fo, val, val_fo, measurement, comp, result_path, report_path, t
    )


def demo_table(demo: DemoResult) -> str:
    """The demo's closing table: truth, both estimates, residuals, pointing before/after."""
    from spherical_calib.report.text import parameter_table, per_pose_lines, standoff_note

    fg, fo = demo.factor_graph, demo.first_order
    lines = [
        parameter_table(
            [
                ("true", demo.device.errors.vector, None),
                ("factor graph ± sigma", fg.errors.vector, fg.sigma),
                ("first-order", fo.errors.vector, None),
            ]
        ),  # fmt: skip
        "",
    ]
    z = (fg.errors.vector - demo.device.errors.vector) / fg.sigma
    lines.append(f"factor graph within {np.max(np.abs(z)):.2f} sigma of the truth "
                 f"(NEES/14 = {np.mean(z**2):.2f})")  # fmt: skip
    v = demo.validation.to_json_dict()
    c = demo.compensation.summary()
    b, a = fg.residuals_before, fg.residuals_after
    lines += [
        "",
        f"{'':<34}{'before':>12}{'after':>12}",
        f"{'pose residual RMS, position (µm)':<34}{b.rms_position_um():12.2f}"
        f"{a.rms_position_um():12.2f}",
        f"{'pose residual RMS, rotation (arcsec)':<34}{b.rms_rotation_arcsec():12.1f}"
        f"{a.rms_rotation_arcsec():12.1f}",
        f"{'held-out position RMS (µm)':<34}{v['position_rms_um']['before']:12.2f}"
        f"{v['position_rms_um']['after']:12.2f}",
        f"{'held-out pointing RMS (arcmin)':<34}{v['pointing_rms_arcmin']['before']:12.3f}"
        f"{v['pointing_rms_arcmin']['after']:12.3f}",
        f"{'compensated pointing RMS (arcmin)':<34}"
        f"{c['before_arcmin']['rms']:12.3f}{c['after_arcmin']['rms']:12.3f}"
        f"   ({c['ratio_rms']:.0f}x, true device, {c['n']} held-out directions)",
        f"{'held-out predictive chi2/6':<34}{'':>12}{demo.validation.mean_chi2_per_dof:12.3f}"
        f"   (1 when the uncertainty the result states for a new pose holds)",
        f"noise model: {fg.per_pose_error.describe()}",
        *per_pose_lines(fg.per_pose_error.to_json_dict()),
        f"corner RMS {demo.measurement['corner_rms_px']:.3f} px; "
        f"{demo.measurement['n_used']} of {demo.measurement['n_images']} pictures used",
    ]
    note = standoff_note(fg)
    return "\n".join(lines + ([note] if note else []))
