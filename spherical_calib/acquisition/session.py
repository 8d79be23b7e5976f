"""The acquisition session: from a plan to a DATASET that survives interruptions (SPEC §8).

For each row k = 1..N of the plan (the joint commands, in the order to take them) that the
DATASET does not hold yet:

1. **move** the device to the command;
2. then, for each take (at most 1 + ``retakes``):

   a. wait ``settle_s`` (vibrations, the encoder's filter);
   b. **read** the joints: this reading, never the command, is what ``joints.csv`` gets; one
      farther from the command than ``reading_tolerance`` (or outside the joint limits,
      where ``calibrate`` would refuse it) is reported, and kept;
   c. **capture** a picture to ``images/.NNNN.tmp.png`` (NNNN = k);
   d. **check** it at once (:class:`~spherical_calib.vision.capture.PictureChecker`: enough
      corners, the board inside the image, sharp, not clipped; its size that of camera.json).
      A picture that fails is deleted and taken again, the reason logged;
   e. **keep** it: the picture is flushed to disk and renamed ``images/NNNN.png``, then
      ``joints.csv`` is rewritten atomically with the new row (a temporary file moved over
      it). So a row never exists without its picture, and a crash at any instant leaves
      ``joints.csv`` either without the row or with it, complete.

   A pose whose every take fails the check is **given up** (listed in the summary) and the
   session goes on.

Each device or camera operation (move, read, capture, and a picture that cannot be read or has
the wrong size) is tried 1 + ``retries`` times; one that still fails ends the session with
:class:`AcquisitionFailed` (an :class:`~spherical_calib.exceptions.InputError`: exit status 2,
one line). Ctrl-C ends it with :class:`AcquisitionInterrupted`. Either way the DATASET holds
every picture kept so far and is valid: ``camera.json`` and ``target.json`` were copied in
first, and ``joints.csv`` only ever names pictures that are there.

**Resume.** The plan is copied into the DATASET (``plan.csv``); ``resume=True`` requires the
same plan, camera and board, keeps every row of ``joints.csv`` (a row whose picture has gone
is dropped, with a warning) and takes the plan rows whose picture ``images/NNNN.png`` is not
listed, so no row is ever taken twice. Left-over temporary pictures are removed.
``acquisition.json`` records every plan row: its status, command, reading, the pictures taken
in the last session, the rejected ones' reasons, device failures and the kept picture's check.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from spherical_calib.acquisition.cameras import CameraSource
from spherical_calib.acquisition.devices import Device
from spherical_calib.exceptions import DeviceError, InputError
from spherical_calib.io.dataset import (
    CAMERA_FILE,
    IMAGES_DIR,
    JOINTS_FILE,
    TARGET_FILE,
    read_joints,
    write_joints,
)
from spherical_calib.io.joints import read_joint_columns
from spherical_calib.io.result_json import dumps_json
from spherical_calib.kinematics.mechanism import READING_SLACK, FiveBar, Mechanism
from spherical_calib.outputs import (
    check_output_dir,
    check_outputs,
    write_bytes_atomic,
    write_text_atomic,
)
from spherical_calib.vision.camera import Camera, load_camera
from spherical_calib.vision.capture import PictureCheck, PictureChecker, PictureCheckOptions
from spherical_calib.vision.target import PlanarTarget, load_target

log = logging.getLogger(__name__)

PLAN_FILE = "plan.csv"
LOG_FILE = "acquisition.json"
#: Status of a plan row in the summary.
TAKEN, KEPT, GIVEN_UP, NOT_REACHED = "taken", "kept", "given up", "not reached"


@dataclass(frozen=True)
class AcquisitionOptions:
    """How the session runs (see the module docstring).

    Attributes:
        settle_s: Wait after a move (and before each retake), s.
        retries: Further tries of a device or camera operation that failed.
        retakes: Further pictures of a pose whose picture failed the live check.
        reading_tolerance: Largest |reading - command| not reported, (rad for revolute joints,
            m for prismatic ones and positions).
        check: The live check's thresholds.
    """

    settle_s: float = 0.5
    retries: int = 2
    retakes: int = 2
    reading_tolerance: tuple[float, float] = (math.radians(1.0), 1e-3)
    check: PictureCheckOptions = field(default_factory=PictureCheckOptions)

    def __post_init__(self) -> None:
        if not self.settle_s >= 0:
            raise ValueError(f"settle_s must not be negative, got {self.settle_s}")
        if self.retries < 0 or self.retakes < 0:
            raise ValueError("retries and retakes must not be negative")
        if not all(t > 0 for t in self.reading_tolerance):
            raise ValueError("the reading tolerances must be positive")


class PictureHook(Protocol):
    """Told about the pictures (the simulation writes its truth.json with it)."""

    def start(self, root: Path, kept: Sequence[str]) -> None:
        """Before the first move, with the pictures the DATASET already holds."""
        ...

    def taken(self, root: Path, image: str, command: np.ndarray, reading: np.ndarray) -> None:
        """A picture was kept (renamed into place); its row is written next."""
        ...


@dataclass
class PoseRecord:
    """What happened to one plan row (filled in while the session runs).

    Attributes:
        row: The 1-based plan row.
        command: The joint command, rad or m. Shape (J,).
        status: ``"taken"``, ``"kept"`` (from an earlier session), ``"given up"`` or
            ``"not reached"``.
        image: The picture, relative to the DATASET (taken or kept rows).
        reading: The stored joint reading, rad or m. Shape (J,), or None.
        takes: Pictures taken of this pose in this session.
        rejected: The live check's reason for each rejected picture.
        failures: Device and camera failures that were retried (and the last, if fatal).
        check: The kept picture's check (corners, sigma, blur, clipping, margin).
        notes: Reports, e.g. a reading far from the command.
    """

    row: int
    command: np.ndarray
    status: str = NOT_REACHED
    image: str | None = None
    reading: np.ndarray | None = None
    takes: int = 0
    rejected: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    check: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        """A JSON-ready record."""
        return {
            "row": self.row,
            "status": self.status,
            "image": self.image,
            "command": [float(v) for v in self.command],
            "reading": None if self.reading is None else [float(v) for v in self.reading],
            "takes": self.takes,
            "rejected": list(self.rejected),
            "failures": list(self.failures),
            "check": self.check,
            "notes": list(self.notes),
        }


@dataclass(frozen=True)
class AcquisitionResult:
    """The outcome of a session (complete, or up to a failure or an interruption).

    Attributes:
        root: The DATASET folder.
        records: One per plan row, in plan order.
        joint_names: The mechanism's joints.
        joint_is_angle: Per joint, whether it is an angle.
        elapsed_s: Wall time of the session, s.
        complete: Whether every plan row was handled (taken, kept or given up).
    """

    root: Path
    records: tuple[PoseRecord, ...]
    joint_names: tuple[str, ...]
    joint_is_angle: tuple[bool, ...]
    elapsed_s: float
    complete: bool

    def count(self, status: str) -> int:
        """Number of plan rows with this status."""
        return sum(r.status == status for r in self.records)

    @property
    def n_pictures(self) -> int:
        """Plan rows the DATASET holds a picture of (taken now or kept)."""
        return self.count(TAKEN) + self.count(KEPT)

    def as_json(self) -> dict[str, Any]:
        """A JSON-ready summary (also written as ``acquisition.json``)."""
        return {
            "dataset": str(self.root),
            "joint_names": list(self.joint_names),
            "complete": self.complete,
            "n_plan": len(self.records),
            "n_taken": self.count(TAKEN),
            "n_kept": self.count(KEPT),
            "n_given_up": self.count(GIVEN_UP),
            "n_not_reached": self.count(NOT_REACHED),
            "elapsed_s": round(self.elapsed_s, 3),
            "poses": [r.as_json() for r in self.records],
        }

    def summary(self) -> str:
        """A readable table of every plan row: status, command, reading, the check, notes."""
        head = (
            f"{self.n_pictures} of {len(self.records)} planned pictures in {self.root} "
            f"({self.count(TAKEN)} taken now, {self.count(KEPT)} kept from before, "
            f"{self.count(GIVEN_UP)} given up, {self.count(NOT_REACHED)} not reached) "
            f"in {self.elapsed_s:.1f} s"
        )
        units = ["deg" if a else "mm" for a in self.joint_is_angle]
        cols = " ".join(f"{f'{n} ({u})':>12}" for n, u in zip(self.joint_names, units, strict=True))
        lines = [head, f"  {'row':>4} {'status':<11} {cols} {'|read-cmd|':>11} {'corners':>7} "
                       f"{'sigma px':>8} {'blur px':>7} {'takes':>5}  notes"]  # fmt: skip
        for r in self.records:
            q = " ".join(f"{v:12.4f}" for v in _edge_units(r.command, self.joint_is_angle))
            dev = corners = sigma = blur = ""
            if r.reading is not None:
                d = _edge_units(r.reading - r.command, self.joint_is_angle)
                dev = f"{np.max(np.abs(d)):.4f}"
            if r.check:
                corners = str(r.check.get("n_corners", ""))
                sigma = _fmt(r.check.get("sigma_px"), ".3f")
                blur = _fmt(r.check.get("blur_px"), ".2f")
            notes = list(r.notes)
            if r.status == GIVEN_UP and r.rejected:
                notes.append(f"last rejection: {r.rejected[-1]}")
            notes = "; ".join(notes)
            lines.append(f"  {r.row:>4} {r.status:<11} {q} {dev:>11} {corners:>7} {sigma:>8} "
                         f"{blur:>7} {r.takes:>5}  {notes}".rstrip())  # fmt: skip
        return "\n".join(lines)


class AcquisitionFailed(InputError):
    """A device or camera still failing after the retries (exit status 2); ``result`` holds
    what was taken (a valid DATASET)."""

    result: AcquisitionResult | None = None


class AcquisitionInterrupted(KeyboardInterrupt):
    """Ctrl-C (or ``q`` in manual mode) during a session; ``result`` holds what was taken."""

    def __init__(self, result: AcquisitionResult) -> None:
        super().__init__("interrupted")
        self.result = result


def read_plan(path: str | os.PathLike, mechanism: Mechanism | None = None) -> np.ndarray:
    """The plan: the mechanism's joint columns (SPEC §6), one row per picture, every row
    within the joint limits (a device is about to be driven there).

    Returns:
        The joint commands, rad or m. Shape (N, J).

    Raises:
        InputError: a missing or malformed file, no row, or a row outside the limits.
    """
    mech = mechanism or FiveBar()
    q = read_joint_columns(path, 1, tuple(mech.joint_names))
    outside = np.flatnonzero(~mech.within_limits(q))
    if outside.size:
        r = int(outside[0])
        limits = mech.joint_limits
        what = (
            "outside the joint limits "
            + ", ".join(f"[{lo:.6g}, {hi:.6g}]" for lo, hi in np.asarray(limits))
            if limits is not None
            else "not a valid platform pose (unit quaternion)"
        )
        raise InputError(f"joint values {_plain(q[r])} are {what}", str(path), r + 1)
    return q


def image_name(row: int, n_rows: int) -> str:
    """The picture of 1-based plan row ``row``: ``images/NNNN.png``."""
    width = max(4, len(str(n_rows)))
    return f"{IMAGES_DIR}/{row:0{width}d}.png"


_IMAGE_ROW = re.compile(rf"^{IMAGES_DIR}/(\d+)\.png$")
_TEMP = re.compile(r"^\.\d+\.tmp\.png$")


def _plan_row_of(image: str) -> int | None:
    m = _IMAGE_ROW.match(image)
    return int(m.group(1)) if m else None


def check_acquire_outputs(root: str | os.PathLike, resume: bool) -> Path:
    """Check, before the device moves, that a session can write ``root``.

    Raises:
        InputError: the folder cannot be written, or it already holds an acquisition (or a
            DATASET) and ``resume`` is False.
    """
    root = check_output_dir(root, "the data set folder")
    if root.exists():
        if not resume:
            held = [n for n in (JOINTS_FILE, PLAN_FILE, LOG_FILE) if (root / n).exists()]
            if held:
                raise InputError(
                    f"already holds {held[0]}: give --resume to continue that acquisition, "
                    f"or choose a new folder",
                    str(root),
                )
        check_output_dir(root / IMAGES_DIR, "the pictures folder")
        names = (JOINTS_FILE, CAMERA_FILE, TARGET_FILE, PLAN_FILE, LOG_FILE)
        check_outputs([(root / n, n) for n in names])
    return root


def acquire(
    plan: np.ndarray,
    root: str | os.PathLike,
    *,
    camera: Camera,
    target: PlanarTarget,
    device: Device,
    source: CameraSource,
    mechanism: Mechanism | None = None,
    options: AcquisitionOptions | None = None,
    resume: bool = False,
    camera_file: str | os.PathLike | None = None,
    target_file: str | os.PathLike | None = None,
    hook: PictureHook | None = None,
    progress: bool = True,
) -> AcquisitionResult:
    """Drive the device through the plan, take and check the pictures, write the DATASET.

    Args:
        plan: The joint commands, rad or m, in the order to take them. Shape (N, J).
        root: The DATASET folder (created).
        camera: The camera (``camera.json``); pictures must have its size.
        target: The board.
        device: Moves and reads the joints.
        source: Takes the pictures.
        mechanism: The mechanism (default the built-in five-bar): joint names, limits, units.
        options: Settle time, retries, retakes, tolerances, the live check.
        resume: Continue the acquisition already in ``root`` (see the module docstring).
        camera_file, target_file: The files to copy in byte for byte (default: ``camera`` and
            ``target`` written out).
        hook: Told about each kept picture before its row is written (the simulation's truth).
        progress: A progress bar on stderr when it is a terminal.

    Returns:
        An :class:`AcquisitionResult` (every plan row handled).

    Raises:
        InputError: an unusable folder, or ``resume`` with another plan, camera or board.
        AcquisitionFailed: a device or camera still failing after the retries (the DATASET
            holds what was taken).
        AcquisitionInterrupted: Ctrl-C (likewise).
    """
    mech = mechanism or FiveBar()
    options = options or AcquisitionOptions()
    names = tuple(mech.joint_names)
    plan = np.asarray(plan, float).reshape(-1, len(names))
    session = _Session(plan, Path(root), camera, target, device, source, mech, options, hook)
    session.prepare(resume, camera_file, target_file)
    return session.run(progress)


class _Session:
    def __init__(self, plan, root, camera, target, device, source, mech, options, hook) -> None:
        self.plan = plan
        self.root = root
        self.camera = camera
        self.target = target
        self.device = device
        self.source = source
        self.mech = mech
        self.options = options
        self.hook = hook
        self.names = tuple(mech.joint_names)
        self.is_angle = tuple(bool(a) for a in np.asarray(mech.joint_is_angle))
        self.records = [PoseRecord(k + 1, plan[k].copy()) for k in range(len(plan))]
        self.images: list[str] = []  # joints.csv, in order
        self.q: list[np.ndarray] = []
        self.start = time.perf_counter()
        self.checker = PictureChecker(target, camera, options.check)

    # -- before the first move ----------------------------------------------------------------

    def prepare(self, resume: bool, camera_file, target_file) -> None:
        root = check_acquire_outputs(self.root, resume)
        previous: dict[int, dict] = {}
        if resume and root.exists():
            self._check_same_setup(root)
            previous = _previous_records(root / LOG_FILE)
            if (root / JOINTS_FILE).exists():
                self._keep_rows(root, previous)
        (root / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
        for p in (root / IMAGES_DIR).iterdir():
            if _TEMP.match(p.name):
                p.unlink()
        if not (root / CAMERA_FILE).exists():
            self._copy_in(camera_file, root / CAMERA_FILE, self.camera.as_dict(), "camera.json")
        if not (root / TARGET_FILE).exists():
            self._copy_in(target_file, root / TARGET_FILE, self.target.as_dict(), "target.json")
        if not (root / PLAN_FILE).exists():
            lines = [",".join(self.names)]
            lines += [",".join(repr(float(v)) for v in row) for row in self.plan]
            write_text_atomic(root / PLAN_FILE, "\n".join(lines) + "\n", "the plan copy")
        if self.hook is not None:
            self.hook.start(root, [r.image for r in self.records if r.status == KEPT])

    def _copy_in(self, src, dst: Path, data: dict, what: str) -> None:
        if src is not None:
            write_bytes_atomic(dst, Path(src).read_bytes(), what)
        else:
            write_text_atomic(dst, dumps_json(data), what)

    def _check_same_setup(self, root: Path) -> None:
        if (root / CAMERA_FILE).exists() and load_camera(root / CAMERA_FILE) != self.camera:
            raise InputError("--resume: this DATASET was taken with another camera.json",
                             str(root / CAMERA_FILE))  # fmt: skip
        if (root / TARGET_FILE).exists() and load_target(root / TARGET_FILE) != self.target:
            raise InputError("--resume: this DATASET was taken with another target.json",
                             str(root / TARGET_FILE))  # fmt: skip
        if (root / JOINTS_FILE).exists() and not (root / PLAN_FILE).exists():
            raise InputError(
                f"--resume: this DATASET was not started by acquire (it has no {PLAN_FILE}: its "
                f"pictures cannot be matched to plan rows); acquire into a new folder",
                str(root),
            )
        if (root / PLAN_FILE).exists():
            stored = read_joint_columns(root / PLAN_FILE, 1, self.names)
            if stored.shape != self.plan.shape or not np.array_equal(stored, self.plan):
                raise InputError(
                    "--resume: the plan is not the one this DATASET was started with (its copy "
                    "is this file); resume with that plan",
                    str(root / PLAN_FILE),
                )

    def _keep_rows(self, root: Path, previous: dict[int, dict]) -> None:
        images, q = read_joints(root / JOINTS_FILE, self.names)
        dropped = []
        for image, qk in zip(images, q, strict=True):
            if not (root / image).is_file():
                dropped.append(image)
                continue
            self.images.append(image)
            self.q.append(qk)
            row = _plan_row_of(image)
            if row is not None and 1 <= row <= len(self.records):
                rec = self.records[row - 1]
                rec.status, rec.image, rec.reading = KEPT, image, qk
                old = previous.get(row, {})
                rec.check = old.get("check")
                rec.notes = list(old.get("notes", []))
        if dropped:
            log.warning("%s: dropped %d row(s) whose picture is missing (%s); taking them again",
                        root / JOINTS_FILE, len(dropped), ", ".join(dropped[:3]))  # fmt: skip
            self._write_joints()

    # -- the loop -----------------------------------------------------------------------------

    def run(self, progress: bool) -> AcquisitionResult:
        from tqdm import tqdm
        from tqdm.contrib.logging import logging_redirect_tqdm

        from spherical_calib.vision.parallel import progress_enabled

        todo = [r for r in self.records if r.status != KEPT]
        n_kept = len(self.records) - len(todo)
        if n_kept:
            log.info("resuming: %d of %d plan rows already in %s", n_kept, len(self.records),
                     self.root)  # fmt: skip
        enabled = progress_enabled(progress)
        bar = tqdm(total=len(todo), desc="acquire", unit="pose", file=sys.stderr, leave=False,
                   disable=not enabled)  # fmt: skip
        redirect = logging_redirect_tqdm() if enabled else contextlib.nullcontext()
        try:
            with redirect:
                for i, rec in enumerate(todo):
                    self._pose(rec, f"[{n_kept + i + 1:>{len(str(len(self.records)))}}/"
                                    f"{len(self.records)}]")  # fmt: skip
                    self._write_log(complete=False)
                    bar.update(1)
        except AcquisitionFailed as exc:
            exc.result = self._result(complete=False)
            raise
        except KeyboardInterrupt:
            raise AcquisitionInterrupted(self._result(complete=False)) from None
        finally:
            bar.close()
            self._remove_temps()
            with contextlib.suppress(InputError):
                self._write_log(complete=False)
            for obj in (self.source, self.device):
                close = getattr(obj, "close", None)
                if callable(close):
                    with contextlib.suppress(Exception):
                        close()
        result = self._result(complete=True)
        self._write_log(complete=True)
        return result

    def _pose(self, rec: PoseRecord, tag: str) -> None:
        image = image_name(rec.row, len(self.records))
        tmp = self.root / IMAGES_DIR / f".{Path(image).stem}.tmp.png"
        cmd_text = _format_joints(rec.command, self.names, self.is_angle)
        log.debug("%s row %d: moving to %s", tag, rec.row, cmd_text)
        self._retry(rec, "the device (move)", lambda: self.device.move_to(rec.command.copy()))
        for take in range(self.options.retakes + 1):
            if self.options.settle_s:
                time.sleep(self.options.settle_s)
            reading = self._retry(rec, "the device (read)", self._read)
            check = self._retry(rec, "the camera", lambda: self._capture(tmp, image))
            rec.takes += 1
            if check.ok:
                rec.notes += self._reading_notes(rec.command, reading)
                self._keep(rec, tmp, image, reading, check)
                log.info(
                    "%s row %d: %s, read %s; %d corners, sigma %.3f px, blur %.2f px -> %s",
                    tag, rec.row, cmd_text, _format_joints(reading, self.names, self.is_angle),
                    check.n_corners, check.sigma_px, check.blur_px, image,
                )  # fmt: skip
                for note in rec.notes:
                    log.warning("%s row %d: %s", tag, rec.row, note)
                return
            rec.rejected.append(check.reason or "rejected")
            tmp.unlink(missing_ok=True)
            more = take < self.options.retakes
            log.info("%s row %d: picture %d rejected: %s%s", tag, rec.row, take + 1, check.reason,
                     "; taking it again" if more else "")  # fmt: skip
        rec.status = GIVEN_UP
        log.warning("%s row %d: given up after %d pictures (%s)", tag, rec.row, rec.takes,
                    rec.rejected[-1])  # fmt: skip

    def _retry(self, rec: PoseRecord, what: str, func):
        tries = self.options.retries + 1
        for attempt in range(1, tries + 1):
            try:
                return func()
            except DeviceError as exc:
                rec.failures.append(f"{what}: {exc}")
                if attempt == tries:
                    n = sum(r.status in (TAKEN, KEPT) for r in self.records)
                    raise AcquisitionFailed(
                        f"{what} still failing at plan row {rec.row} after {tries} "
                        f"{'try' if tries == 1 else 'tries'}: {exc}; the {n} picture(s) taken "
                        f"so far are kept (a valid DATASET; continue with --resume)",
                        str(self.root),
                    ) from None
                log.info("row %d: %s failed (%s); trying again (%d of %d)", rec.row, what, exc,
                         attempt + 1, tries)  # fmt: skip
        raise AssertionError("unreachable")

    def _read(self) -> np.ndarray:
        q = np.asarray(self.device.read_joints(), dtype=float).reshape(-1)
        if q.shape != (len(self.names),) or not np.all(np.isfinite(q)):
            raise DeviceError(
                f"the reading {q.tolist()} is not {len(self.names)} finite numbers "
                f"({', '.join(self.names)})"
            )
        return q

    def _capture(self, tmp: Path, image: str) -> PictureCheck:
        from spherical_calib.vision.capture import load_picture

        tmp.unlink(missing_ok=True)
        try:
            self.source.capture(tmp)
            gray = load_picture(tmp, self.camera)  # DeviceError: none, unreadable, wrong size
        except DeviceError:
            tmp.unlink(missing_ok=True)
            raise
        return self.checker.check(gray, image)

    def _keep(self, rec, tmp: Path, image: str, reading: np.ndarray, check: PictureCheck) -> None:
        final = self.root / image
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
        if self.hook is not None:
            self.hook.taken(self.root, image, rec.command, reading)
        self.images.append(image)  # a plan row not yet in joints.csv: never listed twice
        self.q.append(reading)
        self._write_joints()
        rec.status, rec.image, rec.reading, rec.check = TAKEN, image, reading, check.as_json()

    def _write_joints(self) -> None:
        write_joints(self.root / JOINTS_FILE, self.images, np.array(self.q), self.names)

    def _reading_notes(self, command: np.ndarray, reading: np.ndarray) -> list[str]:
        notes = []
        if not bool(self.mech.within_limits(reading[None], READING_SLACK)[0]):
            notes.append("the reading is outside the joint limits (calibrate will refuse it)")
        tol_angle, tol_length = self.options.reading_tolerance
        if self.mech.kind == "known-poses":
            dp = float(np.linalg.norm(reading[:3] - command[:3]))
            cos = abs(float(np.dot(reading[3:], command[3:]))) / max(
                float(np.linalg.norm(reading[3:]) * np.linalg.norm(command[3:])), 1e-300
            )
            angle = 2.0 * math.acos(min(cos, 1.0))
            if dp > tol_length or angle > tol_angle:
                notes.append(f"the reading is {dp * 1e3:.3f} mm and {math.degrees(angle):.3f} deg "
                             f"from the command")  # fmt: skip
            return notes
        d = reading - command
        tol = np.where(self.is_angle, tol_angle, tol_length)
        for name, angle, dk, tk in zip(self.names, self.is_angle, d, tol, strict=True):
            if abs(dk) > tk:
                size = f"{math.degrees(dk):+.4f} deg" if angle else f"{dk * 1e3:+.4f} mm"
                limit = f"{math.degrees(tk):g} deg" if angle else f"{tk * 1e3:g} mm"
                notes.append(f"reading {name} is {size} from the command (tolerance {limit})")
        return notes

    # -- records ------------------------------------------------------------------------------

    def _result(self, complete: bool) -> AcquisitionResult:
        return AcquisitionResult(self.root, tuple(self.records), self.names, self.is_angle,
                                 time.perf_counter() - self.start, complete)  # fmt: skip

    def _write_log(self, complete: bool) -> None:
        data = self._result(complete).as_json()
        write_text_atomic(self.root / LOG_FILE, dumps_json(data), "the acquisition log")

    def _remove_temps(self) -> None:
        folder = self.root / IMAGES_DIR
        if folder.is_dir():
            for p in folder.iterdir():
                if _TEMP.match(p.name):
                    p.unlink(missing_ok=True)


def _previous_records(path: Path) -> dict[int, dict]:
    """The previous session's records by plan row (empty when there is no readable log)."""
    import json

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {int(p["row"]): p for p in data.get("poses", [])}
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return {}


def _edge_units(q: np.ndarray, is_angle: Sequence[bool]) -> np.ndarray:
    """Joint values in degrees (angles) and millimetres (lengths)."""
    q = np.asarray(q, float)
    return np.where(is_angle, np.degrees(q), q * 1e3)


def _format_joints(q: np.ndarray, names: Sequence[str], is_angle: Sequence[bool]) -> str:
    vals = _edge_units(q, is_angle)
    return " ".join(f"{n} {v:+.3f}{' deg' if a else ' mm'}"
                    for n, v, a in zip(names, vals, is_angle, strict=True))  # fmt: skip


def _plain(q: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.6g}" for v in q) + ")"


def _fmt(v, spec: str) -> str:
    return "" if v is None else format(float(v), spec)
