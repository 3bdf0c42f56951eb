"""A finished cell's file, ``cells/<cell>.npz``: its arrays, timings and digest.

Each cell file carries a SHA-256 digest of its arrays (names, dtypes, shapes
and bytes, :func:`array_digest`) and its *binding*: what it was computed for,
as canonical JSON (the cell's name, the resolved config's hash, the seed and
the code digest). :func:`read_cell` gives a cell back only if it reads back
whole, matches its digest and is bound to the cell asked for; anything else
is a :class:`CellFileError` saying why.
"""

import hashlib
import io
import json
from pathlib import Path

import numpy as np

#: The keys of a cell file that are not the cell's arrays.
_RESERVED = ("_digest", "_binding", "_compile_seconds", "_run_seconds")


class CellFileError(Exception):
    """A cell file that cannot be reused: ``what`` it is (``"is corrupt"``,
    ``"is not a cell of this run"``) and ``why``."""

    def __init__(self, why: str, what: str = "is corrupt"):
        super().__init__(f"{what} ({why})")
        self.why, self.what = why, what


def array_digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes, by name."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        header = json.dumps([name, array.dtype.str, list(array.shape)])
        digest.update(header.encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """``arrays`` as the bytes of an ``.npz`` file (``np.savez``)."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def cell_bytes(arrays: dict, compile_s: float, run_s: float, binding: str) -> bytes:
    """The file of a cell: its ``arrays``, its timings [s] and ``binding``
    (canonical JSON), under a digest of them all."""
    payload = dict(
        arrays,
        _compile_seconds=np.float64(compile_s),
        _run_seconds=np.float64(run_s),
        _binding=np.asarray(binding),
    )
    payload["_digest"] = np.asarray(array_digest(payload))
    return npz_bytes(payload)


def read_cell(path: Path, expected: dict) -> tuple[dict[str, np.ndarray], float, float]:
    """``(arrays, compile seconds, run seconds)`` of the cell file ``path``,
    verified against its digest and against the binding ``expected``.

    Raises:
      CellFileError: the file cannot be read whole, lacks a key, does not
        match its digest, or is bound to another cell, config, seed or code.
    """
    try:
        with np.load(path) as stored:
            payload = {key: stored[key] for key in stored.files}
    except Exception as error:  # noqa: BLE001  (truncated, empty, not npz...)
        raise CellFileError(f"cannot be read: {type(error).__name__}") from None
    missing = set(_RESERVED) - set(payload)
    if missing:
        raise CellFileError(f"no {', '.join(sorted(missing))}")
    digest = payload.pop("_digest")
    if digest.shape != () or str(digest) != array_digest(payload):
        raise CellFileError("its arrays do not match its digest")
    arrays = {k: v for k, v in payload.items() if not k.startswith("_")}
    if not arrays:
        raise CellFileError("no arrays")
    try:
        binding = json.loads(str(payload["_binding"]))
    except ValueError:
        raise CellFileError("its _binding is not JSON") from None
    if binding != expected:
        raise CellFileError(_mismatch(binding, expected), "is not a cell of this run")
    return (
        arrays,
        float(payload["_compile_seconds"]),
        float(payload["_run_seconds"]),
    )


def _mismatch(binding, expected: dict) -> str:
    """Why a cell's binding is not this cell's of this run, in words."""
    if not isinstance(binding, dict):
        return "its _binding is not a mapping"
    if binding.get("cell") != expected["cell"]:
        return f"it holds cell {binding.get('cell')}, not {expected['cell']}"
    if binding.get("seed") != expected["seed"]:
        return f"computed with seed {binding.get('seed')}, not {expected['seed']}"
    if binding.get("config") != expected["config"]:
        return "computed for another config"
    return "computed by other code"
