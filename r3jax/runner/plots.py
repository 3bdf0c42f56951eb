"""PNG figures in the style of the paper's: trial means with standard-error bands.

A kind describes its figures as :class:`Panel` s of :class:`Curve` s
(:mod:`r3jax.runner.kinds`); this module lays them out (:func:`figures`) and
:mod:`r3jax.runner.drawing` draws them. Without a sweep each panel is one
PNG, ``<experiment>_<panel>.png``. With a sweep each panel is one PNG holding
a subplot per point, laid out by the sweep's axes (:func:`sweep_layout`):

* ``grid`` mode over two axes or more: a grid whose rows are the first axis's
  values and whose columns are the other axes' (their product, the last
  varying fastest, as the points do); each row is labelled at its left with
  its value (``gamma=0.9``), each column above the top row
  (``task_params.friction=0.1``, or with three axes ``sigma_floor=0.01,
  task_params.friction=0.1``);
* one axis, or ``zip`` mode (the points are one sequence): the points in
  order, row by row, :data:`WRAP` to a row, each subplot titled with its
  point.

A key is labelled as the config writes it, as ``curves.csv`` and
``summary.json`` name it (:func:`r3jax.runner.sweep.display_key`); a group's
axis by its name and the value of its last key, as in ``summary.json``'s
``sweep_axes``. A sweep over two axes in ``grid`` mode also gets heat maps of
the kind's headline numbers, each cell annotated with its mean and standard
error.

The ``r3jax`` command draws in a process of its own (:class:`DrawingProcess`),
started as the run begins: matplotlib's import and the drawing take about a
second of a warm 200-trial Fig. 6 run, and the second core is idle while
this process traces and loads its programs, and while it writes the arrays.
"""

import itertools
import json
import math
import subprocess
import sys
import threading
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from r3jax.runner import drawing
from r3jax.runner.store import atomic_write


class Curve(NamedTuple):
    x: Any
    mean: Any
    se: Any
    style: dict


class Panel(NamedTuple):
    name: str  # file-name suffix
    title: str
    xlabel: str
    ylabel: str
    band: str  # what the shaded bands are
    curves: list[Curve]


def band_label(trials: int) -> str:
    return f"bands: ± 1 s.e. over {trials} trials"


#: Subplots per row of a sweep's points laid out as one sequence.
WRAP = 4


class Layout(NamedTuple):
    """Where a sweep's subplots go: ``rows x cols``, point ``i`` at row
    ``i // cols``, column ``i % cols``."""

    rows: int
    cols: int
    row_labels: list[str] | None  # a grid's: the first axis's values
    col_labels: list[str] | None  # a grid's: the other axes' values


def sweep_layout(config, summary: dict) -> Layout:
    """The layout of a sweep's subplots (module doc): a grid of the sweep's
    axes in ``grid`` mode over two axes or more, else the points wrapped at
    :data:`WRAP` to a row, without margin labels."""
    from r3jax.runner.sweep import assignment_label

    points, axes = summary["points"], summary.get("sweep_axes", [])
    if config.sweep_mode == "grid" and len(axes) >= 2:
        labels = [
            [assignment_label(name, text) for text in texts] for name, texts in axes
        ]
        row_labels = labels[0]
        col_labels = [", ".join(combo) for combo in itertools.product(*labels[1:])]
        return Layout(len(row_labels), len(col_labels), row_labels, col_labels)
    cols = min(len(points), WRAP)
    return Layout(math.ceil(len(points) / cols), cols, None, None)


def figures(kind, config, summary: dict) -> list[tuple[str, dict]]:
    """Every PNG of a run of ``kind``: its file name and its figure
    (:mod:`r3jax.runner.drawing`'s plain-data description)."""
    from r3jax.runner.summary import per_point_summaries
    from r3jax.runner.sweep import display_key, point_label

    experiment, trials = summary["experiment"], summary["trials"]
    heading = f"{experiment} ({summary['task']})"
    summaries = per_point_summaries(kind, summary)
    per_point = [kind.panels(config, s, trials) for s in summaries]
    out = []
    points = summary["points"]
    for index, panel in enumerate(per_point[0]):
        name = f"{experiment}_{panel.name}.png"
        if len(points) == 1 and not points[0]:
            axes = [_panel(panel, f"{heading}: {panel.title}")]
            out.append((name, drawing.figure((5.0, 3.6), 1, 1, None, axes)))
            continue
        layout = sweep_layout(config, summary)
        # In a grid the margins name the points; a sequence titles each one.
        gridded = layout.row_labels is not None
        axes = [
            _panel(panels[index], "" if gridded else point_label(point))
            for point, panels in zip(points, per_point, strict=True)
        ]
        figure = drawing.figure(
            (4.2 * layout.cols, 3.3 * layout.rows),
            layout.rows,
            layout.cols,
            f"{heading}: {panel.title}",
            axes,
            layout.row_labels,
            layout.col_labels,
        )
        out.append((name, figure))
    if config.sweep:
        for panel in kind.sweep_panels(config, summary, trials):
            axes = [_panel(panel, f"{heading}: {panel.title}")]
            figure = drawing.figure((6.4, 4.4), 1, 1, None, axes)
            out.append((f"{experiment}_{panel.name}.png", figure))
    sweep_axes = summary.get("sweep_axes", [])
    if len(sweep_axes) == 2 and config.sweep_mode == "grid":
        (row_name, rows), (col_name, cols) = sweep_axes
        for name, title, mean, se in kind.heat_maps(config, summaries):
            figure = drawing.heat_map(
                f"{experiment}: {title}",
                display_key(row_name),
                [str(value) for value in rows],
                display_key(col_name),
                [str(value) for value in cols],
                np.asarray(mean, float).tolist(),
                None if se is None else np.asarray(se, float).tolist(),
                trials,
            )
            out.append((f"{experiment}_heat_{name}.png", figure))
    return out


def _panel(panel: Panel, title: str) -> dict:
    curves = [
        {
            "x": np.asarray(curve.x).tolist(),
            "mean": np.asarray(curve.mean, float).tolist(),
            "se": np.asarray(curve.se, float).tolist(),
            "style": dict(curve.style),
        }
        for curve in panel.curves
    ]
    return drawing.panel(title, panel.xlabel, panel.ylabel, panel.band, curves)


def write(named: list[tuple[str, dict]], out_dir: Path, process=None) -> list[Path]:
    """Write the PNGs of :func:`figures` into ``out_dir``; returns their paths.

    ``process``: a :class:`DrawingProcess` given these figures
    (:meth:`DrawingProcess.submit`), whose PNGs are used if it drew them all;
    otherwise they are drawn here.
    """
    pngs = process.pngs(named) if process is not None else None
    if pngs is None:
        pngs = [drawing.png(figure) for _, figure in named]
    paths = []
    for (name, _), data in zip(named, pngs, strict=True):
        path = Path(out_dir) / name
        atomic_write(path, lambda f, data=data: f.write(data))
        paths.append(path)
    return paths


class DrawingProcess:
    """:mod:`r3jax.runner.drawing` run as a script, to draw a run's PNGs.

    Started as the run begins, it imports matplotlib while the run traces,
    loads and runs its programs; given the figures (:meth:`submit`), it draws
    them while this process writes the arrays and the curves. Should it fail
    to start, fail or hang (no PNGs :attr:`TIMEOUT` seconds after
    :meth:`submit`), :meth:`pngs` says so (``None``, with a warning)
    and :func:`write` draws here: a run never loses a figure to it. The
    process reads its figures from a pipe, so it ends, with nothing drawn,
    when this one does.
    """

    #: Seconds to wait for the PNGs before drawing them here instead.
    TIMEOUT = 300.0
    #: ``-P``: the script's folder (this package's) stays off ``sys.path``, so
    #: that none of its modules shadows one that matplotlib imports.
    COMMAND = (sys.executable, "-P", drawing.__file__)

    def __init__(self):
        self._result = None  # (stdout, stderr) once the process has ended
        self._thread = None
        self._failure: str | None = None  # why there are no PNGs
        self._submitted = None  # the figures handed to the process
        try:
            self._process = subprocess.Popen(
                self.COMMAND,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
            )
        except Exception as error:  # noqa: BLE001  (e.g. sys.executable None)
            self._process, self._failure = None, f"cannot start it ({error})"

    def submit(self, named: list[tuple[str, dict]]) -> None:
        """Hand the process the figures of :func:`figures`; returns at once."""
        if self._process is None:
            return
        self._submitted = [figure for _, figure in named]
        try:
            payload = json.dumps(self._submitted).encode()
        except (TypeError, ValueError) as error:  # e.g. a NumPy value in a style
            self._failure = f"the figures are not JSON ({error})"
            return
        self._thread = threading.Thread(
            target=self._communicate, args=(payload,), daemon=True
        )
        self._thread.start()

    def _communicate(self, payload: bytes) -> None:
        try:
            self._result = self._process.communicate(payload, timeout=self.TIMEOUT)
        except subprocess.TimeoutExpired:
            self._failure = f"no PNGs after {self.TIMEOUT:.0f} s"
        except Exception as error:  # noqa: BLE001  (reported by pngs)
            self._failure = f"{type(error).__name__}: {error}"

    def pngs(self, named: list[tuple[str, dict]]) -> list[bytes] | None:
        """The PNGs of ``named``, the figures submitted, or ``None`` (with a
        warning saying why) if the process did not draw them all. What the
        process wrote on stderr (matplotlib's warnings) is passed on."""
        figures = [figure for _, figure in named]
        if self._thread is not None and figures != self._submitted:
            self._failure = "it was given other figures"
        elif self._thread is not None:
            self._thread.join()
            if self._result is not None:
                out, err = self._result
                pngs = _split_pngs(out)
                text = err.decode(errors="replace")
                drawn = pngs is not None and len(pngs) == len(named)
                if self._process.returncode == 0 and drawn:
                    sys.stderr.write(text)
                    return pngs
                last = text.strip().splitlines()[-1:]
                self._failure = (
                    f"exit status {self._process.returncode}, "
                    f"{len(pngs) if pngs is not None else 'unreadable'} of "
                    f"{len(named)} PNGs" + (f": {last[0]}" if last else "")
                )
        elif self._failure is None:
            self._failure = "it was given no figures"
        warnings.warn(
            f"r3jax: the drawing process failed ({self._failure or 'no PNGs'}); "
            "drawing here",
            RuntimeWarning,
            stacklevel=2,
        )
        self.close()
        return None

    def close(self) -> None:
        """End the process if it still runs (a run that ends early)."""
        if self._process is not None and self._process.poll() is None:
            self._process.kill()
            self._process.wait()


def _split_pngs(out: bytes) -> list[bytes] | None:
    """The PNGs of the drawing process's output, each after its 8-byte
    length; ``None`` unless the output is exactly such a sequence."""
    pngs, at = [], 0
    while at + 8 <= len(out):
        size = int.from_bytes(out[at : at + 8], "big")
        if at + 8 + size > len(out):
            return None
        pngs.append(out[at + 8 : at + 8 + size])
        at += 8 + size
    return pngs if at == len(out) else None
