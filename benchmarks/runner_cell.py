"""One cell as the runner builds it, for the scripts that time or check it.

* :func:`setup` and :func:`run_cell`: the config's kind
  (:func:`r3jax.runner.kind.lookup`), task, sweep points and one cell run
  through ``kind.run_cell``, as ``r3jax run`` runs it (without its progress
  lines, run directory or stored arrays);
* :func:`r3_static` and :func:`r3_hyperparams`: R^3's family
  (:mod:`r3jax.learn.families.r3`: NIW, IW, R3, ...) as ``kind: iterated``
  builds its program, for the scripts that compile ``make_r3(static).train``
  under their own ``vmap`` over scenarios and trials.
"""

from typing import Any, NamedTuple

from r3jax.learn.family import builtin
from r3jax.runner import cells
from r3jax.runner.config import config_dir
from r3jax.runner.kind import lookup
from r3jax.runner.kinds.iterated.config import scenarios
from r3jax.runner.kinds.iterated.program import scenario_hyperparams


class Setup(NamedTuple):
    """What every cell of a config shares."""

    kind: Any  # the experiment kind (r3jax.runner.kind.Kind)
    task: Any
    task_params: Any  # the task's parameters, the config's overrides applied
    points: list  # the sweep's points (r3jax.runner.cells.Point); one unswept


def setup(config, source: str = "<config>") -> Setup:
    """The kind, task and sweep points of ``config`` (``source``: its file,
    for a task or kind named beside it)."""
    kind = lookup(config.kind, config_dir(source))
    task, task_params = cells.make_task(config, source)
    return Setup(kind, task, task_params, cells.make_points(kind, config, task, source))


def run_cell(
    config, kind, task, points, episodes: int, mesh, source: str = "<config>"
) -> cells.CellResult:
    """The cell ``M = episodes`` of ``points`` on ``mesh``, as the runner runs
    it: the kind's compiled programs (from the program store when they are
    there), progress lines dropped."""
    modules = cells.code_modules(kind, config, task, source)
    cell = cells.Cell(
        episodes, points, lambda line: None, mesh, cells.Timeline(), modules
    )
    return kind.run_cell(config, task, cell)


def r3_family():
    """R^3's :class:`r3jax.learn.family.Family`."""
    return builtin()[0]


def r3_static(config, task, episodes: int):
    """The static ``R3Config`` of R^3's family in the cell ``M = episodes``."""
    return r3_family().static_config(config, task, episodes)


def r3_hyperparams(config, task, task_params):
    """The hyper-parameters ``[S, ...]`` of the config's scenarios, stacked in
    its order.

    Raises:
      ValueError: for a scenario of another family (the runner runs it in a
        program of its own).
    """
    family = r3_family()
    pairs = scenarios(config)
    others = [scenario.name for owner, scenario in pairs if owner is not family]
    if others:
        raise ValueError(f"not scenarios of R^3's family: {', '.join(others)}")
    chosen = tuple(scenario for _, scenario in pairs)
    return scenario_hyperparams(config, task, task_params, family, chosen)
