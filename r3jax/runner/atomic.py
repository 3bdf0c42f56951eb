"""Atomic file writes: a temporary file in the same directory, then a rename.

A crash or Ctrl-C leaves either the old file or the new one, never half of
one; a write that fails (a full disk) removes its temporary file.
"""

import os
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    """The process's umask, read without changing it where Linux allows."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    # Elsewhere it can only be read by setting it: briefly to the strictest
    # mask, so that a file another thread creates meanwhile is never looser.
    with _UMASK_LOCK:
        mask = os.umask(0o777)
        os.umask(mask)
    return mask


def atomic_write(
    path: Path, write: Callable, binary: bool = True, mode: int | None = None
) -> None:
    """Write ``path`` through ``write(file)`` on a temporary file, then rename.

    The file gets the mode any tool's new file gets, ``0o666 & ~umask``
    (``tempfile.mkstemp`` alone would leave it ``0o600``), or exactly ``mode``
    when given, whatever the umask (the program store's ``0o600``). On any
    error the temporary file is removed, and an ``OSError`` (a full disk, a
    failing device) names ``path`` as its ``filename``, not the temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask() if mode is None else mode)
        with os.fdopen(fd, "wb" if binary else "w") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(error, OSError):
            error.filename, error.filename2 = str(path), None
        raise
