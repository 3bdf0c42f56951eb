"""A cache of traced programs, so that a warm run skips Python tracing.

JAX's persistent compilation cache skips XLA's compile on a warm run, but not
the Python tracing and lowering in front of it, which for a Fig. 6 cell costs
about 0.7 s (a warm ``r3jax run configs/fig6.yaml`` spent 1.4 of its 4.2 s
there, ``benchmarks/plate_sweep.py``). This cache stores each cell's lowered
program with ``jax.export`` and, on the next run, compiles the stored program
directly.

The key is a hash of everything that determines a program: r3jax's own source
files and models, the versions of JAX, jaxlib, MuJoCo, MJX and NumPy, the
resolved config (the seed aside: it only changes the program's inputs), the
cell, the program's role, the device count, the x64 mode, and the shapes,
dtypes and shardings of the arguments. Any failure to export, store or load
falls back to tracing, with no change in results: the stored module is the
same StableHLO that tracing produces.
"""

import hashlib
import json
import os
import warnings
from collections.abc import Callable
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

import jax

from r3jax.core.policy import GaussianPolicy
from r3jax.core.stats import EpisodeStats
from r3jax.learn.buffer import Buffer
from r3jax.learn.r3 import Hyperparams, Metrics, TrainState
from r3jax.runner.store import atomic_write
from r3jax.tasks.plate import PlateParams

_directory: Path | None = None
_REGISTERED: set[type] = set()


def enable(directory: str | os.PathLike | None) -> None:
    """Store and reuse traced programs under ``directory`` (``None``: off)."""
    global _directory
    _directory = None if directory is None else Path(directory)


def _register(*types_: type) -> None:
    for cls in types_:
        if cls not in _REGISTERED:
            jax.export.register_namedtuple_serialization(
                cls, serialized_name=f"r3jax.{cls.__qualname__}"
            )
            _REGISTERED.add(cls)


@cache
def _source_digest() -> str:
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    files = sorted(root.rglob("*.py")) + sorted(root.parent.glob("models/*.xml"))
    for path in files:
        digest.update(str(path.relative_to(root.parent)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _describe(args) -> list:
    def leaf(x):
        sharding = getattr(x, "sharding", None)
        return [str(x.shape), str(x.dtype), repr(sharding)]

    return [str(jax.tree.structure(args)), [leaf(x) for x in jax.tree.leaves(args)]]


@cache
def _versions() -> dict[str, str]:
    """Versions of the packages whose code ends up inside a traced program."""
    out = {}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def _key(identity: dict, args, out_shardings) -> str:
    payload = {
        "identity": identity,
        "source": _source_digest(),
        "versions": _versions(),
        "x64": bool(jax.config.jax_enable_x64),
        "devices": [jax.device_count(), jax.default_backend()],
        "args": _describe(args),
        "out_shardings": repr(out_shardings),
    }
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def lower(
    function: Callable,
    args: tuple,
    identity: dict,
    out_shardings: Any = None,
) -> jax.stages.Lowered:
    """``jax.jit(function).lower(*args)``, from the store when it holds it."""
    jitted = jax.jit(function, out_shardings=out_shardings)
    # Typed PRNG keys among sharded arguments (a chunked run's state) do not
    # survive jax 0.10's export (a sharding of the wrong rank); such programs
    # are long-running anyway, so tracing them costs little.
    has_keys = any(
        jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)
        for leaf in jax.tree.leaves(args)
    )
    if _directory is None or jax.process_count() > 1 or has_keys:
        return jitted.lower(*args)
    try:
        _register(
            TrainState,
            Metrics,
            GaussianPolicy,
            Buffer,
            EpisodeStats,
            Hyperparams,
            PlateParams,
        )
        if identity.get("task") == "wam":
            from r3jax.tasks.wam import WamParams

            _register(WamParams)
        path = _directory / f"{_key(identity, args, out_shardings)}.jaxexport"
        if path.exists():
            exported = jax.export.deserialize(bytearray(path.read_bytes()))
            # The exported module carries its own output shardings.
            return jax.jit(exported.call).lower(*args)
        exported = jax.export.export(jitted)(*args)
        data = exported.serialize()
        atomic_write(path, lambda handle: handle.write(data))
        return jax.jit(exported.call).lower(*args)
    except Exception as error:  # noqa: BLE001  (any failure: trace as usual)
        warnings.warn(
            f"r3jax program cache unavailable ({type(error).__name__}: {error}); "
            "tracing instead",
            RuntimeWarning,
            stacklevel=2,
        )
        return jitted.lower(*args)
