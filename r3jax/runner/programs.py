"""A cache of traced programs, so that a warm run skips Python tracing.

JAX's persistent compilation cache skips XLA's compile on a warm run, but not
the Python tracing and lowering in front of it, which is then a large part of
the run's time (benchmarks/README.md has the numbers). This cache stores each
cell's lowered program with ``jax.export`` and, on the next run, compiles the
stored program directly.

The key is a hash of everything that determines a program: r3jax's own source
files and models, the versions of JAX, jaxlib, MuJoCo, MJX and NumPy, the
resolved config (the seed aside: it only changes the program's inputs), the
cell, the program's role, the device count, the x64 mode, and the shapes,
dtypes and shardings of the arguments. Any failure to export, store or load
falls back to tracing, with no change in results: the stored module is the
same StableHLO that tracing produces.
"""

import hashlib
import importlib
import json
import os
import warnings
from collections.abc import Callable
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

import jax

from r3jax.runner.store import atomic_write

_directory: Path | None = None
_REGISTERED: set[type] = set()


def enable(directory: str | os.PathLike | None) -> None:
    """Store and reuse traced programs under ``directory`` (``None``: off)."""
    global _directory
    _directory = None if directory is None else Path(directory)


def _namedtuple_types(treedef) -> set[type]:
    """Every ``NamedTuple`` class among the nodes of a pytree structure."""
    data = treedef.node_data()
    cls = data[0] if data else None
    found = {cls} if cls is not None and hasattr(cls, "_fields") else set()
    for child in treedef.children():
        found |= _namedtuple_types(child)
    return found


def _type_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _register(types_) -> None:
    """Let ``jax.export`` (de)serialise these ``NamedTuple`` classes by name.

    The serialised name is the class's import path, so a program stored by
    one process can name, and another import, every type in its signature:
    r3jax's own records and those of a user's task or improver alike.
    """
    for cls in types_:
        if cls not in _REGISTERED:
            jax.export.register_namedtuple_serialization(
                cls, serialized_name=_type_name(cls)
            )
            _REGISTERED.add(cls)


def _import_type(name: str) -> type:
    module, _, qualname = name.partition(":")
    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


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
        path = _directory / f"{_key(identity, args, out_shardings)}.jaxexport"
        types_path = path.with_suffix(".types.json")
        if path.exists() and types_path.exists():
            names = json.loads(types_path.read_text())
            _register(_import_type(name) for name in names)
            exported = jax.export.deserialize(bytearray(path.read_bytes()))
            # The exported module carries its own output shardings.
            return jax.jit(exported.call).lower(*args)
        exported = jax.export.export(jitted)(*args)
        types_ = _namedtuple_types(exported.in_tree) | _namedtuple_types(
            exported.out_tree
        )
        _register(types_)
        data = exported.serialize()
        path.parent.mkdir(parents=True, exist_ok=True)
        # The type list first: a program without its list is never loaded.
        names = sorted(_type_name(cls) for cls in types_)
        atomic_write(types_path, lambda f: f.write(json.dumps(names).encode()))
        atomic_write(path, lambda f: f.write(data))
        return jax.jit(exported.call).lower(*args)
    except Exception as error:  # noqa: BLE001  (any failure: trace as usual)
        warnings.warn(
            f"r3jax program cache unavailable ({type(error).__name__}: {error}); "
            "tracing instead",
            RuntimeWarning,
            stacklevel=2,
        )
        return jitted.lower(*args)
