"""External commands from templates: the device's and the camera's own tools (SPEC §8).

A template such as ``'mydevice goto {q1} {q5}'`` is split like a POSIX shell line
(:func:`shlex.split`), then each argument is formatted on its own with the placeholders, so a
value never changes the argument boundaries and no shell is involved (``sh -c '...'`` gives one
where pipes or redirections are wanted). The placeholders are the mechanism's joint names
(``{q1}``, ``{q5}``: rad or m, Python's shortest exact repr; a format spec works,
``{q1:.6f}``), the same with their unit for a tool that wants degrees or millimetres
(``{q1_deg}``, ``{d2_mm}``), and ``{path}`` for the picture of ``--capture-cmd``.

Every command runs with a timeout. One that is still running then is killed together with
everything it started (its own process group) and counts as a failure, like a non-zero exit
status; both raise :class:`~spherical_calib.exceptions.DeviceError` with one line saying which
command failed and why (the last line of its stderr).
"""

from __future__ import annotations

import math
import os
import shlex
import shutil
import signal
import string
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from spherical_calib.exceptions import DeviceError, InputError


@dataclass(frozen=True)
class CommandTemplate:
    """A command line with placeholders, checked when made.

    Attributes:
        option: The option it came from (``"--move-cmd"``), for messages.
        text: The template as given.
        args: Its arguments after shell-like splitting (each still a template).
    """

    option: str
    text: str
    args: tuple[str, ...]

    @staticmethod
    def parse(option: str, text: str, placeholders: Sequence[str]) -> CommandTemplate:
        """Split and check a template.

        Raises:
            InputError: it is empty, cannot be split (an unbalanced quote), uses a placeholder
                not in ``placeholders`` or a malformed one, or its program is not found.
        """
        try:
            args = tuple(shlex.split(text))
        except ValueError as exc:
            raise InputError(f"{option}: cannot split {text!r} ({exc})") from None
        if not args:
            raise InputError(f"{option} is empty")
        known = set(placeholders)
        for arg in args:
            try:
                fields = [f for _, f, _, _ in string.Formatter().parse(arg) if f is not None]
            except ValueError as exc:
                raise InputError(f"{option}: malformed placeholder in {arg!r} ({exc})") from None
            for f in fields:
                if f not in known:
                    raise InputError(
                        f"{option}: unknown placeholder {{{f}}} in {text!r} "
                        f"(known: {', '.join('{' + k + '}' for k in placeholders)})"
                    )
        program = args[0]
        if "{" not in program and shutil.which(program) is None:
            raise InputError(f"{option}: program {program!r} not found")
        return CommandTemplate(option, text, args)

    def format(self, values: Mapping[str, object]) -> list[str]:
        """The argument list with the placeholders filled in."""
        return [arg.format_map(values) for arg in self.args]


def joint_placeholders(joint_names: Sequence[str], is_angle: Sequence[bool]) -> tuple[str, ...]:
    """The placeholder names for joints: each name, and it with ``_deg`` or ``_mm``."""
    out = list(joint_names)
    out += [f"{n}_deg" if a else f"{n}_mm" for n, a in zip(joint_names, is_angle, strict=True)]
    return tuple(out)


def joint_values(
    joint_names: Sequence[str], is_angle: Sequence[bool], q: np.ndarray
) -> dict[str, float]:
    """Placeholder values of joints q (J,): SI, and in degrees / millimetres."""
    out: dict[str, float] = {}
    for name, angle, v in zip(joint_names, is_angle, np.asarray(q, float), strict=True):
        out[name] = float(v)
        out[f"{name}_deg" if angle else f"{name}_mm"] = math.degrees(v) if angle else v * 1e3
    return out


def run_command(args: Sequence[str], timeout_s: float, what: str) -> str:
    """Run a command (no shell) and return its stdout.

    Args:
        args: The program and its arguments.
        timeout_s: Longest run, s; a command still running then is killed (its whole process
            group) and the call fails.
        what: What the command does, for messages (``"the move command"``).

    Returns:
        What it printed on stdout (decoded as UTF-8, undecodable bytes replaced).

    Raises:
        DeviceError: it cannot be started, exits with a non-zero status, or times out.
        KeyboardInterrupt: propagated after the command (and its group) is killed.
    """
    posix = os.name == "posix"
    try:
        proc = subprocess.Popen(
            list(args),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=posix,
        )
    except OSError as exc:
        raise DeviceError(f"{what} cannot be started: {exc.strerror or exc}") from None
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _kill(proc, posix)
        raise DeviceError(f"{what} timed out after {timeout_s:g} s and was killed") from None
    except BaseException:  # KeyboardInterrupt: leave nothing running behind us
        _kill(proc, posix)
        raise
    if proc.returncode != 0:
        last = _last_line(err) or _last_line(out)
        detail = f": {last}" if last else ""
        raise DeviceError(f"{what} failed (exit status {proc.returncode}){detail}")
    return out.decode("utf-8", errors="replace")


def _kill(proc: subprocess.Popen, posix: bool) -> None:
    """Kill a command and everything in its process group, and reap it."""
    try:
        if posix:
            os.killpg(proc.pid, signal.SIGKILL)
        else:  # pragma: no cover - not POSIX
            proc.kill()
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.communicate(timeout=5.0)
    except subprocess.TimeoutExpired:  # a grandchild left the group and holds the pipes
        for pipe in (proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()


def _last_line(data: bytes) -> str:
    lines = [line.strip() for line in data.decode("utf-8", "replace").splitlines()]
    lines = [line for line in lines if line]
    return lines[-1][:200] if lines else ""


def parse_readings(text: str, joint_names: Sequence[str], what: str) -> np.ndarray:
    """Joint readings from a line of numbers separated by commas or spaces (the last
    non-empty line of ``text``), in the order of ``joint_names``.

    Raises:
        DeviceError: no line, the wrong count, or a value that is not a finite number.
    """
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines:
        raise DeviceError(f"{what} printed nothing (expected {', '.join(joint_names)})")
    line = lines[-1]
    fields = line.replace(",", " ").split()
    if len(fields) != len(joint_names):
        raise DeviceError(
            f"{what} printed {line[:80]!r}: expected {len(joint_names)} numbers "
            f"({', '.join(joint_names)})"
        )
    try:
        q = np.array([float(f) for f in fields])
    except ValueError:
        raise DeviceError(f"{what} printed {line[:80]!r}: not numbers") from None
    if not np.all(np.isfinite(q)):
        raise DeviceError(f"{what} printed {line[:80]!r}: not finite numbers")
    return q
