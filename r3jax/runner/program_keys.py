"""The program store's keys: what a stored program or executable is found by.

A traced program's key (:func:`program_key`) is a hash of everything that
determines it: the run's code identity (:mod:`r3jax.runner.provenance`:
r3jax's own source files and models, the user's task and feature-map modules
and every module of the user's they import), the versions of JAX, jaxlib,
MuJoCo, MJX, NumPy and optax, JAX's configuration (the x64 mode, the PRNG
implementation, ...), the resolved config (the seed aside: it only changes
the program's inputs), the cell, the program's role, the device count, and
the shapes, dtypes and shardings of the arguments. An executable is found
through that key with what XLA's compile depends on besides
(:func:`machine`), and is stored under the key of its lowered module
(:func:`module_key`).
"""

import hashlib
import json
import os
import platform
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

import jax

from r3jax import _jax_private
from r3jax.runner import provenance
from r3jax.runner.program_types import TRACED_PACKAGES


def describe_args(args) -> list:
    """The structure of ``args``, and each leaf's shape, dtype and sharding."""

    def leaf(x):
        sharding = getattr(x, "sharding", None)
        return [str(x.shape), str(x.dtype), repr(sharding)]

    return [str(jax.tree.structure(args)), [leaf(x) for x in jax.tree.leaves(args)]]


@cache
def versions() -> dict[str, str]:
    """Versions of the packages whose code ends up inside a traced program."""
    out = {}
    for name in TRACED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def jax_configuration() -> dict[str, Any]:
    """JAX's settings, which may change what a trace produces, less those of
    the caches themselves (``r3jax run --cache-dir`` sets them)."""
    ignored = ("jax_compilation_cache", "jax_persistent_cache")
    return {
        name: value
        for name, value in jax.config.values.items()
        if not name.startswith(ignored)
    }


@cache
def machine() -> dict[str, Any]:
    """What a compiled executable depends on besides its program: the
    backend, the processor (its model and instruction-set extensions, from
    ``/proc/cpuinfo`` where there is one) and XLA's flags. Once per process:
    XLA reads its flags once, as the backend starts (which this does)."""
    backend = _jax_private.backend_platform()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    described_lines = ("model name", "flags", "Features", "CPU implementer", "CPU part")
    processor = sorted({line for line in lines if line.startswith(described_lines)})
    return {
        "backend": backend,
        "architecture": platform.machine(),
        "processor": processor or platform.processor(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def digest(payload: dict) -> str:
    """A key: the SHA-256 of ``payload`` as canonical JSON."""
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def program_key(
    code: provenance.CodeIdentity, identity: dict, args, out_shardings, **more
) -> str:
    """The key of the program ``identity`` names, run by ``code``
    (:meth:`r3jax.runner.programs.ProgramStore.code`), for these arguments
    (``more``: what else it depends on, such as :func:`machine`)."""
    payload = {
        "identity": identity,
        "code": code.digest,
        "versions": versions(),
        "jax_config": jax_configuration(),
        "devices": [jax.device_count(), jax.default_backend()],
        "args": describe_args(args),
        "out_shardings": repr(out_shardings),
        **more,
    }
    return digest(payload)


def storable(args) -> bool:
    """Whether programs of these arguments may be stored at all.

    Typed PRNG keys among sharded arguments (a chunked run's state) do not
    survive jax 0.10's export (a sharding of the wrong rank); such programs
    are long-running anyway, so tracing and compiling them costs little.
    With several processes (multi-host), each would write the same files
    into what may be a shared directory, unsynchronised; they trace instead.
    """
    has_keys = any(
        jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)
        for leaf in jax.tree.leaves(args)
    )
    return jax.process_count() == 1 and not has_keys


def module_key(
    lowered: jax.stages.Lowered, identity: dict, code: provenance.CodeIdentity
) -> str:
    """What names a compiled executable: the lowered module (without its
    source locations, as JAX's own cache key), which arguments it keeps, its
    argument and result structures, the program's identity less the code's
    digest (so that two programs that lower alike keep apart, and an edit
    that leaves the module as it was still finds it), and what else XLA's
    compile depends on (:func:`machine`)."""
    # Which of the arguments the module keeps (jit drops the unused ones):
    # two programs can lower to the same text and read different arguments.
    kept = _jax_private.kept_argument_indices(lowered)
    payload = {
        "module": hashlib.sha256(lowered.as_text().encode()).hexdigest(),
        "kept": sorted(kept) if kept is not None else code.digest,
        "trees": [str(lowered.in_tree), str(lowered.out_tree)],
        "identity": identity,
        "machine": machine(),
        "versions": versions(),
        "jax_config": jax_configuration(),
    }
    return digest(payload)
