"""The fixed-capacity sample-reuse buffer ``D^{1:L}`` (Sec. 2.5).

R^3 keeps every episode it has collected. A jitted loop needs static shapes, so
the buffer is allocated once for all ``C = L_max * M`` episodes of a run and a
boolean ``mask`` switches on the slots filled so far. Episodes are stored as
their sufficient statistics (:mod:`r3jax.core.stats`), which is all the
regression, the importance weights and IWCV ever read.

Every leaf has the episode axis first: ``[C, ...]``; per-subsystem leaves then
carry the subsystem axis ``A`` second.

A dataset ``D`` of ``M`` recorded episodes is itself a :class:`Buffer` of
``M`` slots (:func:`summarise_dataset`, :func:`record_dataset`), which the
loop writes into the run's buffer (:func:`append`).
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.policy import GaussianPolicy
from r3jax.core.returns import discounted_returns, transform_returns
from r3jax.core.stats import EpisodeStats, episode_stats, trajectory_log_likelihood
from r3jax.learn.rollout import Episodes, Features, collect
from r3jax.tasks.base import Task


class Buffer(NamedTuple):
    stats: EpisodeStats  # gram [C, A, b, b], cross [C, A, b], sq/steps [C, A]
    returns: jax.Array  # [C, A] untransformed returns R(d)
    # [C, A] Eq. (9)'s R'(d), made at collection; under return_transform: exp
    # an improver remakes its weights at each update from ``returns``
    # (r3jax.core.returns.update_em_weights)
    em_weights: jax.Array
    log_p_behaviour: jax.Array  # [C, A] log P(d; theta_l) of the generating policy
    # (or, under parameter exploration, the log density of the episode's draw)
    gains: jax.Array  # [C, A, b] the gains k the episode acted with
    dataset_id: jax.Array  # [C] int: the iteration l that collected the episode
    mask: jax.Array  # [C] bool: slot holds an episode


def empty_buffer(
    capacity: int,
    episodes_per_dataset: int,
    num_subsystems: int,
    num_features: int,
    dtype,
) -> Buffer:
    """An all-masked buffer of ``capacity`` slots.

    Slot ``i`` will hold an episode of dataset ``i // M``, and carries that
    ``dataset_id`` from the start: stratified folds drawn over the whole
    buffer then give every dataset, filled or not, ``M/K`` slots per fold.
    """
    c, a, b = capacity, num_subsystems, num_features
    zeros = lambda *shape: jnp.zeros(shape, dtype)  # noqa: E731
    return Buffer(
        stats=EpisodeStats(zeros(c, a, b, b), zeros(c, a, b), zeros(c, a), zeros(c, a)),
        returns=zeros(c, a),
        em_weights=zeros(c, a),
        log_p_behaviour=zeros(c, a),
        gains=zeros(c, a, b),
        dataset_id=jnp.arange(c, dtype=jnp.int32) // episodes_per_dataset,
        mask=jnp.zeros(c, bool),
    )


def append(buffer: Buffer, batch: Buffer, start: jax.Array) -> Buffer:
    """Write ``batch`` (a :class:`Buffer` of ``M`` episodes) at slot ``start``."""
    return jax.tree.map(
        lambda whole, part: jax.lax.dynamic_update_slice_in_dim(whole, part, start, 0),
        buffer,
        batch,
    )


def record_dataset(
    key: jax.Array,
    task: Task,
    task_params: Any,
    policy: GaussianPolicy,
    features: Features,
    num_episodes: int,
    num_steps: int,
    gamma: jax.Array,
) -> Buffer:
    """Collect a dataset ``D`` of ``M`` episodes with ``policy`` and summarise it
    (:func:`summarise_dataset`)."""
    episodes = collect(
        key, task, task_params, policy, features, num_episodes, num_steps
    )
    return summarise_dataset(episodes, policy, features, gamma)


def summarise_dataset(
    episodes: Episodes,
    policy: GaussianPolicy,
    features: Features,
    gamma: jax.Array,
    exploration: tuple[GaussianPolicy, jax.Array] | None = None,
) -> Buffer:
    """A :class:`Buffer` of the ``M`` recorded ``episodes`` of ``policy``.

    All slots masked in, ``dataset_id`` 0; per subsystem, the sufficient
    statistics, returns ``R(d)``, EM weights ``R'(d)`` and ``log P(d; policy)``,
    the last two over the steps taken before the episode terminated.
    With ``exploration = (episode_policies [M], log_q [M, A])`` (parameter
    exploration, :class:`r3jax.learn.loop.Improver`), the gains are each
    episode's own and ``log_q`` is recorded as the behaviour's log density.
    """
    num_episodes = episodes.actions.shape[0]
    phi = features(episodes.obs)  # [M, N, A, b]
    # Per subsystem; the steps after termination are masked out (D11).
    stats = jax.vmap(episode_stats, (2, 2, None), 1)(
        phi, episodes.actions, episodes.alive
    )
    returns = discounted_returns(episodes.rewards, gamma)  # [M, A]
    if exploration is None:
        gains = jnp.broadcast_to(policy.k, (num_episodes, *policy.k.shape))
        log_p = jax.vmap(trajectory_log_likelihood, (1, 0, 0), 1)(
            stats, policy.k, policy.sigma
        )
    else:
        gains, log_p = exploration[0].k, exploration[1]
    return Buffer(
        stats=stats,
        returns=returns,
        em_weights=transform_returns(returns),
        log_p_behaviour=log_p,
        gains=gains,
        dataset_id=jnp.zeros(num_episodes, jnp.int32),
        mask=jnp.ones(num_episodes, bool),
    )
