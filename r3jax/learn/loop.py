"""The generic sample-reuse loop; a learner plugs in as an :class:`Improver`.

Each iteration ``L = 1, 2, ...`` (Sec. 2.4-2.5):

1. collect ``D^L``: ``M`` episodes of ``N`` steps with the current policy
   ``theta_L``, and record each episode's sufficient statistics, returns
   ``R(d)``, EM weights ``R'(d)`` (Eq. (9); the R^3 improvers under
   ``return_transform: exp`` remake theirs from ``R(d)`` at each update,
   :func:`r3jax.core.returns.update_em_weights`) and ``log P(d; theta_L)``,
   all over the steps taken before the episode terminated;
2. append them to the buffer that holds ``D^1, ..., D^L``;
3. estimate ``J(theta_L)`` by Monte Carlo, with one evaluation key per trial
   (common random numbers across iterations, scenarios and sweep points);
4. let the learner improve: ``theta_{L+1} = improve(key, buffer, theta_L,
   ...)``. R^3 (AIW + IWCV, :mod:`r3jax.learn.r3`) and plain RWR are
   improvers; so is anything a user writes with the same shape.

Static configuration (shapes and loop lengths: the ``config``) is separate
from traced hyper-parameters (``hp``: a pytree of arrays), so one compiled
program serves ``jax.vmap`` over trials, scenarios and sweep points.

Writing an improver::

    def init(policy, hp):                      # -> learner state (any pytree)
        return ()                              # e.g. an optax optimiser state
    def improve(key, buffer, policy, state, hp):
        ...                                    # read buffer.stats, .returns,
        return new_policy, state, info         # .em_weights, .log_p_behaviour
    loop = make_loop(config, Improver(init, improve))
    state, metrics = jax.jit(loop.train)(key, hp)

``info`` is any pytree of arrays (a ``NamedTuple`` reads best): the loop
stacks it over iterations into ``Metrics.info``.

A learner that explores in parameter space (PGPE, :mod:`r3jax.learn.pgpe`)
also gives ``explore(key, policy, state, hp) -> (episode_policy, log_q)``:
each episode then acts with its own draw (``episode_policy``, e.g. gains
``theta ~ N(eta, diag tau^2)`` and ``sigma = 0``), the buffer records those
gains (``Buffer.gains``), and ``log_q [A]``, the draw's log density, replaces
``log P(d; theta_l)`` in ``Buffer.log_p_behaviour``. The evaluation episodes
explore too, so ``J`` is the hyper-policy's expected return.

``hp`` must carry the loop's own fields (``gamma``, ``init_k`` (``(low,
high)``), ``init_sigma``, ``task_params``; every learner's hyper-parameters
have them, :class:`r3jax.learn.base.LearnerHyperparams`).

The loop's state, its metrics and the stages of one iteration are
:mod:`r3jax.learn.iteration`'s; what a dataset records,
:mod:`r3jax.learn.buffer`'s. Both are importable from here too.

:func:`make_scenario_loop` runs several scenarios of one improver (their
``hp`` stacked) as one program, the improver optionally one scenario at a
time so that a ``lax.cond`` on ``hp`` branches (docs/design.md, D22).
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.learn.buffer import record_dataset, summarise_dataset
from r3jax.learn.iteration import (
    Collected,
    Improver,
    Metrics,
    TrainState,
    iteration_stages,
    num_features,
)


class Loop(NamedTuple):
    """A learner as pure functions over :class:`TrainState`."""

    init: Callable[[jax.Array, Any], TrainState]
    update: Callable[[TrainState, Any], tuple[TrainState, Metrics]]
    run: Callable[[TrainState, Any, int], tuple[TrainState, Metrics]]
    train: Callable[[jax.Array, Any], tuple[TrainState, Metrics]]


def make_loop(config, improver: Improver) -> Loop:
    """The loop's ``init``, ``update``, chunked ``run`` and whole ``train``.

    Args:
      config: static configuration with ``task``, ``features``,
        ``iterations``, ``episodes`` (``M``), ``steps`` (``N``) and
        ``eval_episodes`` (:class:`r3jax.learn.base.LearnerConfig` has them).
      improver: the learner's part (:class:`Improver`).
    """
    stages = iteration_stages(config, improver)

    def update(state: TrainState, hp, starts_eval=None) -> tuple[TrainState, Metrics]:
        collected = stages.collect(state, hp, starts_eval)
        return stages.finish(collected, *stages.improve(collected, hp))

    def run(state: TrainState, hp, num_iterations: int):
        """``num_iterations`` updates in one ``lax.scan`` (a chunk of a run);
        the evaluation's starts are drawn once, before it."""
        starts_eval = stages.evaluation_starts(state.eval_key, hp)
        return jax.lax.scan(
            lambda s, _: update(s, hp, starts_eval), state, None, length=num_iterations
        )

    def train(key: jax.Array, hp) -> tuple[TrainState, Metrics]:
        """The whole run of ``config.iterations`` iterations."""
        return run(stages.init(key, hp), hp, config.iterations)

    return Loop(stages.init, update, run, train)


class ScenarioLoop(NamedTuple):
    """Every scenario and trial of a learner as one program.

    ``init(keys [T], hp [S, ...]) -> TrainState [S, T, ...]``: every scenario
    starts each trial from the same key (common random numbers);
    ``run(state, hp, n) -> (state, Metrics [S, T, n, ...])``, ``n`` iterations
    (a chunk of a run), from a state of ``init`` or of an earlier ``run``: it
    reads each trial's keys from scenario 0, since they are every scenario's;
    ``train(keys, hp)`` the whole run.
    """

    init: Callable[[jax.Array, Any], TrainState]
    run: Callable[[TrainState, Any, int], tuple[TrainState, Metrics]]
    train: Callable[[jax.Array, Any], tuple[TrainState, Metrics]]


def make_scenario_loop(
    config, improver: Improver, *, improve_in_turn: bool = False
) -> ScenarioLoop:
    """:func:`make_loop` over scenarios ``[S]`` and trials ``[T]`` at once.

    With ``improve_in_turn`` off this is ``jax.vmap`` over scenarios of
    ``jax.vmap`` over trials of :func:`make_loop`'s functions. With it on,
    collection, the buffer and the evaluation still run for every scenario
    at once, but the improver runs for one scenario after another
    (``lax.map``), each over all trials. Its hyper-parameters are then not
    batched, so a ``lax.cond`` on one of them skips the branch not taken
    instead of computing both and selecting: R^3's improver computes the
    IWCV curve only where ``hp.select_nu`` holds, so NIW and IW beside R^3
    no longer pay for it (docs/design.md, D22). The numbers are the same
    either way, up to float rounding.

    Args:
      config: the static configuration, as for :func:`make_loop`.
      improver: the learner's part (:class:`Improver`).
      improve_in_turn: run the improver scenario by scenario (static).
    """
    stages = iteration_stages(config, improver)

    def init(keys: jax.Array, hp) -> TrainState:
        return jax.vmap(jax.vmap(stages.init, (0, None)), (None, 0))(keys, hp)

    def improve(collected: Collected, hp):
        per_trial = jax.vmap(stages.improve, (0, None))
        if improve_in_turn:
            return jax.lax.map(lambda args: per_trial(*args), (collected, hp))
        return jax.vmap(per_trial)(collected, hp)

    def update(state: TrainState, hp, starts_eval) -> tuple[TrainState, Metrics]:
        # Every scenario of a trial holds the trial's keys (init draws them
        # from its key alone): read once, D^L's noise is drawn once per trial
        # instead of once per scenario.
        shared = state._replace(key=state.key[0], eval_key=state.eval_key[0])
        axes = TrainState(
            policy=0, learner=0, buffer=0, iteration=0, key=None, eval_key=None
        )
        collect = jax.vmap(
            jax.vmap(stages.collect, (0, None, (0, 1))), (axes, 0, (0, None))
        )
        collected = collect(shared, hp, starts_eval)
        improved = improve(collected, hp)
        return jax.vmap(jax.vmap(stages.finish))(collected, *improved)

    def run(state: TrainState, hp, num_iterations: int):
        # The evaluation's starts, drawn once for the scan: the states [S, T,
        # E, ...] (P_1 is a hyper-parameter), the noise [N, T, E, A] (it is
        # not: one copy serves every scenario; time-major, as the step loop
        # reads it).
        per_trial = jax.vmap(stages.evaluation_starts, (0, None), out_axes=(0, 1))
        starts_eval = jax.vmap(per_trial, (None, 0), out_axes=(0, None))(
            state.eval_key[0], hp
        )
        state, metrics = jax.lax.scan(
            lambda s, _: update(s, hp, starts_eval), state, None, length=num_iterations
        )
        # [n, S, T, ...] -> [S, T, n, ...], as vmap over scan stacks them.
        return state, jax.tree.map(lambda x: jnp.moveaxis(x, 0, 2), metrics)

    def train(keys: jax.Array, hp) -> tuple[TrainState, Metrics]:
        return run(init(keys, hp), hp, config.iterations)

    return ScenarioLoop(init, run, train)


__all__ = [
    "Collected",
    "Improver",
    "Loop",
    "Metrics",
    "ScenarioLoop",
    "TrainState",
    "make_loop",
    "make_scenario_loop",
    "num_features",
    "record_dataset",
    "summarise_dataset",
]
