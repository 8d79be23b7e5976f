"""Whole jobs built from the layers below: simulating a DATASET with its truth.

``simulate_dataset`` draws (or is given) a device with errors in the default scene, picks the
joint poses (a grid over the workspace by default), renders the pictures and writes a DATASET
(SPEC §2.2) plus ``truth.json`` with every true value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.io.result_json import write_json
from spherical_calib.kinematics.geometry import PARAMETER_NAMES
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target, workspace_grid
from spherical_calib.simulation import Device, random_errors
from spherical_calib.vision.camera import Camera, default_camera
from spherical_calib.vision.target import CharucoTarget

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


def default_device(seed: int = 0, length_m: float = 3e-4, angle_deg: float = 0.3) -> Device:
    """A device with seeded random errors (tenths of a mm and of a degree) in the default
    scene, its board centred on the platform axis."""
    target = default_target()
    return Device(
        errors=random_errors(np.random.default_rng(seed), length_m, angle_deg),
        T_cam_base=default_T_cam_base(),
        T_M_target=default_T_M_target(target.size),
    )


def truth_dict(device: Device, q: np.ndarray, images, T_cam_target, camera: Camera,
               target: CharucoTarget, render: dict) -> dict:  # fmt: skip
    """The content of ``truth.json``."""
    return {
        "error_parameters": dict(zip(PARAMETER_NAMES, device.errors.vector.tolist(), strict=True)),
        "units": "rad and m",
        "T_cam_base": {"matrix": device.T_cam_base.tolist()},
        "T_M_target": {"matrix": device.T_M_target.tolist()},
        "nominal_geometry": device.geometry.to_toml_dict(),
        "camera": camera.as_dict(),
        "target": target.as_dict(),
        "render": render,
        "pictures": [
            {"image": im, "q1": float(qk[0]), "q5": float(qk[1]), "T_cam_target": T.tolist()}
            for im, qk, T in zip(images, q, T_cam_target, strict=True)
        ],
    }


def simulate_dataset(
    outdir: str | Path,
    *,
    device: Device | None = None,
    q: np.ndarray | None = None,
    grid: int = 8,
    range_deg: float = 40.0,
    seed: int = 0,
    camera: Camera | None = None,
    target: CharucoTarget | None = None,
    render=None,
    progress: bool = True,
    workers: int = 2,
) -> SimulatedDataset:
    """Render a synthetic DATASET of a device and write its truth (see the module docstring).

    Args:
        outdir: Folder to write (created).
        device: The truth (default: :func:`default_device` with ``seed``).
        q: Joint poses, rad (N, 2) (default: a ``grid`` x ``grid`` grid over +-range_deg).
        seed: Seeds the device (when drawn) and the picture noise.
        camera, target, render: Camera (default 1280x1024, f 2700 px), board (default
            :func:`default_target`) and :class:`~spherical_calib.vision.render.RenderOptions`.
        progress: Progress bar. workers: rendering processes.
    """
    from spherical_calib.vision.pipeline import write_dataset
    from spherical_calib.vision.render import RenderOptions

    device = device or default_device(seed)
    q = workspace_grid(grid, range_deg) if q is None else np.asarray(q, float).reshape(-1, 2)
    camera = camera or default_camera()
    target = target or default_target()
    render = render or RenderOptions()
    T = device.T_cam_target(q)
    rng = np.random.default_rng([seed, 1])
    written = write_dataset(outdir, q, T, camera, target, render, rng, progress, workers)
    render_dict = {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                   for k, v in vars(render).items()}  # fmt: skip
    write_json(truth_dict(device, q, written.images, T, camera, target, render_dict),
               Path(outdir) / TRUTH_FILE)  # fmt: skip
    return SimulatedDataset(Path(outdir), device, q, T, written.images)
