"""User code: ``package.module:Name`` import paths, and calls into what they name.

The task and feature-map registries import user objects by path (the current
directory is searched first, as ``python -m`` does, so that an object in
``./my_tasks.py`` is ``my_tasks:MyTask``; then the folder of the config that
names it) and call into them to check their contracts before anything is
compiled. Whatever such code raises,
``SystemExit`` included, becomes a :class:`ContractError` of one line naming
the path and the member; only ``KeyboardInterrupt`` passes through, so that
Ctrl-C still interrupts the command.
"""

import importlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: The longest exception message quoted in a :class:`ContractError`: a
#: traced function's error can run to pages.
MAX_MESSAGE = 200
#: The floating types a task's and a feature map's arrays may have: the
#: regression's sums of squared features lose every digit that matters in
#: float16 or bfloat16, and integers are no states at all.
FLOAT_DTYPES = ("float32", "float64")
#: What :func:`attribute_of` returns for an attribute that does not exist.
MISSING = object()


class ContractError(ValueError):
    """User code (a task, a feature map) that fails or breaks its contract.

    The message is one line that names the object (its import path or
    registered name) and the member at fault.
    """


def described(error: BaseException) -> str:
    """``Type: message`` of ``error`` on one line, abbreviated to
    :data:`MAX_MESSAGE` characters."""
    message = " ".join(str(error).split())
    if len(message) > MAX_MESSAGE:
        message = message[: MAX_MESSAGE - 3] + "..."
    kind = type(error).__name__
    return f"{kind}: {message}" if message else kind


def called(name: str, member: str, fn: Callable, *args: Any) -> Any:
    """``fn(*args)``; whatever it raises but ``KeyboardInterrupt`` becomes a
    :class:`ContractError` ``"<name>: <member> raised <Type>: <message>"``
    (one that is already a ContractError, from a nested check, passes)."""
    try:
        return fn(*args)
    except (KeyboardInterrupt, ContractError):
        raise
    except BaseException as error:  # noqa: BLE001  (SystemExit is the user's too)
        raise ContractError(f"{name}: {member} raised {described(error)}") from None


def attribute_of(obj: Any, attribute: str, name: str) -> Any:
    """``getattr(obj, attribute)``, or :data:`MISSING` when it has none; a
    lookup that raises anything else (a property, a module's ``__getattr__``)
    is a :class:`ContractError` naming ``name`` and the attribute."""
    try:
        return getattr(obj, attribute)
    except AttributeError:
        return MISSING
    except (KeyboardInterrupt, ContractError):
        raise
    except BaseException as error:  # noqa: BLE001
        raise ContractError(
            f"{name}: reading {attribute} raised {described(error)}"
        ) from None


def array_text(array: Any) -> str:
    """``float32[1, 2]``: the dtype and shape of an array or ShapeDtypeStruct."""
    return f"{array.dtype}{list(array.shape)}"


def check_floating(array: Any, what: str) -> None:
    """Raise :class:`ContractError` unless ``array``'s dtype is one of
    :data:`FLOAT_DTYPES`; ``what`` names it (``"<name>: reset's state.obs"``)."""
    if str(array.dtype) not in FLOAT_DTYPES:
        raise ContractError(
            f"{what} has dtype {array.dtype}; expected "
            f"{' or '.join(FLOAT_DTYPES)} (lower precision or integers would "
            "ruin the regression)"
        )


def split_import_path(path: str) -> tuple[str, str]:
    """``(module, attribute)`` of ``package.module:Name``, checked for its
    syntax alone (nothing is imported): both parts dotted Python identifiers.

    Raises:
      ValueError: for any other text.
    """
    module_name, _, attribute = path.partition(":")
    parts = module_name.split(".") + attribute.split(".")
    if not all(part.isidentifier() for part in parts):
        raise ValueError(
            f"expected package.module:Name (dotted Python identifiers), got {path!r}"
        )
    return module_name, attribute


def _add_to_path(folders: list[Path]) -> None:
    """Put each of ``folders`` that ``sys.path`` lacks on it, the first at its
    front and each other right after the one before.

    They stay there, so that a module found in one can import its
    neighbours, at once or later, as a script's own folder allows.
    """
    position = 0
    for folder in map(str, folders):
        if folder not in sys.path:
            sys.path.insert(position, folder)
        position = sys.path.index(folder) + 1


def import_path(path: str, config_dir: str | Path | None = None) -> Any:
    """The object ``Name`` (dots allowed) of ``package.module:Name``.

    The module is looked up in the working directory first, then in
    ``config_dir`` (the folder of the config that names it), then on the rest
    of ``sys.path``.

    Raises:
      ValueError: for a path that is not of that form (:func:`split_import_path`);
      ContractError: for a module found in none of those places (the message
        names the folders), one that raises anything at import (the error's
        type and message; ``SystemExit`` included, ``KeyboardInterrupt``
        re-raised), a missing attribute, or a lookup that raises.
    """
    module_name, attribute = split_import_path(path)
    folders = [Path.cwd()]
    if config_dir is not None:
        folders.append(Path(config_dir).resolve())
    _add_to_path(folders)
    try:
        module = importlib.import_module(module_name)
    except KeyboardInterrupt:
        raise
    except BaseException as error:  # noqa: BLE001  (any import failure is the user's)
        message = _import_failure(path, module_name, error, folders)
        raise ContractError(message) from None
    obj = module
    for part in attribute.split("."):
        obj = attribute_of(obj, part, path)
        if obj is MISSING:
            raise ContractError(
                f"{path}: module {module_name!r} has no attribute {attribute!r}"
            )
    return obj


def _import_failure(
    path: str, module_name: str, error: BaseException, folders: list[Path]
) -> str:
    """The message of a failed import of ``module_name`` for ``path``: where
    it was looked for when it is not there, else what its import raised."""
    missing = getattr(error, "name", None)
    prefixes = module_name.split(".")
    own = {".".join(prefixes[: i + 1]) for i in range(len(prefixes))}
    if isinstance(error, ModuleNotFoundError) and missing in own:
        places = [f"the working directory ({folders[0]})"]
        if len(folders) > 1 and folders[1] != folders[0]:
            places.append(f"beside the config ({folders[1]})")
        where = " or ".join(places)
        return f"{path}: cannot import {module_name!r}: not in {where}, nor installed"
    return f"{path}: cannot import {module_name!r} ({described(error)})"
