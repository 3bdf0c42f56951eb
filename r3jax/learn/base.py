"""What every learner of the loop shares: its static configuration, the traced
hyper-parameters the loop and every sample-reuse learner read, their checks,
and two helpers over the buffer.

* :class:`LearnerConfig` (``R3Config``): shapes and loop lengths, static;
  every learner (R^3, R^3-basis, PG, PGPE) takes one.
* :class:`LearnerHyperparams`: the traced fields the loop reads (``gamma``,
  ``init_k``, ``init_sigma``, ``task_params``) and those every reuse learner
  reads (``nu``, ``select_nu``, ``nu_grid``, ``reuse``, ``sigma_floor``). A
  learner's own hyper-parameters are these fields followed by its own
  (:func:`with_learner_fields`): R^3's :class:`r3jax.learn.r3.Hyperparams`
  adds the age grid and ``best_n``, PG's :class:`r3jax.learn.pg.PGHyperparams`
  the learning rate. :func:`learner_hyperparams` makes the shared fields
  arrays; :func:`check_hyperparams` checks any of them against
  :data:`HYPERPARAM_DOMAINS`, and :func:`checked_loop` does so before a
  loop's every function.
* :func:`per_subsystem` and :func:`newest_dataset`: the buffer as the
  improvers read it, one subsystem at a time and ``D^L`` alone.
"""

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.aiw import SIGMA_FLOOR
from r3jax.core.domains import (
    POSITIVE,
    UNIT_INTERVAL,
    Interval,
    check_fields,
    check_range,
)
from r3jax.core.iwcv import NORMALIZERS, check_fold_layout
from r3jax.core.policy import linear_features
from r3jax.core.returns import RETURN_TRANSFORMS
from r3jax.learn.buffer import Buffer
from r3jax.learn.iteration import num_features
from r3jax.learn.loop import Loop
from r3jax.tasks.base import Task


@dataclass(frozen=True)
class LearnerConfig:
    """Static configuration: everything that fixes shapes or loop lengths.

    Attributes:
      task: the task (``Plate()``, ``Wam()``, ...).
      features: feature map ``obs [..., A, d] -> phi [..., A, b]``.
      iterations: number of RWR iterations ``L``.
      episodes: episodes per iteration ``M``; must be divisible by ``folds``.
      steps: steps per episode ``N``.
      folds: ``K`` of the K-fold IWCV.
      normalizer: IWCV normaliser, ``"stable"``, ``"ordinary"`` or ``"pooled"``.
      eval_episodes: Monte Carlo episodes per estimate of ``J(theta_L)``.
      age_decay_grid_size: number ``R`` of IWCV candidates in
        ``Hyperparams.age_decay_grid`` (R^3-age's decays ``rho``); every
        scenario of a program scores the ``G x R`` grid (``G`` the size of
        ``hp.nu_grid``), so IWCV costs ``R`` times R^3's. 1
        (``age_decay_grid = [1]``) is R^3.
      iwcv: compute the IWCV scores. ``False`` serves programs whose every
        scenario fixes ``nu`` (``hp.select_nu`` false): the improver then skips
        IWCV and the fold draw and reports NaN scores (not computed); a
        scenario that would choose ``nu`` gets ``hp.nu`` instead. With it on,
        a scenario that fixes ``nu`` skips IWCV too where its ``hp`` is not
        batched (``lax.cond``; :func:`r3jax.learn.loop.make_scenario_loop`).
      return_transform: the EM weights' transform of the returns
        (:mod:`r3jax.core.returns`): ``"paper"``, Eq. (9), needs costs;
        ``"exp"``, RWR's ``exp(beta (R - max R))``, takes returns of any sign
        and is remade at every update over the episodes it fits on.
    """

    task: Task
    features: Callable[[jax.Array], jax.Array] = field(default=linear_features)
    iterations: int = 30
    episodes: int = 5
    steps: int = 20
    folds: int = 5
    normalizer: str = "stable"
    eval_episodes: int = 300
    age_decay_grid_size: int = 1
    iwcv: bool = True
    return_transform: str = "paper"

    def __post_init__(self):
        for name in (
            "iterations",
            "episodes",
            "steps",
            "eval_episodes",
            "age_decay_grid_size",
        ):
            value = getattr(self, name)
            # A bool is an int to Python, not a count to a user.
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        check_fold_layout(self.episodes, self.folds, "folds")
        if not isinstance(self.iwcv, bool):
            raise ValueError(f"iwcv must be True or False, got {self.iwcv!r}")
        if self.normalizer not in NORMALIZERS:
            raise ValueError(
                f"normalizer must be one of {NORMALIZERS}, got {self.normalizer!r}"
            )
        if self.return_transform not in RETURN_TRANSFORMS:
            raise ValueError(
                f"return_transform must be one of {RETURN_TRANSFORMS}, got "
                f"{self.return_transform!r}"
            )

    @property
    def capacity(self) -> int:
        return self.iterations * self.episodes

    @property
    def num_features(self) -> int:
        return num_features(self)


#: R^3's name for :class:`LearnerConfig`, the public one since the first
#: release: the same class, not a subclass, so that a config built under
#: either name equals, hashes and checks as the other.
R3Config = LearnerConfig


class LearnerHyperparams(NamedTuple):
    """The traced numbers every sample-reuse learner reads, the loop's own
    among them: a sweep vmaps over these without recompiling.

    Attributes:
      nu: fixed flattening parameter, used when ``select_nu`` is false.
      select_nu: choose ``nu`` by IWCV over ``nu_grid`` instead.
      nu_grid: ``[G]`` IWCV candidates for ``nu``.
      gamma: discount factor.
      sigma_floor: lower bound on every learned ``sigma``.
      init_k: ``(low, high)``: the initial gains are ``k ~ U[low, high]``
        elementwise (each bound a scalar or ``[A, b]``), as the config's
        ``init_k: [low, high]``.
      init_sigma: initial ``sigma`` (scalar or ``[A]``).
      task_params: the task's parameter pytree.
      reuse: fit on the whole buffer ``D^1..D^L`` or, when false, on ``D^L``
        alone (no sample reuse: RWR, PG, PGPE).
    """

    nu: jax.Array
    select_nu: jax.Array
    nu_grid: jax.Array
    gamma: jax.Array
    sigma_floor: jax.Array
    init_k: tuple[jax.Array, jax.Array]
    init_sigma: jax.Array
    task_params: Any
    reuse: jax.Array


def with_learner_fields(cls: type) -> type:
    """The ``NamedTuple`` ``cls`` remade with :class:`LearnerHyperparams`'
    fields first, then its own: a learner declares only what it adds.

    ``cls`` is a ``NamedTuple`` of fields alone (no defaults, no methods), so
    that nothing of it is lost; the result keeps its name, module and
    docstring. Use it as a class decorator.

    Raises:
      TypeError: for a field ``LearnerHyperparams`` has, a default or a method.
    """
    shared, own = LearnerHyperparams.__annotations__, cls.__annotations__
    repeated = sorted(set(shared) & set(own))
    if repeated:
        raise TypeError(f"{cls.__name__} repeats LearnerHyperparams' {repeated}")
    merged = NamedTuple(cls.__name__, [*shared.items(), *own.items()])
    # What the class statement defined beyond a NamedTuple's own attributes
    # (the functional form lacks only __orig_bases__, the class's bases).
    lost = sorted(set(vars(cls)) - set(vars(merged)) - {"__orig_bases__"})
    if lost or cls._field_defaults:
        raise TypeError(
            f"{cls.__name__} must declare fields alone, without defaults "
            f"{cls._field_defaults} or methods {lost}"
        )
    merged.__module__, merged.__qualname__ = cls.__module__, cls.__qualname__
    merged.__doc__ = cls.__doc__
    return merged


#: What the traced numbers of every learner's hyper-parameters may hold
#: (R^3's age grid and the gradient learners' rate included): a field a
#: learner lacks is not checked. A ``nu`` beyond 1 or a decay beyond 1
#: computes finite, wrong weights.
HYPERPARAM_DOMAINS = {
    "nu": UNIT_INTERVAL,
    "nu_grid": UNIT_INTERVAL,
    "age_decay_grid": Interval(0.0, 1.0, low_open=True),
    "age_decay": Interval(0.0, 1.0, low_open=True),
    "gamma": Interval(0.0, 1.0, low_open=True),
    "sigma_floor": POSITIVE,
    "init_sigma": POSITIVE,
    "learning_rate": POSITIVE,
}
#: Fields that hold a range ``(low, high)``, ``low <= high`` elementwise.
HYPERPARAM_RANGES = ("init_k",)


def check_hyperparams(hp):
    """``hp``, after checking the fields it has against
    :data:`HYPERPARAM_DOMAINS` and :data:`HYPERPARAM_RANGES` (``ValueError``
    naming the first outside, in that order).

    Only concrete fields are checked: under ``jit`` or ``vmap`` they are
    tracers, so a traced sweep compiles, and what it is given is checked
    where it was built (:func:`r3jax.learn.r3.hyperparams`,
    :func:`r3jax.learn.pg.pg_hyperparams`).
    """
    present = {k: v for k, v in HYPERPARAM_DOMAINS.items() if k in hp._fields}
    check_fields(hp, present)
    for name in HYPERPARAM_RANGES:
        check_range(name, getattr(hp, name))
    return hp


def learner_hyperparams(
    task: Task,
    *,
    nu: float = 0.0,
    select_nu: bool = False,
    nu_grid=tuple(i / 10 for i in range(11)),
    gamma: float = 0.95,
    sigma_floor: float = SIGMA_FLOOR,
    init_k=(0.0, 0.1),
    init_sigma=0.2,
    task_params: Any = None,
    reuse: bool = True,
) -> LearnerHyperparams:
    """:class:`LearnerHyperparams` with the paper's defaults, as arrays
    (``task_params`` ``None``: the task's defaults); a learner's own builder
    adds its fields and checks the whole (:func:`check_hyperparams`).

    Raises:
      ValueError: for an ``init_k`` that is not a pair ``(low, high)``.
    """
    as_array = jnp.asarray
    check_range("init_k", init_k)  # a pair, before its bounds are arrays
    return LearnerHyperparams(
        nu=as_array(nu, float),
        select_nu=as_array(select_nu, bool),
        nu_grid=as_array(nu_grid, float),
        gamma=as_array(gamma, float),
        sigma_floor=as_array(sigma_floor, float),
        init_k=tuple(as_array(bound, float) for bound in init_k),
        init_sigma=as_array(init_sigma, float),
        task_params=task.default_params() if task_params is None else task_params,
        reuse=as_array(reuse, bool),
    )


def checked_loop(loop: Loop) -> Loop:
    """``loop`` whose functions first check a concrete ``hp``
    (:func:`check_hyperparams`); a traced one passes as it is."""

    def init(key, hp):
        return loop.init(key, check_hyperparams(hp))

    def update(state, hp, *rest):
        return loop.update(state, check_hyperparams(hp), *rest)

    def run(state, hp, num_iterations):
        return loop.run(state, check_hyperparams(hp), num_iterations)

    def train(key, hp):
        return loop.train(key, check_hyperparams(hp))

    return Loop(init, update, run, train)


def per_subsystem(tree):
    """Swap ``[C, A, ...]`` leaves to ``[A, C, ...]`` for a vmap over subsystems."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tree)


def newest_dataset(buffer: Buffer) -> jax.Array:
    """``D^L``'s mask ``[C]``: the filled slots of the latest dataset."""
    newest = jnp.max(jnp.where(buffer.mask, buffer.dataset_id, -1))
    return buffer.mask & (buffer.dataset_id == newest)


__all__ = [
    "HYPERPARAM_DOMAINS",
    "HYPERPARAM_RANGES",
    "LearnerConfig",
    "LearnerHyperparams",
    "R3Config",
    "check_hyperparams",
    "checked_loop",
    "learner_hyperparams",
    "newest_dataset",
    "per_subsystem",
    "with_learner_fields",
]
