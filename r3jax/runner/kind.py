"""Experiment kinds: the :class:`Kind` protocol, and the registry that finds one.

A config's ``kind:`` names what its cells compute and how their results are
summarised: ``one_step`` (the protocol of Figs. 4 and 5,
:mod:`r3jax.runner.kinds.one_step`), ``iterated`` (whole learning runs,
Figs. 6 and 9, :mod:`r3jax.runner.kinds.iterated`), or a user's kind,
``package.module:NAME``, looked up in the working directory and then beside
the config, as a task is. A kind is any object with the members of
:class:`Kind`, usually a module (the built-in ones are); the runner looks it
up once, when it loads the config, and hands it to every stage that depends
on it. Nothing in the runner's core imports a kind: the built-in ones are
found by import path, as a user's is.
"""

import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

from r3jax._importing import ContractError, called, import_path

#: The kinds r3jax ships, by name: the modules that implement them.
BUILTIN = {
    "one_step": "r3jax.runner.kinds.one_step",
    "iterated": "r3jax.runner.kinds.iterated",
}


def cell_name(episodes: int) -> str:
    """The name of the cell ``M = episodes`` in a run directory: ``M5``."""
    return f"M{episodes}"


class CellResult(NamedTuple):
    """What a kind's cell program returns: its arrays, and the seconds it
    spent compiling and running."""

    arrays: dict[str, Any]
    compile_seconds: float
    run_seconds: float


@runtime_checkable
class Kind(Protocol):
    """What the runner asks of an experiment kind.

    The config (``config``) is an instance of the kind's config class; a
    *cell* is one value of ``M`` (``episodes``), its *points* the sweep's
    (:class:`r3jax.runner.cells.Point`), and ``arrays_point`` one point's
    arrays of one cell.

    Attributes:
      CONFIG: the kind's config class: a frozen dataclass deriving from
        :class:`r3jax.runner.config.BaseConfig`, whose fields are the keys a
        config of this kind may hold.
      METADATA: the ``summary.json`` keys of :func:`metadata`.
      SWEEP_KEYS: the keys of :func:`sweep_summary`.
      CLAMPED_AXES: the axes of its ``clamped`` array, if it has one
        (``summary.json``'s ``clamped_fraction``; ``"scenario"`` among them
        names them by :func:`labels`).
      TABLE_HEADER: the terminal table's header, a format string of
        ``point`` and ``width``.
    """

    CONFIG: type
    METADATA: Sequence[str]
    SWEEP_KEYS: Sequence[str]
    CLAMPED_AXES: Sequence[str]
    TABLE_HEADER: str

    def config_class(self, raw: dict, source: str) -> type:
        """The config class for the raw mapping ``raw`` (``CONFIG``, or a
        subclass with the keys of the user code it names)."""

    def validate(self, config, fail, directory: Path) -> None:
        """Check the kind's own keys (``fail(key, message)`` raises)."""

    def traced_keys(self, config) -> tuple[str, ...]:
        """The keys a ``sweep:`` may vary in one program (besides
        ``task_params.<name>``)."""

    def check(self, config, task, source: str) -> None:
        """What the kind needs of the task (raises ``ConfigError``)."""

    def code(self, config, directory: Path) -> tuple:
        """The user objects its programs call beyond the task (feature maps,
        learners), whose modules identify the run's code."""

    def memory(self, config, task, num_points: int, episodes: int) -> dict:
        """``{key: bytes}`` of one cell's program (:mod:`r3jax.runner.memory`)."""

    def run_cell(self, config, task, cell) -> CellResult:
        """One cell (:class:`r3jax.runner.cells.Cell`): every point, and
        whatever else it runs, as compiled programs."""

    def labels(self, config) -> dict[str, list]:
        """The names of its arrays' indices by axis (``{"scenario": [...]}``)."""

    def summarise_point(self, config, cells: dict, task) -> dict:
        """One point's summary, from its arrays of every cell."""

    def metadata(self, config) -> dict:
        """What ``summary.json`` says of the whole run."""

    def sweep_summary(self, config, summaries: list) -> dict:
        """What a sweep's summary says across its points."""

    def watched(self, config, task, arrays_point: dict) -> list:
        """Its arrays of returns and policies, for ``non_finite``
        (:class:`r3jax.runner.summary.Watched`)."""

    def table_rows(self, summary_point: dict, label: str) -> list[str]:
        """The terminal table's rows of one point."""

    def csv_rows(self, config, arrays_point: dict, m: int) -> tuple[list, list]:
        """``(columns, rows)`` of ``curves.csv`` for one point and cell."""

    def metric_rows(self, config, arrays_point: dict, m: int, point: int) -> list:
        """The learning curves of ``metrics.jsonl`` and TensorBoard; a kind
        without iterations sets ``metric_rows = None`` and writes neither."""

    def panels(self, config, summary_point: dict, trials: int) -> list:
        """One point's plot panels (:class:`r3jax.runner.plots.Panel`)."""

    def sweep_panels(self, config, summary: dict, trials: int) -> list:
        """A sweep's panels across its points."""

    def heat_maps(self, config, summaries: list) -> list:
        """``(suffix, title, mean [P], se [P])`` of a two-axis sweep."""


class KindDefaults:
    """What a kind may leave out: subclass it and define the rest.

    A user's kind is usually a class deriving from this one (``kind:
    mymodule:MyKind``; the runner makes one instance), which then needs
    ``CONFIG``, ``METADATA``, ``TABLE_HEADER``, :meth:`memory`,
    :meth:`run_cell`, :meth:`summarise_point`, :meth:`metadata`,
    :meth:`table_rows`, :meth:`csv_rows` and :meth:`panels`
    (``docs/extending.md`` has an example). The defaults: no traced keys of
    its own (a sweep may vary ``gamma``, ``sigma_floor`` and
    ``task_params.<name>``), no checks beyond the shared keys', no user code,
    nothing across sweep points, no watched arrays, no learning curves.
    """

    SWEEP_KEYS: Sequence[str] = ()
    CLAMPED_AXES: Sequence[str] = ()
    metric_rows = None

    def config_class(self, raw: dict, source: str) -> type:
        return self.CONFIG

    def validate(self, config, fail, directory: Path) -> None:
        return None

    def traced_keys(self, config) -> tuple[str, ...]:
        return ("gamma", "sigma_floor")

    def check(self, config, task, source: str) -> None:
        return None

    def code(self, config, directory: Path) -> tuple:
        return ()

    def labels(self, config) -> dict[str, list]:
        return {}

    def sweep_summary(self, config, summaries: list) -> dict:
        return {}

    def watched(self, config, task, arrays_point: dict) -> list:
        return []

    def sweep_panels(self, config, summary: dict, trials: int) -> list:
        return []

    def heat_maps(self, config, summaries: list) -> list:
        return []


#: The members every kind must have.
MEMBERS = tuple(
    name for name in (*Kind.__annotations__, *vars(Kind)) if not name.startswith("_")
)


def is_path(name: str) -> bool:
    """Whether ``kind:`` names a user's kind by import path."""
    return ":" in name


def lookup(name: str, directory: str | Path | None = None) -> Kind:
    """The kind called ``name``: a built-in one (:data:`BUILTIN`) or
    ``package.module:NAME`` (looked up in the working directory, then in
    ``directory``, the config's folder).

    Raises:
      ValueError: for an unknown name, listing the known ones.
      ContractError: for user code that cannot be imported, or lacks members
        of :class:`Kind` (the message names them).
    """
    if not isinstance(name, str) or not (name in BUILTIN or is_path(name)):
        known = ", ".join(BUILTIN)
        raise ValueError(
            f"unknown kind {name!r}: one of {known}, or package.module:NAME"
        )
    if name in BUILTIN:
        kind = importlib.import_module(BUILTIN[name])
    else:
        kind = import_path(name, directory)
        if isinstance(kind, type):  # a class: the runner makes the instance
            kind = called(name, "its constructor", kind)
    missing = [member for member in MEMBERS if not hasattr(kind, member)]
    if missing:
        raise ContractError(
            f"{name}: is not an experiment kind: it lacks {', '.join(missing)} "
            "(r3jax.runner.kind.Kind)"
        )
    return kind
