"""The program store's files: their record format and the checks on reading.

:mod:`r3jax.runner.programs` decides what to store and under which key; this
module holds how a file is written and what makes it usable:

* every file is a record (:func:`record`) of the kind and key it was stored
  under and a SHA-256 of its contents, and is used only if both match the key
  it is looked up by (:func:`parse_record`): a file that is truncated,
  edited, renamed or swapped with another is not used;
* the directory must be this user's and writable by nobody else, and so must
  each file (:func:`untrusted`); the directory is created ``0o700`` and the
  files ``0o600``, whatever the umask. Only regular files are read, opened
  relative to the checked directory's descriptor, without following a
  symbolic link and without blocking (a FIFO in a file's place).

A file that fails a check is removed (:meth:`StoreDirectory.refuse`), with
one warning of one line saying what was wrong and what is done instead.
"""

import contextlib
import errno
import hashlib
import json
import os
import re
import stat
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

from r3jax._importing import described
from r3jax.runner.atomic import atomic_write

#: The first line of every record; a new layout gets a new one.
MAGIC = b"r3jax program store 1\n"
#: A store key: a SHA-256, in hex.
KEY = re.compile(r"[0-9a-f]{64}")


class StoredFileError(Exception):
    """A stored file that must not be used; the message says why."""


def warn(message: str) -> None:
    """The store's warning: one line, a ``RuntimeWarning``."""
    warnings.warn(f"r3jax program cache: {message}", RuntimeWarning, stacklevel=4)


class Record(NamedTuple):
    """A stored file's contents, checked (:func:`parse_record`)."""

    meta: dict  # what the file says about its payload (JSON data)
    payload: bytes
    digest: str  # SHA-256 of the header line and the payload


def record(kind: str, key: str, meta: dict, payload: bytes) -> tuple[bytes, str]:
    """``(file contents, digest)`` of a record: a magic line, a header line
    (canonical JSON of ``kind``, the ``key`` it is stored under and
    ``meta``), the SHA-256 of the header line and the payload, the payload."""
    fields = {"kind": kind, "key": key, "meta": meta}
    header = json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()
    digest = hashlib.sha256(header + b"\n" + payload).hexdigest()
    return MAGIC + header + b"\n" + digest.encode() + b"\n" + payload, digest


def parse_record(data: bytes, kind: str, key: str) -> Record:
    """The record in ``data``, if it is a ``kind`` stored under ``key``.

    Raises:
      StoredFileError: saying what is wrong.
    """
    if not data.startswith(MAGIC):
        raise StoredFileError("is not a record of this release's program store")
    header, _, rest = data[len(MAGIC) :].partition(b"\n")
    digest, newline, payload = rest.partition(b"\n")
    if not newline:
        raise StoredFileError("is truncated")
    computed = hashlib.sha256(header + b"\n" + payload).hexdigest()
    if digest != computed.encode():
        raise StoredFileError("does not match its SHA-256 (truncated or edited)")
    fields = json.loads(header)
    stored_as = (fields.get("kind"), fields.get("key"))
    if stored_as != (kind, key):
        raise StoredFileError(
            f"was stored as {stored_as[0]} {str(stored_as[1])[:16]}..., not as "
            "the file it is (renamed, or swapped with another)"
        )
    return Record(fields.get("meta", {}), payload, computed)


def untrusted(info: os.stat_result) -> str | None:
    """What makes a file or directory writable by another user, or None."""
    if info.st_uid != os.geteuid():
        return f"belongs to another user (uid {info.st_uid})"
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"is writable by other users (mode {stat.S_IMODE(info.st_mode):o})"
    return None


class StoreDirectory:
    """The store's directory, opened for one program's look-ups.

    Files are opened relative to the directory's descriptor (``fd``), so
    that the directory that was checked is the one read, even if another is
    renamed into its place meanwhile.
    """

    def __init__(self, path: Path, fd: int):
        self.path, self.fd = path, fd

    def read(self, name: str, kind: str, key: str) -> Record | None:
        """The ``kind`` record stored as ``name`` under ``key``; ``None`` when
        there is no such file.

        Raises:
          StoredFileError: for anything but this user's regular file, writable
            by nobody else, that holds such a record.
        """
        flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            fd = os.open(name, flags, dir_fd=self.fd)
        except FileNotFoundError:
            return None
        except OSError as error:
            if error.errno == errno.ELOOP:
                raise StoredFileError("is a symbolic link") from None
            raise StoredFileError(f"cannot be opened ({error.strerror})") from None
        try:
            info = os.fstat(fd)
            if not stat.S_ISREG(info.st_mode):
                raise StoredFileError("is not a regular file")
            problem = untrusted(info)
            if problem:
                raise StoredFileError(problem)
            with open(fd, "rb", closefd=False) as handle:
                data = handle.read()
        finally:
            os.close(fd)
        return parse_record(data, kind, key)

    def write(self, name: str, kind: str, key: str, meta: dict, payload: bytes):
        """Store a record as ``name`` (``0o600``); returns its digest."""
        data, digest = record(kind, key, meta, payload)
        atomic_write(self.path / name, lambda f: f.write(data), mode=0o600)
        return digest

    def remove(self, name: str) -> None:
        """Remove ``name`` if it can be (an empty directory too), so that a
        file refused once is not refused, and warned about, at every run."""
        with contextlib.suppress(OSError):
            try:
                os.unlink(name, dir_fd=self.fd)
            except IsADirectoryError:
                os.rmdir(name, dir_fd=self.fd)

    def refuse(self, name: str, error: Exception, instead: str) -> None:
        """Warn that ``name`` is not used, and why, and remove it."""
        if not isinstance(error, StoredFileError):
            error = f"cannot be loaded ({described(error)})"
        warn(f"{name} {error}; {instead}")
        self.remove(name)


@contextlib.contextmanager
def opened(
    directory: Path, refused: Callable[[str], None]
) -> Iterator[StoreDirectory | None]:
    """``directory``, created ``0o700`` if need be, opened; or ``None``,
    after ``refused(problem)``, when it cannot be opened or another user could
    write to it."""
    try:
        make_private_directory(directory)
        flags = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
        fd = os.open(directory, flags)
    except OSError as error:
        refused(f"cannot be opened ({error.strerror or error})")
        yield None
        return
    try:
        problem = untrusted(os.fstat(fd))
        if problem:
            refused(problem)
            yield None
        else:
            yield StoreDirectory(directory, fd)
    finally:
        os.close(fd)


def make_private_directory(path: Path) -> None:
    """Create ``path`` with mode ``0o700`` unless it exists (its parents as
    any directory)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        return
    os.chmod(path, 0o700)  # mkdir's mode is masked by the umask
