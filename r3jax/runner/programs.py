"""A cache of cells' programs, so that a warm run skips tracing and compiling.

JAX's persistent compilation cache skips XLA's compile on a warm run, but not
the Python tracing and lowering in front of it, nor the hash of the lowered
module by which it finds the executable; on a warm run they are a large part
of the run's time (benchmarks/README.md has the numbers). This cache keeps
two things per cell program, and :func:`compiled` tries them in this order:

1. the compiled executable (``jax.experimental.serialize_executable``), this
   machine's code: loading it skips everything in front of running;
2. the lowered program (``jax.export``), portable: it skips the tracing, and
   XLA then compiles it, or finds it in the persistent compilation cache.

The traced program's key is a hash of everything that determines it: r3jax's
own source files and models, the versions of JAX, jaxlib, MuJoCo, MJX and
NumPy, JAX's configuration (the x64 mode, the PRNG implementation, ...), the
resolved config (the seed aside: it only changes the program's inputs), the
cell, the program's role, the device count, and the shapes, dtypes and
shardings of the arguments. The executable is found through that key with
what XLA's compile depends on besides (:func:`_machine`): the backend and
its version, the processor and its instruction-set extensions, and
``XLA_FLAGS``. It is stored under the key of its lowered module
(:func:`_module_key`), so that a program whose key changed but whose module
did not (an edit elsewhere in r3jax, a new release) finds it after one
lowering.

Any failure to store or load falls back to the next tier, with a warning and
no change in results: the stored module is the same StableHLO that tracing
produces, and the stored executable the same code that compiling it produces.
The store is trusted as JAX's own cache is: it holds machine code, and the
executables' pytree structures are pickled.
"""

import hashlib
import importlib
import json
import os
import pickle
import platform
import threading
import warnings
from collections.abc import Callable
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
from jax.experimental import serialize_executable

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


def _jax_configuration() -> dict[str, Any]:
    """JAX's settings, which may change what a trace produces, less those of
    the caches themselves (``r3jax run --cache-dir`` sets them)."""
    ignored = ("jax_compilation_cache", "jax_persistent_cache")
    return {
        name: value
        for name, value in jax.config.values.items()
        if not name.startswith(ignored)
    }


@cache
def _machine() -> dict[str, Any]:
    """What a compiled executable depends on besides its program: the
    backend, the processor (its model and instruction-set extensions, from
    ``/proc/cpuinfo`` where there is one) and XLA's flags."""
    backend = jax.devices()[0].client
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    described = ("model name", "flags", "Features", "CPU implementer", "CPU part")
    processor = sorted({line for line in lines if line.startswith(described)})
    return {
        "backend": [backend.platform, backend.platform_version],
        "architecture": platform.machine(),
        "processor": processor or platform.processor(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _key(identity: dict, args, out_shardings) -> str:
    payload = {
        "identity": identity,
        "source": _source_digest(),
        "versions": _versions(),
        "jax_config": _jax_configuration(),
        "devices": [jax.device_count(), jax.default_backend()],
        "args": _describe(args),
        "out_shardings": repr(out_shardings),
    }
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _storable(args) -> bool:
    """Whether programs of these arguments may be stored at all.

    Typed PRNG keys among sharded arguments (a chunked run's state) do not
    survive jax 0.10's export (a sharding of the wrong rank); such programs
    are long-running anyway, so tracing and compiling them costs little.
    Several processes would each store the same program side by side.
    """
    has_keys = any(
        jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)
        for leaf in jax.tree.leaves(args)
    )
    return _directory is not None and jax.process_count() == 1 and not has_keys


def _warn(error: Exception, instead: str) -> None:
    warnings.warn(
        f"r3jax program cache unavailable ({type(error).__name__}: {error}); "
        f"{instead} instead",
        RuntimeWarning,
        stacklevel=3,
    )


def compiled(
    function: Callable,
    args: tuple,
    identity: dict,
    out_shardings: Any = None,
) -> jax.stages.Compiled:
    """``jax.jit(function).lower(*args).compile()``, loaded from the store
    when it holds this machine's executable.

    Executables are stored by their module's key (:func:`_module_key`: the
    lowered StableHLO and this machine), and found through a small file named
    by the program's key, which needs no lowering. Loading through it skips
    the tracing, the lowering, and the hash of the lowered module by which
    JAX's persistent cache finds its copy (benchmarks/README.md has what that
    saves). On a miss (a new program, or an edit to r3jax's sources that left
    the module as it was) the program is lowered, and its executable loaded
    by the module's key or compiled; a fresh compile is stored
    (:func:`_compile_fresh`), except for a program with host callbacks
    (Python code the executable calls back).
    """
    if not _storable(args):
        return lower(function, args, identity, out_shardings).compile()
    machine = {"identity": identity, "machine": _machine()}
    pointer = _directory / f"{_key(machine, args, out_shardings)}.executable-key"
    if pointer.exists():
        try:
            return _load_executable(_directory / pointer.read_text())
        except Exception as error:  # noqa: BLE001  (any failure: lower it)
            _warn(error, "lowering")
            pointer.unlink(missing_ok=True)  # so that it warns once
    lowered = lower(function, args, identity, out_shardings)
    path = _directory / f"{_module_key(lowered)}.executable"
    try:
        executable = _load_executable(path) if path.exists() else None
    except Exception as error:  # noqa: BLE001  (any failure: compile it)
        _warn(error, "compiling")
        path.unlink(missing_ok=True)
        executable = None
    if executable is None:
        executable, fresh = _compile_fresh(lowered)
        if not fresh:
            return executable
    try:
        if not path.exists():
            _store_executable(path, executable)
        if path.exists():
            atomic_write(pointer, lambda f: f.write(path.name.encode()))
    except Exception as error:  # noqa: BLE001  (the run goes on unstored)
        _warn(error, "not storing the executable")
    return executable


def _module_key(lowered: jax.stages.Lowered) -> str:
    """What names a compiled executable: the lowered module (without its
    source locations, as JAX's own cache key), its argument and result
    structures, and what else XLA's compile depends on (:func:`_machine`)."""
    payload = {
        "module": hashlib.sha256(lowered.as_text().encode()).hexdigest(),
        "trees": [str(lowered.in_tree), str(lowered.out_tree)],
        "machine": _machine(),
        "versions": _versions(),
        "jax_config": _jax_configuration(),
    }
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


#: Per compiling thread (cells compile side by side): whether JAX wrote the
#: executable it compiled to its persistent cache.
_compiles = threading.local()
_CACHE_WRITE = "/jax/compilation_cache/cache_misses"


def _note_cache_write(event: str, **_) -> None:
    if event == _CACHE_WRITE:
        _compiles.written = True


@cache
def _listen_for_cache_writes() -> None:
    jax.monitoring.register_event_listener(_note_cache_write)


def _compile_fresh(lowered: jax.stages.Lowered) -> tuple[jax.stages.Compiled, bool]:
    """``(lowered.compile(), whether XLA compiled it just now)``.

    Only such an executable may be stored: one that JAX loaded from its
    persistent cache serialises without its code on XLA:CPU (the stored copy
    then fails at its first call, "Function ... not found"). The evidence is
    JAX's own event for writing a fresh executable to that cache, so this
    store works beside JAX's persistent cache (``r3jax run`` turns on both),
    and a JAX that renames the event only makes it miss, never load a broken
    executable.
    """
    _listen_for_cache_writes()
    _compiles.written = False
    executable = lowered.compile()
    return executable, _compiles.written


def _store_executable(path: Path, compiled: jax.stages.Compiled) -> None:
    """Write ``compiled`` to ``path``, unless it cannot be stored (then
    nothing is written)."""
    unloaded = getattr(compiled._executable, "_unloaded_executable", None)
    if unloaded is None or unloaded.host_callbacks:
        return
    data, in_tree, out_tree = serialize_executable.serialize(compiled)
    devices = [device.id for device in unloaded.device_list]
    record = pickle.dumps((data, in_tree, out_tree, devices))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: f.write(record))


def _load_executable(path: Path) -> jax.stages.Compiled:
    data, in_tree, out_tree, device_ids = pickle.loads(path.read_bytes())
    by_id = {device.id: device for device in jax.devices()}
    return serialize_executable.deserialize_and_load(
        data, in_tree, out_tree, execution_devices=[by_id[i] for i in device_ids]
    )


def lower(
    function: Callable,
    args: tuple,
    identity: dict,
    out_shardings: Any = None,
) -> jax.stages.Lowered:
    """``jax.jit(function).lower(*args)``, from the store when it holds it."""
    jitted = jax.jit(function, out_shardings=out_shardings)
    if not _storable(args):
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
        _warn(error, "tracing")
        return jitted.lower(*args)
