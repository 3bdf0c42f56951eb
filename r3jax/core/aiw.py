"""The adaptive-importance-weighted reward-weighted regression of Eq. (7).

Given episodes ``d`` drawn by earlier policies ``theta_l``, EM weights
``R'(d) >= 0`` and importance weights ``w(d) = P(d; theta_L) / P(d; theta_l)``,
AIW with flattening parameter ``nu`` in [0, 1] sets ``c_d = R'(d) w(d)^nu`` and

    k     = (sum_d c_d sum_n phi_n phi_n^T)^{-1} (sum_d c_d sum_n a_n phi_n),
    sigma^2 = (sum_d c_d sum_n (a_n - k^T phi_n)^2) / (N sum_d c_d).

``nu = 0`` is NIW (no importance weight), ``nu = 1`` is IW.

Numerics (DESIGN-NOTES item 5): ``c_d`` is formed in log space,
``log c_d = log R'(d) + nu log w(d)``, and the maximum over the used episodes
is subtracted before exponentiating. Both ratios above are homogeneous of
degree zero in ``c``, so this is exact: a common scale of ``R'`` or of ``w``
changes nothing. The Gram matrix gets a ridge of ``16 eps * trace / b`` (scale-
free too; ``eps`` is the dtype's machine epsilon) plus a tiny absolute term,
so a degenerate or empty Gram matrix yields finite gains (``k = 0`` when
nothing is weighted). ``sigma`` is floored at ``sigma_floor`` (DESIGN-NOTES
item 7): without a floor RWR can collapse ``sigma`` to zero, after which the
importance weights of every older episode under-flow and the policy stops
exploring.
"""

import jax
import jax.numpy as jnp

from r3jax.core.stats import EpisodeStats, episode_stats

#: Default lower bound on the learned exploration noise ``sigma``.
SIGMA_FLOOR = 1e-3
#: Relative ridge on the weighted Gram matrix, in units of the dtype's epsilon:
#: just enough to make a singular Gram matrix solvable, far below any bias that
#: float32 or float64 arithmetic could resolve.
RIDGE_EPS = 16.0


def normalised_log_weights(log_c: jax.Array, mask: jax.Array) -> jax.Array:
    """``exp(log_c - max(log_c))`` over the masked entries, zero elsewhere.

    Returns all zeros (not NaN) when no entry is used or all are ``-inf``.
    """
    log_c = jnp.where(mask, log_c, -jnp.inf)
    top = jnp.max(log_c)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    return jnp.where(mask, jnp.exp(log_c - top), 0.0)


def flattened_log_weights(log_w: jax.Array, nu: jax.Array) -> jax.Array:
    """``nu * log w``, with ``nu = 0`` giving exactly 0 even where ``log w`` is
    infinite (so NIW never sees an importance weight)."""
    return jnp.where(nu == 0, 0.0, nu * log_w)


def fit_from_stats(
    stats: EpisodeStats,
    returns: jax.Array,
    log_w: jax.Array,
    nu: jax.Array,
    mask: jax.Array | None = None,
    sigma_floor: float | jax.Array = SIGMA_FLOOR,
    ridge: float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Eq. (7) from per-episode sufficient statistics.

    Args:
      stats: :class:`EpisodeStats` of ``E`` episodes (``gram: [E, b, b]``).
      returns: ``[E]`` non-negative EM weights ``R'(d)``; entries ``<= 0`` get
        zero weight.
      log_w: ``[E]`` log importance weights toward the current policy.
      nu: scalar flattening parameter in [0, 1].
      mask: optional ``[E]`` booleans; ``False`` switches an episode off.
      sigma_floor: lower bound on the returned ``sigma``.
      ridge: relative ridge added to the Gram matrix; default
        ``RIDGE_EPS * eps`` of the dtype.

    Returns:
      ``(k [b], sigma [])``.
    """
    if mask is None:
        mask = jnp.ones(returns.shape, bool)
    log_returns = jnp.log(jnp.maximum(returns, 0.0))
    c = normalised_log_weights(log_returns + flattened_log_weights(log_w, nu), mask)

    gram = jnp.einsum("e,ebc->bc", c, stats.gram)
    cross = c @ stats.cross
    num_features = gram.shape[-1]
    eye = jnp.eye(num_features, dtype=gram.dtype)
    finfo = jnp.finfo(gram.dtype)
    ridge = RIDGE_EPS * finfo.eps if ridge is None else ridge
    damping = ridge * jnp.trace(gram) / num_features + finfo.tiny
    k = jnp.linalg.solve(gram + damping * eye, cross)

    rss = c @ stats.sq - 2.0 * k @ cross + k @ gram @ k
    steps = c @ stats.steps
    variance = jnp.where(steps > 0, jnp.maximum(rss, 0.0) / steps, 0.0)
    sigma = jnp.maximum(jnp.sqrt(variance), sigma_floor)
    return k, sigma


@jax.jit
def aiw_fit(
    phi: jax.Array,
    actions: jax.Array,
    returns: jax.Array,
    log_w: jax.Array,
    nu: jax.Array,
    mask: jax.Array | None = None,
    sigma_floor: float | jax.Array = SIGMA_FLOOR,
) -> tuple[jax.Array, jax.Array]:
    """The AIW regression of Eq. (7) for one subsystem.

    Args:
      phi: ``[E, N, b]`` features of the visited states.
      actions: ``[E, N]`` actions as drawn.
      returns: ``[E]`` non-negative EM weights ``R'(d)`` (Eq. (9)).
      log_w: ``[E]`` ``log P(d; theta_target) - log P(d; theta_behaviour)``.
      nu: scalar flattening parameter; 0 is NIW, 1 is IW. ``jax.vmap`` over
        ``nu`` fits a whole grid at once.
      mask: optional ``[E]`` booleans switching episodes off (fixed-capacity
        buffers).
      sigma_floor: lower bound on the returned ``sigma``.

    Returns:
      ``(k [b], sigma [])``, never NaN.
    """
    return fit_from_stats(
        episode_stats(phi, actions), returns, log_w, nu, mask, sigma_floor
    )


def effective_sample_size(log_w: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Kish's effective sample size ``(sum w)^2 / sum w^2`` of ``log_w: [E]``.

    Between 1 (one episode carries all the weight) and the number of masked
    episodes (equal weights); 0 when nothing is masked in.
    """
    if mask is None:
        mask = jnp.ones(log_w.shape, bool)
    w = normalised_log_weights(log_w, mask)
    total_sq = jnp.sum(w**2)
    return jnp.where(
        total_sq > 0, jnp.sum(w) ** 2 / jnp.where(total_sq > 0, total_sq, 1.0), 0.0
    )
