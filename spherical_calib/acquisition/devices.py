"""Devices that acquisition drives: the :class:`Device` protocol and its three kinds (SPEC §8).

A device moves to a joint command and reads its joints back, in the mechanism's joint order
and units (rad or m):

- :class:`CommandDevice`: two command templates, ``--move-cmd`` (returns when the move is
  done; exit status 0 is success) and ``--read-cmd`` (prints the readings on one line,
  separated by commas or spaces); see :mod:`.commands`.
- A Python class from an entry point of the group ``spherical_calib.devices``
  (:func:`load_device`, ``--device NAME``): a package registers

      [project.entry-points."spherical_calib.devices"]
      mydevice = "mypackage.driver:MyDevice"

  and ``MyDevice(mechanism=..., **device_args)`` is called with the mechanism
  (:class:`~spherical_calib.kinematics.mechanism.Mechanism`) and each ``--device-arg
  KEY=VALUE`` as a string keyword; the object needs ``move_to(q)`` and ``read_joints()``
  (and may have ``close()``). ``--device module:attribute`` loads one that is not registered.
  This package registers ``simulated`` (:mod:`.simulated`).
- :class:`ManualDevice` (``--manual``): the user moves the device, presses Enter, and types
  the readings (or presses Enter to confirm that the device shows the commanded values).

Failures raise :class:`~spherical_calib.exceptions.DeviceError`; acquisition retries them.
"""

from __future__ import annotations

import importlib.metadata
import math
import re
import sys
from collections.abc import Mapping, Sequence
from typing import IO, Protocol, runtime_checkable

import numpy as np

from spherical_calib.acquisition.commands import (
    CommandTemplate,
    joint_values,
    parse_readings,
    run_command,
)
from spherical_calib.exceptions import DeviceError, InputError

#: The entry-point group of device classes.
DEVICE_GROUP = "spherical_calib.devices"


@runtime_checkable
class Device(Protocol):
    """What acquisition needs of a device."""

    def move_to(self, q: np.ndarray) -> None:
        """Move to the joint command q (J,), rad or m; return when the move is done.

        Raises:
            DeviceError: the move failed.
        """
        ...

    def read_joints(self) -> np.ndarray:
        """The joint readings (J,), rad or m, in the mechanism's joint order.

        Raises:
            DeviceError: no reading.
        """
        ...


class CommandDevice:
    """A device driven by two command templates (see :mod:`.commands`).

    Args:
        move: The ``--move-cmd`` template (joint placeholders).
        read: The ``--read-cmd`` template.
        joint_names: The mechanism's joints.
        is_angle: Per joint, whether it is an angle (rad) or a length (m).
        timeout_s: Longest run of each command, s.
    """

    def __init__(
        self,
        move: CommandTemplate,
        read: CommandTemplate,
        joint_names: Sequence[str],
        is_angle: Sequence[bool],
        timeout_s: float,
    ) -> None:
        self.move = move
        self.read = read
        self.joint_names = tuple(joint_names)
        self.is_angle = tuple(bool(a) for a in is_angle)
        self.timeout_s = float(timeout_s)
        self._last: dict[str, float] = {}

    def move_to(self, q: np.ndarray) -> None:
        self._last = joint_values(self.joint_names, self.is_angle, q)
        run_command(self.move.format(self._last), self.timeout_s, "the move command")

    def read_joints(self) -> np.ndarray:
        # The read template may use the joint placeholders too (the last command).
        text = run_command(self.read.format(self._last), self.timeout_s, "the read command")
        return parse_readings(text, self.joint_names, "the read command")


class ManualDevice:
    """The user is the device: prompts on ``output``, answers on ``input``.

    ``move_to`` shows the command (in degrees or millimetres, and in rad or m) and waits for
    Enter; ``read_joints`` asks for the readings: numbers in rad or m, or with a unit (``12.5
    deg``, ``3 mm``), separated by commas or spaces; an empty answer confirms the commanded
    values as what the device shows. ``q`` stops (as Ctrl-C does: what was taken stays, and
    ``--resume`` continues). The end of the input is a device failure.

    Args:
        joint_names: The mechanism's joints.
        is_angle: Per joint, whether it is an angle.
        input, output: The streams (default stdin and stdout).
    """

    def __init__(
        self,
        joint_names: Sequence[str],
        is_angle: Sequence[bool],
        input: IO[str] | None = None,
        output: IO[str] | None = None,
    ) -> None:
        self.joint_names = tuple(joint_names)
        self.is_angle = tuple(bool(a) for a in is_angle)
        self._in = input
        self._out = output
        self._command: np.ndarray | None = None

    def _ask(self, prompt: str) -> str:
        out = self._out or sys.stdout
        out.write(prompt)
        out.flush()
        line = (self._in or sys.stdin).readline()
        if not line:
            raise DeviceError("--manual: no answer, the input ended")
        answer = line.strip()
        if answer.lower() in ("q", "quit", "stop"):
            raise KeyboardInterrupt
        return answer

    def _show(self, q: np.ndarray) -> str:
        parts = []
        for name, angle, v in zip(self.joint_names, self.is_angle, q, strict=True):
            edge = f"{math.degrees(v):.4f} deg" if angle else f"{v * 1e3:.4f} mm"
            parts.append(f"{name} = {edge} ({v:.6f} {'rad' if angle else 'm'})")
        return ", ".join(parts)

    def move_to(self, q: np.ndarray) -> None:
        self._command = np.asarray(q, float).copy()
        self._ask(f"move the device to {self._show(self._command)}, then press Enter: ")

    def read_joints(self) -> np.ndarray:
        names = " ".join(self.joint_names)
        answer = self._ask(
            f"readings {names} (rad/m, or with deg/mm; Enter: the device shows the command): "
        )
        if not answer:
            if self._command is None:
                raise DeviceError("--manual: no command to confirm yet")
            return self._command.copy()
        return parse_typed_readings(answer, self.joint_names, self.is_angle)


_NUMBER_UNIT = re.compile(r"^([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(deg|°|rad|mm|m)?$")


def parse_typed_readings(
    text: str, joint_names: Sequence[str], is_angle: Sequence[bool]
) -> np.ndarray:
    """Readings typed by a user: numbers (rad or m) separated by commas or spaces, each
    optionally followed by a unit (``deg``, ``°``, ``rad``, ``mm``, ``m``).

    Raises:
        DeviceError: the wrong count, a value that is not a number, a unit that does not fit
            the joint (degrees for a prismatic joint).
    """
    tokens = text.replace(",", " ").split()
    values: list[str] = []
    for tok in tokens:  # a unit on its own belongs to the number before it
        if values and tok.lower() in ("deg", "°", "rad", "mm", "m"):
            values[-1] += tok
        else:
            values.append(tok)
    if len(values) != len(joint_names):
        raise DeviceError(
            f"--manual: {text!r} has {len(values)} values, expected {len(joint_names)} "
            f"({', '.join(joint_names)})"
        )
    q = np.empty(len(values))
    for k, (tok, angle) in enumerate(zip(values, is_angle, strict=True)):
        m = _NUMBER_UNIT.match(tok.lower())
        if m is None:
            raise DeviceError(f"--manual: {tok!r} is not a number (with an optional unit)")
        v, unit = float(m.group(1)), m.group(2)
        if (unit in ("deg", "°", "rad") and not angle) or (unit in ("mm", "m") and angle):
            raise DeviceError(f"--manual: {tok!r}: joint {joint_names[k]} is not in {unit}")
        q[k] = math.radians(v) if unit in ("deg", "°") else v * 1e-3 if unit == "mm" else v
    if not np.all(np.isfinite(q)):
        raise DeviceError(f"--manual: {text!r} holds a value that is not finite")
    return q


def installed_devices() -> dict[str, importlib.metadata.EntryPoint]:
    """The device entry points installed (group ``spherical_calib.devices``), by name."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=DEVICE_GROUP)}


def load_device(name: str, mechanism: object, device_args: Mapping[str, str]) -> Device:
    """Create the device of an entry point (see the module docstring).

    Args:
        name: A name in the group ``spherical_calib.devices``, or ``module:attribute``.
        mechanism: Passed to the class as ``mechanism=``.
        device_args: Further keyword arguments (strings).

    Raises:
        InputError: no such entry point, it cannot be loaded, the class refuses the
            arguments, or the object is not a device.
    """
    found = installed_devices()
    if name in found:
        ep = found[name]
    elif ":" in name:
        ep = importlib.metadata.EntryPoint(name=name, value=name, group=DEVICE_GROUP)
    else:
        have = ", ".join(sorted(found)) or "none"
        raise InputError(
            f"--device {name}: no such device in the entry-point group {DEVICE_GROUP} "
            f"(installed: {have}; or give module:attribute)"
        )
    try:
        factory = ep.load()
    except (ImportError, AttributeError) as exc:
        raise InputError(f"--device {name}: cannot load {ep.value} ({exc})") from None
    try:
        device = factory(mechanism=mechanism, **dict(device_args))
    except (TypeError, ValueError) as exc:  # the user's --device-arg values
        raise InputError(f"--device {name}: cannot create the device ({exc})") from None
    if not isinstance(device, Device):
        raise InputError(
            f"--device {name}: {ep.value} gave a {type(device).__name__}, which has no "
            f"move_to(q) and read_joints()"
        )
    return device
