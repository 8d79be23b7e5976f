"""The one exception type for bad input.

Every problem with what a user hands us (a file, a row, an image, a joint value) is raised as
:class:`InputError`, which carries where the problem is. The command line maps it to a single
line on stderr and exit status 2; library users can catch it and read its fields.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class InputError(Exception):
    """Bad input, with the context needed to find and fix it.

    Attributes:
        message: What is wrong, in one sentence.
        file: The file concerned, if any.
        row: The 1-based data row (header excluded) concerned, if any.
        image: The image concerned, if any.
    """

    message: str
    file: str | None = None
    row: int | None = None
    image: str | None = None

    def __post_init__(self) -> None:
        super().__init__(str(self))

    def __str__(self) -> str:
        where = []
        if self.file is not None:
            where.append(str(self.file))
        if self.row is not None:
            where.append(f"row {self.row}")
        if self.image is not None:
            where.append(f"image {self.image}")
        prefix = ", ".join(where)
        return f"{prefix}: {self.message}" if prefix else self.message


class ConvergenceError(RuntimeError):
    """A numerical solve (loop closure, inverse kinematics, optimisation) did not converge."""


class KinematicsError(ValueError):
    """A joint configuration or direction the mechanism cannot take.

    Attributes:
        kind: One of ``"unreachable"`` (the loop cannot be assembled / the direction is not on
            the assembly branch), ``"singular"`` (at or too near a singularity),
            ``"out_of_limits"`` (outside the geometry's joint limits) or ``"no_convergence"``.
        indices: Flat indices (into the batch) of the offending poses, in increasing order.
    """

    def __init__(self, kind: str, message: str, indices=()) -> None:
        super().__init__(message)
        self.kind = kind
        self.indices = tuple(int(i) for i in indices)


class DeviceError(RuntimeError):
    """A device or camera operation failed: a command's non-zero exit status or its timeout, a
    reading that cannot be parsed, no frame from a camera, a picture of the wrong size.

    Acquisition retries the operation (``--retries``); one that still fails ends the run with
    exit status 2 (SPEC §8), its message naming the operation and the cause.
    """
