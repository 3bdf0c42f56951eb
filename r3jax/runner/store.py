"""The run directory: atomic files, finished cells, and resumption.

Layout of ``runs/<name>/``::

    config.yaml        the resolved config (every key, defaults included)
    cells/M5.npz       raw arrays of one finished cell, its timings and digest
    arrays.npz         all cells' arrays, keys "<cell>/<name>" (e.g. "M5/nu")
    curves.csv         the same in long format: a row per point, M, scenario,
                       trial and iteration (or nu)
    summary.json       means, standard errors and timings; written last
    *.png              one figure per panel
    .lock              flock-ed by the run that has the directory open

Every file is written to a temporary name in the same directory and then
renamed, so a crash or Ctrl-C leaves either the old file or the new one, never
half of one. A run is complete exactly when ``summary.json`` exists. Rerunning
the same config into the same directory skips the cells in ``cells/``; a
different config there is refused unless ``--force`` is given, which starts the
directory afresh (removing its results and, in a run directory, its PNGs).

Each cell file carries a SHA-256 digest of its arrays (names, dtypes, shapes
and bytes); a cell is reused only if it reads back whole and matches its
digest, and any other cell file (truncated, empty, edited, from an older
r3jax) is an error naming the file, never silently merged.
"""

import hashlib
import io
import json
import os
import shutil
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from r3jax.runner import safe_yaml
from r3jax.runner.lock import DirectoryLock, LockHeld

#: The lock file of a run directory (see :mod:`r3jax.runner.lock`).
LOCK_NAME = ".lock"


class RunDirectoryError(RuntimeError):
    """The run directory cannot be used as asked (the message says why)."""


def check_run_path(path: Path) -> None:
    """Refuse, touching nothing, a ``--out`` that cannot become a run directory.

    ``path`` must be a directory, or not exist below a directory; that
    directory (the nearest existing one) must be writable.

    Raises:
      RunDirectoryError: naming ``--out`` and what is wrong.
    """
    path = Path(path)
    where = f"--out {path}"
    try:
        existing = path
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if not existing.is_dir():
            if existing == path:
                raise RunDirectoryError(f"{where}: is a file, not a directory")
            raise RunDirectoryError(f"{where}: {existing} is a file, not a directory")
    except OSError as error:
        raise RunDirectoryError(f"{where}: {error.strerror or error}") from None
    if not os.access(existing, os.W_OK | os.X_OK):
        raise RunDirectoryError(f"{where}: {existing} is not writable")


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


def atomic_write(path: Path, write: Callable, binary: bool = True) -> None:
    """Write ``path`` through ``write(file)`` on a temporary file, then rename.

    The file gets the mode any tool's new file gets, ``0o666 & ~umask``
    (``tempfile.mkstemp`` alone would leave it ``0o600``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb" if binary else "w") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def array_digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes, by name."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        header = json.dumps([name, array.dtype.str, list(array.shape)])
        digest.update(header.encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


class RunDirectory:
    """A run directory bound to one resolved config, locked while open.

    Creating one takes an exclusive lock on ``<path>/.lock`` (refused at once,
    naming the holder's pid, while another run holds it) before it deletes or
    writes anything; :meth:`close`, leaving a ``with`` block, or the end of
    the process releases it.
    """

    def __init__(self, path: Path, config: dict, force: bool = False):
        self.path = Path(path)
        self.config = config
        self.cells_dir = self.path / "cells"
        self._lock = DirectoryLock(self.path / LOCK_NAME)
        try:
            self._open(force)
        except OSError as error:
            raise RunDirectoryError(
                f"{self.path}: cannot use the run directory ({error.strerror or error})"
            ) from None

    def _open(self, force: bool) -> None:
        existing = self.path / "config.yaml"
        if (
            not force
            and not existing.exists()
            and self.path.exists()
            and any(child.name != LOCK_NAME for child in self.path.iterdir())
        ):
            raise RunDirectoryError(
                f"{self.path} exists and is not an r3jax run directory; pass --force "
                "to use it anyway, or choose another --out"
            )
        self.path.mkdir(parents=True, exist_ok=True)
        try:
            self._lock.acquire()
        except LockHeld as error:
            raise RunDirectoryError(
                f"{self.path}: {error}; wait for it to finish, or choose another --out"
            ) from None
        try:
            self._start(force, existing)
        except BaseException:
            self._lock.release()
            raise

    def _start(self, force: bool, existing: Path) -> None:
        config = self.config
        if force:
            if existing.exists():  # a run directory: its plots are the runner's
                for png in self.path.glob("*.png"):
                    png.unlink(missing_ok=True)
            for child in ("summary.json", "arrays.npz"):
                (self.path / child).unlink(missing_ok=True)
            shutil.rmtree(self.cells_dir, ignore_errors=True)
        elif existing.exists():
            previous = self._previous_config(existing)
            if previous != config:
                changed = sorted(
                    key
                    for key in set(previous or {}) | set(config)
                    if (previous or {}).get(key) != config.get(key)
                )
                raise RunDirectoryError(
                    f"{self.path} holds a run of a different config (keys differ: "
                    f"{', '.join(changed)}); pass --force to start it afresh, or "
                    "choose another --out"
                )
        text = yaml.safe_dump(config, sort_keys=False)
        atomic_write(existing, lambda f: f.write(text), binary=False)

    def _previous_config(self, existing: Path) -> dict:
        try:
            previous = safe_yaml.load(safe_yaml.read_text(existing))
        except (safe_yaml.TextFileError, yaml.YAMLError):
            previous = None
        if not isinstance(previous, dict):
            raise RunDirectoryError(
                f"{existing} is not a readable r3jax config; pass --force to "
                "start the run directory afresh, or choose another --out"
            )
        return previous

    def close(self) -> None:
        """Release the directory's lock (the process's exit releases it too)."""
        self._lock.release()

    def __enter__(self) -> "RunDirectory":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def cell_path(self, name: str) -> Path:
        return self.cells_dir / f"{name}.npz"

    def has_cell(self, name: str) -> bool:
        return self.cell_path(name).exists()

    def save_cell(self, name: str, arrays: dict, compile_s: float, run_s: float):
        payload = dict(
            arrays,
            _compile_seconds=np.float64(compile_s),
            _run_seconds=np.float64(run_s),
        )
        payload["_digest"] = np.asarray(array_digest(payload))
        data = _npz_bytes(payload)
        atomic_write(self.cell_path(name), lambda f: f.write(data))

    def load_cell(self, name: str) -> tuple[dict[str, np.ndarray], float, float]:
        """A finished cell's arrays and timings, verified against its digest.

        Raises:
          RunDirectoryError: the file cannot be read whole, lacks a key, or
            does not match its digest; the message names it and says how to
            recompute it.
        """
        path = self.cell_path(name)

        def corrupt(why):
            return RunDirectoryError(
                f"{path} is corrupt ({why}); rerun with --force to recompute "
                "every cell, or delete the file to recompute this one"
            )

        try:
            with np.load(path) as stored:
                payload = {key: stored[key] for key in stored.files}
        except Exception as error:  # noqa: BLE001  (truncated, empty, not npz...)
            raise corrupt(f"cannot be read: {type(error).__name__}") from None
        missing = {"_digest", "_compile_seconds", "_run_seconds"} - set(payload)
        if missing:
            raise corrupt(f"no {', '.join(sorted(missing))}")
        digest = payload.pop("_digest")
        if digest.shape != () or str(digest) != array_digest(payload):
            raise corrupt("its arrays do not match its digest")
        arrays = {k: v for k, v in payload.items() if not k.startswith("_")}
        if not arrays:
            raise corrupt("no arrays")
        return (
            arrays,
            float(payload["_compile_seconds"]),
            float(payload["_run_seconds"]),
        )

    def finish(
        self,
        cells: dict[str, dict[str, np.ndarray]],
        summary: dict,
        write_plots: Callable[[Path], list[Path]],
        curves_csv: str = "",
    ) -> list[Path]:
        """Write ``arrays.npz``, ``curves.csv``, the plots and, last,
        ``summary.json``."""
        flat = {
            f"{cell}/{key}": value
            for cell, arrays in cells.items()
            for key, value in arrays.items()
        }
        data = _npz_bytes(flat)
        atomic_write(self.path / "arrays.npz", lambda f: f.write(data))
        if curves_csv:
            atomic_write(
                self.path / "curves.csv", lambda f: f.write(curves_csv), binary=False
            )
        pngs = write_plots(self.path)
        text = json.dumps(summary, indent=1)
        atomic_write(self.path / "summary.json", lambda f: f.write(text), binary=False)
        return pngs
