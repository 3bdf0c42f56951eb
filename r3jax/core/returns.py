"""Discounted returns and the return transform of Eq. (9)."""

import jax
import jax.numpy as jnp

#: The constant of Eq. (9): ``R'(d) = -1 / (TRANSFORM_OFFSET + R(d))``.
TRANSFORM_OFFSET = 1e-5


def discounted_returns(rewards: jax.Array, gamma: float | jax.Array) -> jax.Array:
    """``R(d) = sum_n gamma^(n-1) r_n`` along the step axis.

    Args:
      rewards: ``[..., N, A]``, one reward per step and subsystem.
      gamma: discount factor in (0, 1].

    Returns:
      ``[..., A]``.
    """
    num_steps = rewards.shape[-2]
    discounts = jnp.asarray(gamma, rewards.dtype) ** jnp.arange(
        num_steps, dtype=rewards.dtype
    )
    return jnp.einsum("...na,n->...a", rewards, discounts)


def transform_returns(
    returns: jax.Array, offset: float = TRANSFORM_OFFSET
) -> jax.Array:
    """Eq. (9): map non-positive returns to positive EM weights.

        R'(d) = -1 / (offset + R(d)),   offset = 1e-5.

    The formula is positive only for ``R(d) < -offset``; at ``R(d) = -offset`` it
    diverges and above it turns negative, which would silently flip the sign of
    an EM weight (docs/design.md, D4). We therefore clamp the return to at most
    ``-2 * offset`` first, so that

        R'(d) = 1 / (offset - min(R(d), -2 * offset))   in (0, 1 / offset].

    The map is continuous and non-decreasing in ``R(d)``: every return at or
    above ``-2e-5`` (a near-perfect or positive-reward episode) receives the
    largest weight, ``1e5``. Tasks with strictly negative rewards, like both of
    the paper's, never reach the clamp in practice.
    """
    clamped = jnp.minimum(returns, -2.0 * offset)
    return -1.0 / (offset + clamped)
