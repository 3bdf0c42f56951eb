"""Learner families: what a learner declares so that the runner can run it.

A *family* is one improver (:class:`r3jax.learn.loop.Improver`) with one
learner state and one static configuration. Its *scenarios* differ only in
traced hyper-parameters, so they ``vmap`` together as one compiled program;
``kind: iterated`` runs one program per family present in a config, all
under the same trial keys. A family is a :class:`Family` value that declares,
in its own module:

* its scenarios (:class:`Scenario`): their names, the ``nu`` each reports,
  the traced numbers each sets, and their plot styles;
* the config keys it reads beyond the loop's (:class:`Key`: type, default,
  domain, whether a sweep may vary it, and what it means);
* how to build its improver, its static configuration and each scenario's
  hyper-parameters;
* the fields it reports (:class:`Reported`) and the headline differences of
  its scenarios (:class:`Comparison`);
* its part of a cell's memory estimate.

The built-in families (:data:`BUILTIN`) are named by import path, as a
user's is: ``scenarios: [R3, mypkg.mylearner:FAMILY]`` runs R^3 and every
scenario of the family that ``mypkg/mylearner.py`` defines as ``FAMILY``.
The runner holds no family's or scenario's name; ``docs/extending.md`` has a
complete example.

The runner hands a family its *config*: any object with the loop's keys as
attributes (``iterations``, ``episodes``, ``steps``, ``folds``, ``nu_grid``,
``normalizer``, ``eval_episodes``, ``return_transform``, ``gamma``,
``sigma_floor``, ``init_k``, ``init_sigma``, ``scenarios``) and the family's
own keys.
"""

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from r3jax._importing import ContractError, import_path
from r3jax.core.domains import Interval
from r3jax.learn.base import LearnerConfig

#: Fails a config: ``fail(key, message)`` raises the runner's error naming the
#: config file and ``key``.
Fail = Callable[[str, str], None]


@dataclass(frozen=True)
class Key:
    """A config key that a family reads, beyond the loop's.

    Attributes:
      name: the key, top-level in the YAML config (``best_n``).
      hint: its type: ``int``, ``float``, ``str``, ``bool``, ``tuple[float,
        ...]`` (a list), ``dict[str, Any]`` (a mapping) or a union of them.
      default: its value when the config does not set it.
      doc: what it means, one sentence or two (``docs/runner.md`` lists it).
      domain: an :class:`r3jax.core.domains.Interval` every number of the
        value must lie in, or ``None``.
      traced: whether a ``sweep:`` may vary it in one program (it enters the
        program as an array, not as a shape).
      traced_entries: for a mapping, the entries a sweep may vary, each as
        ``<name>.<entry>`` (``optimizer.learning_rate``).
    """

    name: str
    hint: Any
    default: Any
    doc: str
    domain: Interval | None = None
    traced: bool = False
    traced_entries: tuple[str, ...] = ()


class From(str):
    """A :class:`Scenario` setting read from the config key of this name
    (``From("best_n")``: the config's ``best_n``)."""


@dataclass(frozen=True)
class Scenario:
    """One scenario of a family.

    Attributes:
      name: as a config's ``scenarios`` names it.
      nu: the flattening it reports: a number, :class:`From` a config key
        (AIW's ``nu``), or ``None`` when it chooses ``nu`` by IWCV.
      settings: the traced numbers it sets, by hyper-parameter name, each a
        value or :class:`From` a config key (RWR's ``{"reuse": False}``,
        RWR-best's ``{"best_n": From("best_n")}``).
      style: its curves' matplotlib style (``color``, ``marker``,
        ``label``); ``label`` defaults to the name.
    """

    name: str
    nu: float | str | None = 0.0
    settings: Mapping[str, Any] = field(default_factory=dict)
    style: Mapping[str, Any] = field(default_factory=dict)

    def fixed_nu(self, config) -> float | None:
        """The ``nu`` it reports under ``config`` (``None``: chosen by IWCV)."""
        return getattr(config, self.nu) if isinstance(self.nu, From) else self.nu

    def resolved(self, config) -> dict[str, Any]:
        """:attr:`settings` with every :class:`From` read from ``config``."""
        return {
            key: getattr(config, value) if isinstance(value, From) else value
            for key, value in self.settings.items()
        }

    def plot_style(self) -> dict[str, Any]:
        return {"marker": ".", "label": self.name, **self.style}


@dataclass(frozen=True)
class Reported:
    """A field of the improver's ``info`` that the runner reports.

    Attributes:
      name: the field (``nu``), ``[A]`` per iteration, or any shape.
      label: what it is, in words.
      csv: write it to ``curves.csv``, a column per subsystem (``[A]``
        fields only).
      summary: the ``summary.json`` key of its curve per ``M`` and scenario
        (the mean over trials and subsystems at each iteration), or ``None``.
      selecting_only: report that curve only for the scenarios that choose
        ``nu`` by IWCV (the others' are constants).
      categories: the config key listing the names of an integer field's
        values (``feature_maps`` for R^3-basis's ``basis``): the curve is
        then the share of trials and subsystems choosing each.
      headline: ``(key, scenario)``: that scenario's curve also goes under
        ``summary.json[key]`` per ``M`` (empty where it does not run): R3's
        ``nu`` as ``nu_chosen``, the layout of Fig. 6.
    """

    name: str
    label: str
    csv: bool = True
    summary: str | None = None
    selecting_only: bool = False
    categories: str | None = None
    headline: tuple[str, str] | None = None


@dataclass(frozen=True)
class Comparison:
    """A headline difference, final ``J(scenario) - J(baseline)`` paired over
    trials, reported in ``summary.json`` under ``key`` (NaN unless both run)
    and drawn over a two-axis sweep as the heat map ``heat_<figure>_M<m>``,
    titled ``title``."""

    key: str
    scenario: str
    baseline: str
    title: str
    figure: str


def _no_memory(config, task, trials, runs, capacity) -> dict[str, float]:
    return {}


def _nothing(*args) -> None:
    return None


@dataclass(frozen=True, repr=False)
class Family:
    """A learner family (module doc).

    Attributes:
      name: short and unique (``r3``); names its programs and cache entries.
      scenarios: its scenarios with fixed names, in order.
      improver: ``improver(config, static) -> Improver``.
      hyperparams: ``hyperparams(config, task, task_params, scenario) -> hp``,
        one scenario's traced numbers, a pytree of arrays that carries the
        loop's fields (:func:`loop_hyperparams`); the scenarios' trees are
        stacked, so they must share one structure and shapes.
      keys: the config keys it reads beyond the loop's.
      static: ``static(config, task, episodes) -> LearnerConfig`` of one
        cell's program; default :func:`learner_config`.
      reports: the improver's fields the runner reports.
      comparisons: its headline differences.
      resolve: ``resolve(name) -> Scenario | None`` for names beyond
        :attr:`scenarios` (R^3's ``nu=<value>``); ``None``: none.
      validate: ``validate(config, fail, directory)``: checks across its keys
        (``fail(key, message)`` raises), with the config file's folder for
        user code the keys name. It is called for every config that holds
        its keys, whether its scenarios run or not (a built-in family's keys
        are in every ``kind: iterated`` config): what only a running
        scenario needs is checked under :meth:`runs_in`.
      check: ``check(config, task, fail)``: what it needs of the task.
      memory: ``memory(config, task, trials, runs, capacity) -> {key:
        bytes}``: what its program holds beyond the loop's
        (:mod:`r3jax.runner.memory`), over ``trials`` trials (sweep points
        included), ``runs`` of them times the config's scenarios, and a
        buffer of ``capacity`` episodes, by the key that makes each part
        large.
      code: ``code(config, directory) -> tuple`` of the user objects its
        program calls (feature maps), whose modules identify the run's code.
    """

    name: str
    scenarios: tuple[Scenario, ...]
    improver: Callable[[Any, Any], Any]
    hyperparams: Callable[[Any, Any, Any, Scenario], Any]
    keys: tuple[Key, ...] = ()
    static: Callable[[Any, Any, int], Any] | None = None
    reports: tuple[Reported, ...] = ()
    comparisons: tuple[Comparison, ...] = ()
    resolve: Callable[[str], Scenario | None] | None = None
    validate: Callable[[Any, Fail, Path], None] = _nothing
    check: Callable[[Any, Any, Fail], None] = _nothing
    memory: Callable[[Any, Any, int, int, int], dict[str, float]] = _no_memory
    code: Callable[[Any, Path], tuple] = lambda config, directory: ()

    def __repr__(self) -> str:
        names = [scenario.name for scenario in self.scenarios]
        return f"Family({self.name!r}, scenarios={names})"

    def runs_in(self, config) -> bool:
        """Whether any of ``config``'s scenarios is this family's."""
        return any(self.scenario(name) is not None for name in config.scenarios)

    def scenario(self, name: str) -> Scenario | None:
        """The scenario called ``name``, or ``None`` if this family has none."""
        for scenario in self.scenarios:
            if scenario.name == name:
                return scenario
        return None if self.resolve is None else self.resolve(name)

    def static_config(self, config, task, episodes: int):
        """The static configuration of one cell's program."""
        if self.static is not None:
            return self.static(config, task, episodes)
        return learner_config(config, task, episodes)


def learner_config(config, task, episodes: int, **extra) -> LearnerConfig:
    """The static :class:`r3jax.learn.base.LearnerConfig` of one cell from the
    config's loop keys (``extra``: a family's own fields, e.g. ``features``)."""
    return LearnerConfig(
        task=task,
        iterations=config.iterations,
        episodes=episodes,
        steps=config.steps,
        folds=config.folds,
        normalizer=config.normalizer,
        eval_episodes=config.eval_episodes,
        return_transform=config.return_transform,
        **extra,
    )


def loop_hyperparams(config, task_params, scenario: Scenario) -> dict[str, Any]:
    """The hyper-parameters every family's ``hp`` carries, for one scenario:
    the loop's (``gamma``, ``init_k``, ``init_sigma``, ``task_params``,
    ``sigma_floor``) and the reuse learners' ``nu`` fields (``nu``,
    ``select_nu``, ``nu_grid``), as keyword arguments of
    :func:`r3jax.learn.r3.hyperparams` and its likes
    (:func:`r3jax.learn.base.learner_hyperparams`)."""
    nu = scenario.fixed_nu(config)
    return dict(
        nu=0.0 if nu is None else nu,
        select_nu=nu is None,
        nu_grid=config.nu_grid,
        gamma=config.gamma,
        sigma_floor=config.sigma_floor,
        init_k=config.init_k,
        init_sigma=config.init_sigma,
        task_params=task_params,
    )


#: Bytes of a float32, in which the programs compute (unless x64 is on).
FLOAT = 4


def held_out_fit_bytes(config, task, trials: int) -> int:
    """What K-fold IWCV's held-out fits of ``G`` candidates hold over
    ``trials`` trials: ``[G, K, K]`` rescalings and ``[G, K, b, b]`` sums per
    subsystem, quadratic in ``K`` (``b = d + 1``: features with room for a
    bias term)."""
    a, b = task.num_subsystems, task.obs_dim + 1
    grid, folds = len(config.nu_grid), config.folds
    return trials * grid * folds * (folds + b * b) * a * FLOAT


def iwcv_bytes(config, task, trials: int, runs: int, capacity: int) -> dict:
    """What R^3's K-fold IWCV over a buffer of ``capacity`` episodes holds
    for ``G`` candidates, by key: per trial (beside scenarios that fix
    ``nu``, those that choose it run one at a time) the held-out fits
    (:func:`held_out_fit_bytes`, ``folds``); per run a few ``[G, C]`` arrays
    per subsystem (``iterations``, which makes ``C`` large)."""
    grid, a = len(config.nu_grid), task.num_subsystems
    return {
        "folds": held_out_fit_bytes(config, task, trials),
        "iterations": runs * grid * capacity * a * FLOAT * 4,
    }


def fold_split_key(folds: int, split: int, key: str) -> str:
    """The key an array over ``K`` folds and ``split`` episodes is charged
    to: ``folds`` once ``K^2 > split`` (more folds than episodes in each),
    else ``key``, the key that makes ``split`` large."""
    return "folds" if folds * folds > split else key


#: The families r3jax ships, by import path, in the order they are searched.
BUILTIN = (
    "r3jax.learn.families.r3:FAMILY",
    "r3jax.learn.families.basis:FAMILY",
    "r3jax.learn.families.pg:FAMILY",
    "r3jax.learn.families.pgpe:FAMILY",
    "r3jax.learn.families.reps:FAMILY",
    "r3jax.learn.families.es:CMA_ES",
    "r3jax.learn.families.es:SNES",
    "r3jax.learn.families.es:OPEN_ES",
)


@functools.cache
def builtin() -> tuple[Family, ...]:
    """The built-in families (:data:`BUILTIN`)."""
    return tuple(import_path(path) for path in BUILTIN)


def is_path(name: str) -> bool:
    """Whether a ``scenarios`` entry names a family by import path."""
    return ":" in name


def load(path: str, directory: str | Path | None = None) -> Family:
    """The family at import path ``package.module:NAME``, checked.

    Raises:
      ContractError: one line naming the path, if it cannot be imported or is
        not a :class:`Family` whose scenarios have distinct names.
    """
    family = import_path(path, directory)
    if not isinstance(family, Family):
        raise ContractError(
            f"{path}: is not an r3jax.learn.family.Family, got {type(family).__name__}"
        )
    names = [scenario.name for scenario in family.scenarios]
    if not names:
        raise ContractError(f"{path}: declares no scenario")
    if len(set(names)) != len(names) or any(is_path(name) for name in names):
        raise ContractError(
            f"{path}: scenario names must be distinct and hold no ':', got {names}"
        )
    return family


def scenario_of(name: str) -> tuple[Family, Scenario] | None:
    """The built-in family and scenario called ``name``, or ``None``."""
    for family in builtin():
        scenario = family.scenario(name)
        if scenario is not None:
            return family, scenario
    return None


def known_names() -> tuple[str, ...]:
    """The built-in scenarios' fixed names, for error messages."""
    return tuple(s.name for family in builtin() for s in family.scenarios)


#: The scenarios of a config of ``kind: iterated`` that names none: Fig. 6's.
DEFAULT_SCENARIOS = ("NIW", "IW", "R3")
