"""A simulated device and camera for acquisition without hardware (``--simulate``).

:class:`SimulatedDevice` (also the entry point ``simulated`` of the group
``spherical_calib.devices``, :func:`simulated`) is a mechanism with true manufacturing errors
(drawn as ``spherical-calib simulate --seed`` draws them) that does not go exactly where it is
told and does not read exactly where it is:

- **positioning error**: a move to the command q_c ends at q = q_c + e, e ~ N(0, sigma_p^2) per
  joint (default 3 arcmin, 20 µm for a prismatic joint), clipped to the joint limits (the
  controller's);
- **encoder noise**: a reading is q + n, n ~ N(0, sigma_e^2) (default 0.5 arcsec, 0.5 µm),
  clipped to the limits as well (``calibrate`` refuses a reading outside them);
- **failures**: a move fails (:class:`~spherical_calib.exceptions.DeviceError`) with
  probability ``failure_rate`` (default 0).

So the commands are off by ~1e-3 rad while the readings are within ~2e-6 rad of the truth: a
``joints.csv`` holding the commands instead of the readings is told apart at once (tested),
and one holding the readings calibrates as well as exact joints do (the default encoder noise
is well below the corner-level pose noise of the default scene, ~2e-5 rad).

:class:`SimulatedCamera` renders the board (:mod:`spherical_calib.vision.render`) at the
device's *true* pose, ``T_cam_base · T_0_M(q; true errors) · T_M_target``, and
:class:`SimulationTruth` writes every true value next to the data (``truth.json``, as
``spherical-calib simulate`` does, plus each picture's command and reading).

**Reproducible noise.** Each move starts a random stream seeded by (``noise_seed``, the
command, how many times that command was given): the positioning error, the readings and the
picture's noise of that move come from it, so a run is reproducible. truth.json records each
kept picture's stream, and a resumed run starts every command's count after the streams of
the pictures it keeps: no two pictures of a DATASET share noise, even of a repeated pose.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import DeviceError, InputError
from spherical_calib.kinematics.geometry import ErrorParameters, Geometry
from spherical_calib.kinematics.mechanism import FiveBar, Mechanism, Parameters
from spherical_calib.kinematics.scene import default_T_cam_base, default_T_M_target
from spherical_calib.simulation import Device as Truth
from spherical_calib.simulation import random_errors, random_parameters
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.render import RenderOptions, render_with_options, write_image
from spherical_calib.vision.target import PlanarTarget

#: Default positioning error (1 sigma per joint): revolute rad, prismatic m.
POSITIONING_ERROR = (math.radians(3.0 / 60.0), 20e-6)
#: Default encoder noise (1 sigma per joint): revolute rad, prismatic m.
ENCODER_NOISE = (math.radians(0.5 / 3600.0), 0.5e-6)


class SimulatedDevice:
    """A mechanism with true errors, a positioning error and encoder noise (module doc).

    Args:
        mechanism: The nominal mechanism (a five-bar or a serial chain).
        errors: Its true errors (ErrorParameters for a five-bar, else Parameters).
        positioning_sigma: Positioning error per joint, rad or m. Shape (J,).
        encoder_sigma: Encoder noise per joint, rad or m. Shape (J,).
        failure_rate: Probability that a move fails.
        noise_seed: Seeds the per-move random streams.
    """

    def __init__(
        self,
        mechanism: Mechanism,
        errors: ErrorParameters | Parameters,
        positioning_sigma: np.ndarray,
        encoder_sigma: np.ndarray,
        failure_rate: float = 0.0,
        noise_seed: int | Sequence[int] = 0,
    ) -> None:
        if mechanism.joint_limits is None:
            raise ValueError(f"a {mechanism.kind} mechanism has no joints to simulate")
        if not 0.0 <= failure_rate < 1.0:
            raise ValueError(f"failure_rate must be in [0, 1), got {failure_rate}")
        self.mechanism = mechanism
        self.errors = errors
        J = len(mechanism.joint_names)
        self.positioning_sigma = np.broadcast_to(np.asarray(positioning_sigma, float), (J,))
        self.encoder_sigma = np.broadcast_to(np.asarray(encoder_sigma, float), (J,))
        self.failure_rate = float(failure_rate)
        self.noise_seed = [int(s) for s in np.atleast_1d(noise_seed)]
        self._moves: dict[int, int] = {}
        self.rng: np.random.Generator | None = None
        self.stream: tuple[int, ...] | None = None
        self.command: np.ndarray | None = None
        self.actual: np.ndarray | None = None

    def skip_streams(self, streams: Sequence[Sequence[int]]) -> None:
        """Never draw these streams again (those of the pictures a resumed DATASET keeps)."""
        n = len(self.noise_seed)
        for stream in streams:
            stream = [int(v) for v in stream]
            if len(stream) == n + 2 and stream[:n] == self.noise_seed:
                key, count = stream[n], stream[n + 1]
                self._moves[key] = max(self._moves.get(key, 0), count + 1)

    def _clip(self, q: np.ndarray) -> np.ndarray:
        limits = np.asarray(self.mechanism.joint_limits, float)
        return np.clip(q, limits[:, 0], limits[:, 1])

    def move_to(self, q: np.ndarray) -> None:
        q = np.asarray(q, float).reshape(len(self.positioning_sigma))
        key = zlib.crc32(q.tobytes())
        count = self._moves.get(key, 0)
        self._moves[key] = count + 1
        self.stream = (*self.noise_seed, key, count)
        self.rng = np.random.default_rng(self.stream)
        if self.rng.uniform() < self.failure_rate:
            self.actual = None
            raise DeviceError("the simulated device failed to move")
        self.command = q.copy()
        self.actual = self._clip(q + self.rng.normal(0.0, 1.0, q.shape) * self.positioning_sigma)

    def read_joints(self) -> np.ndarray:
        if self.actual is None or self.rng is None:
            raise DeviceError("the simulated device has not moved yet")
        noise = self.rng.normal(0.0, 1.0, self.actual.shape) * self.encoder_sigma
        return self._clip(self.actual + noise)

    def truth(self, T_cam_base: np.ndarray, T_M_target: np.ndarray) -> Truth:
        """The true device and scene (as ``spherical-calib simulate`` keeps it)."""
        if isinstance(self.mechanism, FiveBar):
            return Truth(self.errors, T_cam_base, T_M_target, geometry=self.mechanism.geometry)
        return Truth(self.errors, T_cam_base, T_M_target, mechanism=self.mechanism)


def simulated(
    mechanism: Mechanism | None = None,
    seed: str | int = 0,
    error_mm: str | float = 0.3,
    error_deg: str | float = 0.3,
    positioning_error_arcmin: str | float | None = None,
    positioning_error_um: str | float | None = None,
    encoder_noise_arcsec: str | float | None = None,
    encoder_noise_um: str | float | None = None,
    failure_rate: str | float = 0.0,
    noise_seed: str | int | None = None,
) -> SimulatedDevice:
    """The entry point ``simulated``: a :class:`SimulatedDevice` from ``--device-arg`` strings.

    Args:
        mechanism: The mechanism (None: the built-in five-bar).
        seed: Seeds the true errors (as ``spherical-calib simulate --seed``).
        error_mm, error_deg: Standard deviation of the true length and angle errors.
        positioning_error_arcmin, positioning_error_um: Positioning error of a revolute and a
            prismatic joint (default 3 arcmin, 20 µm).
        encoder_noise_arcsec, encoder_noise_um: Encoder noise (default 0.5 arcsec, 0.5 µm).
        failure_rate: Probability that a move fails.
        noise_seed: Seeds the noise (default: ``seed``).

    Raises:
        ValueError: a value that is not a number or out of range.
    """
    mechanism = mechanism or FiveBar(Geometry.nominal())
    if mechanism.joint_limits is None:
        raise ValueError(f"a {mechanism.kind} mechanism has no joints to simulate")
    seed = int(seed)
    rng = np.random.default_rng(seed)
    length, angle = float(error_mm) * 1e-3, float(error_deg)
    if isinstance(mechanism, FiveBar):
        errors: ErrorParameters | Parameters = random_errors(rng, length, angle)
    else:
        errors = random_parameters(mechanism, rng, length, angle)

    def sigma(arc: str | float | None, um: str | float | None, default: tuple[float, float],
              arc_unit: float) -> np.ndarray:  # fmt: skip
        rad = default[0] if arc is None else math.radians(float(arc) * arc_unit)
        m = default[1] if um is None else float(um) * 1e-6
        if rad < 0 or m < 0:
            raise ValueError("noise levels must not be negative")
        return np.where(mechanism.joint_is_angle, rad, m)

    return SimulatedDevice(
        mechanism,
        errors,
        sigma(positioning_error_arcmin, positioning_error_um, POSITIONING_ERROR, 1 / 60),
        sigma(encoder_noise_arcsec, encoder_noise_um, ENCODER_NOISE, 1 / 3600),
        float(failure_rate),
        seed if noise_seed is None else int(noise_seed),
    )


def simulated_scene(
    mechanism: Mechanism,
    camera: Camera,
    target: PlanarTarget,
    plan: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The true placement (T_cam_base, T_M_target) when none is given: the planner's default
    scene for a five-bar; for another mechanism a camera facing the board over the plan
    (:func:`~spherical_calib.kinematics.scene.scene_facing`)."""
    if isinstance(mechanism, FiveBar):
        return default_T_cam_base(), default_T_M_target(target.size) @ target.T_board_target
    from spherical_calib.kinematics.scene import scene_facing

    T_base_M = mechanism.pose_and_jacobian(np.zeros(mechanism.n_params), plan)[0]
    X, Y = scene_facing(T_base_M, target.size, float(camera.K[0, 0]), float(camera.width))
    return X, Y @ target.T_board_target


class SimulatedCamera:
    """Renders the board at the simulated device's true pose (a camera source).

    Args:
        device: The device (its ``actual`` joints and noise stream).
        truth: The true device and scene (:meth:`SimulatedDevice.truth`).
        camera: The camera (its size is the pictures').
        target: The board.
        render: Rendering settings.
    """

    def __init__(
        self,
        device: SimulatedDevice,
        truth: Truth,
        camera: Camera,
        target: PlanarTarget,
        render: RenderOptions | None = None,
    ) -> None:
        self.device = device
        self.truth_device = truth
        self.camera = camera
        self.target = target
        self.render = render or RenderOptions()
        self.last: tuple[np.ndarray, np.ndarray] | None = None
        self.stream: tuple[int, ...] = ()

    def capture(self, path) -> None:
        q = self.device.actual
        if q is None or self.device.rng is None:
            raise DeviceError("the simulated device has not moved yet")
        T = self.truth_device.T_cam_target(q[None])[0]
        image = render_with_options(T, self.target, self.camera, self.render, self.device.rng)
        write_image(str(path), image)
        self.last = (q.copy(), T)
        self.stream = tuple(int(v) for v in self.device.stream or ())


class SimulationTruth:
    """Writes ``truth.json`` (the true device, scene and each picture's true joints and pose,
    with its command and reading) before each row enters ``joints.csv``.

    Args:
        camera_source: The simulated camera (its last picture's truth).
    """

    def __init__(self, camera_source: SimulatedCamera) -> None:
        self.source = camera_source
        self.pictures: list[dict] = []

    def start(self, root: Path, kept: Sequence[str]) -> None:
        """Keep the truth of the pictures already in the DATASET (``--resume``).

        Raises:
            InputError: the DATASET's truth.json is of another device (another seed).
        """
        from spherical_calib.workflow import TRUTH_FILE

        path = root / TRUTH_FILE
        if not kept or not path.exists():
            return
        from spherical_calib.vision.jsonfile import read_json

        data = read_json(path)
        mine = self._truth_dict([])
        for key in ("error_parameters", "T_cam_base", "T_M_target"):
            if not np.array_equal(_as_array(data.get(key)), _as_array(mine[key])):
                raise InputError(
                    f"its {key} is not the simulated device's: resume with the same "
                    f"--device-arg seed and --scene as the first run",
                    str(path),
                )
        keep = set(kept)
        self.pictures = [p for p in data.get("pictures", []) if p.get("image") in keep]
        self.source.device.skip_streams([p["noise_stream"] for p in self.pictures
                                         if "noise_stream" in p])  # fmt: skip

    def taken(self, root: Path, image: str, command: np.ndarray, reading: np.ndarray) -> None:
        """Record the picture just taken and rewrite truth.json atomically."""
        from spherical_calib.io.result_json import write_json
        from spherical_calib.workflow import TRUTH_FILE

        if self.source.last is None:
            raise RuntimeError("no simulated picture was taken")
        q, T = self.source.last
        names = self.source.device.mechanism.joint_names
        self.pictures = [p for p in self.pictures if p["image"] != image]
        self.pictures.append({
            "image": image, **dict(zip(names, map(float, q), strict=True)),
            "T_cam_target": T.tolist(),
            "commanded": [float(v) for v in command], "read": [float(v) for v in reading],
            "noise_stream": list(self.source.stream),
        })  # fmt: skip
        write_json(self._truth_dict(self.pictures), root / TRUTH_FILE, "the truth")

    def _truth_dict(self, pictures: list[dict]) -> dict:
        from spherical_calib.workflow import truth_dict

        src = self.source
        device = src.device
        render = {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                  for k, v in asdict(src.render).items()}  # fmt: skip
        out = truth_dict(src.truth_device, np.zeros((0, len(device.mechanism.joint_names))), [],
                         np.zeros((0, 4, 4)), src.camera, src.target, render)  # fmt: skip
        out["pictures"] = pictures
        out["acquisition"] = {
            "positioning_error_sigma": device.positioning_sigma.tolist(),
            "encoder_noise_sigma": device.encoder_sigma.tolist(),
            "failure_rate": device.failure_rate,
            "units": "rad or m per joint; the joint columns of a picture are its true joints",
        }
        return out


def _as_array(value: object) -> np.ndarray:
    if isinstance(value, Mapping):
        value = value.get("matrix", list(value.values()))
    try:
        return np.asarray(value, float)
    except (TypeError, ValueError):
        return np.full(1, np.nan)
