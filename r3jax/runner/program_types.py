"""What a stored program may name: its types, its pytree structures, and the
globals in an executable's pickle.

A stored file never makes anything be imported or run:

* the ``NamedTuple`` types that a stored program or executable names must be
  defined in r3jax, in the packages whose versions are in the program's key
  (:data:`TRACED_PACKAGES`), or in the run's own modules, and be imported
  already (:func:`stored_type`);
* pytree structures are stored as JSON data (:func:`tree_data`), read back
  through those types alone (:func:`tree_from_data`);
* an executable is JAX's own pickle of XLA's code, unpickled only after its
  opcodes are found to name nothing but classes and functions of JAX, jaxlib
  and NumPy (:func:`check_pickle`, read without running it).
"""

import pickletools
import sys
import threading
from pathlib import Path
from typing import Any

import jax

from r3jax import _jax_private
from r3jax.runner import provenance
from r3jax.runner.program_files import StoredFileError

#: The packages whose code ends up inside a traced program, by distribution,
#: with the module whose types a stored program may name.
TRACED_PACKAGES = {
    "jax": "jax",
    "jaxlib": "jaxlib",
    "mujoco": "mujoco",
    "mujoco-mjx": "mujoco.mjx",
    "numpy": "numpy",
    "optax": "optax",
    "evosax": "evosax",
    "flax": "flax",
}

#: The classes registered with ``jax.export``: a mirror of JAX's own registry,
#: which is the process's (a class cannot be registered twice, nor removed).
_REGISTERED: set[type] = set()
_REGISTERING = threading.Lock()


def is_namedtuple(cls) -> bool:
    return isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields")


def type_name(cls: type) -> str:
    """A class's import path, ``module:QualName``."""
    return f"{cls.__module__}:{cls.__qualname__}"


def namedtuple_types(treedef) -> set[type]:
    """Every ``NamedTuple`` class among the nodes of a pytree structure."""
    data = treedef.node_data()
    cls = data[0] if data else None
    found = {cls} if is_namedtuple(cls) else set()
    for child in treedef.children():
        found |= namedtuple_types(child)
    return found


def register(types_) -> None:
    """Let ``jax.export`` (de)serialise these ``NamedTuple`` classes by name.

    The serialised name is the class's import path, so a program stored by
    one process can name, and another find, every type in its signature:
    r3jax's own records and those of a user's task or improver alike.
    """
    with _REGISTERING:  # cells are traced side by side, in threads
        for cls in types_:
            if cls not in _REGISTERED:
                jax.export.register_namedtuple_serialization(
                    cls, serialized_name=type_name(cls)
                )
                _REGISTERED.add(cls)


def _allowed_module(name: str, code: provenance.CodeIdentity) -> bool:
    """Whether a stored file may name types of module ``name``: r3jax's, a
    traced package's (optax's optimiser states are in the learners'
    signatures), or one of the run's own modules (its file is in ``code``)."""
    roots = ("r3jax", *TRACED_PACKAGES.values())
    if any(name == root or name.startswith(f"{root}.") for root in roots):
        return True
    module = sys.modules.get(name)
    path = getattr(module, "__file__", None)
    return isinstance(path, str) and str(Path(path).resolve()) in code.files


def stored_type(name, code: provenance.CodeIdentity) -> type:
    """The ``NamedTuple`` class a stored file names as ``module:QualName``,
    looked up among the modules already imported (never importing one).

    Raises:
      StoredFileError: for a name of a module not allowed
        (:func:`_allowed_module`) or not imported, or of no such class.
    """
    if not isinstance(name, str) or ":" not in name:
        raise StoredFileError(f"names a type as {name!r}")
    module_name, _, qualname = name.partition(":")
    if not _allowed_module(module_name, code):
        raise StoredFileError(f"names type {name}, of no module of this run")
    obj = sys.modules.get(module_name)
    if obj is None:
        raise StoredFileError(f"names type {name}, whose module is not imported")
    for part in qualname.split("."):
        obj = getattr(obj, part, None)
    if not is_namedtuple(obj) or type_name(obj) != name:
        raise StoredFileError(f"names type {name}, which is no NamedTuple there")
    return obj


def tree_data(treedef) -> Any:
    """A pytree structure as JSON data: ``"*"`` a leaf, ``None``, and tuples,
    lists, dicts of string keys and ``NamedTuple`` records (by import path)
    of structures.

    Raises:
      ValueError: for any other node (a custom pytree node).
    """
    data = treedef.node_data()
    if data is None:
        return "*"
    kind, aux = data
    children = [tree_data(child) for child in treedef.children()]
    if kind is type(None):
        return None
    if kind in (tuple, list):
        return {kind.__name__: children}
    if kind is dict and all(isinstance(name, str) for name in aux):
        return {"dict": list(aux), "children": children}
    if is_namedtuple(kind):
        return {"namedtuple": type_name(kind), "children": children}
    raise ValueError(f"a pytree node of type {kind.__name__} cannot be stored")


def tree_from_data(data: Any, code: provenance.CodeIdentity):
    """The pytree structure :func:`tree_data` described (types by
    :func:`stored_type`)."""

    def example(node):
        if node == "*":
            return 0
        if node is None:
            return None
        if "tuple" in node:
            return tuple(map(example, node["tuple"]))
        if "list" in node:
            return list(map(example, node["list"]))
        children = list(map(example, node["children"]))
        if "dict" in node:
            return dict(zip(node["dict"], children, strict=True))
        return stored_type(node["namedtuple"], code)(*children)

    return jax.tree.structure(example(data))


_STRING_OPS = {
    "STRING",
    "BINSTRING",
    "SHORT_BINSTRING",
    "UNICODE",
    "BINUNICODE",
    "SHORT_BINUNICODE",
    "BINUNICODE8",
}
_UNKNOWN = object()


def check_pickle(data: bytes) -> None:
    """Refuse a pickle that names any global but a class or function of an
    already imported module of JAX, jaxlib or NumPy
    (:data:`r3jax._jax_private.PICKLED_MODULES`), read without running it
    (``pickletools``): what JAX's own executables name.

    Each name a ``STACK_GLOBAL`` takes is followed to the string that
    pushed it, directly or through the memo; one that cannot be, an
    extension code, and a dotted attribute (a way out of the module) are
    refused.

    Raises:
      StoredFileError: naming the global.
    """
    memo: dict[int, Any] = {}
    pushed: list = []  # the values of the latest pushes, _UNKNOWN if not strings
    for opcode, arg, _ in pickletools.genops(data):
        name = opcode.name
        if name in ("GLOBAL", "INST", "STACK_GLOBAL"):
            if name == "STACK_GLOBAL":
                module, attribute = pushed[-2:] if len(pushed) >= 2 else (None, None)
            else:
                module, _, attribute = arg.partition(" ")
            _check_global(module, attribute)
            pushed.append(_UNKNOWN)
        elif name.startswith("EXT"):
            raise StoredFileError("names a global by an extension code")
        elif name in _STRING_OPS:
            pushed.append(arg)
        elif name in ("GET", "BINGET", "LONG_BINGET"):
            pushed.append(memo.get(arg, _UNKNOWN))
        elif name in ("PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE"):
            index = len(memo) if name == "MEMOIZE" else arg
            memo[index] = pushed[-1] if pushed else _UNKNOWN
        elif name not in ("FRAME", "PROTO"):
            pushed.append(_UNKNOWN)


def _check_global(module, attribute) -> None:
    if not (isinstance(module, str) and isinstance(attribute, str)):
        raise StoredFileError("names a global that cannot be read without running it")
    allowed = module in ("jax", "numpy") or module.startswith(
        _jax_private.PICKLED_MODULES
    )
    if not allowed or module not in sys.modules or "." in attribute:
        raise StoredFileError(f"names {module}.{attribute}, which no executable does")
