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

Two fields say what went wrong:

* ``clamped_fraction`` (stacked over points, as a curve is): per ``M``, the
  share of the EM learners' episodes whose return Eq. (9) clamped
  (``return_transform: paper``; 0 under ``exp``), by scenario for
  ``iterated`` (``{M: {scenario: share}}``, the scenarios of R^3's family
  and R3-basis) and one number for ``one_step`` (``{M: share}``);
* ``non_finite`` (over the whole run, never stacked): one record per run
  (``M``, sweep ``point``, ``scenario``, ``trial``, as far as the kind has
  them) and ``what`` went non-finite, ``"return"`` or ``"policy"``, with the
  first ``iteration`` (1-based, as in ``curves.csv``) where it did
  (:func:`non_finite`); empty when all is finite.

``summary.json`` is strict JSON (:func:`strict_json`): a number that is not
finite is ``null``, whether it is not applicable (a curve that a scenario does
not compute, as its IWCV curve with a fixed ``nu``; a difference to a scenario
that does not run) or the mean of runs that went non-finite.
"""

import csv
import io
import math
from typing import Any, NamedTuple

import numpy as np

from r3jax.runner.kind import cell_name


def mean_and_se(values: np.ndarray, axis: int = 0) -> tuple[list, list]:
    """Mean and standard error over ``axis`` (the trials), as lists.

    Non-finite values give NaN (``null`` in ``summary.json``) without NumPy's
    warnings: the run reports them once, in ``non_finite``.
    """
    values = np.asarray(values, np.float64)
    count = values.shape[axis]
    with np.errstate(invalid="ignore", over="ignore"):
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


def summarise(kind, config, task, cells: dict, points: list) -> dict:
    """The summary dictionary of a finished run of ``kind``."""
    swept = bool(config.sweep)
    per_point = []
    for i, p in enumerate(points):
        arrays = point_arrays(cells, i if swept else None)
        per_point.append(
            {
                **kind.summarise_point(p.config, arrays, task),
                "clamped_fraction": clamped_fraction(kind, config, arrays),
            }
        )
    summary: dict[str, Any] = {
        "experiment": config.experiment,
        "kind": config.kind,
        "task": config.task,
        **kind.metadata(config),
        "points": [p.values for p in points],
    }
    if swept:
        from r3jax.runner.sweep import axis_labels

        summary["sweep_axes"] = axis_labels(kind, config)
    summary.update(_stack(per_point) if swept else per_point[0])
    if swept:
        summary.update(kind.sweep_summary(config, per_point))
    summary["non_finite"] = non_finite(kind, config, task, cells, points)
    return summary


#: The summary's fields about the whole run, never stacked over points.
RUN_KEYS = ("non_finite", "r3jax_version", "code_digest")


def clamped_fraction(kind, config, cells_point: dict) -> dict:
    """One point's ``clamped_fraction`` (module doc): the mean of each cell's
    ``clamped`` array (the share of each dataset's returns that Eq. (9)
    clamped) over every axis but the kind's ``scenario`` axis
    (``kind.CLAMPED_AXES``). A scenario that does not report it (NaN: a
    learner without EM weights) is left out, and so is a cell without the
    array."""
    axes = kind.CLAMPED_AXES
    out: dict[str, Any] = {}
    for m in config.episodes:
        shares = cells_point[cell_name(m)].get("clamped")
        if shares is None:
            continue
        shares = np.asarray(shares, np.float64)
        if "scenario" not in axes:
            out[str(m)] = float(shares.mean())
            continue
        by_scenario = np.moveaxis(shares, axes.index("scenario"), 0)
        out[str(m)] = {
            name: float(values.mean())
            for name, values in zip(
                kind.labels(config)["scenario"], by_scenario, strict=True
            )
            if not np.isnan(values).all()
        }
    return out


class Watched(NamedTuple):
    """An array of one point's cell that holds returns or the policy, which
    :func:`non_finite` checks."""

    values: np.ndarray  # its entries, those that hold no value by design finite
    axes: tuple[str, ...]  # the name of each axis: "scenario", "trial", ...
    what: str  # "return" or "policy"
    # For an array without an "iteration" axis: the iteration (1-based) whose
    # values it holds, if any (the policy after the last update: L + 1).
    iteration: int | None = None


#: The axes that tell runs apart in ``non_finite``'s records, after ``M`` and
#: the sweep point; the others but ``iteration`` are reduced.
RUN_AXES = ("scenario", "trial")


def non_finite(kind, config, task, cells: dict, points: list) -> list[dict]:
    """``summary.json``'s ``non_finite``: a record per run and ``what`` whose
    returns or policy hold a NaN or an infinity.

    Kind-independent: each kind names its watched arrays and their axes
    (``kind.watched(config, task, arrays) -> [Watched]``, one point's arrays
    of one cell); a record holds ``M``, ``point``, each of :data:`RUN_AXES`
    that the arrays have (``scenario`` by name), ``what``, and ``iteration``,
    the first iteration where any of the run's arrays of that ``what`` is
    not finite (where the arrays have one). Records come in the order of
    ``M``, point, scenario, trial and ``what``.
    """
    swept = bool(config.sweep)
    labels = kind.labels(config)
    iterations: dict[tuple, list[int]] = {}  # (M, point, run, what) -> firsts
    for m_index, m in enumerate(config.episodes):
        for point in range(len(points)):
            arrays = point_arrays(cells, point if swept else None)[cell_name(m)]
            for array in kind.watched(config, task, arrays):
                for run, iteration in _first_non_finite(array):
                    known = iterations.setdefault((m_index, point, run, array.what), [])
                    known += [] if iteration is None else [iteration]
    records = []
    for (m_index, point, run, what), known in sorted(iterations.items()):
        record: dict[str, Any] = {"M": config.episodes[m_index], "point": point}
        for name, index in run:
            record[name] = labels[name][index] if name in labels else index
        record["what"] = what
        if known:
            record["iteration"] = min(known)
        records.append(record)
    return records


def _first_non_finite(array: Watched):
    """``(((axis, index), ...), first iteration)`` of every run of ``array``
    (its indices along :data:`RUN_AXES`) with a non-finite entry."""
    bad = ~np.isfinite(np.asarray(array.values, np.float64))
    run_axes = [a for a in RUN_AXES if a in array.axes]
    timed = "iteration" in array.axes
    keep = run_axes + (["iteration"] if timed else [])
    reduce = tuple(i for i, a in enumerate(array.axes) if a not in keep)
    bad = bad.any(axis=reduce) if reduce else bad
    left = [a for a in array.axes if a in keep]  # the axes left, in their order
    bad = np.transpose(bad, [left.index(a) for a in keep])
    hit = bad.any(axis=-1) if timed else bad
    for index in zip(*np.nonzero(hit), strict=True):
        run = tuple((name, int(i)) for name, i in zip(run_axes, index, strict=True))
        yield run, int(bad[index].argmax()) + 1 if timed else array.iteration


def strict_json(value: Any) -> Any:
    """``value`` as strict JSON data: every number that is not finite (NaN,
    ``inf``) becomes ``None`` (``null``), NumPy scalars and arrays Python
    numbers and lists, tuples lists; what ``json.dumps(..., allow_nan=False)``
    then writes, any strict parser reads."""
    if isinstance(value, dict):
        return {key: strict_json(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(item) for item in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        number = float(value)
        return number if math.isfinite(number) else None
    return value


def run_warnings(summary: dict) -> list[str]:
    """The warnings a finished run prints, one line each, from its summary:
    Eq. (9)'s clamp reached (``clamped_fraction``), and runs that went
    non-finite (``non_finite``)."""
    lines = []
    swept = any(summary.get("points", [{}]))
    shares = []  # (share, where)
    for m, value in summary.get("clamped_fraction", {}).items():
        by_scenario = value if isinstance(value, dict) else {None: value}
        for scenario, per_point in by_scenario.items():
            for point, share in enumerate(per_point if swept else [per_point]):
                where = f"M = {m}" + (f", point {point}" if swept else "")
                whose = f"{scenario}'s episodes" if scenario else "the episodes"
                shares.append((share, f"{whose} at {where}"))
    if any(share > 0 for share, _ in shares):
        share, where = max(shares, key=lambda item: item[0])
        lines.append(
            f"Eq. (9) clamped the returns of {share:.0%} of {where} (the most "
            "of any; summary.json: clamped_fraction): every return above "
            "-2e-05 gets the same EM weight, and EM learns little; for rewards "
            "that are not costs set return_transform: exp"
        )
    records = summary.get("non_finite", [])
    if records:
        first = min(records, key=lambda r: r.get("iteration") or 0)
        shown = {"M": "M = {}", "scenario": "{}", "point": "point {}"}
        shown["trial"] = "trial {}"
        where = ", ".join(
            form.format(first[key]) for key, form in shown.items() if key in first
        )
        when = f" at iteration {first['iteration']}" if "iteration" in first else ""
        runs = {
            tuple(r.get(k) for k in ("M", "point", "scenario", "trial"))
            for r in records
        }
        lines.append(
            f"non-finite results in {len(runs)} run(s) (summary.json: "
            f"non_finite, null in the means); first: the {first['what']} of "
            f"{where}{when}"
        )
    return lines


def per_point_summaries(kind, summary: dict) -> list[dict]:
    """The summary of each point, un-stacked (a one-element list unswept)."""
    count = len(summary["points"])
    if not any(summary["points"]):
        return [summary]

    def pick(value, i):
        if isinstance(value, dict):
            return {key: pick(v, i) for key, v in value.items()}
        return value[i]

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
            *RUN_KEYS,
        }
    )
    return [
        {
            key: value if key in fixed else pick(value, i)
            for key, value in summary.items()
        }
        for i in range(count)
    ]


def table(kind, summary: dict) -> str:
    """A plain-text table of the headline numbers: a row per point (and
    scenario, for iterated runs)."""
    from r3jax.runner.sweep import point_label

    labels = [point_label(point) for point in summary["points"]]
    width = max(5, *map(len, labels))
    lines = [kind.TABLE_HEADER.format(point="point", width=width)]
    for label, point_summary in zip(
        labels, per_point_summaries(kind, summary), strict=True
    ):
        lines += kind.table_rows(point_summary, label.ljust(width))
    return "\n".join(lines)


def curves_csv(kind, config, cells: dict, points: list) -> str:
    """``curves.csv``: long format, one row per point, ``M``, scenario, trial
    and iteration (or ``nu``), with the swept keys as the first columns,
    each named as the config names it (:func:`r3jax.runner.sweep.display_key`:
    ``task_params.friction``, as the plots label it)."""
    from r3jax.runner.sweep import display_key

    swept = bool(config.sweep)
    keys = list(points[0].values)
    blocks = []
    for i, point in enumerate(points):
        per_cell = point_arrays(cells, i if swept else None)
        for m in config.episodes:
            columns, rows = kind.csv_rows(point.config, per_cell[cell_name(m)], m)
            if not blocks:
                header = ("point", *map(display_key, keys), "M", *columns)
                blocks.append(_csv_lines([header]))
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
