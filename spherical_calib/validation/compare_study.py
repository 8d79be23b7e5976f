"""Does ``compare`` keep its promises? Pairs of simulated calibrations with a known truth.

Each draw is independent of the others: a new device (random errors), a new placement of the
camera and the board (the default scene turned by about a degree and shifted by a few tenths of
a millimetre), new joint poses (the demo's 8 x 8 grid over +-40 deg, each pose moved by up to
2 deg) for each of the two calibrations, and new noise. The two calibrations of a pair see the
same device and placement unless the scenario changes one of them:

- ``"same"``: nothing changes: ``compare`` should say "consistent" at its nominal rate;
- ``"device"``: one error parameter of the second calibration's device is changed by ``size``
  (m or rad): the device test should fire and name that parameter first;
- ``"camera"``: the camera of the second calibration is moved (``T_cam_base`` composed on the
  right with a body-frame move of ``camera_move_m`` and ``camera_move_rad``): the device should
  stay "consistent" and ``camera_moved`` become true.

The measurements are pose level with PnP-like noise: each pose's 6x6 covariance is the
Gauss-Newton covariance of PnP on the board's 35 corners seen by the default camera with
``sigma_px`` per pixel coordinate (:func:`spherical_calib.vision.detect.pose_covariance`), and
the noise is drawn from it (t + n_t, Exp(n_r) R, SPEC §2.1). The default 0.005 px is the corner
noise the demo's rendered pictures show (its ``info.sigma_px``), so the sigmas are the demo's
(da2 about 1 µm). Each calibration goes through ``to_json_dict`` and result.json's reader, as
``compare`` sees files.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from spherical_calib.calibration import calibrate
from spherical_calib.comparison import Comparison, compare
from spherical_calib.io.result_json import CalibratedModel, dumps_json, validate_result
from spherical_calib.kinematics.geometry import PARAMETER_NAMES, ErrorParameters
from spherical_calib.kinematics.lie import make_pose, so3_exp
from spherical_calib.kinematics.scene import workspace_grid
from spherical_calib.measurements import Observations
from spherical_calib.simulation import Device, random_device

#: Corner noise of the demo's rendered pictures, px per coordinate.
DEMO_SIGMA_PX = 0.005
SCENARIOS = ("same", "device", "camera")


def draw_poses(
    rng: np.random.Generator, n: int = 8, range_deg: float = 40.0, jitter_deg: float = 2.0
) -> np.ndarray:
    """The demo's n x n grid over +-range_deg, each pose moved by up to jitter_deg. (n*n, 2)."""
    q = workspace_grid(n, range_deg)
    return q + np.radians(rng.uniform(-jitter_deg, jitter_deg, q.shape))


def pnp_observations(
    device: Device, q: np.ndarray, rng: np.random.Generator, sigma_px: float = DEMO_SIGMA_PX
) -> Observations:
    """Pose observations of the device at q (N, 2) with PnP-like noise (see the module doc)."""
    from spherical_calib.vision.camera import default_camera
    from spherical_calib.vision.detect import pose_covariance
    from spherical_calib.workflow import default_target

    camera, corners = default_camera(), default_target().chessboard_corners
    T = device.T_cam_target(q)
    cov = np.stack([pose_covariance(camera, Tk, corners, sigma_px) for Tk in T])
    n = np.einsum("kij,kj->ki", np.linalg.cholesky(cov), rng.normal(size=(len(T), 6)))
    T_meas = make_pose(so3_exp(n[:, 3:]) @ T[:, :3, :3], T[:, :3, 3] + n[:, :3])
    return Observations.from_arrays(q, T_meas, covariance=cov)


def calibrated_model(obs: Observations, label: str) -> CalibratedModel:
    """Calibrate (factor graph) and read the result back as ``compare`` reads a file.

    The identifiability check is skipped: the demo's grid determines every error (the check
    costs a third of the time of a draw)."""
    result = calibrate(obs, check_identifiability=False)
    return validate_result(json.loads(dumps_json(result.to_json_dict())), label)


@dataclass(frozen=True)
class Draw:
    """One pair: the comparison and what was changed (parameter name, or None)."""

    comparison: Comparison
    changed: str | None


def draw_pair(
    rng: np.random.Generator,
    scenario: str = "same",
    *,
    parameter: str = "da2",
    size: float = 20e-6,
    camera_move_m: float = 1e-3,
    camera_move_rad: float = np.radians(0.5),
    sigma_px: float = DEMO_SIGMA_PX,
) -> Draw:
    """One independent pair of calibrations of a scenario (see the module docstring)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {SCENARIOS}")
    device = random_device(rng, scene_jitter=0.02)
    second = device
    if scenario == "device":
        errors = device.errors.as_vector()
        errors[PARAMETER_NAMES.index(parameter)] += size
        second = Device(ErrorParameters(errors), device.T_cam_base, device.T_M_target)
    elif scenario == "camera":
        t = rng.normal(size=3)
        r = rng.normal(size=3)
        move = make_pose(
            so3_exp(r / np.linalg.norm(r) * camera_move_rad), t / np.linalg.norm(t) * camera_move_m
        )
        second = Device(device.errors, device.T_cam_base @ move, device.T_M_target)
    a = calibrated_model(pnp_observations(device, draw_poses(rng), rng, sigma_px), "A.json")
    b = calibrated_model(pnp_observations(second, draw_poses(rng), rng, sigma_px), "B.json")
    return Draw(compare(a, b), parameter if scenario == "device" else None)


@dataclass(frozen=True)
class StudySummary:
    """Rates over the draws of one scenario.

    Attributes:
        scenario: The scenario. n: draws.
        device_changed: Draws whose device test said "changed".
        named_first: Draws whose first parameter (largest |z|) was the changed one.
        named_by_w: Draws whose largest |w| was the changed one.
        camera_moved: Draws with ``camera_moved``.
        p_values: The device test's p-value per draw. Shape (n,).
        camera_p_values: The T_cam_base test's. Shape (n,).
        changed_sigma: Median sigma of the changed parameter's difference (NaN: none).
    """

    scenario: str
    n: int
    device_changed: int
    named_first: int
    named_by_w: int
    camera_moved: int
    p_values: np.ndarray
    camera_p_values: np.ndarray
    changed_sigma: float = float("nan")


def study(scenario: str, n_draws: int, seed: int = 0, progress=None, **options) -> StudySummary:
    """Run ``n_draws`` independent pairs of a scenario and count the verdicts.

    Args:
        scenario: ``"same"``, ``"device"`` or ``"camera"``.
        n_draws: Pairs. seed: of the random generator.
        progress: Optional callable called after each draw (a progress bar's update).
        options: Those of :func:`draw_pair`.
    """
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(n_draws):
        draws.append(draw_pair(rng, scenario, **options))
        if progress is not None:
            progress()
    cs = [d.comparison for d in draws]
    first = [
        bool(c.parameters) and c.parameters[0].name == d.changed
        for c, d in zip(cs, draws, strict=True)
    ]
    by_w = [
        c.single_change is not None and c.single_change.name == d.changed
        for c, d in zip(cs, draws, strict=True)
    ]
    sig = [
        p.sigma for c, d in zip(cs, draws, strict=True) for p in c.parameters if p.name == d.changed
    ]
    return StudySummary(
        scenario,
        n_draws,
        device_changed=sum(c.tests["device"].changed for c in cs),
        named_first=sum(first),
        named_by_w=sum(by_w),
        camera_moved=sum(c.camera_moved for c in cs),
        p_values=np.array([c.tests["device"].p_value for c in cs]),
        camera_p_values=np.array([c.tests["T_cam_base"].p_value for c in cs]),
        changed_sigma=float(np.median(sig)) if sig else float("nan"),
    )


__all__ = [
    "DEMO_SIGMA_PX",
    "Draw",
    "StudySummary",
    "draw_pair",
    "draw_poses",
    "pnp_observations",
    "study",
]
