"""Evolution strategies over the policy's gains: evosax's CMA-ES, SNES and
OpenES as learners of the loop.

Like PGPE (:mod:`r3jax.learn.pgpe`), an evolution strategy explores in the
space of gains. Per subsystem it keeps a Gaussian search distribution

    theta ~ N(m, Sigma),    theta, m: [b],

and each iteration's ``M`` episodes are its population: episode ``i`` acts
deterministically with its gains ``theta_i`` (the linear policy of Eq. (4)
with ``k = theta_i``, ``sigma = 0``) and its return ``R(d_i)``, untransformed,
scores the member. The strategy, not this module, turns the ``M``
pairs ``(theta_i, R(d_i))`` into the next ``(m, Sigma)``; the loop's policy
is ``k = m`` and ``sigma`` the root-mean-square of ``Sigma``'s marginal
standard deviations. The three strategies are evosax's own (Lange, "evosax:
JAX-based evolution strategies", GECCO 2023; evosax 0.3.2):

* ``CMA-ES`` (Hansen, "The CMA evolution strategy: a tutorial", 2016):
  ``Sigma = s^2 C``, the step size ``s`` by cumulative step-size adaptation,
  ``C`` by rank-one and rank-mu updates with negative weights;
* ``SNES`` (Wierstra et al., "Natural evolution strategies", JMLR 15, 2014):
  ``Sigma = diag s^2``, natural-gradient steps on ``m`` and ``log s``;
* ``OpenES`` (Salimans et al., "Evolution strategies as a scalable
  alternative to reinforcement learning", 2017): ``Sigma = s^2 I`` with ``s``
  fixed, and a plain gradient step on ``m`` from centred ranks,
  ``m <- m + eta sum_i u_i (theta_i - m) / (M s^2)``, ``u_i`` the centred
  rank of ``R(d_i)`` in ``[-1/2, 1/2]`` and ``eta`` the rate.

The adapter (:func:`es_improver`). evosax minimises, so a member's fitness
is ``-R(d_i)``. The learner state is each subsystem's evosax state as
``tell`` leaves it (a dict of its fields, leaves ``[A, ...]``). An episode's
``explore`` asks evosax for a population under the episode's own key and
acts with its member 0; the update tells the strategy the gains the ``M``
episodes of ``D^L`` acted with, as the buffer recorded them, and their
fitnesses, in the buffer's order (:func:`told_population`). So member ``i``
of the population told is exactly what episode ``i`` acted with. The loop
gives ``explore`` a key and not the episode's index, so the ``M`` members
are ``M`` independent asks rather than the rows of one: for CMA-ES and
SNES, whose ``ask`` draws its rows independently, that is the same
distribution; OpenES's mirrored pairs (``theta``, ``2 m - theta``) would
need the index, so its draws are independent too (evosax's
``use_antithetic_sampling=False``). ``ask``'s state (CMA-ES's
eigendecomposition of ``C``) does not depend on its key, so the update asks
once more, for that state, and tells it.

``explore``'s ``log_q`` is the draw's log density under the strategy's
Gaussian, ``log N(theta; m, Sigma)`` (:func:`gaussian_log_density`), recorded
as ``Buffer.log_p_behaviour``; the strategies reuse no episode of an earlier
iteration, so nothing here reads it.

evosax's settings kept, and why:

* the population size is ``M``, the iteration's episodes (OpenES needs it
  even, which evosax asserts);
* every strategy's fitness shaping (CMA-ES's and SNES's rank weights,
  OpenES's centred ranks): being rank-based, each is blind to the returns'
  scale and offset, as the paper's task needs no tuning for;
* CMA-ES's defaults of Hansen's tutorial (evosax's ``default_params``:
  ``elite_ratio = 0.5``, negative weights, ``c_1``, ``c_mu``, ``c_c``,
  ``c_std``, ``d_std``, mean rate 1): they are derived from ``M`` and ``b``,
  and are CMA-ES;
* SNES's utilities, its step-size rate ``(3 + ln b) / (5 sqrt b)`` and its
  mean's SGD rate 1: the natural-gradient step of Wierstra et al.;
* OpenES's constant ``s`` (evosax's default schedule is constant) and its
  SGD optimiser on ``m``.

Changed: the initial ``s`` is ``hp.init_sigma`` for all three (evosax's is
1, far beyond the paper's gains); OpenES's SGD rate is ``hp.learning_rate``
(at evosax's ``1e-3``, ``J`` on the plate gains 0.02 in ten iterations of
``M = 10``, against 0.6 at 0.1). Both are traced: the rate is a leaf of the
optimiser's state (:func:`optax.inject_hyperparams`), ``s`` a leaf of
evosax's state (OpenES's set again after each ``tell``, which resets it to
its schedule's value), so a sweep of either is one program.
"""

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.policy import GaussianPolicy
from r3jax.learn.base import (
    LearnerConfig,
    LearnerHyperparams,
    check_hyperparams,
    checked_loop,
    learner_hyperparams,
    newest_dataset,
)
from r3jax.learn.buffer import Buffer
from r3jax.learn.loop import Improver, Loop, make_loop
from r3jax.learn.pg import PGHyperparams, pg_hyperparams
from r3jax.tasks.base import Task

#: evosax's ``init`` takes a key that none of the three strategies reads.
_UNREAD_KEY = 0


class Strategy(NamedTuple):
    """How to drive one evosax algorithm (module doc).

    Attributes:
      name: the scenario's name (``CMA-ES``).
      build: ``build(population_size, num_dims) -> algorithm``, an evosax
        distribution-based algorithm over a flat ``[b]`` solution.
      init: ``init(algorithm, mean [b], sigma [], hp) -> state``: the
        strategy at ``N(mean, sigma^2 I)``, with ``hp``'s traced settings.
      after_tell: ``after_tell(before, told) -> state``: what ``tell`` reset
        that the strategy keeps (OpenES's ``s``).
      gaussian: ``gaussian(asked) -> (rotation [b, b], scales [b])`` of the
        search distribution of a state as ``ask`` leaves it, ``Sigma =
        rotation diag(scales^2) rotation^T``.
    """

    name: str
    build: Callable[[int, int], Any]
    init: Callable[[Any, jax.Array, jax.Array, Any], Any]
    after_tell: Callable[[Any, Any], Any]
    gaussian: Callable[[Any], tuple[jax.Array, jax.Array]]


def _told(before, told):
    return told


def _identity_rotation(scales: jax.Array) -> jax.Array:
    return jnp.eye(scales.shape[-1], dtype=scales.dtype)


def _with_defaults(class_name: str) -> Callable[[int, int], Any]:
    """A ``build`` of the evosax algorithm ``class_name`` with its defaults."""

    def build(population_size: int, num_dims: int):
        import evosax.algorithms

        algorithm = getattr(evosax.algorithms, class_name)
        return algorithm(population_size, jnp.zeros(num_dims))

    return build


def _init_with_std(algorithm, mean, sigma, hp):
    params = algorithm.default_params.replace(std_init=sigma)
    return algorithm.init(jax.random.key(_UNREAD_KEY), mean, params)


def _cma_es_gaussian(asked) -> tuple[jax.Array, jax.Array]:
    # C = B diag(D^2) B^T from ask's eigendecomposition; Sigma = std^2 C.
    return asked.B, asked.std * asked.D


def _snes_gaussian(asked) -> tuple[jax.Array, jax.Array]:
    return _identity_rotation(asked.std), asked.std


def _build_open_es(population_size: int, num_dims: int):
    import optax
    from evosax.algorithms import Open_ES as Algorithm

    from r3jax.learn.gradient import transformation

    # The rate here is a placeholder: init sets the state's to hp's.
    optimizer = transformation(optax.sgd, 1e-3)
    return Algorithm(
        population_size,
        jnp.zeros(num_dims),
        use_antithetic_sampling=False,
        optimizer=optimizer,
    )


def _init_open_es(algorithm, mean, sigma, hp):
    state = algorithm.init(jax.random.key(_UNREAD_KEY), mean, algorithm.default_params)
    rate = jnp.asarray(hp.learning_rate, state.mean.dtype)
    opt_state = state.opt_state._replace(
        hyperparams={**state.opt_state.hyperparams, "learning_rate": rate}
    )
    return state.replace(std=sigma, opt_state=opt_state)


def _open_es_after_tell(before, told):
    return told.replace(std=before.std)


def _open_es_gaussian(asked) -> tuple[jax.Array, jax.Array]:
    scales = jnp.broadcast_to(asked.std, asked.mean.shape)
    return _identity_rotation(scales), scales


CMA_ES = Strategy(
    "CMA-ES", _with_defaults("CMA_ES"), _init_with_std, _told, _cma_es_gaussian
)
SNES = Strategy("SNES", _with_defaults("SNES"), _init_with_std, _told, _snes_gaussian)
OPEN_ES = Strategy(
    "OpenES", _build_open_es, _init_open_es, _open_es_after_tell, _open_es_gaussian
)
#: The strategies by scenario name.
STRATEGIES = {strategy.name: strategy for strategy in (CMA_ES, SNES, OPEN_ES)}


class ESInfo(NamedTuple):
    """What an evolution strategy reports on each update ``L -> L + 1``."""

    search_std: jax.Array  # [A, b] marginal std of each gain under the next Sigma
    best_return: jax.Array  # [A] the largest return R(d) told so far


def es_hyperparams(task: Task, **shared) -> LearnerHyperparams:
    """CMA-ES's and SNES's hyper-parameters: the shared fields alone
    (:func:`r3jax.learn.base.learner_hyperparams`), checked; ``init_sigma`` is
    the initial search scale ``s``, ``reuse`` is not read."""
    return check_hyperparams(learner_hyperparams(task, **shared))


def open_es_hyperparams(task: Task, *, learning_rate: float, **shared) -> PGHyperparams:
    """OpenES's: the shared fields and the mean's SGD rate
    (:func:`r3jax.learn.pg.pg_hyperparams`); ``init_sigma`` is its fixed
    ``s``."""
    return pg_hyperparams(task, learning_rate=learning_rate, **shared)


def gaussian_log_density(
    theta: jax.Array, mean: jax.Array, rotation: jax.Array, scales: jax.Array
) -> jax.Array:
    """``log N(theta; mean, R diag(scales^2) R^T)`` for one ``[b]`` draw.

    With ``z = R^T (theta - mean) / scales``, it is ``-|z|^2 / 2 - sum log
    scales - b log(2 pi) / 2``; ``rotation`` ``R`` is orthogonal ``[b, b]``.
    """
    z = (rotation.T @ (theta - mean)) / scales
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    return -0.5 * jnp.sum(z**2) - jnp.sum(jnp.log(scales)) - theta.size * half_log_2pi


def marginal_std(rotation: jax.Array, scales: jax.Array) -> jax.Array:
    """``sqrt(diag Sigma)`` ``[b]`` of ``Sigma = R diag(scales^2) R^T``."""
    return jnp.sqrt((rotation**2) @ (scales**2))


def told_population(buffer: Buffer, episodes: int) -> tuple[jax.Array, jax.Array]:
    """What ``tell`` receives: the gains the ``M`` episodes of ``D^L`` acted
    with, ``[A, M, b]``, and their fitness ``-R(d)``, ``[A, M]``, in the
    buffer's order (the loop writes a dataset to consecutive slots)."""
    start = jnp.argmax(newest_dataset(buffer))
    gains = jax.lax.dynamic_slice_in_dim(buffer.gains, start, episodes)
    returns = jax.lax.dynamic_slice_in_dim(buffer.returns, start, episodes)
    return jnp.swapaxes(gains, 0, 1), -returns.T


def _strong(tree):
    """``tree`` with every leaf a strongly typed array, so that the state
    ``init`` makes has the avals ``tell`` gives back (``lax.scan``'s carry)."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), tree)


def state_fields(state) -> dict[str, Any]:
    """An evosax state (a flax dataclass) as the dict of its fields: the
    learner state holds this, plain containers that a stored program's
    signature can name (:mod:`r3jax.runner.program_types`)."""
    return _strong({f.name: getattr(state, f.name) for f in dataclasses.fields(state)})


def evosax_state_type(algorithm) -> type:
    """The class of ``algorithm``'s state, to remake it from
    :func:`state_fields`."""
    key, params = jax.random.key(_UNREAD_KEY), algorithm.default_params
    return type(jax.eval_shape(algorithm.init, key, algorithm.solution, params))


def es_improver(config: LearnerConfig, strategy: Strategy) -> Improver:
    """``strategy`` (:data:`CMA_ES`, :data:`SNES`, :data:`OPEN_ES`) as an
    :class:`Improver` over ``config.episodes`` members (module doc).

    The learner state is the evosax state of each subsystem's strategy as a
    dict of its fields (:func:`state_fields`), leaves ``[A, ...]``; ``init``
    starts it at ``N(policy.k, policy.sigma^2 I)``, the loop's ``theta_1``.
    """
    algorithm = strategy.build(config.episodes, config.num_features)
    params = algorithm.default_params
    state_type = evosax_state_type(algorithm)

    def init(policy: GaussianPolicy, hp) -> dict[str, Any]:
        def start(mean, sigma):
            return state_fields(strategy.init(algorithm, mean, sigma, hp))

        return jax.vmap(start)(policy.k, policy.sigma)

    def draw(key, fields):
        """Member 0 of ``ask``'s population, and its log density."""
        population, asked = algorithm.ask(key, state_type(**fields), params)
        theta = population[0]
        return theta, gaussian_log_density(theta, asked.mean, *strategy.gaussian(asked))

    def explore(key, policy: GaussianPolicy, state, hp):
        """One episode's gains ``[A, b]`` and their log density ``[A]``."""
        keys = jax.random.split(key, policy.k.shape[0])
        theta, log_q = jax.vmap(draw)(keys, state)
        return GaussianPolicy(theta, jnp.zeros(theta.shape[:1], theta.dtype)), log_q

    def tell(key, population, fitness, fields):
        key_ask, key_tell = jax.random.split(key)
        before = state_type(**fields)
        _, asked = algorithm.ask(key_ask, before, params)
        told, _ = algorithm.tell(key_tell, population, fitness, asked, params)
        told = strategy.after_tell(before, told)
        # The next distribution, as the next iteration's asks will see it.
        _, next_asked = algorithm.ask(key_ask, told, params)
        return state_fields(told), marginal_std(*strategy.gaussian(next_asked))

    def improve(key, buffer: Buffer, policy: GaussianPolicy, state, hp):
        population, fitness = told_population(buffer, config.episodes)
        keys = jax.random.split(key, policy.k.shape[0])
        state, std = jax.vmap(tell)(keys, population, fitness, state)
        rms = jnp.sqrt(jnp.mean(std**2, axis=-1))
        return (
            GaussianPolicy(state["mean"], rms),
            state,
            ESInfo(std, -state["best_fitness"]),
        )

    return Improver(init, improve, explore)


def make_es(config: LearnerConfig, strategy: Strategy) -> Loop:
    """The loop of :mod:`r3jax.learn.loop` with :func:`es_improver`; each
    function checks a concrete ``hp`` first."""
    return checked_loop(make_loop(config, es_improver(config, strategy)))


__all__ = [
    "CMA_ES",
    "OPEN_ES",
    "SNES",
    "STRATEGIES",
    "ESInfo",
    "Strategy",
    "es_hyperparams",
    "es_improver",
    "evosax_state_type",
    "gaussian_log_density",
    "make_es",
    "marginal_std",
    "open_es_hyperparams",
    "state_fields",
    "told_population",
]
