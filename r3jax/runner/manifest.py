"""The run directory's manifest, ``r3jax-run.json``: what makes it r3jax's.

The manifest records r3jax's version, the run's code identity (one digest,
and one per source file) and every file r3jax wrote into the directory
(:func:`manifest_bytes`). A directory is used only if it has one, or is new
or empty (but for its lock file, :data:`LOCK_NAME`); each file is listed
before it is first written, so that ``--force`` removes exactly the files
r3jax wrote. :func:`parse_manifest` trusts a manifest with nothing but files
of the directory itself and of its ``cells/`` (:func:`is_run_file`).
"""

import json

from r3jax.runner.provenance import CodeIdentity

#: The lock file of a run directory (see :mod:`r3jax.runner.lock`).
LOCK_NAME = ".lock"
#: The manifest that marks a directory as an r3jax run and lists its files.
MANIFEST_NAME = "r3jax-run.json"
#: The manifest's layout, bumped when it changes incompatibly.
MANIFEST_FORMAT = 1
#: A manifest larger than this was not written by r3jax (about 16 MiB).
MANIFEST_MAX_BYTES = 1 << 24


def is_run_file(name) -> bool:
    """Whether ``name`` is one r3jax writes into a run directory: a file of
    the directory itself or of its ``cells/``, relative, never up or across
    (a manifest is trusted with nothing else)."""
    if not isinstance(name, str) or "\\" in name or "\x00" in name:
        return False
    parts = name.split("/")
    if any(part in ("", ".", "..") for part in parts):
        return False
    if len(parts) == 1:
        return name not in (LOCK_NAME, MANIFEST_NAME)
    return len(parts) == 2 and parts[0] == "cells"


def parse_manifest(data: bytes) -> dict | None:
    """A manifest's record, or ``None`` unless it is one that r3jax wrote."""
    if len(data) > MANIFEST_MAX_BYTES:
        return None
    try:
        record = json.loads(data.decode("utf-8"))
    except (ValueError, RecursionError):  # not UTF-8, not JSON, nested too deep
        return None
    if not isinstance(record, dict) or record.get("format") != MANIFEST_FORMAT:
        return None
    files, written = record.get("code_files"), record.get("written")
    valid = (
        isinstance(record.get("r3jax_version"), str)
        and isinstance(record.get("code_digest"), str)
        and isinstance(files, dict)
        and all(isinstance(k, str) and isinstance(v, str) for k, v in files.items())
        and isinstance(written, list)
        and all(is_run_file(name) for name in written)
    )
    return record if valid else None


def manifest_bytes(code: CodeIdentity, written: set[str]) -> bytes:
    """The manifest of a run of ``code`` that has written (or is about to
    write) the files ``written``."""
    record = {
        "format": MANIFEST_FORMAT,
        "r3jax_version": code.version,
        "code_digest": code.digest,
        "written": sorted(written),
        "code_files": code.files,
    }
    return json.dumps(record, indent=1).encode()
