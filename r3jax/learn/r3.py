"""R^3 as one compiled program: ``make_train(config) -> train(key, hparams)``.

R^3 is the generic loop of :mod:`r3jax.learn.loop` (collect ``D^L``, buffer
``D^1..D^L``, evaluate ``J(theta_L)``) with the improver of Sec. 3
(:func:`r3_improver`): per subsystem, choose the flattening parameter ``nu``
(fixed: NIW ``nu = 0``, IW ``nu = 1``, or any value; or by K-fold IWCV over a
grid: R^3, Sec. 3.2) and refit ``theta_{L+1} = AIW(nu)`` on the whole buffer
with the importance weights ``w = P(d; theta_L) / P(d; theta_l)`` (Eq. (7)).
With ``reuse`` off it is plain RWR on ``D^L`` alone; with ``best_n`` set it
is RWR-best, RWR on the ``n`` buffered episodes of largest return. R^3-age
(Sec. 3.1's "different for each ``D^l``"; docs/design.md, D19) gives each
dataset its own flattening ``nu_l = nu0 rho^(L-1-l)`` and chooses ``(nu0,
rho)`` by IWCV over ``nu_grid x age_decay_grid``.

Static configuration (:class:`R3Config`: shapes and loop lengths) is separate
from traced hyper-parameters (:class:`Hyperparams`: ``nu``, ``gamma``, the
``sigma`` floor, the initial-policy ranges, the task's parameters), so a single
compiled program serves ``jax.vmap`` over trials *and* over scenarios::

    train = make_train(config)
    metrics = jax.jit(jax.vmap(jax.vmap(train, (0, None)), (None, 0)))(
        trial_keys, stacked_hparams)[1]                # [S, T, L, ...]

What R^3 shares with the other learners lives in their common modules, and
is importable from here as well: the static configuration and the shared
hyper-parameter fields (:mod:`r3jax.learn.base`), and the per-subsystem
refit with its choice of episodes, their flattening by age and IWCV over
the buffer (:mod:`r3jax.learn.subsystem`, also R^3-basis's).
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.iwcv import select_nu_and_rho
from r3jax.learn.base import (
    HYPERPARAM_DOMAINS,
    HYPERPARAM_RANGES,
    R3Config,
    check_hyperparams,
    checked_loop,
    learner_hyperparams,
    newest_dataset,
    with_learner_fields,
)
from r3jax.learn.loop import (
    Improver,
    Loop,
    Metrics,
    TrainState,
    make_loop,
    record_dataset,
    summarise_dataset,
)
from r3jax.learn.subsystem import (
    SubsystemData,
    best_episodes,
    dataset_ages,
    dataset_flattening,
    iwcv_curve,
    refit,
    reported_scores,
    subsystem_improver,
)
from r3jax.tasks.base import Task


@with_learner_fields
class Hyperparams(NamedTuple):
    """Traced numbers of R^3: a sweep vmaps over these without recompiling.

    The fields of :class:`r3jax.learn.base.LearnerHyperparams` (``nu``,
    ``select_nu``, ``nu_grid``, ``gamma``, ``sigma_floor``, ``init_k``,
    ``init_sigma``, ``task_params``, ``reuse``), then R^3's own. Read by
    R^3: a fixed ``nu`` with ``age_decay`` is the ``nu`` of the newest
    off-policy dataset; ``select_nu`` chooses ``nu`` (with ``age_decay_grid``
    of ones: R^3) or ``(nu0, rho)`` (R^3-age) by IWCV over ``nu_grid x
    age_decay_grid``; ``reuse`` false is plain RWR, on ``D^L`` alone.

    Attributes:
      age_decay_grid: ``[R]`` IWCV candidates for the decay ``rho`` in (0, 1]
        of R^3-age, which flattens dataset ``D^l`` by ``nu_l = nu0
        rho^(L-1-l)`` (:func:`r3jax.learn.subsystem.dataset_flattening`); all
        ones is R^3. Named as the config's ``age_decay_grid``.
      age_decay: the fixed ``rho`` used when ``select_nu`` is false (1: one
        ``nu`` for every dataset, as NIW, IW and AIW).
      best_n: int; when positive, fit on only the ``best_n`` episodes with the
        largest EM weights ``R'(d)`` (under ``exp``: returns) among those
        ``reuse`` selects (RWR-best,
        :func:`r3jax.learn.subsystem.best_episodes`); 0 uses them all.
    """

    age_decay_grid: jax.Array
    age_decay: jax.Array
    best_n: jax.Array


def hyperparams(
    task: Task,
    *,
    age_decay_grid=(1.0,),
    age_decay: float = 1.0,
    best_n: int = 0,
    **shared,
) -> Hyperparams:
    """:class:`Hyperparams` with the paper's defaults, as arrays.

    ``shared``: the fields every learner shares, by keyword, with their
    defaults (:func:`r3jax.learn.base.learner_hyperparams`: ``nu = 0``,
    ``select_nu`` false, ``nu_grid = 0, 0.1, ..., 1``, ``gamma = 0.95``,
    ``sigma_floor = r3jax.core.aiw.SIGMA_FLOOR``, ``init_k = (0, 0.1)``,
    ``init_sigma = 0.2``, ``task_params`` the task's defaults, ``reuse``
    true).

    Raises:
      ValueError: naming the first concrete field outside its domain
        (:func:`check_hyperparams`): every ``nu`` and ``nu_grid`` entry in
        [0, 1], decays and ``gamma`` in (0, 1], positive ``sigma`` s,
        ``init_k`` a pair ``(low, high)`` with ``low <= high``.
    """
    hp = Hyperparams(
        **learner_hyperparams(task, **shared)._asdict(),
        age_decay_grid=jnp.asarray(age_decay_grid, float),
        age_decay=jnp.asarray(age_decay, float),
        best_n=jnp.asarray(best_n, jnp.int32),
    )
    return check_hyperparams(hp)


class R3Info(NamedTuple):
    """What the R^3 improver reports on each update ``theta_L -> theta_{L+1}``."""

    nu: jax.Array  # [A] flattening parameter used for theta_{L+1} (R3-age: nu0)
    rho: jax.Array  # [A] R3-age's decay across datasets (1 for R3, NIW, IW, ...)
    iwcv: jax.Array  # [A, G] IWCV curve over nu_grid at the argmax rho (NaN: nu fixed)
    iwcv_age: jax.Array  # [A, G, R] IWCV scores over nu_grid x age grid (NaN: fixed)
    ess: jax.Array  # [A] effective sample size of the flattened weights w^nu
    em_ess: jax.Array  # [A] effective sample size of the regression weights R' w^nu
    clamped: jax.Array  # [A] share of D^L's returns Eq. (9) clamped (0 under exp)


#: R^3 is the loop with the :func:`r3_improver`; kept under its old name.
R3 = Loop


def check_age_decay_grid(config: R3Config, hp: Hyperparams) -> None:
    """Raise ``ValueError`` unless ``hp.age_decay_grid`` has the config's size."""
    if hp.age_decay_grid.shape != (config.age_decay_grid_size,):
        raise ValueError(
            f"hp.age_decay_grid has shape {hp.age_decay_grid.shape}; "
            f"R3Config.age_decay_grid_size is {config.age_decay_grid_size}"
        )


def r3_improver(config: R3Config) -> Improver:
    """AIW (Eq. (7)) with ``nu`` fixed or chosen by K-fold IWCV (Sec. 3.2).

    Per subsystem: the importance weights ``w = P(d; theta_L) / P(d;
    theta_l)`` of every buffered episode, the IWCV curve over
    ``hp.nu_grid``, then ``nu = argmax`` (``hp.select_nu``, R^3) or
    ``hp.nu`` (NIW, IW, any fixed AIW), and the refit on the buffer. With
    ``hp.reuse`` false only ``D^L`` is used: plain RWR (Eq. (6)), whose
    on-policy weights are all 1 so that ``nu`` does not matter. With
    ``hp.best_n = n > 0`` only the ``n`` episodes of largest ``R'(d)`` are
    used (per subsystem, :func:`best_episodes`): with ``nu = 0`` that is
    RWR-best, PoWER's reuse heuristic.

    R^3-age: the candidates are the ``G x R`` pairs ``(nu0, rho)`` of
    ``hp.nu_grid x hp.age_decay_grid``, each a per-episode flattening ``nu_l =
    nu0 rho^(L-1-l)`` (:func:`dataset_flattening`); IWCV scores them all
    and :func:`r3jax.core.iwcv.select_nu_and_rho` takes the argmax (ties:
    smallest ``nu0``, then largest ``rho``). With ``age_decay_grid`` all ones
    every column is R^3's curve and the choice is R^3's. Fixed modes use
    ``(hp.nu, hp.age_decay)``. The learner has no state of its own.
    """

    def choose_and_fit(data: SubsystemData, hp: Hyperparams):
        check_age_decay_grid(config, hp)
        candidates = dataset_flattening(
            hp.nu_grid[:, None, None], hp.age_decay_grid[None, :, None], data.ages
        )
        num_nu, num_rho, slots = candidates.shape
        # With R3Config.iwcv off no scenario chooses; where hp is not batched
        # (make_scenario_loop's improve_in_turn) the cond skips the scenarios
        # that fix nu, and under vmap it selects: NaN scores, either way.
        select = hp.select_nu & config.iwcv

        def curve():
            flat = candidates.reshape(num_nu * num_rho, slots)
            scores = iwcv_curve(config, data, flat, hp.sigma_floor)
            return scores.reshape(num_nu, num_rho)

        def not_computed():
            return jnp.full((num_nu, num_rho), jnp.nan, data.log_w.dtype)

        scores = (
            jax.lax.cond(select, curve, not_computed) if config.iwcv else not_computed()
        )
        nu0, rho, column = select_nu_and_rho(scores, hp.nu_grid, hp.age_decay_grid)
        nu0 = jnp.where(select, nu0, hp.nu)
        rho = jnp.where(select, rho, hp.age_decay)
        nu = dataset_flattening(nu0, rho, data.ages)
        k_next, sigma_next, ess, em_ess = refit(data, nu, hp.sigma_floor)
        reported = reported_scores(config, data, scores)
        info = R3Info(
            nu0, rho, reported[:, column], reported, ess, em_ess, data.clamped
        )
        return (k_next, sigma_next), info

    return subsystem_improver(config, choose_and_fit, lambda hp: hp.select_nu)


def make_r3(config: R3Config) -> Loop:
    """Build R^3's ``init``, ``update``, chunked ``run`` and whole ``train``;
    each checks a concrete ``hp`` first (:func:`checked_loop`)."""
    return checked_loop(make_loop(config, r3_improver(config)))


def make_train(config: R3Config) -> Callable[[jax.Array, Hyperparams], Any]:
    """``train(key, hparams) -> (final TrainState, Metrics [L, ...])``."""
    return make_r3(config).train


# Beside R^3's own names, those it has always offered that now live in the
# modules R^3 shares with the other learners (base, subsystem).
__all__ = [
    "R3Config",
    "Hyperparams",
    "hyperparams",
    "R3Info",
    "SubsystemData",
    "TrainState",
    "Metrics",
    "HYPERPARAM_DOMAINS",
    "HYPERPARAM_RANGES",
    "best_episodes",
    "check_age_decay_grid",
    "check_hyperparams",
    "checked_loop",
    "dataset_ages",
    "dataset_flattening",
    "iwcv_curve",
    "newest_dataset",
    "r3_improver",
    "refit",
    "reported_scores",
    "subsystem_improver",
    "make_r3",
    "make_train",
    "record_dataset",
    "summarise_dataset",
]
