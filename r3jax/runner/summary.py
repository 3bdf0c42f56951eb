"""``summary.json``, the terminal table and ``curves.csv`` of a run.

Returns are the untransformed expected returns ``J(theta)``, as the paper plots
them; for a task with several subsystems the total is the sum of their
returns. A standard error is ``std / sqrt(trials)`` (``ddof = 1``); a paired
difference's standard error is that of the per-trial differences.

Without a sweep the summary holds the kind's fields as they always were. With
one, ``points`` lists the sweep points (``{key: value}``, in sweep order) and
every curve gains a leading point axis: ``return[M][scenario]`` is then a
list of ``P`` curves, and the kind adds what it says across points (its
``sweep_summary``: for iterated runs, each scenario's best point). The kind's
metadata (``M``, ``nu``, ``scenarios``, ...) is never stacked.
"""

import csv
import io
from typing import Any

import numpy as np


def mean_and_se(values: np.ndarray, axis: int = 0) -> tuple[list, list]:
    """Mean and standard error over ``axis`` (the trials), as lists."""
    values = np.asarray(values, np.float64)
    count = values.shape[axis]
    se = (
        values.std(axis=axis, ddof=1) / np.sqrt(count)
        if count > 1
        else 0 * values.mean(axis)
    )
    return values.mean(axis=axis).tolist(), np.asarray(se).tolist()


def point_arrays(cells: dict, index: int | None) -> dict:
    """One sweep point's arrays of every cell (``index=None``: unswept)."""
    if index is None:
        return cells
    return {
        name: {key: value[index] for key, value in arrays.items()}
        for name, arrays in cells.items()
    }


def _stack(per_point: list) -> Any:
    """Nested dicts of curves -> the same dicts with a leading point axis."""
    first = per_point[0]
    if isinstance(first, dict):
        return {key: _stack([p[key] for p in per_point]) for key in first}
    return list(per_point)


def summarise(config, task, cells: dict, points: list) -> dict:
    """The summary dictionary of a finished run."""
    from r3jax.runner.kinds import kind_of

    kind = kind_of(config)
    swept = bool(config.sweep)
    per_point = [
        kind.summarise_point(p.config, point_arrays(cells, i if swept else None), task)
        for i, p in enumerate(points)
    ]
    summary: dict[str, Any] = {
        "experiment": config.experiment,
        "kind": config.kind,
        "task": config.task,
        **kind.metadata(config),
        "points": [p.values for p in points],
    }
    if swept:
        from r3jax.runner.sweep import axis_labels

        summary["sweep_axes"] = axis_labels(config)
    summary.update(_stack(per_point) if swept else per_point[0])
    if swept:
        summary.update(kind.sweep_summary(config, per_point))
    return summary


def per_point_summaries(summary: dict) -> list[dict]:
    """The summary of each point, un-stacked (a one-element list unswept)."""
    count = len(summary["points"])
    if not any(summary["points"]):
        return [summary]

    def pick(value, i):
        if isinstance(value, dict):
            return {key: pick(v, i) for key, v in value.items()}
        return value[i]

    from r3jax.runner.kinds import KINDS

    kind = KINDS[summary["kind"]]
    fixed = (
        set(kind.METADATA)
        | set(kind.SWEEP_KEYS)
        | {
            "experiment",
            "kind",
            "task",
            "points",
            "sweep_axes",
            "trials",
            "timing",
        }
    )
    return [
        {
            key: value if key in fixed else pick(value, i)
            for key, value in summary.items()
        }
        for i in range(count)
    ]


def table(summary: dict) -> str:
    """A plain-text table of the headline numbers: a row per point (and
    scenario, for iterated runs)."""
    from r3jax.runner.kinds import KINDS
    from r3jax.runner.sweep import point_label

    kind = KINDS[summary["kind"]]
    labels = [point_label(point) for point in summary["points"]]
    width = max(5, *map(len, labels))
    lines = [kind.TABLE_HEADER.format(point="point", width=width)]
    for label, point_summary in zip(labels, per_point_summaries(summary), strict=True):
        lines += kind.table_rows(point_summary, label.ljust(width))
    return "\n".join(lines)


def curves_csv(config, cells: dict, points: list) -> str:
    """``curves.csv``: long format, one row per point, ``M``, scenario, trial
    and iteration (or ``nu``), with the swept keys as the first columns."""
    from r3jax.runner.experiments import cell_name
    from r3jax.runner.kinds import kind_of

    kind = kind_of(config)
    swept = bool(config.sweep)
    keys = list(points[0].values)
    blocks = []
    for i, point in enumerate(points):
        per_cell = point_arrays(cells, i if swept else None)
        for m in config.episodes:
            columns, rows = kind.csv_rows(point.config, per_cell[cell_name(m)], m)
            if not blocks:
                blocks.append(_csv_lines([("point", *keys, "M", *columns)]))
            prefix = (i, *(_plain(point.values[k]) for k in keys), m)
            blocks.append(_csv_lines(rows, prefix))
    return "".join(blocks)


def _csv_lines(rows: list, prefix: tuple = ()) -> str:
    """``prefix + row`` for each of ``rows``, as ``csv.writer`` writes them
    (``lineterminator="\\n"``), in three quarters of the time.

    A 200-trial Fig. 6 run writes 36,000 rows of 16 fields, and most of the
    time goes into ``repr`` of its floats, which both ways do alike. What is
    saved is ``csv.writer``'s deciding, field by field, how to write each:
    here every row goes through one format string made from the first row. A
    number or a boolean is written as ``repr()`` gives it, as ``csv`` does, and
    a column of strings as it is once no string in it needs quoting. Rows with
    anything else (``None``, a string that needs quotes, a column whose type
    changes between rows, rows of different lengths, a single field) go
    through ``csv.writer``.
    """
    head = io.StringIO()
    writer = csv.writer(head, lineterminator="\n")
    first = rows[0] if rows else ()
    types = tuple(map(type, first))
    plain = all(t in (int, float, bool, str) for t in types) and {
        tuple(map(type, row)) for row in rows
    } == {types}
    # csv quotes a row's only field when it is empty: two fields at least.
    plain = plain and len(prefix) + len(types) >= 2
    if plain:
        text_columns = [j for j, t in enumerate(types) if t is str]
        distinct = {row[j] for j in text_columns for row in rows}
        plain = not any(_needs_quotes(text) for text in distinct)
    if not plain:
        writer.writerows(prefix + tuple(row) for row in rows)
        return head.getvalue()
    lead = []
    if prefix:
        # The prefix, quoted as csv quotes it, is the same on every row;
        # written beside a field, as in the rows, so that a lone empty one is
        # not quoted.
        writer.writerow((*prefix, ""))
        lead = [head.getvalue().removesuffix(",\n").replace("%", "%%")]
    fields = ["%s" if t is str else "%r" for t in types]  # repr: as csv does
    line = ",".join(lead + fields) + "\n"
    return "".join([line % tuple(row) for row in rows])


def _needs_quotes(text: str) -> bool:
    """Whether ``csv``'s minimal quoting would quote this field."""
    return any(c in text for c in ',"\r\n')


def _plain(value):
    """A CSV cell: numbers as Python numbers, lists joined by spaces."""
    if isinstance(value, list | tuple | np.ndarray):
        return " ".join(str(_plain(v)) for v in np.ravel(value))
    if isinstance(value, np.generic):
        return value.item()
    return value
