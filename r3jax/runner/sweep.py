"""Sweeps: many settings of traced keys in one compiled program.

A config's ``sweep:`` block maps keys to lists of values::

    sweep:
      init_sigma: [0.1, 0.2, 0.4]
      task_params.init_high: [[0.5, 0.0], [2.0, 0.0]]
    sweep_mode: grid        # every combination (3 x 2 = 6 points); or zip

Keys that must move together form a *group*: a mapping under a name of its
own, whose lists are zipped (equal lengths) and then enter the grid as one
axis::

    sweep:
      perturbation: [0.2, 0.5, 1.0]
      p1_width:                         # one axis of 3: its lists side by side
        task_params.init_low: [[-0.5, 0.0], [-1.0, 0.0], [-2.0, 0.0]]
        task_params.init_high: [[0.5, 0.0], [1.0, 0.0], [2.0, 0.0]]

A *point* is one ``{key: value}`` assignment. Every key must be a traced
number of the config's kind (``kind.traced_keys(config)``, a mapping's entry
such as ``optimizer.learning_rate`` among them) or a task parameter
(``task_params.<name>``): those enter the
compiled program as array leaves, so the points of a cell are one more
``vmap`` axis of one program, beside trials and scenarios, and every point
sees the same trial keys (common random numbers). Keys that fix shapes or
loop lengths (:data:`SHAPE_KEYS`) cannot be swept this way; ``episodes``
stays the cell axis, one program per ``M``.
"""

import dataclasses
import itertools
import math
import typing
from typing import Any

from r3jax.runner.config import BaseConfig, ConfigError, coerce, shown, validate

#: The shared keys that change shapes or loop lengths: each value is its own
#: program (a kind's may too: any key it does not trace).
SHAPE_KEYS = ("episodes", "steps", "folds", "trials", "eval_episodes", "nu_grid")
TASK_PREFIX = "task_params."


def _check_key(kind, config: BaseConfig, key: Any, source: str) -> None:
    where = f"sweep.{key}"
    if not isinstance(key, str):
        raise ConfigError(source, "sweep", f"keys must be strings, got {key!r}")
    if key.startswith(TASK_PREFIX):
        if not key[len(TASK_PREFIX) :]:
            raise ConfigError(source, where, "names no task parameter")
        return
    traced = kind.traced_keys(config)
    fields = {f.name for f in dataclasses.fields(config)}
    if key in SHAPE_KEYS or (key in fields and key not in traced and key != "sweep"):
        other = " (episodes is the cell axis: list its values there)"
        raise ConfigError(
            source,
            where,
            "changes the program's shapes and cannot be swept in one program"
            + (other if key == "episodes" else ""),
        )
    if key not in traced:
        raise ConfigError(
            source,
            where,
            f"is not a traced key of kind {config.kind}: sweep one of "
            f"{', '.join(traced)} or task_params.<name>",
        )


def _value_list(kind, config, key, values, source) -> list | tuple:
    """One key's list of values, checked for its key and its form alone (a
    non-empty list); the values themselves are not looked at."""
    _check_key(kind, config, key, source)
    where = f"sweep.{key}"
    if not isinstance(values, list | tuple):
        message = f"must be a list of values, got {shown(values)}"
        raise ConfigError(source, where, message)
    if not values:
        raise ConfigError(source, where, "must list at least one value")
    return values


def _column(kind, config, key, values, hints, source) -> list:
    """One key's checked list of values."""
    values = _value_list(kind, config, key, values, source)
    if "." in key:  # a task parameter, a mapping's entry
        return list(values)  # checked with the point's whole config
    try:
        return [coerce(v, hints[key], key) for v in values]
    except TypeError as error:
        raise ConfigError(source, f"sweep.{key}", str(error)) from None


def _equal_lengths(lengths: dict[str, int], source: str, where: str) -> int:
    """The common length of lists zipped together, or ConfigError at ``where``."""
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{key}: {n}" for key, n in lengths.items())
        message = f"zip needs lists of equal length ({listed})"
        raise ConfigError(source, where, message)
    return next(iter(lengths.values()))


def sweep_size(kind, config: BaseConfig, source: str = "<config>") -> int:
    """The number of points of ``config.sweep`` (1 without a sweep), from the
    lengths of its lists alone: the product of the axes' lengths for ``grid``,
    their common length for ``zip`` (a group is one axis, its lists' common
    length).

    Every key and the form of every list are checked, but no value is, and
    no point is built: a sweep of more than ``max_sweep_points`` points is
    refused in time proportional to the number of keys, however many points
    it describes.

    Raises:
      ConfigError: as :func:`sweep_points`, for a key that names nothing or
        changes shapes, a value list that is empty or not a list, an empty
        group, a key twice, lists of unequal length where they are zipped,
        or more points than ``max_sweep_points``.
    """
    lengths, keys = {}, []
    for name, values in config.sweep.items():
        if isinstance(values, dict):
            if not values:
                raise ConfigError(source, f"sweep.{name}", "an empty group")
            group = {
                key: len(_value_list(kind, config, key, v, source))
                for key, v in values.items()
            }
            lengths[name] = _equal_lengths(group, source, f"sweep.{name}")
            keys += group
        else:
            lengths[name] = len(_value_list(kind, config, name, values, source))
            keys.append(name)
    if len(set(keys)) != len(keys):
        raise ConfigError(source, "sweep", f"a key appears twice: {keys}")
    if not lengths:
        return 1
    if config.sweep_mode == "zip":
        count = _equal_lengths(lengths, source, "sweep")
    else:
        count = math.prod(lengths.values())
    if count > config.max_sweep_points:
        raise ConfigError(
            source,
            "sweep",
            f"{count} points exceed max_sweep_points = {config.max_sweep_points}",
        )
    return count


def sweep_axes(kind, config: BaseConfig, source: str = "<config>") -> list[tuple]:
    """The sweep's axes: ``[(name, [row {key: value}, ...]), ...]``.

    A plain key is an axis of its own; a group (a mapping of keys) is one axis
    whose rows zip its lists. In ``zip`` mode all axes are zipped in turn. The
    sweep's size is checked first (:func:`sweep_size`), before any value.
    """
    sweep_size(kind, config, source)
    hints = typing.get_type_hints(type(config))
    axes = []
    for name, values in config.sweep.items():
        if isinstance(values, dict):
            columns = {
                key: _column(kind, config, key, v, hints, source)
                for key, v in values.items()
            }
            rows = zip(*columns.values(), strict=True)
            axes.append((name, [dict(zip(columns, row, strict=True)) for row in rows]))
        else:
            column = _column(kind, config, name, values, hints, source)
            axes.append((name, [{name: v} for v in column]))
    return axes


def sweep_points(
    kind, config: BaseConfig, source: str = "<config>"
) -> tuple[dict, ...]:
    """The points of ``config.sweep`` in sweep order; ``({},)`` without a sweep.

    ``grid`` is row-major over the axes (the last varies fastest). The number
    of points is checked against ``max_sweep_points`` from the lists' lengths
    before any value is checked or any point built (:func:`sweep_size`);
    then every point is checked as a whole config (:func:`point_config`), so
    a value outside its key's domain is refused here, before anything runs.

    Raises:
      ConfigError: naming ``sweep.<key>`` for a key that names nothing or
        changes shapes, an empty or non-list value list, a value of the wrong
        type, ``zip`` lists (or a group's lists) of unequal length, or more
        points than ``max_sweep_points``.
    """
    if not config.sweep:
        return ({},)
    rows_per_axis = [rows for _, rows in sweep_axes(kind, config, source)]
    if config.sweep_mode == "zip":
        combos = zip(*rows_per_axis, strict=True)
    else:
        combos = itertools.product(*rows_per_axis)
    points = tuple({k: v for row in combo for k, v in row.items()} for combo in combos)
    for point in points:
        point_config(kind, config, point, source)
    return points


def point_config(kind, config: BaseConfig, point: dict, source: str = "<config>"):
    """The config of one sweep point: ``config`` with the point's values set.

    The result has no sweep of its own; it is validated like any config, with
    errors naming the swept key.
    """
    task_params = dict(config.task_params)
    replaced = {}
    for key, value in point.items():
        if key.startswith(TASK_PREFIX):
            task_params[key[len(TASK_PREFIX) :]] = value
        elif "." in key:  # an entry of a mapping (optimizer.learning_rate)
            head, _, name = key.partition(".")
            mapping = replaced.get(head, getattr(config, head))
            replaced[head] = {**mapping, name: value}
        else:
            replaced[key] = value
    resolved = dataclasses.replace(
        config, sweep={}, task_params=task_params, **replaced
    )
    try:
        validate(kind, resolved, source)
    except ConfigError as error:
        key = error.key if error.key in point else None
        if key is None:
            raise
        raise ConfigError(
            source, f"sweep.{key}", f"value {point[key]!r}: {error.message}"
        ) from None
    return resolved


def axis_labels(kind, config: BaseConfig) -> list[list]:
    """``[[axis name, [row label, ...]], ...]``: what a heat map's ticks say.

    A group's rows are labelled by the value of its last key, so list the key
    that reads best last (``init_high`` for a half-width).
    """
    return [
        [name, [_text(list(row.values())[-1]) for row in rows]]
        for name, rows in sweep_axes(kind, config)
    ]


def _text(value) -> str:
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_text(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def display_key(key: str) -> str:
    """How the outputs name a swept key (or a group's axis): as the config
    writes it, ``task_params.friction`` or ``optimizer.learning_rate``.

    ``curves.csv``'s columns, the table's and the plots' labels name keys by
    this function, and ``summary.json``'s ``points`` and ``sweep_axes`` hold
    the keys as they are: a name seen in one output is found, as it is, in
    the others and in the YAML.
    """
    return key


def assignment_label(key: str, value) -> str:
    """``key=value`` as a label shows it: ``task_params.friction=0.1``."""
    return f"{display_key(key)}={_text(value)}"


def point_label(point: dict) -> str:
    """A short label: ``init_sigma=0.1, task_params.init_high=[2.0, 0.0]``."""
    if not point:
        return "unswept"
    return ", ".join(assignment_label(key, value) for key, value in point.items())
