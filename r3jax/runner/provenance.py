"""A run's code identity: every source file that shapes its numbers, hashed.

A compiled program is a function of its config *and* of the code that was
traced into it: r3jax itself, the MJCF models it loads, and a user's task and
feature-map modules together with every module those import that is the
user's own (not installed in site-packages, not the standard library),
transitively. :func:`code_identity` hashes all of them, so that the program
store (:mod:`r3jax.runner.programs`) and the run directory
(:mod:`r3jax.runner.store`) notice an edit to any of them, a module
two imports away included.

A user module's imports are found by reading its source (``import x``,
``from x import y`` and ``from . import y``, at any depth of the file,
inside functions too, and ``importlib.import_module("x")`` or
``__import__("x")`` with a literal name), not by watching what Python
happened to import, so the answer does not depend on what else the process
has loaded, and finding them imports nothing. A module named by a computed
string, and any file that is not a module (data a task reads), is not
covered.
"""

import ast
import functools
import hashlib
import importlib.machinery
import importlib.util
import json
import site
import sys
import sysconfig
import types
from collections.abc import Iterable
from functools import cache
from importlib import metadata, resources
from pathlib import Path
from typing import NamedTuple

#: The package whose own files are hashed as ``r3jax/...``.
_PACKAGE_ROOT = Path(__file__).resolve().parents[1]


class CodeIdentity(NamedTuple):
    """The files a run's computation depends on, and one digest of them all.

    ``files`` maps a file's name to the SHA-256 of its bytes: r3jax's own as
    ``r3jax/<path in the package>``, the models as ``r3jax/models/<name>``,
    a user's modules by their absolute path. ``digest`` is the SHA-256 of
    ``files`` as canonical JSON, with r3jax's version.
    """

    version: str
    digest: str
    files: dict[str, str]


def version() -> str:
    """The installed r3jax's version (``"unknown"`` when run from a bare
    source tree)."""
    try:
        return metadata.version("r3jax")
    except metadata.PackageNotFoundError:
        return "unknown"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@cache
def r3jax_files() -> dict[str, str]:
    """r3jax's own sources and the MJCF models it loads, hashed.

    The models are read where the task reads them (``importlib.resources``
    of ``r3jax.models``), so an installed wheel hashes its own copies.
    """
    files = {
        f"r3jax/{path.relative_to(_PACKAGE_ROOT).as_posix()}": _sha256(path)
        for path in sorted(_PACKAGE_ROOT.rglob("*.py"))
    }
    try:
        models = resources.files("r3jax.models")
        for entry in sorted(models.iterdir(), key=lambda e: e.name):
            if entry.name.endswith(".xml") and entry.is_file():
                digest = hashlib.sha256(entry.read_bytes()).hexdigest()
                files[f"r3jax/models/{entry.name}"] = digest
    except ModuleNotFoundError:  # a bare source tree without the package
        for path in sorted(_PACKAGE_ROOT.parent.glob("models/*.xml")):
            files[f"r3jax/models/{path.name}"] = _sha256(path)
    return files


@cache
def _installed_roots() -> tuple[Path, ...]:
    """Folders whose modules are installed code: the standard library and
    every site-packages (their versions name them; they are not hashed)."""
    paths = sysconfig.get_paths()
    roots = {paths.get(name) for name in ("stdlib", "platstdlib", "purelib", "platlib")}
    roots |= set(getattr(site, "getsitepackages", list)())
    user_site = getattr(site, "getusersitepackages", lambda: None)()
    roots.add(user_site)
    return tuple(Path(root).resolve() for root in roots if root)


def _is_users(path: Path) -> bool:
    """Whether ``path`` is a user's own source: not r3jax's, not installed."""
    if path.is_relative_to(_PACKAGE_ROOT):
        return False
    return not any(path.is_relative_to(root) for root in _installed_roots())


def _spec(name: str):
    """The import spec of module ``name``, found without importing anything
    (``importlib.util.find_spec`` would import a dotted name's parents):
    ``None`` when there is none."""
    module = sys.modules.get(name)
    if module is not None:
        return getattr(module, "__spec__", None)
    parent, _, _ = name.rpartition(".")
    try:
        if not parent:
            return importlib.util.find_spec(name)
        locations = getattr(_spec(parent), "submodule_search_locations", None)
        if not locations:
            return None
        return importlib.machinery.PathFinder.find_spec(name, list(locations))
    except (ImportError, ValueError):  # a malformed name, a broken finder
        return None


def _module_file(name: str) -> Path | None:
    """The source file of module ``name``, or ``None`` (built-in, frozen,
    namespace package, not found)."""
    module = sys.modules.get(name)
    # A script run as __main__ has a file but no spec.
    origin = getattr(module, "__file__", None) if module is not None else None
    if origin is None:
        spec = _spec(name)
        if spec is None or not getattr(spec, "has_location", False):
            return None
        origin = spec.origin
    if not isinstance(origin, str):
        return None
    path = Path(origin).resolve()
    return path if path.suffix == ".py" and path.is_file() else None


def _imported_names(source: str, module: str, is_package: bool) -> set[str]:
    """Absolute names of every module a source file may import: each
    ``import a.b`` as ``a`` and ``a.b``, each ``from p import q`` as ``p``
    and ``p.q`` (``q`` may be a submodule), relative imports resolved, and
    the literal names given to ``import_module`` and ``__import__``."""
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return set()
    package = module if is_package else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                names |= {".".join(parts[: i + 1]) for i in range(len(parts))}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".") if package else []
                up = node.level - 1
                if up > len(base_parts):
                    continue
                base_parts = base_parts[: len(base_parts) - up]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if not base:
                continue
            parts = base.split(".")
            names |= {".".join(parts[: i + 1]) for i in range(len(parts))}
            names |= {f"{base}.{alias.name}" for alias in node.names}
        elif isinstance(node, ast.Call) and _is_import_call(node):
            parts = node.args[0].value.split(".")
            names |= {".".join(parts[: i + 1]) for i in range(len(parts))}
    return names


def _is_import_call(node: ast.Call) -> bool:
    """Whether ``node`` is ``import_module("a.b")`` (``importlib.`` or not)
    or ``__import__("a.b")``, with an absolute literal name."""
    function = node.func
    called = getattr(function, "attr", None) or getattr(function, "id", None)
    if called not in ("import_module", "__import__") or not node.args:
        return False
    first = node.args[0]
    return (
        isinstance(first, ast.Constant)
        and isinstance(first.value, str)
        and bool(first.value)
        and not first.value.startswith(".")
    )


def user_files(modules: Iterable[str]) -> dict[str, str]:
    """The user's own source files among ``modules`` and, transitively,
    among everything they import, hashed by absolute path.

    ``modules`` are module names (a task's ``type(task).__module__``, the
    module part of a ``package.module:name`` feature map); r3jax's own and
    installed ones are skipped, since :func:`r3jax_files` and the package
    versions cover them.
    """
    files: dict[str, str] = {}
    pending = list(modules)
    seen: set[str] = set()
    while pending:
        name = pending.pop()
        if name in seen or not name:
            continue
        seen.add(name)
        # Importing a.b runs a/__init__.py too.
        parent = name.rpartition(".")[0]
        if parent:
            pending.append(parent)
        path = _module_file(name)
        if path is None or not _is_users(path):
            continue
        try:
            source = path.read_bytes()
        except OSError:
            continue
        files[str(path)] = hashlib.sha256(source).hexdigest()
        text = source.decode("utf-8", errors="replace")
        pending.extend(_imported_names(text, name, path.name == "__init__.py"))
    return files


def code_identity(modules: Iterable[str] = ()) -> CodeIdentity:
    """The code identity of a run whose user code lives in ``modules``.

    Args:
      modules: names of the modules of the run's task and feature maps (any
        others are harmless: r3jax's own and installed ones are skipped).
    """
    files = {**r3jax_files(), **user_files(modules)}
    release = version()
    text = json.dumps({"version": release, "files": files}, sort_keys=True)
    return CodeIdentity(release, hashlib.sha256(text.encode()).hexdigest(), files)


def changed_files(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """The names whose digests differ between two ``CodeIdentity.files``,
    including those present in only one, sorted."""
    names = set(before) | set(after)
    return sorted(name for name in names if before.get(name) != after.get(name))


def defining_modules(*objects) -> tuple[str, ...]:
    """The names of the modules that define ``objects`` (for an instance, its
    class's module; for a ``functools.partial``, its function's; a module
    names itself): what :func:`code_identity` starts from."""
    names = []
    for obj in objects:
        if isinstance(obj, types.ModuleType):
            names.append(obj.__name__)
            continue
        while isinstance(obj, functools.partial):
            obj = obj.func
        owner = obj if isinstance(obj, type) or callable(obj) else type(obj)
        name = getattr(owner, "__module__", None)
        if name is None or not isinstance(name, str):
            name = type(obj).__module__
        names.append(name)
    return tuple(names)
