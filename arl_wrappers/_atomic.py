"""Atomic file writes: a temp file in the target's folder, fsync, then rename over it.

A write that fails midway (disk full, a file-size limit, an exception in the caller)
leaves the previous file untouched and no temp file behind.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from arl_wrappers.errors import StoreError

__all__ = ["atomic_open", "atomic_write", "default_permissions", "fsync_folder"]


def check_folder(path: Path, name: str, writable: bool = True) -> None:
    """Refuse, naming ``name``, a file ``path`` in a missing (or, with ``writable``,
    read-only) folder, or one that names a folder."""
    folder = path.parent
    if not folder.is_dir():
        raise StoreError(f"{name}: folder {str(folder)!r} does not exist")
    if path.is_dir():
        raise StoreError(f"{name}: {str(path)!r} is a folder, expected a file path")
    if writable and not os.access(folder, os.W_OK | os.X_OK):
        raise StoreError(f"{name}: folder {str(folder)!r} is not writable")


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike[str],
    mode: str = "w",
    name: str = "path",
    **kwargs: Any,
) -> Iterator[IO[Any]]:
    """Open a temp file beside ``path`` for writing; on success it replaces ``path``.

    Args:
        path: the file to (over)write.
        mode: ``"w"`` (text) or ``"wb"`` (binary).
        name: the argument name used in error messages.
        **kwargs: passed to :func:`open` (``newline``, ``encoding``).

    Raises:
        StoreError: the folder is missing or not writable, or the write failed
            (the previous file, if any, is left as it was).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb', got {mode!r}")
    target = Path(path)
    check_folder(target, name)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise StoreError(f"{name}: cannot write {str(target)!r}: {exc}") from exc
    try:
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        default_permissions(tmp)
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise StoreError(f"{name}: cannot write {str(target)!r}: {exc}") from exc
        raise
    fsync_folder(target.parent)


def default_permissions(path: str | os.PathLike[str]) -> None:
    """Give ``path`` the permissions a plain ``open()`` would (``mkstemp`` creates 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def fsync_folder(folder: str | os.PathLike[str]) -> None:
    """fsync ``folder``, making a rename into it durable (best effort: some file
    systems refuse to open or sync a folder)."""
    with contextlib.suppress(OSError):
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def atomic_write(
    path: str | os.PathLike[str],
    writer: Callable[[IO[Any]], Any],
    binary: bool = False,
    name: str = "path",
    **kwargs: Any,
) -> None:
    """Call ``writer(fh)`` on a temp file and atomically move it to ``path``.

    ``writer`` may be e.g. ``lambda fh: torch.save(state, fh)`` or
    ``lambda fh: fig.savefig(fh, format="png")``.
    """
    with atomic_open(path, "wb" if binary else "w", name=name, **kwargs) as fh:
        writer(fh)
