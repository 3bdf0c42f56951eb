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
produces, and the stored executable the same code that compiling it produces,
checked against the arguments' structure, shapes and dtypes as it is loaded.
The store is trusted as JAX's own cache is: it holds machine code, and the
executables' pytree structures are pickled.
"""

import hashlib
import importlib
import json
import os
import pickle
import platform
import re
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
    """Store and reuse programs and their executables under ``directory``
    (``None``: off)."""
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


def _digest(payload: dict) -> str:
    """A key: the SHA-256 of ``payload`` as canonical JSON."""
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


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
    return _digest(payload)


def _storable(args) -> bool:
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

    Executables are stored under their module's key (:func:`_module_key`:
    the lowered StableHLO and this machine), and found through a small file
    named by the program's key (:func:`_key` with :func:`_machine`), which
    needs no lowering. Loading through it skips the tracing, the lowering,
    and the hash of the lowered module by which JAX's persistent cache finds
    its copy (benchmarks/README.md has what that saves). On a miss (a new
    program, or an edit to r3jax's sources that left the module as it was)
    the program is lowered, and its executable loaded by the module's key or
    compiled; a fresh compile is stored (:func:`_compile_fresh`).

    The tier needs JAX's persistent cache on (``r3jax run`` turns on both):
    it is how a fresh compile is told from one loaded from that cache.
    """
    if not (_storable(args) and _persistent_cache_on()):
        return lower(function, args, identity, out_shardings).compile()
    try:
        this_machine = {"identity": identity, "machine": _machine()}
        pointer = _directory / f"{_key(this_machine, args, out_shardings)}.pointer"
        target = _pointed_to(pointer)
    except Exception as error:  # noqa: BLE001  (any failure: lower it)
        _warn(error, "lowering")
        pointer = target = None
    if target is not None:
        executable = _try_load(target, args, "lowering")
        if executable is not None:
            return executable
    lowered = lower(function, args, identity, out_shardings)
    try:
        path = _directory / f"{_module_key(lowered, identity)}.executable"
    except Exception as error:  # noqa: BLE001  (any failure: compile it)
        _warn(error, "compiling")
        return lowered.compile()
    executable = _try_load(path, args, "compiling")
    if executable is None:
        executable, fresh = _compile_fresh(lowered)
        if not fresh:
            return executable
        try:
            _store_executable(path, executable)
        except Exception as error:  # noqa: BLE001  (the run goes on unstored)
            _warn(error, "not storing the executable")
            return executable
    if pointer is not None:
        try:
            atomic_write(pointer, lambda f: f.write(path.name.encode()))
        except Exception as error:  # noqa: BLE001  (the run goes on without it)
            _warn(error, "not storing the pointer")
    return executable


def _persistent_cache_on() -> bool:
    return bool(
        jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir
    )


_EXECUTABLE_NAME = re.compile(r"[0-9a-f]{64}\.executable")


def _pointed_to(pointer: Path) -> Path | None:
    """The executable a pointer names (``None`` when there is no pointer);
    a pointer that names anything but a stored executable is an error."""
    if not pointer.exists():
        return None
    name = pointer.read_text()
    if not _EXECUTABLE_NAME.fullmatch(name):
        pointer.unlink(missing_ok=True)
        raise ValueError(f"{pointer.name} names {name[:80]!r}")
    return _directory / name


def _try_load(path: Path, args: tuple, instead: str) -> jax.stages.Compiled | None:
    """The executable stored at ``path`` for ``args``; ``None`` when there is
    none, or when it cannot be loaded (then it warns once, saying what it
    does ``instead``, and removes the file)."""
    if not path.exists():
        return None
    try:
        return _load_executable(path, args)
    except Exception as error:  # noqa: BLE001  (any failure: do without it)
        _warn(error, instead)
        path.unlink(missing_ok=True)  # so that it warns once, not every run
        return None


def _module_key(lowered: jax.stages.Lowered, identity: dict) -> str:
    """What names a compiled executable: the lowered module (without its
    source locations, as JAX's own cache key), which arguments it keeps, its
    argument and result structures, the program's identity less r3jax's
    sources (so that two programs that lower alike keep apart), and what
    else XLA's compile depends on (:func:`_machine`)."""
    # Which of the arguments the module keeps (jit drops the unused ones):
    # two programs can lower to the same text and read different arguments.
    compile_args = getattr(getattr(lowered, "_lowering", None), "compile_args", {})
    kept = compile_args.get("kept_var_idx")
    payload = {
        "module": hashlib.sha256(lowered.as_text().encode()).hexdigest(),
        "kept": sorted(kept) if kept is not None else _source_digest(),
        "trees": [str(lowered.in_tree), str(lowered.out_tree)],
        "identity": identity,
        "machine": _machine(),
        "versions": _versions(),
        "jax_config": _jax_configuration(),
    }
    return _digest(payload)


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
    JAX's own event for writing a fresh executable to that cache, recorded
    in the compiling thread; a JAX that renames it only makes this store
    miss, never load a broken executable. JAX writes no program with host
    callbacks to its cache, so none is stored here either.

    So an executable that JAX's cache already held before it was stored
    here (a cache that predates this store, a corrupt file removed, a
    machine whose ``/proc/cpuinfo`` changed but not JAX's key) is found
    through JAX's cache from then on, until that cache is cleared.
    """
    _listen_for_cache_writes()
    _compiles.written = False
    executable = lowered.compile()
    return executable, _compiles.written


def _store_executable(path: Path, executable: jax.stages.Compiled) -> None:
    """Write ``executable`` to ``path`` with what loading it needs: its
    argument and result structures and its devices (raises if it cannot be
    serialised)."""
    data, in_tree, out_tree = serialize_executable.serialize(executable)
    unloaded = executable._executable._unloaded_executable  # serialize read it
    devices = [device.id for device in unloaded.device_list]
    record = pickle.dumps((data, in_tree, out_tree, devices))
    atomic_write(path, lambda f: f.write(record))


def _load_executable(path: Path, args: tuple) -> jax.stages.Compiled:
    """The executable stored at ``path``, checked against ``args``: a
    mismatch raises here, where the caller falls back, rather than at the
    call."""
    data, in_tree, out_tree, device_ids = pickle.loads(path.read_bytes())
    by_id = {device.id: device for device in jax.devices()}
    executable = serialize_executable.deserialize_and_load(
        data, in_tree, out_tree, execution_devices=[by_id[i] for i in device_ids]
    )
    expected = [(x.shape, x.dtype) for x in jax.tree.leaves(args)]
    stored = [(x.shape, x.dtype) for x in jax.tree.leaves(executable.args_info)]
    if executable.in_tree != jax.tree.structure((args, {})) or stored != expected:
        raise ValueError("its arguments are not these")
    return executable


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
