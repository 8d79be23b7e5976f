"""Output files: check every path before any work, write every file atomically (SPEC §3).

Two rules hold for every command:

- **Check first.** Before a command reads its data or computes anything, it checks all the
  paths it will write (:func:`check_output_path` for files, :func:`check_output_dir` for output
  folders, :func:`check_outputs` for a command's whole set): the folder exists and is writable,
  the path is not a folder, no two outputs are the same file and no output is one of the
  command's inputs. A bad path is an :class:`~spherical_calib.exceptions.InputError` (exit
  status 2) before a minute of work is lost.
- **Never half-written.** A file is written to a temporary file in the same folder, flushed and
  fsync'ed, then moved over the target with ``os.replace`` (atomic on POSIX and Windows when
  both are on one file system, which the same folder guarantees). On any failure the temporary
  file is removed and an existing target is left exactly as it was. :class:`StagedOutputs`
  extends this to several files: all are written to temporary files first and moved into place
  only when every one of them has been written, so a failure while building the second file
  (say the HTML report) leaves the first (result.json) untouched too.

A new file gets the usual permissions (0o666 less the umask); a replaced file keeps its own.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

from spherical_calib.exceptions import InputError

#: Longest base name kept in a temporary file's name (file systems allow 255 bytes).
_MAX_TMP_STEM = 100


def _describe(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def check_output_path(path: str | os.PathLike, what: str = "output") -> Path:
    """Check that a file can be written at ``path``, before any work is done.

    Args:
        path: The file to write (it may exist; it is then replaced).
        what: What the file is, for the message (e.g. ``"the result"``, ``"the report"``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        InputError: (naming ``path``) the path is empty, is a folder, its folder does not exist
            or is not a folder, or the folder or an existing file is not writable.
    """
    if os.fspath(path) == "":
        raise InputError(f"cannot write {what}: empty file name")
    p = Path(path)
    parent = p.parent
    if p.is_dir():
        raise InputError(f"cannot write {what}: is a folder, expected a file name", str(p))
    if not parent.exists():
        raise InputError(f"cannot write {what}: output folder does not exist ({parent})", str(p))
    if not parent.is_dir():
        raise InputError(f"cannot write {what}: {parent} is not a folder", str(p))
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"cannot write {what}: output folder {parent} is not writable", str(p))
    if p.exists() and not os.access(p, os.W_OK):
        raise InputError(f"cannot write {what}: the existing file is read-only", str(p))
    return p


def check_output_dir(path: str | os.PathLike, what: str = "the output folder") -> Path:
    """Check that an output folder can be used (or created, with its missing parents).

    Raises:
        InputError: (naming ``path``) the path is a file, or the folder (or, when it does not
            exist yet, its nearest existing ancestor) is not a writable folder.
    """
    if os.fspath(path) == "":
        raise InputError(f"cannot write {what}: empty folder name")
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise InputError(f"cannot write {what}: exists and is not a folder", str(p))
        if not os.access(p, os.W_OK | os.X_OK):
            raise InputError(f"cannot write {what}: folder is not writable", str(p))
        return p
    ancestor = p.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"cannot write {what}: {ancestor} is not a folder", str(p))
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"cannot create {what}: {ancestor} is not writable", str(p))
    return p


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def check_outputs(
    outputs: Iterable[tuple[str | os.PathLike | None, str]],
    inputs: Sequence[str | os.PathLike] = (),
) -> list[Path]:
    """Check a command's output files together (see :func:`check_output_path`).

    Args:
        outputs: (path, what) pairs; a None path (an output not asked for) is skipped.
        inputs: Files the command reads; no output may be one of them.

    Returns:
        The checked paths, in the given order (None entries dropped).

    Raises:
        InputError: a path that cannot be written, two outputs naming the same file, or an
            output that would overwrite an input.
    """
    checked: list[tuple[Path, str]] = []
    for path, what in outputs:
        if path is None:
            continue
        p = check_output_path(path, what)
        for q, other in checked:
            if _same_file(p, q):
                raise InputError(f"{what} and {other} would be the same file", str(p))
        for src in inputs:
            if Path(src).exists() and _same_file(p, Path(src)):
                raise InputError(f"{what} would overwrite an input file", str(p))
        checked.append((p, what))
    return [p for p, _ in checked]


def _open_temp(target: Path, what: str) -> tuple[str, int]:
    """Create a new temporary file beside ``target``: (its path, an open descriptor)."""
    stem = target.name[:_MAX_TMP_STEM]
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = os.path.join(target.parent, f".{stem}.{secrets.token_hex(4)}.tmp")
        try:
            return tmp, os.open(tmp, flags, 0o666)
        except FileExistsError:
            continue
        except OSError as exc:
            check_output_path(target, what)  # the clearer message when the folder is the cause
            raise InputError(f"cannot write {what} ({_describe(exc)})", str(target)) from None
    raise InputError(f"cannot write {what} (no free temporary name)", str(target))


def _remove(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


class StagedOutputs:
    """Several output files written as one: nothing is moved into place until all are written.

    Use as a context manager::

        with StagedOutputs() as out:
            with out.open("result.json", "the result") as f:
                json.dump(data, f)
            out.write_text("report.html", build_report(data), "the report")
        # both files are in place here; after an exception in the block, neither was touched

    Each file goes to a temporary file in its own folder; on leaving the block without an
    exception they are moved over their targets with ``os.replace`` in the order they were
    staged. On an exception every temporary file is removed and no target is changed.
    (Should a move itself fail, e.g. the disk is removed, the files already moved stay.)
    """

    def __init__(self) -> None:
        self._staged: list[tuple[str, Path, str]] = []
        self._done = False

    def __enter__(self) -> StagedOutputs:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()

    @contextlib.contextmanager
    def open(
        self,
        path: str | os.PathLike,
        what: str = "output",
        mode: str = "w",
        *,
        encoding: str | None = "utf-8",
        newline: str | None = None,
    ) -> Iterator[IO[Any]]:
        """A file object writing ``path``'s temporary file (``mode`` "w" or "wb")."""
        if mode not in ("w", "wb"):
            raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
        if self._done:
            raise RuntimeError("these outputs were already committed or discarded")
        target = Path(path)
        tmp, fd = _open_temp(target, what)
        try:
            kwargs = {} if mode == "wb" else {"encoding": encoding, "newline": newline}
            with os.fdopen(fd, mode, **kwargs) as f:
                yield f
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            _remove(tmp)
            raise InputError(f"cannot write {what} ({_describe(exc)})", str(target)) from None
        except BaseException:
            _remove(tmp)
            raise
        self._staged.append((tmp, target, what))

    def write_text(self, path: str | os.PathLike, text: str, what: str = "output") -> None:
        """Stage a text file (UTF-8, newlines as given)."""
        with self.open(path, what, newline="") as f:
            f.write(text)

    def write_bytes(self, path: str | os.PathLike, data: bytes, what: str = "output") -> None:
        """Stage a binary file."""
        with self.open(path, what, "wb") as f:
            f.write(data)

    def commit(self) -> list[Path]:
        """Move every staged file into place (in staging order); returns the targets."""
        if self._done:
            return [t for _, t, _ in self._staged]
        self._done = True
        try:
            for k, (tmp, target, what) in enumerate(self._staged):
                try:
                    if target.exists():
                        os.chmod(tmp, stat.S_IMODE(target.stat().st_mode))
                    os.replace(tmp, target)
                except OSError as exc:
                    for rest, _, _ in self._staged[k:]:
                        _remove(rest)
                    raise InputError(
                        f"cannot write {what} ({_describe(exc)})", str(target)
                    ) from None
        except BaseException:
            self._remove_all()
            raise
        return [t for _, t, _ in self._staged]

    def discard(self) -> None:
        """Remove every staged temporary file; no target is changed."""
        self._done = True
        self._remove_all()

    def _remove_all(self) -> None:
        for tmp, _, _ in self._staged:
            _remove(tmp)


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike,
    what: str = "output",
    mode: str = "w",
    *,
    encoding: str | None = "utf-8",
    newline: str | None = None,
) -> Iterator[IO[Any]]:
    """Write one file atomically: a file object whose content replaces ``path`` on success.

    On an exception inside the block the temporary file is removed and ``path`` is left as it
    was. An OSError while writing (disk full, permissions) becomes an InputError naming
    ``path``; any other exception is re-raised unchanged.
    """
    with StagedOutputs() as out:
        with out.open(path, what, mode, encoding=encoding, newline=newline) as f:
            yield f


def write_text_atomic(path: str | os.PathLike, text: str, what: str = "output") -> Path:
    """Write a text file (UTF-8) atomically; returns the path."""
    with atomic_open(path, what, newline="") as f:
        f.write(text)
    return Path(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, what: str = "output") -> Path:
    """Write a binary file atomically; returns the path."""
    with atomic_open(path, what, "wb") as f:
        f.write(data)
    return Path(path)


__all__ = [
    "StagedOutputs",
    "atomic_open",
    "check_output_dir",
    "check_output_path",
    "check_outputs",
    "write_bytes_atomic",
    "write_text_atomic",
]
