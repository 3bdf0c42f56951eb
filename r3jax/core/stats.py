"""Per-episode sufficient statistics of the linear Gaussian policy.

Every quantity R^3 needs from an episode ``d = {(s_n, a_n)}_{n=1}^{N_d}`` of
one subsystem enters through three sums and a count,

    gram_d  = sum_n phi(s_n) phi(s_n)^T     [b, b]
    cross_d = sum_n a_n phi(s_n)             [b]
    sq_d    = sum_n a_n^2                    []
    steps_d = N_d                            [],

because the residual sum of squares of any gain vector ``k`` is the quadratic

    rss_d(k) = sum_n (a_n - k^T phi(s_n))^2 = sq_d - 2 k^T cross_d + k^T gram_d k.

So the regression of Eq. (7), the trajectory log-likelihood
``log prod_n pi(a_n | s_n; theta)`` and the importance weights of every
candidate policy cost ``O(b^2)`` per episode instead of ``O(N b)``, which is what
lets the IWCV search of Sec. 3.2 fit ``G x K`` policies at every iteration.

Episodes that end. When a task terminates an episode early (the ball leaves
the arm's tray), the trajectory is the ``N_d <= N`` steps actually taken: its
probability ``P(d; theta)``, and so every importance weight, IWCV score and
regression sum, runs over those steps only. The arrays keep their static
length ``N``; a step mask ``alive: [E, N]`` switches the steps after
termination off, and ``steps_d`` counts the steps left on (``docs/design.md``,
D11).

Precision: ``rss`` is a difference of sums of squares. In float32 its absolute
error is about ``1e-7 * sq_d``; this matters only when ``sigma`` nears its floor
(``rss / sigma^2`` then carries the error into log-likelihoods). Enable
``jax_enable_x64`` for studies of very small ``sigma``.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp


class EpisodeStats(NamedTuple):
    """Sufficient statistics of ``E`` episodes of one subsystem."""

    gram: jax.Array  # [E, b, b]  sum_n phi phi^T
    cross: jax.Array  # [E, b]    sum_n a phi
    sq: jax.Array  # [E]          sum_n a^2
    steps: jax.Array  # [E]       N, the number of steps


def episode_stats(
    phi: jax.Array, actions: jax.Array, step_mask: jax.Array | None = None
) -> EpisodeStats:
    """Sums over the step axis: ``phi: [E, N, b]``, ``actions: [E, N]``.

    ``step_mask``: optional ``[E, N]`` booleans, ``False`` for the steps after
    an episode terminated; they contribute nothing, and ``steps`` counts the
    steps left on. Masked entries of ``phi`` and ``actions`` may hold any
    finite or non-finite value: they are zeroed before the sums.
    """
    phi, actions = jnp.asarray(phi), jnp.asarray(actions)
    if step_mask is None:
        num_steps = jnp.full(actions.shape[:1], actions.shape[1], actions.dtype)
    else:
        step_mask = jnp.asarray(step_mask, bool)
        phi = jnp.where(step_mask[..., None], phi, 0.0)
        actions = jnp.where(step_mask, actions, 0.0)
        num_steps = jnp.sum(step_mask, axis=1).astype(actions.dtype)
    return EpisodeStats(
        gram=jnp.einsum("enb,enc->ebc", phi, phi),
        cross=jnp.einsum("enb,en->eb", phi, actions),
        sq=jnp.sum(actions**2, axis=1),
        steps=num_steps,
    )


def residual_sums(stats: EpisodeStats, k: jax.Array) -> jax.Array:
    """``rss_d(k) = sum_n (a_n - k^T phi_n)^2`` for every episode: ``[E]``.

    ``k`` is one gain vector ``[b]`` for all episodes, or one per episode
    ``[E, b]``. Clamped at zero, since rounding can push the quadratic
    slightly below it.
    """
    linear = jnp.sum(stats.cross * k, axis=-1)
    quadratic = jnp.sum(k[..., :, None] * stats.gram * k[..., None, :], axis=(-2, -1))
    return jnp.maximum(stats.sq - 2.0 * linear + quadratic, 0.0)


def trajectory_log_likelihood(
    stats: EpisodeStats, k: jax.Array, sigma: jax.Array
) -> jax.Array:
    """``log prod_n pi(a_n | s_n; k, sigma)`` for every episode: ``[E]``.

    ``k: [b]`` and ``sigma: []`` for one policy, or ``k: [E, b]`` and
    ``sigma: [E]`` for a policy per episode.

    This is the policy's part of ``log P(d; theta)`` in Eq. (1); the initial-
    state and transition densities cancel in every ratio R^3 takes.
    """
    return -stats.steps * (
        jnp.log(sigma) + 0.5 * math.log(2 * math.pi)
    ) - residual_sums(stats, k) / (2.0 * sigma**2)


def log_importance_weights(
    stats: EpisodeStats,
    target: tuple[jax.Array, jax.Array],
    log_p_behaviour: jax.Array,
) -> jax.Array:
    """``log w(d) = log P(d; theta_target) - log P(d; theta_behaviour)``: ``[E]``.

    Args:
      stats: the episodes' sufficient statistics.
      target: ``(k [b], sigma [])`` of the policy the weights point to.
      log_p_behaviour: ``[E]`` log-likelihood of each episode under the policy
        that generated it (:func:`trajectory_log_likelihood` at collection time).
    """
    k, sigma = target
    return trajectory_log_likelihood(stats, k, sigma) - log_p_behaviour
