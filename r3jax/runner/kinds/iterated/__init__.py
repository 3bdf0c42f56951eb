"""``kind: iterated``: whole learning runs in several scenarios (Figs. 6 and 9).

The kind (:class:`r3jax.runner.kind.Kind`) is this package: its config
(:mod:`.config`), its cell programs (:mod:`.program`), and its summary,
table, CSV and plots (:mod:`.report`). Its scenarios come from learner
families (:mod:`r3jax.learn.family`), built in or a user's.
"""

import numpy as np

from r3jax._importing import ContractError
from r3jax.learn import family as families
from r3jax.learn.family import FLOAT, iwcv_bytes
from r3jax.runner import memory as estimate
from r3jax.runner.config import ConfigError
from r3jax.runner.kinds.iterated.config import (
    CONFIG,
    IteratedConfig,
    config_class,
    config_families,
    families_present,
    scenario_names,
    traced_keys,
    validate,
)
from r3jax.runner.kinds.iterated.program import merge_scenarios, run_cell
from r3jax.runner.kinds.iterated.report import (
    CLAMPED_AXES,
    METADATA,
    SWEEP_KEYS,
    TABLE_HEADER,
    csv_rows,
    heat_maps,
    labels,
    metadata,
    metric_rows,
    panels,
    summarise_point,
    sweep_panels,
    sweep_summary,
    table_rows,
    watched,
)


def check(config, task, source: str) -> None:
    """Any task fits the iterated protocol; each family present checks what
    it needs of it (R3-basis: that its feature maps map the task's
    observations to ``[A, b]``), and a user's family is checked whole, as a
    user's task is (:func:`check_family`)."""

    def fail(key, message):
        raise ConfigError(source, key, message)

    for member in families_present(config):
        member.check(config, task, fail)
    for path in filter(families.is_path, config.scenarios):
        try:
            check_family(families.load(path), path, config, task)
        except ContractError as error:
            raise ConfigError(source, "scenarios", str(error)) from None


def check_family(member, path: str, config, task) -> None:
    """Build a user family's program for the config's first ``M`` and trace it
    (:func:`jax.eval_shape`: nothing is compiled), so that a family that
    cannot run is refused in one line, naming ``path`` and the member at
    fault, before a run directory exists.

    Raises:
      ContractError: for a member that raises, hyper-parameters of the
        scenarios that do not stack (one structure and shapes for all), or a
        program that fails to trace.
    """
    import jax

    from r3jax._importing import called
    from r3jax.runner.cells import stack
    from r3jax.runner.kinds.iterated.program import family_loop

    params = task.default_params()
    trees = [
        called(path, "hyperparams", member.hyperparams, config, task, params, s)
        for s in member.scenarios
    ]
    hp = called(path, "hyperparams (stacked over its scenarios)", stack, trees)
    select = np.asarray(getattr(hp, "select_nu", np.zeros(len(trees), bool)))
    static = called(
        path, "static", member.static_config, config, task, config.episodes[0]
    )
    loop = called(path, "improver", family_loop, config, static, member, select)
    keys = jax.random.split(jax.random.key(0), 1)
    called(path, "improver (traced)", jax.eval_shape, loop.train, keys, hp)


def code(config, directory) -> tuple:
    """The user objects the run's code starts from: what each family's keys
    name (R3-basis's feature maps, whether it runs or not: the config names
    them) and the user families themselves."""
    members = config_families(config)
    return tuple(obj for m in members for obj in (m, *m.code(config, directory)))


def memory(config, task, num_points: int, episodes: int) -> dict[str, float]:
    """One cell's estimate: what the loop holds (each iteration records the
    ``M + E`` episodes' obs, actions and rewards and holds every episode's
    task state while it runs; the buffer; the metrics; R^3's IWCV over the
    buffer and its held-out fits, which every reuse learner shares), plus
    what each family present declares (``Family.memory``)."""
    trials = num_points * config.trials
    runs = trials * len(scenario_names(config))
    a, d = task.num_subsystems, task.obs_dim
    b = d + 1  # features, with room for a bias term
    n, m, e = config.steps, episodes, config.eval_episodes
    grid = len(config.nu_grid)
    state = estimate.state_bytes(task)
    capacity = config.iterations * m
    iwcv = iwcv_bytes(config, task, trials, runs, capacity)
    parts = {
        "eval_episodes": runs * (e * n * a * (d + 3) * FLOAT + e * state),
        "steps": runs * (m * n * a * (d + 3) * FLOAT),
        "episodes": runs * (m * state),
        "iterations": runs
        * (
            capacity * a * (b * b + b + 6) * FLOAT  # the buffer
            + config.iterations * a * (grid + 2 * b + 8) * FLOAT  # metrics
        )
        + iwcv["iterations"],  # IWCV over the buffer
        "folds": iwcv["folds"],
        "feature_maps": 0,
    }
    for member in families_present(config):
        for key, size in member.memory(config, task, trials, runs, capacity).items():
            parts[key] = parts.get(key, 0) + size
    return parts


__all__ = [
    "CONFIG",
    "IteratedConfig",
    "CLAMPED_AXES",
    "METADATA",
    "SWEEP_KEYS",
    "TABLE_HEADER",
    "check",
    "check_family",
    "code",
    "config_class",
    "csv_rows",
    "heat_maps",
    "labels",
    "memory",
    "merge_scenarios",
    "metadata",
    "metric_rows",
    "panels",
    "run_cell",
    "summarise_point",
    "sweep_panels",
    "sweep_summary",
    "table_rows",
    "traced_keys",
    "validate",
    "watched",
]
