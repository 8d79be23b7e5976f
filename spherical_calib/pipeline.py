"""Whole data sets: detect every picture of a DATASET, or render a synthetic DATASET.

:func:`detect_dataset` is ``spherical-calib detect``: it reads ``joints.csv``, detects the board
in every picture on several cores, and writes ``observations.csv`` (SPEC §2.1, with the image
and the full pose covariance) and ``detections.json`` (every picture's corners, residual RMS
and status). :func:`write_dataset` renders pictures at given poses and writes a DATASET
(SPEC §2.2); ``spherical-calib simulate`` builds on it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.dataset import (
    CAMERA_FILE,
    DETECTIONS_FILE,
    IMAGES_DIR,
    JOINTS_FILE,
    OBSERVATIONS_FILE,
    TARGET_FILE,
    Dataset,
    read_dataset,
    write_dataset_files,
)
from spherical_calib.io.observations import Observations, format_observations
from spherical_calib.io.result_json import dumps_json
from spherical_calib.outputs import StagedOutputs
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.detect import (
    Detection,
    DetectionOptions,
    Detector,
    format_rejections,
)
from spherical_calib.vision.parallel import parallel_map
from spherical_calib.vision.render import RenderOptions, render_with_options, write_image
from spherical_calib.vision.target import PlanarTarget

#: Fewest usable pictures for ``detect`` to succeed (a pose-level calibration needs several).
MIN_PICTURES = 3


@dataclass(frozen=True)
class DetectDatasetResult:
    """Outcome of detecting a whole data set.

    Attributes:
        dataset: The data set read.
        detections: One :class:`Detection` per picture, in ``joints.csv`` order.
        observations: The usable pictures as pose observations (SPEC §2.1).
        observations_path: Where ``observations.csv`` was written (None if not written).
        detections_path: Where ``detections.json`` was written (None if not written).
        elapsed_s: Wall-clock time of the detection, s.
    """

    dataset: Dataset
    detections: tuple[Detection, ...]
    observations: Observations
    observations_path: Path | None
    detections_path: Path | None
    elapsed_s: float

    @property
    def rejected(self) -> list[tuple[str, str]]:
        """(image, reason) of every picture without a usable pose."""
        return [(d.image, d.reason or "") for d in self.detections if not d.ok]

    @property
    def n_ok(self) -> int:
        """Number of usable pictures."""
        return sum(d.ok for d in self.detections)

    def corner_variance(self) -> tuple[np.ndarray, np.ndarray]:
        """(each usable picture's own PnP residual variance per coordinate, px^2, its dof
        2 M - 6), in the rows of :attr:`observations`."""
        ok = [d for d in self.detections if d.ok]
        s2 = np.array([d.rms_px**2 * 2 * len(d.corner_ids) / d.dof for d in ok])
        return s2, np.array([d.dof for d in ok], float)

    def summary(self) -> str:
        """A readable summary: counts, residual statistics, and the rejected pictures."""
        ok = [d for d in self.detections if d.ok]
        n = len(self.detections)
        lines = [
            f"{len(ok)} of {n} pictures usable ({n / max(self.elapsed_s, 1e-9):.1f} pictures/s)"
        ]
        if ok:
            rms = np.array([d.rms_px for d in ok])
            corners = np.array([len(d.corner_ids) for d in ok])
            sd_t = np.array([np.sqrt(np.diag(d.covariance)[:3]) for d in ok]) * 1e6
            sd_r = np.array([np.sqrt(np.diag(d.covariance)[3:]) for d in ok]) * 206264.806
            lines += [
                f"  corners per picture   {corners.min()} .. {corners.max()} "
                f"(median {np.median(corners):.0f})",
                f"  reprojection RMS px   median {np.median(rms):.3f}, max {rms.max():.3f}",
                "  pose sigma (median)   t [x y z] um "
                + " ".join(f"{v:.1f}" for v in np.median(sd_t, axis=0))
                + ", r [x y z] arcsec "
                + " ".join(f"{v:.1f}" for v in np.median(sd_r, axis=0)),
            ]
        if self.observations_path is not None:
            lines.append(f"  wrote {self.observations_path} and {self.detections_path}")
        rejected = self.rejected
        if rejected:
            lines.append(f"  rejected ({len(rejected)}):")
            lines += [f"    {image}: {reason}" for image, reason in rejected]
        return "\n".join(lines)


# -- detection on worker processes -----------------------------------------------------------


def _detect_one(detector: Detector, task: tuple[str, str]) -> Detection:
    """Detect one picture. :meth:`Detector.detect` already turns the expected failures (an
    unreadable picture, an OpenCV error, a degenerate detection) into a rejection with its
    reason; anything else is a programming error and stops the run."""
    path, name = task
    return detector.detect(path, name)


def detect_dataset(
    dataset: str | os.PathLike | Dataset,
    workers: int = 2,
    progress: bool = True,
    options: DetectionOptions | None = None,
    *,
    min_pictures: int | None = None,
    write: bool = True,
    backend: str = "thread",
    joint_names: Sequence[str] | None = None,
    camera: Camera | None = None,
) -> DetectDatasetResult:
    """Detect the board in every picture of a DATASET and write its observations.

    Writes ``DATASET/observations.csv`` (SPEC §2.1: joints, T_cam_target, per-row isotropic
    summaries ``sigma_t = sqrt(tr(Sigma_t) / 3)`` and ``sigma_r = sqrt(tr(Sigma_r) / 3)``, the
    image, and the full 6x6 covariance in ``cov_ij`` columns) and ``DATASET/detections.json``
    (per picture: status, reason, corner ids and pixels, reprojection RMS and its degrees of
    freedom 2M - 6, pose, covariance).
    Both are written atomically and only when enough pictures are usable.

    Args:
        dataset: The DATASET folder (or an already read :class:`Dataset`).
        workers: Parallel workers (1: in this thread only).
        progress: Show a progress bar on stderr when it is a terminal.
        options: Detection settings and rejection thresholds.
        min_pictures: Fewest usable pictures; fewer raise InputError (default
            :data:`MIN_PICTURES`, or every picture of a smaller data set, e.g. one held out for
            validation).
        write: Write the two files (False: only return the result).
        backend: ``"thread"`` or ``"process"`` workers (see :mod:`.parallel`).
        joint_names: The mechanism's joint columns of joints.csv (default the five-bar's).
        camera: Use this camera instead of camera.json (e.g. a calibration's refined one).

    Returns:
        A :class:`DetectDatasetResult`.

    Raises:
        InputError: an invalid data set (see :func:`read_dataset`), or fewer than
            ``min_pictures`` usable pictures (nothing is written then).
    """
    if isinstance(dataset, Dataset):
        ds = dataset
    else:
        ds = read_dataset(dataset, *(() if joint_names is None else (joint_names,)))
    if camera is not None:
        ds = replace(ds, camera=camera)
    options = options or DetectionOptions()
    start = time.perf_counter()
    tasks = [(str(ds.image_path(i)), name) for i, name in enumerate(ds.images)]
    detections = parallel_map(
        _detect_one,
        tasks,
        setup=Detector,
        setup_args=(ds.target, ds.camera, options),
        workers=workers,
        backend=backend,
        progress=progress,
        desc="detect",
    )
    elapsed = time.perf_counter() - start
    ok = [i for i, d in enumerate(detections) if d.ok]
    if min_pictures is None:
        min_pictures = min(MIN_PICTURES, len(detections))
    if len(ok) < min_pictures:
        reasons = format_rejections([(d.image, d.reason or "") for d in detections if not d.ok])
        raise InputError(
            f"only {len(ok)} of {len(detections)} pictures gave a usable pose "
            f"(minimum {min_pictures}); rejected: {reasons}",
            str(ds.joints_path),
        )
    covariance = np.stack([detections[i].covariance for i in ok])
    sigma_t, sigma_r = isotropic_sigmas(covariance)
    observations = Observations.from_arrays(
        q=ds.q[ok],
        T_cam_target=np.stack([detections[i].T_cam_target for i in ok]),
        sigma_t=sigma_t,
        sigma_r=sigma_r,
        covariance=covariance,
        image=[ds.images[i] for i in ok],
        joint_names=ds.joint_names,
    )
    observations = replace(observations, source=str(ds.root / OBSERVATIONS_FILE))
    obs_path = det_path = None
    if write:
        obs_path = ds.root / OBSERVATIONS_FILE
        det_path = ds.root / DETECTIONS_FILE
        detections_text = dumps_json(
            {
                "dataset": str(ds.root),
                "camera": ds.camera.as_dict(),
                "target": ds.target.as_dict(),
                "options": _options_json(options),
                "n_pictures": len(detections),
                "n_ok": len(ok),
                "pictures": [d.as_json() for d in detections],
            }
        )
        with StagedOutputs() as out:  # both files or neither
            out.write_text(det_path, detections_text, "the detections")
            out.write_text(obs_path, format_observations(observations), "the observations")
    return DetectDatasetResult(
        dataset=ds,
        detections=tuple(detections),
        observations=observations,
        observations_path=obs_path,
        detections_path=det_path,
        elapsed_s=elapsed,
    )


def _options_json(options: DetectionOptions) -> dict[str, Any]:
    out = asdict(options)
    out["distance_range"] = list(options.distance_range)
    return out


# -- rendering a data set --------------------------------------------------------------------


@dataclass(frozen=True)
class WrittenDataset:
    """A rendered DATASET on disk.

    Attributes:
        root: The folder.
        images: Picture paths relative to ``root``. Length N.
        q: Joint readings written, rad. Shape (N, 2).
        T_cam_target: True poses of {T} in {C} the pictures were rendered at, m. Shape (N, 4, 4).
        seeds: Seed of each picture's noise generator (to re-render one). Shape (N,).
    """

    root: Path
    images: tuple[str, ...]
    q: np.ndarray
    T_cam_target: np.ndarray
    seeds: np.ndarray


def _render_setup(
    target: PlanarTarget, camera: Camera, options: RenderOptions
) -> tuple[PlanarTarget, Camera, RenderOptions]:
    return target, camera, options


def _render_one(
    setup: tuple[PlanarTarget, Camera, RenderOptions], task: tuple[np.ndarray, int, str]
) -> str:
    target, camera, options = setup
    T, seed, path = task
    image = render_with_options(T, target, camera, options, np.random.default_rng(seed))
    write_image(path, image)
    return path


def write_dataset(
    outdir: str | os.PathLike,
    q: np.ndarray,
    T_cam_target: np.ndarray,
    camera: Camera,
    target: PlanarTarget,
    options: RenderOptions | None = None,
    rng: np.random.Generator | None = None,
    progress: bool = True,
    workers: int = 2,
    backend: str = "thread",
    joint_names: Sequence[str] = ("q1", "q5"),
) -> WrittenDataset:
    """Render one picture per pose and write a DATASET folder (SPEC §2.2).

    Writes ``images/0000.png`` ..., ``camera.json``, ``target.json`` and, last, ``joints.csv``.
    On failure every file written so far is removed again. Pictures are reproducible: picture
    k uses its own generator seeded from ``rng``, whatever the number of workers.

    Args:
        outdir: The folder (created if needed; existing files of the same names are replaced).
        q: Joint readings to record, rad. Shape (N, 2).
        T_cam_target: True poses of {T} in {C}, m. Shape (N, 4, 4).
        camera: The camera (its image size is the pictures').
        target: The board.
        options: Rendering settings (blur, noise, light, supersampling).
        rng: Random generator for the noise (a fresh unseeded one if None).
        progress: Show a progress bar on stderr when it is a terminal.
        workers: Parallel workers to render with.
        backend: ``"thread"`` or ``"process"`` workers (see :mod:`.parallel`).
        joint_names: The joint columns of joints.csv (the mechanism's; SPEC §5).

    Returns:
        A :class:`WrittenDataset`.
    """
    q = np.asarray(q, dtype=float).reshape(-1, len(joint_names))
    T_cam_target = np.asarray(T_cam_target, dtype=float).reshape(-1, 4, 4)
    if len(q) != len(T_cam_target):
        raise ValueError("need one pose per joint pair")
    options = options or RenderOptions()
    rng = np.random.default_rng() if rng is None else rng
    seeds = rng.integers(0, 2**63 - 1, size=len(q))
    root = Path(outdir)
    created_root = not root.exists()
    metadata = [root / name for name in (CAMERA_FILE, TARGET_FILE, JOINTS_FILE)]
    preexisting = {p for p in metadata if p.exists()}
    (root / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
    width = max(4, len(str(len(q) - 1)))
    images = tuple(f"{IMAGES_DIR}/{k:0{width}d}.png" for k in range(len(q)))
    tasks = [(T_cam_target[k], int(seeds[k]), str(root / images[k])) for k in range(len(q))]
    try:
        parallel_map(
            _render_one,
            tasks,
            setup=_render_setup,
            setup_args=(target, camera, options),
            workers=workers,
            backend=backend,
            progress=progress,
            desc="render",
        )
        write_dataset_files(root, images, q, camera, target, joint_names)
    except BaseException:
        for name in images:
            for p in (root / name, Path(str(root / name) + ".part.png")):
                if p.exists():
                    p.unlink()
        for p in metadata:
            if p not in preexisting and p.exists():
                p.unlink()
        if created_root:
            _remove_empty_tree(root)
        raise
    return WrittenDataset(root, images, q, T_cam_target, seeds)


def _remove_empty_tree(root: Path) -> None:
    for sub in (root / IMAGES_DIR, root):
        try:
            sub.rmdir()
        except OSError:
            pass


def isotropic_sigmas(covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic summaries (sigma_t m, sigma_r rad) of pose covariances (..., 6, 6)."""
    sigma_t = np.sqrt(np.trace(covariance[..., :3, :3], axis1=-2, axis2=-1) / 3)
    sigma_r = np.sqrt(np.trace(covariance[..., 3:, 3:], axis1=-2, axis2=-1) / 3)
    return sigma_t, sigma_r
