"""Atomic file writes: a reader sees the old file or the whole new one, never a half-written one.

The data goes to a temp file in the target's own directory (so ``os.replace`` is a rename on one
file system, which POSIX makes atomic), is flushed and fsynced before the rename (otherwise a crash
soon after can leave the new name pointing at an empty or truncated file on ext4/xfs), gets its
final permissions, and replaces the target. On any failure the temp file is removed and the
target is left as it was.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


def write_atomic(path: Path, data: bytes | str, *, mode: int = 0o644) -> None:
    """Write ``data`` (``str`` as UTF-8) to ``path`` atomically, with permissions ``mode``.

    The parent directory must exist: creating it is the caller's decision, and a missing one
    raises ``FileNotFoundError`` with nothing written.
    """
    payload = data.encode("utf-8") if isinstance(data, str) else data
    with open_atomic(path, mode=mode) as fh:
        fh.write(payload)


@contextmanager
def open_atomic(path: Path, *, mode: int = 0o644) -> Iterator[BinaryIO]:
    """Like :func:`write_atomic`, for writers that stream: yields a binary file to write into.

    The target is replaced only when the ``with`` block ends without an exception.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
            # mkstemp creates the file 0600; the files written here are meant to be read by others.
            os.fchmod(fh.fileno(), mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)


def _fsync_directory(directory: Path) -> None:
    # The rename itself lives in the directory; without this a crash can bring back the old name.
    flags = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0)
    try:
        dir_fd = os.open(directory, flags)
    except OSError:  # platforms (Windows) where a directory cannot be opened for fsync
        return
    try:
        os.fsync(dir_fd)
    except OSError:  # some file systems refuse fsync on a directory; the file itself is synced
        pass
    finally:
        os.close(dir_fd)
