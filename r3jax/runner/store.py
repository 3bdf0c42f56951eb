"""The run directory: atomic files, finished cells, and resumption.

Layout of ``runs/<name>/``::

    config.yaml        the resolved config (every key, defaults included), under
                       a comment with r3jax's version and the code digest
    r3jax-run.json     the manifest: r3jax's version, the code identity (one
                       digest, and one per source file) and every file r3jax
                       wrote here
    cells/M5.npz       raw arrays of one finished cell, its timings and digest
    arrays.npz         all cells' arrays, keys "<cell>/<name>" (e.g. "M5/nu")
    curves.csv         the same in long format: a row per point, M, scenario,
                       trial and iteration (or nu)
    metrics.jsonl      an iterated run's learning curves, a JSON line per point,
                       M, scenario and iteration, appended as chunks finish
                       (:mod:`r3jax.runner.metrics`)
    summary.json       means, standard errors, timings, version and code digest;
                       written last
    *.png              one figure per panel
    .lock              flock-ed by the run that has the directory open

Every file is written to a temporary name in the same directory and then
renamed, so a crash or Ctrl-C leaves either the old file or the new one, never
half of one (:mod:`r3jax.runner.atomic`); a write that fails (a full disk)
removes its temporary file and is a one-line :class:`RunDirectoryError`
naming the file. A run is complete exactly when ``summary.json`` exists.

The manifest (:mod:`r3jax.runner.manifest`) makes the directory r3jax's: a
directory is used only if it has one, or is new or empty (but for a
``.lock``). Each file is listed there before it is first written, so
``--force`` removes exactly the files r3jax wrote (and their temporary files)
and nothing else, and a directory that holds files but no manifest is never
written into, ``--force`` or not.

Rerunning the same config with the same code into the directory skips the
cells in ``cells/``; a different config, or a different code identity
(:mod:`r3jax.runner.provenance`: r3jax's sources and models, the user's task
and feature-map modules), is refused, naming the keys or the first changed
file, unless ``--force`` is given, which starts the directory afresh.

Each cell file carries a SHA-256 digest of its arrays (names, dtypes, shapes
and bytes) and of what it was computed for: the cell's name, the resolved
config's hash, the seed and the code digest. A cell is reused only if it reads
back whole, matches its digest and was computed for this cell of this run; any
other cell file (truncated, empty, edited, from an older r3jax, copied from
another run or renamed) is an error naming the file, never silently merged
(:mod:`r3jax.runner.cell_files`).
"""

import hashlib
import json
import os
import threading
from collections.abc import Callable, Iterable
from glob import escape
from pathlib import Path

import numpy as np
import yaml

from r3jax.runner import safe_yaml
from r3jax.runner.atomic import atomic_write
from r3jax.runner.cell_files import (
    CellFileError,
    array_digest,
    cell_bytes,
    npz_bytes,
    read_cell,
)
from r3jax.runner.lock import DirectoryLock, LockHeld, LockUnusable
from r3jax.runner.manifest import (
    LOCK_NAME,
    MANIFEST_FORMAT,
    MANIFEST_MAX_BYTES,
    MANIFEST_NAME,
    manifest_bytes,
    parse_manifest,
)
from r3jax.runner.provenance import CodeIdentity, changed_files, code_identity

# Importable from here as before: the run directory's files and layout.
__all__ = [
    "LOCK_NAME",
    "MANIFEST_FORMAT",
    "MANIFEST_MAX_BYTES",
    "MANIFEST_NAME",
    "RunDirectory",
    "RunDirectoryError",
    "array_digest",
    "atomic_write",
    "check_run_path",
    "config_digest",
]


class RunDirectoryError(RuntimeError):
    """The run directory cannot be used as asked (the message says why)."""


def check_run_path(path: Path, option: str = "--out") -> None:
    """Refuse, touching nothing, a ``--out`` (or another ``option``'s
    directory) that cannot become a run directory.

    ``path`` must be a directory, or not exist below a directory; that
    directory (the nearest existing one) must be writable.

    Raises:
      RunDirectoryError: naming ``option`` and what is wrong.
    """
    if "\x00" in str(path):  # no system call takes it: Python raises ValueError
        raise RunDirectoryError(
            f"{option} {str(path)!r}: a path cannot hold a NUL byte"
        )
    path = Path(path)
    where = f"{option} {path}"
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


def config_digest(config: dict) -> str:
    """SHA-256 of a resolved config as canonical JSON (sorted keys)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _write_failed(path: Path | str, error: OSError) -> RunDirectoryError:
    return RunDirectoryError(
        f"{path}: cannot write it ({error.strerror or error}); the finished "
        "cells are kept: rerun to resume"
    )


class RunDirectory:
    """A run directory bound to one resolved config and code, locked while open.

    Creating one refuses, creating nothing, a directory that holds files but
    no r3jax manifest; then takes an exclusive lock on ``<path>/.lock``
    (refused at once, naming the holder's pid, while another run holds it)
    before it deletes or writes anything. :meth:`close`, leaving a ``with``
    block, or the end of the process releases it.

    Args:
      path: the run directory.
      config: the resolved config (:func:`r3jax.runner.config.to_mapping`).
      force: start the directory afresh: remove every file the manifest
        lists, whatever config and code wrote them.
      code: the run's code identity (default: r3jax's alone, for a run
        without user modules).
    """

    def __init__(
        self,
        path: Path,
        config: dict,
        force: bool = False,
        code: CodeIdentity | None = None,
    ):
        self.path = Path(path)
        self.config = config
        self.code = code_identity() if code is None else code
        self.cells_dir = self.path / "cells"
        self._lock = DirectoryLock(self.path / LOCK_NAME)
        self._manifest_lock = threading.Lock()  # cells are saved from threads
        self._written: set[str] = set()
        self._binding = {
            "config": config_digest(config),
            "seed": config.get("seed"),
            "code": self.code.digest,
        }
        try:
            self._open(force)
        except OSError as error:
            raise RunDirectoryError(
                f"{self.path}: cannot use the run directory ({error.strerror or error})"
            ) from None

    def _open(self, force: bool) -> None:
        self._manifest()  # a directory that is not r3jax's: refused, untouched
        self.path.mkdir(parents=True, exist_ok=True)
        try:
            self._lock.acquire()
        except LockHeld as error:
            raise RunDirectoryError(
                f"{self.path}: {error}; wait for it to finish, or choose another --out"
            ) from None
        except LockUnusable as error:
            raise RunDirectoryError(
                f"{error}; remove it, or choose another --out"
            ) from None
        try:
            # Read again under the lock: no other run can change it now.
            self._start(force, self._manifest())
        except BaseException:
            self._lock.release()
            raise

    def _manifest(self) -> dict | None:
        """The manifest's record; ``None`` for a new directory or an empty one
        (a ``.lock`` aside).

        Raises:
          RunDirectoryError: the directory holds other files but no manifest,
            or a manifest that r3jax did not write.
        """
        path = self.path / MANIFEST_NAME
        try:
            with open(path, "rb") as handle:
                data = handle.read(MANIFEST_MAX_BYTES + 1)
        except FileNotFoundError:
            if self.path.is_dir() and any(
                child.name != LOCK_NAME for child in self.path.iterdir()
            ):
                raise RunDirectoryError(
                    f"{self.path} exists and is not an r3jax run directory (it has "
                    f"no {MANIFEST_NAME}; r3jax writes only into a new or empty "
                    "directory or its own run, --force or not): choose another "
                    "--out, or empty it"
                ) from None
            return None
        record = parse_manifest(data)
        if record is None:
            raise RunDirectoryError(
                f"{path} is not a readable r3jax run manifest, so r3jax cannot tell "
                "which files there are its own: choose another --out, or delete "
                "the directory"
            )
        return record

    def _start(self, force: bool, manifest: dict | None) -> None:
        if manifest is not None and force:
            self._remove(manifest["written"])
        elif manifest is not None:
            self._check_same_run(manifest)
            self._written = set(manifest["written"])
        text = (
            f"# The resolved config of an r3jax run (every key): r3jax "
            f"{self.code.version},\n# code digest {self.code.digest} "
            f"(per file in {MANIFEST_NAME}).\n"
        ) + yaml.safe_dump(self.config, sort_keys=False)
        self._write("config.yaml", text.encode())

    def _check_same_run(self, manifest: dict) -> None:
        """Refuse a directory that holds a run of another config or code."""
        existing = self.path / "config.yaml"
        if existing.exists():
            previous = self._previous_config(existing)
            if previous != self.config:
                changed = sorted(
                    key
                    for key in set(previous) | set(self.config)
                    if previous.get(key) != self.config.get(key)
                )
                raise RunDirectoryError(
                    f"{self.path} holds a run of a different config (keys differ: "
                    f"{', '.join(changed)}); pass --force to start it afresh, or "
                    "choose another --out"
                )
        if manifest["code_digest"] != self.code.digest:
            changed = changed_files(manifest["code_files"], self.code.files)
            if changed:
                more = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
                what = f"{changed[0]}{more} changed"
            else:
                what = f"r3jax {manifest['r3jax_version']} is now {self.code.version}"
            raise RunDirectoryError(
                f"{self.path} holds a run of other code ({what} since it was "
                "written); pass --force to recompute it, or choose another --out"
            )

    def _remove(self, names: Iterable[str]) -> None:
        """Delete the files r3jax wrote (``summary.json`` first, so that the
        directory stops being complete at once), with any temporary file a
        killed write left of them; a user's files, in ``cells/`` too, stay."""
        for name in sorted(names, key=lambda name: name != "summary.json"):
            target = self.path / name
            stale = target.parent.glob(f".{escape(target.name)}.*.tmp")
            for path in [target, *stale]:
                path.unlink(missing_ok=True)  # a symbolic link itself, not its target
        try:
            self.cells_dir.rmdir()
        except OSError:  # not there, or holds files r3jax did not write
            pass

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

    def _record(self, *names: str) -> None:
        """List ``names`` in the manifest (rewritten if any is new), before
        they are written, so that no file of r3jax's is ever unlisted."""
        with self._manifest_lock:
            written = self._written | set(names)
            if written == self._written and (self.path / MANIFEST_NAME).exists():
                return
            data = manifest_bytes(self.code, written)
            self._atomic(self.path / MANIFEST_NAME, data)
            self._written = written

    def _write(self, name: str, data: bytes) -> None:
        """Write the run directory's file ``name`` (``cells/M5.npz``), listed
        in the manifest first."""
        self._record(name)
        self._atomic(self.path / name, data)

    def write_file(self, name: str, data: bytes) -> None:
        """Replace the run directory's file ``name`` atomically, listed in the
        manifest first (so that ``--force`` removes it)."""
        self._write(name, data)

    def append_file(self, name: str, data: bytes) -> None:
        """Append ``data`` to the run directory's file ``name``, listed in the
        manifest first, and flush it, so that a reader following the file
        sees it at once. The file is opened without following a symbolic
        link (an atomic :meth:`write_file` replaces one)."""
        self._record(name)
        path = self.path / name
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
        try:
            with os.fdopen(os.open(path, flags, 0o666), "ab") as handle:
                handle.write(data)
        except OSError as error:
            raise _write_failed(path, error) from None

    @staticmethod
    def _atomic(path: Path, data: bytes) -> None:
        try:
            atomic_write(path, lambda f: f.write(data))
        except OSError as error:
            raise _write_failed(path, error) from None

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

    def _cell_binding(self, name: str) -> str:
        """What cell ``name`` of this run is computed for, as canonical JSON."""
        return json.dumps(dict(self._binding, cell=name), sort_keys=True)

    def save_cell(self, name: str, arrays: dict, compile_s: float, run_s: float):
        """Write cell ``name``'s file: its arrays, timings [s] and digest
        (:func:`r3jax.runner.cell_files.cell_bytes`)."""
        data = cell_bytes(arrays, compile_s, run_s, self._cell_binding(name))
        self._write(f"cells/{name}.npz", data)

    def load_cell(self, name: str) -> tuple[dict[str, np.ndarray], float, float]:
        """A finished cell's arrays and timings, verified against its digest
        and against what it was computed for
        (:func:`r3jax.runner.cell_files.read_cell`).

        Raises:
          RunDirectoryError: the file cannot be read whole, lacks a key, does
            not match its digest, or was computed for another cell, config,
            seed or code; the message names it and says how to recompute it.
        """
        path = self.cell_path(name)
        try:
            return read_cell(path, json.loads(self._cell_binding(name)))
        except CellFileError as error:
            raise RunDirectoryError(
                f"{path} {error}; rerun with --force to recompute every cell, "
                "or delete the file to recompute this one"
            ) from None

    def finish(
        self,
        cells: dict[str, dict[str, np.ndarray]],
        summary: dict,
        write_plots: Callable[[Path], list[Path]],
        curves_csv: str = "",
        plots: Iterable[str] = (),
    ) -> list[Path]:
        """Write ``arrays.npz``, ``curves.csv``, the plots and, last,
        ``summary.json``.

        ``write_plots(directory)`` writes the PNGs (:func:`atomic_write`) and
        returns their paths; ``plots`` names them beforehand, so that the
        manifest lists them before they exist.
        """
        flat = {
            f"{cell}/{key}": value
            for cell, arrays in cells.items()
            for key, value in arrays.items()
        }
        extra = ["curves.csv"] if curves_csv else []
        self._record("arrays.npz", *extra, *plots, "summary.json")
        self._write("arrays.npz", npz_bytes(flat))
        if curves_csv:
            self._write("curves.csv", curves_csv.encode())
        try:
            pngs = write_plots(self.path)
        except OSError as error:
            raise _write_failed(error.filename or self.path, error) from None
        self._record(*(png.name for png in pngs))  # any not named beforehand
        self._write(
            "summary.json", json.dumps(summary, indent=1, allow_nan=False).encode()
        )
        return pngs
