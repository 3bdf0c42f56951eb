"""A cache of cells' programs, so that a warm run skips tracing and compiling.

JAX's persistent compilation cache skips XLA's compile on a warm run, but not
the Python tracing and lowering in front of it, nor the hash of the lowered
module by which it finds the executable; on a warm run they are a large part
of the run's time (benchmarks/README.md has the numbers). This cache keeps
two things per cell program, and :func:`compiled` tries them in this order:

1. the compiled executable (``jax.experimental.serialize_executable``,
   through :mod:`r3jax._jax_private`), this machine's code: loading it skips
   everything in front of running;
2. the lowered program (``jax.export``), portable: it skips the tracing, and
   XLA then compiles it, or finds it in the persistent compilation cache.

A program is found by a key (:mod:`r3jax.runner.program_keys`) of
everything that determines it: the run's code identity, the versions of the
packages traced into it, JAX's configuration, the resolved config less the
seed, the cell, the program's role, the devices and the arguments' shapes,
dtypes and shardings. The executable is found through that key with what
XLA's compile depends on besides (the backend, the processor, ``XLA_FLAGS``),
and is stored under the key of its lowered module, so that a program whose
key changed but whose module did not (an edit elsewhere in r3jax, a new
release) finds it after one lowering.

What is stored is checked before it is used: every file is a record of the
key it was stored under and of its SHA-256, in a directory and files that
only this user can write (:mod:`r3jax.runner.program_files`); the types a
stored program names must be of r3jax, of the packages in the key or of the
run's own modules, already imported, and an executable's pickle must name
nothing but JAX, jaxlib and NumPy (:mod:`r3jax.runner.program_types`). A file
that fails a check is removed, with one warning (a ``RuntimeWarning`` of one
line saying what was wrong and what is done instead), and the program is
traced, lowered or compiled again. No check makes the store safe to share
with someone who may not run code as this user: it holds machine code, and
is trusted as a Python environment is (README, "Compilation cache").

An error raised while tracing the program (the user's task, feature map or
learner) propagates once, as it would without the store; only a failure of
the store itself (I/O, a stored file, what ``jax.export`` cannot serialise)
falls back to tracing, lowering or compiling without it, with a warning and
no change in results: the stored module is the same StableHLO that tracing
produces, and the stored executable the same code that compiling it
produces, checked against the arguments' shapes and dtypes as it is loaded.

One store per run
-----------------
A :class:`ProgramStore` is one run's store: its directory (``None``: off),
the code identities it hashed (a run's own modules are hashed once per run,
as its run directory's manifest is), and whether it warned about its
directory. :func:`using` makes it the store of :func:`compiled` and
:func:`lower` for the length of a ``with`` block, so that nothing of a run
outlives it (``r3jax run`` holds it for the run); outside one, the store is
off.
"""

import contextlib
import os
import threading
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path
from typing import Any

import jax

from r3jax import _jax_private
from r3jax._importing import described
from r3jax.runner import program_files, program_keys, provenance
from r3jax.runner.program_files import (
    KEY,
    StoredFileError,
    StoreDirectory,
    warn,
)
from r3jax.runner.program_types import (
    check_pickle,
    namedtuple_types,
    register,
    stored_type,
    tree_data,
    tree_from_data,
    type_name,
)


class ProgramStore:
    """One run's program store under ``directory`` (``None``: off).

    Its :meth:`compiled` and :meth:`lower` are :func:`compiled` and
    :func:`lower` with this store. Cells compile side by side, in threads:
    what it remembers (the code identities it hashed, whether it warned about
    its directory) is kept under a lock.
    """

    def __init__(self, directory: str | os.PathLike | None):
        self.directory = None if directory is None else Path(directory)
        self._lock = threading.Lock()
        self._code_identities: dict[tuple[str, ...], provenance.CodeIdentity] = {}
        self._warned_directory = False

    def __repr__(self) -> str:
        return f"ProgramStore({self.directory!r})"

    def code(self, identity: dict) -> provenance.CodeIdentity:
        """The code identity of the run whose program ``identity`` names: its
        ``"modules"``, hashed once per store."""
        modules = tuple(identity.get("modules", ()))
        with self._lock:
            if modules not in self._code_identities:
                self._code_identities[modules] = provenance.code_identity(modules)
            return self._code_identities[modules]

    def storable(self, args) -> bool:
        """Whether this store keeps programs of these arguments: it is on,
        and :func:`r3jax.runner.program_keys.storable`."""
        return self.directory is not None and program_keys.storable(args)

    @contextlib.contextmanager
    def opened(self) -> Iterator[StoreDirectory | None]:
        """The directory, created ``0o700`` if need be, or ``None`` (with one
        warning per store) when it cannot be opened or another user could
        write to it."""
        with program_files.opened(self.directory, self._refuse_directory) as found:
            yield found

    def _refuse_directory(self, problem: str) -> None:
        with self._lock:
            warned, self._warned_directory = self._warned_directory, True
        if not warned:
            warn(f"{self.directory} {problem}; compiling without it")

    def compiled(
        self,
        function: Callable,
        args: tuple,
        identity: dict,
        out_shardings: Any = None,
    ) -> jax.stages.Compiled:
        """:func:`compiled` with this store."""
        if not (self.storable(args) and _persistent_cache_on()):
            return self.lower(function, args, identity, out_shardings).compile()
        with self.opened() as directory:
            if directory is None:
                return _lower_unstored(function, args, out_shardings).compile()
            return _compiled_in(
                self, directory, function, args, identity, out_shardings
            )

    def lower(
        self,
        function: Callable,
        args: tuple,
        identity: dict,
        out_shardings: Any = None,
    ) -> jax.stages.Lowered:
        """:func:`lower` with this store."""
        if not self.storable(args):
            return _lower_unstored(function, args, out_shardings)
        with self.opened() as directory:
            if directory is None:
                return _lower_unstored(function, args, out_shardings)
            return _lower_in(self, directory, function, args, identity, out_shardings)


#: The store of :func:`compiled` and :func:`lower`: off but while a run holds
#: one (:func:`using`), or until the next :func:`enable`.
_in_use = ProgramStore(None)


def in_use() -> ProgramStore:
    """The store that :func:`compiled` and :func:`lower` use now."""
    return _in_use


@contextlib.contextmanager
def using(store: ProgramStore) -> Iterator[ProgramStore]:
    """Make ``store`` the one :func:`compiled` and :func:`lower` use, until
    the ``with`` block ends; the store in use before is restored then. A
    run's entry point holds it for the run."""
    global _in_use
    previous, _in_use = _in_use, store
    try:
        yield store
    finally:
        _in_use = previous


def compiled(
    function: Callable,
    args: tuple,
    identity: dict,
    out_shardings: Any = None,
) -> jax.stages.Compiled:
    """``jax.jit(function).lower(*args).compile()``, loaded from the store in
    use (:func:`using`) when it holds this machine's executable.

    ``identity`` names the program (JSON data: the runner's is the resolved
    config less the seed, the cell and the program's role; its ``"modules"``
    are the run's own, whose code identity is part of the key).

    Executables are stored under their module's key
    (:func:`~r3jax.runner.program_keys.module_key`: the lowered StableHLO and
    this machine), and found through a small file named by the program's key
    (:func:`~r3jax.runner.program_keys.program_key` with the machine), which
    needs no lowering. Loading through it skips the tracing, the lowering,
    and the hash of the lowered module by which JAX's persistent cache finds
    its copy (benchmarks/README.md has what that saves). On a miss (a new
    program, or an edit to r3jax's sources that left the module as it was)
    the program is lowered, and its executable loaded by the module's key or
    compiled; a fresh compile is stored (:func:`_compile_fresh`).

    The tier needs JAX's persistent cache on (``r3jax run`` turns on both):
    it is how a fresh compile is told from one loaded from that cache.
    """
    return _in_use.compiled(function, args, identity, out_shardings)


def lower(
    function: Callable,
    args: tuple,
    identity: dict,
    out_shardings: Any = None,
) -> jax.stages.Lowered:
    """``jax.jit(function).lower(*args)``, from the store in use
    (:func:`using`) when it holds it."""
    return _in_use.lower(function, args, identity, out_shardings)


def _lower_unstored(function, args, out_shardings) -> jax.stages.Lowered:
    return jax.jit(function, out_shardings=out_shardings).lower(*args)


# ---------------------------------------------------------------------------
# The two tiers, with the store's directory open.


def _compiled_in(
    store: ProgramStore,
    directory: StoreDirectory,
    function,
    args,
    identity,
    out_shardings,
):
    """:func:`compiled` with the store open."""
    code = store.code(identity)
    key = program_keys.program_key(
        code, identity, args, out_shardings, machine=program_keys.machine()
    )
    pointer = f"{key}.pointer"
    executable = _load_by_pointer(directory, pointer, key, args, code)
    if executable is not None:
        return executable
    lowered = _lower_in(store, directory, function, args, identity, out_shardings)
    try:
        module_key = program_keys.module_key(lowered, identity, code)
    except Exception as error:  # noqa: BLE001  (any failure: compile it)
        warn(f"the lowered program cannot be named ({described(error)})")
        module_key = None
    if module_key is None:  # compiled outside the handler: its errors are XLA's
        return lowered.compile()
    name = f"{module_key}.executable"
    try:
        executable, digest = _load_executable(directory, name, module_key, args, code)
    except Exception as error:  # noqa: BLE001  (any stored file: do without it)
        directory.refuse(name, error, "compiling the program again")
        executable = None
    if executable is None:
        executable, fresh = _compile_fresh(lowered)
        if not fresh:
            return executable
        try:
            digest = _store_executable(directory, name, module_key, executable)
        except Exception as error:  # noqa: BLE001  (the run goes on unstored)
            warn(f"the executable cannot be stored ({described(error)})")
            return executable
    try:
        meta = {"executable": module_key, "digest": digest}
        directory.write(pointer, "pointer", key, meta, b"")
    except Exception as error:  # noqa: BLE001  (the run goes on without it)
        warn(f"the pointer to the executable cannot be stored ({described(error)})")
    return executable


def _load_by_pointer(directory: StoreDirectory, pointer: str, key: str, args, code):
    """The executable the pointer ``pointer`` leads to, or ``None``: no
    pointer, or one to an executable that is gone, or (with a warning, and
    the file at fault removed) a file that fails its checks."""
    instead = "lowering the program again"
    try:
        record = directory.read(pointer, "pointer", key)
        if record is None:
            return None
        module_key, digest = record.meta.get("executable"), record.meta.get("digest")
        if not (isinstance(module_key, str) and KEY.fullmatch(module_key)):
            raise StoredFileError(f"names {str(module_key)[:80]!r}")
    except Exception as error:  # noqa: BLE001  (any stored file: do without it)
        directory.refuse(pointer, error, instead)
        return None
    name = f"{module_key}.executable"
    try:
        executable, stored = _load_executable(directory, name, module_key, args, code)
    except Exception as error:  # noqa: BLE001
        directory.refuse(name, error, instead)
        return None
    if executable is not None and stored != digest:
        directory.refuse(pointer, StoredFileError("names another executable"), instead)
        return None
    return executable


def _persistent_cache_on() -> bool:
    return bool(
        jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir
    )


#: Per compiling thread (cells compile side by side): whether JAX wrote the
#: executable it compiled to its persistent cache.
_compiles = threading.local()


def _note_cache_write(event: str, **_) -> None:
    if event == _jax_private.PERSISTENT_CACHE_WRITE_EVENT:
        _compiles.written = True


@cache
def _listen_for_cache_writes() -> None:
    """Listen to JAX's events, once per process (JAX's listeners are the
    process's, and cannot be removed)."""
    jax.monitoring.register_event_listener(_note_cache_write)


def _compile_fresh(lowered: jax.stages.Lowered) -> tuple[jax.stages.Compiled, bool]:
    """``(lowered.compile(), whether XLA compiled it just now)``.

    Only such an executable may be stored: one that JAX loaded from its
    persistent cache serialises without its code on XLA:CPU (the stored copy
    then fails at its first call, "Function ... not found"). The evidence is
    JAX's own event for writing a fresh executable to that cache
    (:data:`r3jax._jax_private.PERSISTENT_CACHE_WRITE_EVENT`), recorded in
    the compiling thread; a JAX that renames it only makes this store miss,
    never load a broken executable. JAX writes no program with host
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


def _store_executable(
    directory: StoreDirectory,
    name: str,
    module_key: str,
    executable: jax.stages.Compiled,
) -> str:
    """Store ``executable`` as ``name`` with what loading it needs besides
    its arguments: its result structure and its devices; returns the
    record's digest (raises if it cannot be serialised, or would not load)."""
    data, _, out_tree = _jax_private.serialize_executable(executable)
    check_pickle(data)  # what would not load is not stored
    meta = {
        "devices": _jax_private.executable_device_ids(executable),
        "out_tree": tree_data(out_tree),
        "out_tree_text": str(out_tree),
    }
    return directory.write(name, "executable", module_key, meta, data)


def _load_executable(directory: StoreDirectory, name: str, module_key: str, args, code):
    """``(executable, digest)`` of the executable stored as ``name``, checked
    against ``args``, or ``(None, None)`` when there is none.

    Its argument structure is that of ``args``; a mismatch in their number,
    shapes or dtypes raises here, where the caller falls back, rather than at
    the call.
    """
    record = directory.read(name, "executable", module_key)
    if record is None:
        return None, None
    check_pickle(record.payload)
    meta = record.meta
    out_tree = tree_from_data(meta["out_tree"], code)
    if str(out_tree) != meta["out_tree_text"]:
        raise StoredFileError("describes its results inconsistently")
    by_id = {device.id: device for device in jax.devices()}
    executable = _jax_private.deserialize_executable(
        record.payload,
        jax.tree.structure((args, {})),
        out_tree,
        [by_id[i] for i in meta["devices"]],
    )
    expected = [(x.shape, x.dtype) for x in jax.tree.leaves(args)]
    stored = [(x.shape, x.dtype) for x in jax.tree.leaves(executable.args_info)]
    if stored != expected:
        raise ValueError("its arguments are not these")
    return executable, record.digest


def _lower_in(
    store: ProgramStore,
    directory: StoreDirectory,
    function,
    args,
    identity,
    out_shardings,
):
    """:func:`lower` with the store open."""
    jitted = jax.jit(function, out_shardings=out_shardings)
    code = store.code(identity)
    key = program_keys.program_key(code, identity, args, out_shardings)
    name = f"{key}.jaxexport"
    try:
        record = directory.read(name, "program", key)
        if record is not None:
            register([stored_type(type_, code) for type_ in record.meta["types"]])
            exported = jax.export.deserialize(bytearray(record.payload))
            # The exported module carries its own output shardings.
            return jax.jit(exported.call).lower(*args)
    except Exception as error:  # noqa: BLE001  (any stored file: do without it)
        directory.refuse(name, error, "tracing the program again")
    # Outside any handler: an error of the traced code propagates as itself.
    traced = jitted.trace(*args)
    try:
        exported = jax.export.export(jitted)(*args)  # reuses the trace
        types_ = namedtuple_types(exported.in_tree) | namedtuple_types(
            exported.out_tree
        )
        register(types_)
        data = exported.serialize()
        meta = {"types": sorted(type_name(cls) for cls in types_)}
        directory.write(name, "program", key, meta, data)
        return jax.jit(exported.call).lower(*args)
    except Exception as error:  # noqa: BLE001  (what the store cannot hold)
        warn(f"the program cannot be stored ({described(error)}); lowering it")
    return traced.lower()
