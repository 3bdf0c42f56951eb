"""One iteration of the loop of :mod:`r3jax.learn.loop`, in stages.

The loop's state (:class:`TrainState`) and its report (:class:`Metrics`), and
the stages of an iteration ``L`` (:func:`iteration_stages`), each a function
named for its job:

* collection and evaluation (``collect``): the episodes' starts and
  policies, one batch of rollouts for ``D^L`` and for the Monte Carlo
  estimate of ``J(theta_L)``, ``D^L`` summarised into the buffer, and the
  metrics of the evaluation (a :class:`Collected`);
* improvement (``improve``): the learner's ``theta_{L+1}`` from the buffer;
* the update's end (``finish``): the next state, and the metrics with the
  improver's ``info``.

:func:`r3jax.learn.loop.make_loop` runs them in turn; the scenario loop
batches the improvement otherwise than the rest
(:func:`r3jax.learn.loop.make_scenario_loop`).
"""

from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.policy import GaussianPolicy
from r3jax.learn.buffer import Buffer, append, empty_buffer, summarise_dataset
from r3jax.learn.rollout import Evaluated, episode_start, rollout_batch


class Improver(NamedTuple):
    """A learner's part of the loop, as two pure functions.

    Attributes:
      init: ``init(policy, hp) -> learner_state``, called once with
        ``theta_1``.
      improve: ``improve(key, buffer, policy, learner_state, hp) -> (policy,
        learner_state, info)``: ``theta_{L+1}`` from the buffer holding
        ``D^1..D^L`` (``buffer.mask`` marks the filled slots,
        ``buffer.dataset_id`` the iteration that collected each).
      explore: ``None`` (every episode acts with ``policy``) or, for
        exploration in parameter space, ``explore(key, policy, learner_state,
        hp) -> (episode_policy, log_q)``: one episode's own policy and the
        ``[A]`` log density of drawing it (module doc).
    """

    init: Callable[[GaussianPolicy, Any], Any]
    improve: Callable[
        [jax.Array, Buffer, GaussianPolicy, Any, Any],
        tuple[GaussianPolicy, Any, Any],
    ]
    explore: (
        Callable[
            [jax.Array, GaussianPolicy, Any, Any], tuple[GaussianPolicy, jax.Array]
        ]
        | None
    ) = None


class TrainState(NamedTuple):
    policy: GaussianPolicy  # theta_L
    learner: Any  # the improver's state
    buffer: Buffer  # D^1, ..., D^{L-1}
    iteration: jax.Array  # L - 1, counting from 0
    key: jax.Array
    eval_key: jax.Array  # fixed for the whole run: common random numbers


class Metrics(NamedTuple):
    """What one iteration reports; the loop stacks them to ``[L, ...]``."""

    expected_return: jax.Array  # [A] Monte Carlo J(theta_L), untransformed
    expected_return_se: jax.Array  # [] Monte Carlo s.e. of J summed over subsystems
    sample_return: jax.Array  # [A] mean R(d) over the M episodes of D^L
    eval_steps: jax.Array  # [] mean decisions per evaluation episode (N if none end)
    eval_completed: jax.Array  # [] fraction of evaluation episodes that never ended
    k: jax.Array  # [A, b] gains of theta_L
    sigma: jax.Array  # [A] sigma of theta_L
    info: Any  # the improver's report on the update theta_L -> theta_{L+1}

    def arrays(self) -> dict[str, Any]:
        """Every field by name, the improver's ``info`` fields flattened in."""
        out = self._asdict()
        info = out.pop("info")
        if hasattr(info, "_asdict"):
            out.update(info._asdict())
        elif info is not None and info != ():
            out["info"] = info
        return out


def num_features(config) -> int:
    """``b``: the size of ``config.features`` of the task's observation."""
    task = config.task
    probe = jnp.zeros((task.num_subsystems, task.obs_dim))
    return jax.eval_shape(config.features, probe).shape[-1]


class Collected(NamedTuple):
    """One iteration up to the improver: ``D^L`` collected and buffered, and
    ``J(theta_L)`` estimated.

    ``state`` holds ``D^1..D^L`` in its buffer and the next iteration's key;
    ``metrics`` lacks only the improver's ``info``.
    """

    state: TrainState
    key: jax.Array  # the improver's key for this iteration
    metrics: Metrics  # info is None


class Stages(NamedTuple):
    """An iteration in stages, so that
    :func:`r3jax.learn.loop.make_scenario_loop` can batch the improver
    otherwise than collection and evaluation."""

    init: Callable[[jax.Array, Any], TrainState]
    evaluation_starts: Callable[[jax.Array, Any], tuple[Any, jax.Array]]
    collect: Callable[[TrainState, Any, Any], Collected]
    improve: Callable[[Collected, Any], tuple[GaussianPolicy, Any, Any]]
    finish: Callable[[Collected, GaussianPolicy, Any, Any], tuple[TrainState, Metrics]]


def _initial_state(config, improver: Improver, key: jax.Array, hp) -> TrainState:
    """``theta_1`` (gains ``k ~ U[low, high]`` of ``hp.init_k``, ``sigma =
    hp.init_sigma``), the learner's first state and an empty buffer."""
    num_sub, num_feat = config.task.num_subsystems, num_features(config)
    m = config.episodes
    key_policy, key_eval, key_run = jax.random.split(key, 3)
    dtype = hp.init_sigma.dtype
    low, high = (jnp.broadcast_to(b, (num_sub, num_feat)) for b in hp.init_k)
    k = jax.random.uniform(key_policy, (num_sub, num_feat), dtype, low, high)
    policy = GaussianPolicy(k, jnp.broadcast_to(hp.init_sigma, (num_sub,)))
    return TrainState(
        policy=policy,
        learner=improver.init(policy, hp),
        buffer=empty_buffer(config.iterations * m, m, num_sub, num_feat, dtype),
        iteration=jnp.zeros((), jnp.int32),
        key=key_run,
        eval_key=key_eval,
    )


def _episode_starts(config, keys: jax.Array, hp) -> tuple[Any, jax.Array]:
    """Each key's episode start: the first states and the noise ``[..., N, A]``
    (:func:`r3jax.learn.rollout.episode_start`)."""
    return jax.vmap(episode_start, (0, None, None, None, None))(
        keys, config.task, hp.task_params, config.steps, hp.init_sigma.dtype
    )


def _evaluation_starts(config, eval_key: jax.Array, hp) -> tuple[Any, jax.Array]:
    """The ``E`` evaluation episodes' starts and noise, time-major ``[N, E,
    A]`` as the step loop reads it.

    They come from the run's fixed ``eval_key`` (common random numbers), the
    same at every iteration, so a run draws them once, before its loop: XLA
    does not hoist them by itself (they are larger than the key); drawn in
    the loop, they and their copies for every scenario cost a quarter of a
    Fig. 6 cell's run at 200 trials. Laid out ``[E, N, A]``, the noise was
    transposed at every iteration (benchmarks/README.md, "Measurements
    behind code choices").
    """
    keys = jax.random.split(eval_key, config.eval_episodes)
    states, noise = _episode_starts(config, keys, hp)
    return states, jnp.swapaxes(noise, 0, 1)


def _episode_policies(config, explore, key_collect: jax.Array, state, hp):
    """Who acts in the batch of rollouts: ``(exploration, acting,
    policy_axis)`` for :func:`summarise_dataset` and
    :func:`r3jax.learn.rollout.rollout_batch`.

    Without ``explore`` every episode acts with ``theta_L``. With it each of
    the ``M`` collected and ``E`` evaluation episodes draws its own policy
    (``acting``, leaves ``[M + E, ...]``); the evaluation's draws are common
    random numbers too (fixed keys, apart from the starts'), and
    ``exploration`` is the collected episodes' draws and log densities.
    """
    if explore is None:
        return None, state.policy, None
    m = config.episodes
    keys = jnp.concatenate(
        [
            jax.random.split(jax.random.fold_in(key_collect, 1), m),
            jax.random.split(
                jax.random.fold_in(state.eval_key, 1), config.eval_episodes
            ),
        ]
    )
    drawn = jax.vmap(explore, (0, None, None, None))(
        keys, state.policy, state.learner, hp
    )
    return jax.tree.map(lambda x: x[:m], drawn), drawn[0], 0


def _evaluation_metrics(
    evaluated: Evaluated, batch: Buffer, policy: GaussianPolicy
) -> Metrics:
    """``J(theta_L)`` (``[A]``) and the s.e. of its sum over subsystems from
    the ``E`` evaluation episodes, beside ``D^L``'s mean return and
    ``theta_L``; ``info`` is ``None`` until the improver reports."""
    num_eval, dtype = evaluated.returns.shape[0], evaluated.returns.dtype
    total = jnp.sum(evaluated.returns, axis=1)  # [E]
    return Metrics(
        expected_return=jnp.mean(evaluated.returns, axis=0),
        expected_return_se=jnp.std(total, ddof=min(1, num_eval - 1))
        / jnp.sqrt(num_eval),
        sample_return=jnp.mean(batch.returns, axis=0),
        eval_steps=jnp.mean(evaluated.steps),
        eval_completed=jnp.mean(evaluated.completed.astype(dtype)),
        k=policy.k,
        sigma=policy.sigma,
        info=None,
    )


def _collect_and_evaluate(
    config, improver: Improver, state: TrainState, hp, starts_eval=None
) -> Collected:
    """``D^L`` into the buffer and ``J(theta_L)``; ``starts_eval`` from
    :func:`_evaluation_starts` (``None``: drawn here)."""
    m = config.episodes
    key, key_collect, key_improve = jax.random.split(state.key, 3)
    if starts_eval is None:
        starts_eval = _evaluation_starts(config, state.eval_key, hp)

    # D^L and the Monte Carlo evaluation of theta_L run as one batch of
    # rollouts, so the compiled program holds one copy of the task's step
    # (the MJX arm compiles for many seconds per copy).
    states_collect, noise_collect = _episode_starts(
        config, jax.random.split(key_collect, m), hp
    )
    states_eval, noise_eval = starts_eval
    first_states = jax.tree.map(
        lambda a, b: jnp.concatenate([a, b]), states_collect, states_eval
    )
    # The noise stays in its two parts, time-major: the evaluation's is the
    # same at every iteration, and rollout_batch reads both step by step.
    noise = (jnp.swapaxes(noise_collect, 0, 1), noise_eval)
    exploration, acting, policy_axis = _episode_policies(
        config, improver.explore, key_collect, state, hp
    )
    collected, evaluated = rollout_batch(
        first_states,
        noise,
        config.task,
        hp.task_params,
        acting,
        config.features,
        m,
        hp.gamma,
        policy_axis,
        time_major=True,
    )
    batch = summarise_dataset(
        collected, state.policy, config.features, hp.gamma, exploration
    )
    batch = batch._replace(dataset_id=jnp.full(m, state.iteration, jnp.int32))
    buffer = append(state.buffer, batch, state.iteration * m)
    metrics = _evaluation_metrics(evaluated, batch, state.policy)
    return Collected(state._replace(buffer=buffer, key=key), key_improve, metrics)


def _improve(improver: Improver, collected: Collected, hp):
    """The improver's ``(theta_{L+1}, learner state, info)`` from ``D^1..D^L``."""
    state = collected.state
    return improver.improve(
        collected.key, state.buffer, state.policy, state.learner, hp
    )


def _finish_update(
    collected: Collected, policy_next: GaussianPolicy, learner, info
) -> tuple[TrainState, Metrics]:
    """The next iteration's state, and this one's metrics with ``info``."""
    state = collected.state
    next_state = state._replace(
        policy=policy_next, learner=learner, iteration=state.iteration + 1
    )
    return next_state, collected.metrics._replace(info=info)


def iteration_stages(config, improver: Improver) -> Stages:
    """The stages of :func:`r3jax.learn.loop.make_loop`'s iteration, bound to
    ``config`` and ``improver``."""
    return Stages(
        init=partial(_initial_state, config, improver),
        evaluation_starts=partial(_evaluation_starts, config),
        collect=partial(_collect_and_evaluate, config, improver),
        improve=partial(_improve, improver),
        finish=_finish_update,
    )


__all__ = [
    "Collected",
    "Metrics",
    "Stages",
    "TrainState",
    "iteration_stages",
    "num_features",
]
