"""From a recording (frames + joint readings) to a DATASET (SPEC §10, §2.2, §8).

:func:`import_recording` is what ``import-bag`` and ``import-video`` share. Its front ends
hand it a :class:`FrameSource` (the pictures, streamed twice) and a
:class:`~spherical_calib.recordings.still.JointStream` (the readings, on one clock with the
frames' stamps up to the offset).

1. **Still periods** of the joints (:func:`~spherical_calib.recordings.still.find_still_periods`);
   none is bad input, found before a frame is read.
2. **Scan** every frame once, in order (a progress bar): its time, and its change from the
   previous frame (:mod:`spherical_calib.vision.frames`); only two small reduced frames are
   held at a time. The first frame's size must be camera.json's.
3. **Time offset**: the estimate from the motions of both streams
   (:func:`~spherical_calib.recordings.timing.estimate_offset`), logged; ``--time-offset``
   overrides it (with a warning when the two differ by more than a frame period and four
   standard errors).
4. **Choose** a frame for each still period: among the frames whose corrected time lies inside
   the period, at least one frame period from its ends (a frame is exposed over up to one
   period, and the offset is known to well within one), and that differ from neither
   neighbour by motion, the one nearest the period's middle. A period without one is skipped
   with its reason.
5. **Fetch** the chosen frames (a second pass that decodes only those), run the live check of
   ``acquire`` on each (:class:`~spherical_calib.vision.capture.PictureChecker`) and keep
   those that pass as ``images/NNNN.png`` (NNNN the period's number), else skip the period
   with the check's reason.
6. **Write** ``joints.csv`` (``image``, the joint columns: the period's mean reading, then per
   joint ``<name>_sd`` (the readings' standard deviation) and ``n_readings``), camera.json and
   target.json (copied), and ``recording.json`` (every period, taken or why not; the offset).

**Atomic.** Everything is written into a new hidden folder beside DATASET, which is renamed to
DATASET only when complete: a failure or an interruption at any point leaves no DATASET (and
no hidden folder). DATASET must not exist yet, or be an empty folder.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.io.dataset import CAMERA_FILE, IMAGES_DIR, JOINTS_FILE, TARGET_FILE
from spherical_calib.io.result_json import dumps_json
from spherical_calib.kinematics.mechanism import Mechanism
from spherical_calib.outputs import check_output_dir
from spherical_calib.recordings.still import (
    STEADY_WINDOW_S,
    JointStream,
    StillPeriod,
    column_tolerances,
    find_still_periods,
    motion_intervals,
)
from spherical_calib.recordings.timing import (
    FrameMotion,
    OffsetEstimate,
    estimate_offset,
    frame_motion,
)
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.capture import PictureChecker

log = logging.getLogger(__name__)

RECORDING_FILE = "recording.json"
TAKEN, SKIPPED, TOO_SHORT = "taken", "skipped", "too short"


@dataclass(frozen=True)
class ImportOptions:
    """How still periods are found and pictures chosen (SPEC §10).

    Attributes:
        still_s: Shortest still period, s (``--still-s``).
        still_tol_rad: Largest spread of an angle's readings in a still period, rad
            (``--still-tol``).
        still_tol_m: The same for lengths and positions, m (``--still-tol-m``).
        time_offset_s: Added to the camera's times, s (``--time-offset``); None: estimated.
        window_s: Width of the steadiness window, s.
        check: The live check's options (a ``PictureCheckOptions``, as for ``acquire``); None:
            its defaults.
    """

    still_s: float = 0.5
    still_tol_rad: float = 1e-4
    still_tol_m: float = 1e-5
    time_offset_s: float | None = None
    window_s: float = STEADY_WINDOW_S
    check: Any = None

    def __post_init__(self) -> None:
        for name in ("still_s", "still_tol_rad", "still_tol_m", "window_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if self.time_offset_s is not None and not math.isfinite(self.time_offset_s):
            raise ValueError(f"time_offset_s must be finite, got {self.time_offset_s}")


class FrameSource(Protocol):
    """The pictures of a recording, streamed.

    Attributes:
        description: What they are (a topic of a bag, a video file), for messages.
        n_frames: How many frames there are, when known (for the progress bar).
    """

    description: str
    n_frames: int | None

    def scan(self) -> Iterator[tuple[float, np.ndarray]]:
        """Every frame in order: (time on the camera's clock s, 8-bit grayscale picture).

        Raises:
            InputError: a frame that cannot be read (naming it).
        """
        ...

    def fetch(self, wanted: set[int]) -> Iterator[tuple[int, np.ndarray]]:
        """The frames of these 0-based indices (in :meth:`scan` order): (index, picture)."""
        ...


@dataclass
class PeriodRecord:
    """What became of one still period (or too short a pause).

    Attributes:
        number: 1-based, over the periods and pauses in time order.
        period: The period.
        status: ``"taken"``, ``"skipped"`` or ``"too short"``.
        reason: Why it was not taken.
        frame: The chosen frame's 0-based index, or None.
        frame_time_s: Its corrected time, s.
        image: The picture, relative to DATASET (taken).
        check: The live check's figures (checked frames).
    """

    number: int
    period: StillPeriod
    status: str = SKIPPED
    reason: str | None = None
    frame: int | None = None
    frame_time_s: float | None = None
    image: str | None = None
    check: dict[str, Any] | None = None

    def as_json(self, names: Sequence[str]) -> dict[str, Any]:
        """A JSON-ready record."""
        p = self.period
        return {
            "number": self.number,
            "status": self.status,
            "reason": self.reason,
            "start_s": p.start_s,
            "end_s": p.end_s,
            "n_readings": p.n,
            "mean": dict(zip(names, map(float, p.mean), strict=True)),
            "sd": dict(zip(names, map(float, p.sd), strict=True)),
            "spread_in_tolerances": round(p.spread, 4),
            "frame": self.frame,
            "frame_time_s": self.frame_time_s,
            "image": self.image,
            "check": self.check,
        }


@dataclass(frozen=True)
class ImportResult:
    """The outcome of an import.

    Attributes:
        root: The DATASET folder.
        records: Every still period and too short a pause, in time order.
        joint_names: The mechanism's joint columns.
        joint_is_angle: Per joint, whether it is an angle.
        offset: The time offset used.
        n_frames: Frames scanned.
        n_readings: Joint readings.
        source: What was imported (file, topics).
    """

    root: Path
    records: tuple[PeriodRecord, ...]
    joint_names: tuple[str, ...]
    joint_is_angle: tuple[bool, ...]
    offset: OffsetEstimate
    n_frames: int
    n_readings: int
    source: dict[str, Any]

    def count(self, status: str) -> int:
        """Periods with this status."""
        return sum(r.status == status for r in self.records)

    def as_json(self) -> dict[str, Any]:
        """A JSON-ready summary (also written as ``recording.json``)."""
        return {
            "dataset": str(self.root),
            "source": self.source,
            "joint_names": list(self.joint_names),
            "n_frames": self.n_frames,
            "n_readings": self.n_readings,
            "n_still_periods": len(self.records) - self.count(TOO_SHORT),
            "n_taken": self.count(TAKEN),
            "time_offset": self.offset.as_json(),
            "periods": [r.as_json(self.joint_names) for r in self.records],
        }

    def summary(self) -> str:
        """A readable table of every still period: taken, or why not."""
        n_still = len(self.records) - self.count(TOO_SHORT)
        o = self.offset
        how = (
            "given"
            if o.given
            else (
                f"estimated from {len(o.motions)} motions, +-{1e3 * o.sigma_s:.1f} ms"
                if math.isfinite(o.sigma_s)
                else "not estimated"
            )
        )
        lines = [
            f"{self.count(TAKEN)} pictures from {n_still} still periods into {self.root} "
            f"({self.n_frames} frames, {self.n_readings} joint readings; time offset "
            f"{1e3 * o.offset_s:+.1f} ms, {how})"
        ]
        units = ["deg" if a else "mm" for a in self.joint_is_angle]
        cols = " ".join(f"{f'{n} ({u})':>12}" for n, u in zip(self.joint_names, units, strict=True))
        lines.append(
            f"  {'#':>3} {'start s':>8} {'still s':>7} {'reads':>5} {cols} "
            f"{'max sd':>9} {'frame':>6} {'status':<9}  reason"
        )
        for r in self.records:
            p = r.period
            q = " ".join(f"{v:12.4f}" for v in _edge_units(p.mean, self.joint_is_angle))
            sd = _edge_units(p.sd, self.joint_is_angle)
            sd_text = (
                f'{3600 * np.max(sd):.2f}"' if all(self.joint_is_angle) else f"{np.max(sd):.2e}"
            )
            frame = "" if r.frame is None else str(r.frame)
            lines.append(
                f"  {r.number:>3} {p.start_s:8.2f} {p.duration_s:7.2f} {p.n:>5} {q} "
                f"{sd_text:>9} {frame:>6} {r.status:<9}  {r.reason or ''}".rstrip()
            )
        return "\n".join(lines)


def check_import_output(root: str | os.PathLike) -> Path:
    """Check, before any work, that DATASET can be created: a new folder, or an empty one.

    Raises:
        InputError: the folder holds something, or cannot be created.
    """
    root = check_output_dir(root, "the data set folder")
    if root.exists() and any(root.iterdir()):
        raise InputError("already exists and is not empty: import into a new folder", str(root))
    return root


def import_recording(
    frames: FrameSource,
    joints: JointStream,
    root: str | os.PathLike,
    *,
    camera: Camera,
    target,
    mechanism: Mechanism,
    options: ImportOptions | None = None,
    camera_file: str | os.PathLike | None = None,
    target_file: str | os.PathLike | None = None,
    source: dict[str, Any] | None = None,
    progress: bool = True,
) -> ImportResult:
    """A DATASET from a recording (module docstring).

    Args:
        frames: The pictures.
        joints: The readings (the mechanism's joint columns), on the joints' clock.
        root: The DATASET folder to create.
        camera: The camera (the frames' size must be its).
        target: The target (for the live check).
        mechanism: The mechanism (its joint columns and kinds).
        options: Still periods, offset, live check.
        camera_file, target_file: Copied into DATASET (else written from ``camera``, ``target``).
        source: What is imported, recorded in recording.json.
        progress: Show progress bars (on a terminal).

    Returns:
        The :class:`ImportResult`.

    Raises:
        InputError: a frame that cannot be read or has the wrong size, no still period, no
            picture that passes, an unusable folder. No DATASET is left behind.
    """
    options = options or ImportOptions()
    root = check_import_output(root)
    names = tuple(mechanism.joint_names)
    if tuple(joints.names) != names:
        raise ValueError(f"the joint stream's columns {joints.names} are not {names}")
    if len(joints.t) < 2:
        raise InputError("fewer than two joint readings", joints.source)
    is_angle = tuple(bool(a) for a in np.asarray(mechanism.joint_is_angle))
    tol = column_tolerances(is_angle, options.still_tol_rad, options.still_tol_m, joints.quaternion)
    periods = find_still_periods(joints, tol, options.still_s, options.window_s)
    records = [
        PeriodRecord(k + 1, p, SKIPPED if p.still else TOO_SHORT) for k, p in enumerate(periods)
    ]
    for r in records:
        if r.status == TOO_SHORT:
            r.reason = f"still for {r.period.duration_s:.2f} s only (--still-s {options.still_s:g})"
    if not any(p.still for p in periods):
        raise InputError(
            f"no still period: the joints never stayed within --still-tol for --still-s "
            f"{options.still_s:g} s ({len(periods)} shorter pauses)",
            joints.source,
        )
    motion = _scan(frames, camera, progress)  # after the readings: no still period, no scan
    estimate = estimate_offset(motion_intervals(periods), motion)
    if options.time_offset_s is not None:
        offset = OffsetEstimate(float(options.time_offset_s), math.nan, True)
        _check_given_offset(offset.offset_s, estimate, motion.frame_period_s)
    else:
        offset = estimate
        _log_offset(offset)
    _choose(records, motion, offset.offset_s)
    chosen = {r.frame: r for r in records if r.frame is not None}
    width = max(4, len(str(len(records))))
    staging = _staging(root)
    try:
        (staging / IMAGES_DIR).mkdir()
        _fetch_and_check(frames, chosen, staging, camera, target, options.check, width, progress)
        taken = [r for r in records if r.status == TAKEN]
        result = ImportResult(
            root,
            tuple(records),
            names,
            is_angle,
            offset,
            len(motion.t),
            len(joints.t),
            dict(source or {}),
        )
        if not taken:
            first = next((r.reason for r in records if r.status == SKIPPED), None)
            raise InputError(
                f"no picture: none of the {len(records) - result.count(TOO_SHORT)} still periods "
                f"gave one that passes (first reason: {first})",
                frames.description,
            )
        _write_files(staging, result, taken, camera, target, camera_file, target_file)
        _move_into_place(staging, root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return result


def _scan(frames: FrameSource, camera: Camera, progress: bool) -> FrameMotion:
    from tqdm import tqdm

    from spherical_calib.vision.frames import image_change, reduced
    from spherical_calib.vision.parallel import progress_enabled

    times, changes = [], []
    previous = None
    bar = tqdm(
        total=frames.n_frames,
        desc="scan frames",
        unit="frame",
        file=sys.stderr,
        leave=False,
        disable=not progress_enabled(progress),
    )
    try:
        for k, (t, gray) in enumerate(frames.scan()):
            if k == 0:
                h, w = gray.shape
                if (w, h) != camera.image_size:
                    cw, ch = camera.image_size
                    raise InputError(
                        f"the pictures are {w}x{h} px, camera.json says {cw}x{ch} px",
                        frames.description,
                    )
            small = reduced(gray)
            changes.append(math.nan if previous is None else image_change(previous, small))
            times.append(t)
            previous = small
            bar.update(1)
    finally:
        bar.close()
    if len(times) < 2:
        raise InputError(f"{len(times)} frame(s): a recording needs more", frames.description)
    t = np.asarray(times)
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise InputError(f"frame {k}'s time does not follow frame {k - 1}'s", frames.description)
    return frame_motion(t, np.asarray(changes))


def _log_offset(offset: OffsetEstimate) -> None:
    if offset.note:
        log.warning("time offset: %s", offset.note)
        return
    o, s = 1e3 * offset.offset_s, 1e3 * offset.sigma_s
    if abs(o) > max(3.0 * s, 1.0):
        log.warning(
            "the camera's and the joints' header stamps disagree: the camera's times need "
            "%+.1f ms (+-%.1f ms, from %d motions seen in both); applied (--time-offset "
            "overrides)",
            o,
            s,
            len(offset.motions),
        )
    else:
        log.info(
            "time offset %+.1f ms +- %.1f ms (from %d motions): the stamps agree",
            o,
            s,
            len(offset.motions),
        )


def _check_given_offset(given: float, estimate: OffsetEstimate, frame_period: float) -> None:
    """Warn when the pictures' motions say another offset than ``--time-offset``."""
    if estimate.note or not math.isfinite(estimate.sigma_s):
        return
    if abs(given - estimate.offset_s) > max(frame_period, 4.0 * estimate.sigma_s):
        log.warning(
            "--time-offset %+.1f ms, but the motions seen in both streams say %+.1f ms "
            "(+-%.1f ms): pictures may be paired with the wrong readings",
            1e3 * given,
            1e3 * estimate.offset_s,
            1e3 * estimate.sigma_s,
        )


def _choose(records: list[PeriodRecord], motion: FrameMotion, offset_s: float) -> None:
    """The frame of each still period (module docstring, step 4)."""
    tc = motion.t + offset_s
    guard = motion.frame_period_s
    for r in records:
        if r.status == TOO_SHORT:
            continue
        p = r.period
        inside = np.flatnonzero((tc >= p.start_s + guard) & (tc <= p.end_s - guard))
        if inside.size == 0:
            r.reason = (
                f"no frame at least one frame period ({guard:.3f} s) inside it "
                f"(camera times {tc[0]:.2f} to {tc[-1]:.2f} s)"
            )
            continue
        still = [int(k) for k in inside if motion.still_frame(int(k))]
        if not still:
            worst = float(np.nanmax(motion.change[inside]))
            r.reason = (
                f"every frame inside it shows motion (image change {worst:.2f} > "
                f"{motion.threshold:.2f} grey levels): is the time offset right?"
            )
            continue
        k = min(still, key=lambda k: abs(tc[k] - p.middle_s))
        r.frame, r.frame_time_s = k, float(tc[k])


def _fetch_and_check(frames, chosen, staging, camera, target, check_options, width, progress):
    from tqdm import tqdm

    from spherical_calib.vision.frames import encode_picture
    from spherical_calib.vision.parallel import progress_enabled

    checker = PictureChecker(target, camera, check_options)  # None: the check's defaults
    bar = tqdm(
        total=len(chosen),
        desc="check pictures",
        unit="picture",
        file=sys.stderr,
        leave=False,
        disable=not progress_enabled(progress),
    )
    seen = set()
    try:
        for k, gray in frames.fetch(set(chosen)):
            r = chosen[k]
            seen.add(k)
            image = f"{IMAGES_DIR}/{r.number:0{width}d}.png"
            check = checker.check(gray, image)
            r.check = check.as_json()
            if check.ok:
                (staging / image).write_bytes(encode_picture(gray))
                r.status, r.image = TAKEN, image
            else:
                r.reason = f"live check: {check.reason}"
            bar.update(1)
    finally:
        bar.close()
    missing = set(chosen) - seen
    if missing:
        raise InputError(
            f"frame {min(missing)} was there on the first pass and not on the second",
            frames.description,
        )


def _write_files(staging, result, taken, camera, target, camera_file, target_file) -> None:
    from spherical_calib.vision.camera import save_camera
    from spherical_calib.vision.target import save_target

    names = result.joint_names
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["image", *names, *(f"{n}_sd" for n in names), "n_readings"])
    for r in taken:
        p = r.period
        w.writerow(
            [r.image, *(repr(float(v)) for v in p.mean), *(repr(float(v)) for v in p.sd), p.n]
        )
    (staging / JOINTS_FILE).write_text(buf.getvalue(), encoding="utf-8")
    if camera_file is not None:
        shutil.copyfile(camera_file, staging / CAMERA_FILE)
    else:
        save_camera(camera, staging / CAMERA_FILE)
    if target_file is not None:
        shutil.copyfile(target_file, staging / TARGET_FILE)
    else:
        save_target(target, staging / TARGET_FILE)
    (staging / RECORDING_FILE).write_text(dumps_json(result.as_json()), encoding="utf-8")
    for p in staging.rglob("*"):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())


def _staging(root: Path) -> Path:
    parent = root.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{root.name[:100]}.", suffix=".importing", dir=parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
    except OSError as exc:
        raise InputError(f"cannot create the data set folder ({exc.strerror})", str(root)) from None
    return tmp


def _move_into_place(staging: Path, root: Path) -> None:
    try:
        if root.exists():
            root.rmdir()  # empty (checked before); the rename below replaces it
        os.rename(staging, root)
    except OSError as exc:
        raise InputError(f"cannot create the data set folder ({exc.strerror})", str(root)) from None


def _edge_units(q: np.ndarray, is_angle: Sequence[bool]) -> np.ndarray:
    q = np.asarray(q, float)
    return np.where(is_angle, np.degrees(q), q * 1e3)


__all__ = [
    "FrameSource",
    "ImportOptions",
    "ImportResult",
    "PeriodRecord",
    "RECORDING_FILE",
    "check_import_output",
    "import_recording",
]
