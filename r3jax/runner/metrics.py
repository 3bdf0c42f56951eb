"""What a run reports as it goes: progress lines, ``metrics.jsonl``, TensorBoard.

A kind that learns over iterations (``iterated``) has ``metric_rows``: one
row per sweep point, ``M``, scenario and iteration, ::

    {"M": 5, "point": 0, "scenario": "R3", "iteration": 3, "J": -1.23,
     "J_se": 0.05, "nu": 0.42, "sigma": 0.18, "ess": 3.9}

``J`` and ``J_se`` are the mean over trials of ``J(theta_L)`` (summed over
subsystems) and its standard error, as in ``summary.json``'s ``return``;
``nu``, ``sigma`` and ``ess`` are means over trials and subsystems (``ess``:
the effective sample size of the flattened weights ``w^nu``). ``point`` is
the index into ``summary.json``'s ``points`` (0 without a sweep); iterations
count from 1, as in ``curves.csv``. A number that is not finite, or a field a
scenario's learner does not report (NaN in ``arrays.npz``), is ``null``.

:class:`Progress` is the ``report`` a run hands its cells: called with a
line, it prints it; :func:`record` hands it rows. Rows arrive per finished
chunk (``chunk: n``; unchunked, the whole run is one chunk), one per
iteration of the chunk, and are appended to ``metrics.jsonl`` at once (a
plotting tool can follow the file) and written as TensorBoard scalars
(``--tensorboard DIR``, through tensorboardX; tags ``M5/R3/J``, with a
sweep ``M5/p0/R3/J``; step: the iteration). The file starts with the rows
of the cells a resumed run skips, and at the end it is rewritten atomically
from the run's arrays in the canonical order (point, ``M``, scenario,
iteration; that of ``curves.csv``), so a finished run's file is complete and
the same whether or not it was resumed. A kind whose ``metric_rows`` is ``None``
(``one_step``, which has no iterations) writes no ``metrics.jsonl`` and
refuses ``--tensorboard``.
"""

import json
import math
import threading
from pathlib import Path

from r3jax.runner.config import ConfigError
from r3jax.runner.kind import cell_name
from r3jax.runner.store import RunDirectoryError, check_run_path
from r3jax.runner.summary import point_arrays, strict_json

#: The file of the learning curves in a run directory.
METRICS_NAME = "metrics.jsonl"
#: The fields of a row that are numbers of the learning, in TensorBoard too.
SCALARS = ("J", "J_se", "nu", "sigma", "ess")
#: What installs tensorboardX.
TENSORBOARD_EXTRA = "pip install 'r3jax[tensorboard]'"


def check_tensorboard(kind, directory: str | None, config, source: str) -> None:
    """Refuse, before anything is written, a ``--tensorboard DIR`` that cannot
    be served: tensorboardX missing, a kind without learning curves, or a
    ``DIR`` that cannot become a directory.

    Raises:
      ConfigError: naming ``--tensorboard`` (tensorboardX missing) or
        ``kind``.
      RunDirectoryError: naming ``--tensorboard DIR`` and what is wrong.
    """
    if directory is None:
        return
    try:
        import tensorboardX  # noqa: F401
    except ImportError as error:
        raise ConfigError(
            source,
            "--tensorboard",
            f"needs tensorboardX, which cannot be imported ({error}): "
            f"{TENSORBOARD_EXTRA}",
        ) from None
    if kind.metric_rows is None:
        raise ConfigError(
            source,
            "kind",
            f"kind {config.kind} has no learning curves for --tensorboard to "
            "write (no iterations)",
        )
    check_run_path(Path(directory), option="--tensorboard")


def json_lines(rows: list[dict]) -> bytes:
    """``rows`` as JSON lines, strict (a number that is not finite is
    ``null``)."""
    return "".join(
        json.dumps(strict_json(row), allow_nan=False) + "\n" for row in rows
    ).encode()


def run_rows(kind, config, cells: dict, points: list) -> list[dict]:
    """The rows of every cell in ``cells`` (all, or those finished so far), in
    the canonical order: point, ``M``, scenario, iteration."""
    swept = bool(config.sweep)
    rows = []
    for i, point in enumerate(points):
        per_cell = point_arrays(cells, i if swept else None)
        for m in config.episodes:
            if cell_name(m) in per_cell:
                rows += kind.metric_rows(point.config, per_cell[cell_name(m)], m, i)
    return rows


class Progress:
    """A run's ``report``: ``progress(line)`` prints a progress line through
    ``say``; the rows that :func:`record` hands it go to ``metrics.jsonl`` in
    ``directory`` and, with ``tensorboard``, to TensorBoard.

    With ``directory=None`` (a process that writes no results) it only
    prints. Creating it writes the rows of the ``finished`` cells (a resumed
    run's), so that the file never holds a killed run's partial rows;
    :meth:`finish` rewrites it from the whole run; :meth:`close` (or leaving
    a ``with`` block) closes the TensorBoard writer. Cells that run side by
    side hand it rows from their threads.
    """

    def __init__(
        self,
        say,
        kind,
        config,
        points: list,
        directory=None,
        tensorboard: str | None = None,
        finished: dict | None = None,
    ):
        self.say = say
        self.kind, self.config, self.points = kind, config, points
        self.directory = directory if kind.metric_rows is not None else None
        self._swept = bool(config.sweep)
        self._lock = threading.Lock()
        self._writer = None
        if self.directory is None:
            return
        rows = run_rows(kind, config, finished or {}, points)
        self.directory.write_file(METRICS_NAME, json_lines(rows))
        if tensorboard is not None:
            from tensorboardX import SummaryWriter

            try:
                self._writer = SummaryWriter(tensorboard)
            except OSError as error:
                raise RunDirectoryError(
                    f"--tensorboard {tensorboard}: cannot write it "
                    f"({error.strerror or error})"
                ) from None
            self._scalars(rows)

    def __call__(self, message: str) -> None:
        self.say(message)

    def learning(self, rows: list[dict]) -> None:
        """Append ``rows`` to ``metrics.jsonl`` and write their scalars."""
        if self.directory is None:
            return
        with self._lock:
            self.directory.append_file(METRICS_NAME, json_lines(rows))
            self._scalars(rows)

    def _scalars(self, rows: list[dict]) -> None:
        if self._writer is None:
            return
        for row in rows:
            where = f"M{row['M']}/" + (f"p{row['point']}/" if self._swept else "")
            for name in SCALARS:
                value = row[name]
                if value is not None and math.isfinite(value):  # null: no point
                    tag = f"{where}{row['scenario']}/{name}"
                    self._writer.add_scalar(tag, value, row["iteration"])
        self._writer.flush()

    def finish(self, cells: dict) -> None:
        """Rewrite ``metrics.jsonl`` atomically from every cell's arrays."""
        if self.directory is not None:
            rows = run_rows(self.kind, self.config, cells, self.points)
            with self._lock:
                self.directory.write_file(METRICS_NAME, json_lines(rows))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def record(report, rows: list[dict]) -> None:
    """Hand a finished chunk's ``rows`` to ``report``'s stream, if it has one
    (a plain function, as benchmarks pass, takes progress lines only)."""
    learning = getattr(report, "learning", None)
    if learning is not None:
        learning(rows)


def progress_line(
    name: str,
    rows: list[dict],
    done: int,
    iterations: int,
    trials: int,
    seconds_left: float | None,
) -> str:
    """``fig9 M5: iteration 10/20, J: NIW -1.23, R3 -0.98 (mean of 10
    trials), 40 s left`` from a chunk's ``rows``: each scenario's mean ``J``
    at iteration ``done``.

    With a sweep, each scenario's best point's (the highest finite mean
    ``J``, ties to the earlier point; the rule of ``summary.json``'s
    ``best_point_by_scenario``), named after it: ``R3 -0.98 [p2]``.
    """
    latest = [row for row in rows if row["iteration"] == done]
    points = {row["point"] for row in latest}
    parts = []
    for scenario in dict.fromkeys(row["scenario"] for row in latest):
        mine = [row for row in latest if row["scenario"] == scenario]
        finite = [row for row in mine if _finite(row["J"])]
        best = max(finite, key=lambda row: (row["J"], -row["point"]), default=mine[0])
        where = f" [p{best['point']}]" if len(points) > 1 else ""
        parts.append(f"{scenario} {best['J']:.4g}{where}")
    of = f"best point of {len(points)}, " if len(points) > 1 else ""
    line = (
        f"{name}: iteration {done}/{iterations}, J: {', '.join(parts)} "
        f"({of}mean of {trials} trials)"
    )
    if seconds_left is not None and done < iterations:
        line += f", {duration(seconds_left)} left"
    return line


def duration(seconds: float) -> str:
    """``40 s``, ``12 min``, ``3.5 h``: a time to wait, roughly."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _finite(value) -> bool:
    return value is not None and math.isfinite(value)
