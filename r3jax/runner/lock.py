"""An exclusive, non-blocking lock on a run directory.

Two ``r3jax run`` processes writing one run directory would both compute
every cell and overwrite each other's files. :class:`DirectoryLock` takes
``flock(LOCK_EX | LOCK_NB)`` on a lock file (``<run>/.lock``) and writes the
holder's pid into it, so that a second run refuses at once and can say who
holds the directory. The kernel drops a ``flock`` when its file is closed,
which happens however the process ends (``SIGKILL`` included): a killed run
leaves no stale lock, only the file with its last holder's pid.

A ``flock`` belongs to an open file, not to a process, so a second lock on the
same directory is refused within one process too (two ``RunDirectory`` objects
at once). POSIX only (``fcntl``); on file systems without ``flock`` (some
network mounts) the lock may not exclude other hosts.
"""

import fcntl
import os
from pathlib import Path


class LockHeld(RuntimeError):
    """Another open file holds the lock; ``pid`` is its holder's, if known."""

    def __init__(self, path: Path, pid: int | None):
        self.path, self.pid = path, pid
        holder = f"pid {pid}" if pid is not None else "pid unknown"
        super().__init__(f"another run ({holder}) holds {path}")


class DirectoryLock:
    """``flock`` on ``path``; :meth:`acquire`, then :meth:`release` (or exit)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock or raise :class:`LockHeld` at once (never waits)."""
        if self._fd is not None:
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
                pid = int(text) if text.isdigit() else None
                raise LockHeld(self.path, pid) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    def release(self) -> None:
        """Drop the lock (closing the file drops the ``flock``)."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def __enter__(self) -> "DirectoryLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
