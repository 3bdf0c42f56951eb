"""Importance-weighted K-fold cross-validation of the flattening parameter (Sec. 3.2).

The buffer ``D^{1:L}`` is split into ``K`` folds, each holding ``M/K`` episodes
of every dataset ``D^l`` (:func:`stratified_folds`). For each candidate ``nu``
and fold ``k``, AIW(nu) is fitted on the other folds, giving
``theta_{L+1,k}(nu)``, and its expected return is estimated on fold ``k`` with
the importance weight of the *fitted* policy against the policy that generated
each validation episode (DESIGN-NOTES item 1),

    w(d) = P(d; theta_{L+1,k}(nu)) / P(d; theta_l),
    J_k(nu) = (1 / eta_k) sum_{d in fold k} R(d) w(d),

where ``R(d)`` is the untransformed return (item 3). The normaliser
(item 2) is one of

* ``"stable"`` (the paper's): ``eta_k = sum_{d in fold k} w(d)``, i.e. a
  self-normalised average inside each fold; ``J = mean_k J_k``. With a single
  validation episode per fold, ``J_k`` is that episode's own return whatever
  ``nu`` is, and the selection degenerates;
* ``"ordinary"``: ``eta_k`` = the number of validation episodes in fold ``k``;
  ``J = mean_k J_k``. Unbiased but heavy-tailed; evaluated in log space, it can
  still reach +-inf when the weights themselves overflow;
* ``"pooled"``: one self-normalised average over the validation episodes of all
  folds, ``J = sum_k sum_{d in k} R w / sum_k sum_{d in k} w``.

``nu_hat = argmax_nu J(nu)``, ties going to the smallest ``nu``
(:func:`select_nu`). All ``G x K`` fits and scores are vectorised: one call, no
Python loop over ``nu`` or folds.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from r3jax.core.aiw import SIGMA_FLOOR, fit_from_stats
from r3jax.core.stats import EpisodeStats, episode_stats, trajectory_log_likelihood

NORMALIZERS = ("stable", "ordinary", "pooled")


def check_fold_layout(episodes_per_dataset: int, num_folds: int) -> None:
    """Raise ``ValueError`` unless ``K >= 2`` divides ``M`` (DESIGN-NOTES item 8)."""
    if num_folds < 2:
        raise ValueError(f"IWCV needs K >= 2 folds, got K = {num_folds}")
    if episodes_per_dataset % num_folds:
        raise ValueError(
            f"M = {episodes_per_dataset} episodes per dataset is not divisible by "
            f"K = {num_folds} folds: every fold must hold M/K episodes of every "
            "dataset"
        )


@partial(jax.jit, static_argnames="num_folds")
def _stratified_folds(key, dataset_ids, num_folds):
    # Shuffle within each dataset, then deal its episodes round-robin to folds.
    order = jnp.lexsort((jax.random.uniform(key, dataset_ids.shape), dataset_ids))
    sorted_ids = dataset_ids[order]
    first_of_dataset = jnp.searchsorted(sorted_ids, sorted_ids, side="left")
    rank_in_dataset = jnp.arange(dataset_ids.shape[0]) - first_of_dataset
    folds = jnp.empty_like(dataset_ids).at[order].set(rank_in_dataset % num_folds)
    return folds.astype(jnp.int32)


def stratified_folds(
    key: jax.Array, dataset_ids: jax.Array, num_folds: int
) -> jax.Array:
    """Random fold ids ``[E]`` with ``M/K`` episodes of every dataset in each fold.

    Args:
      key: PRNG key.
      dataset_ids: ``[E]`` integers naming the dataset ``D^l`` of each episode.
      num_folds: ``K``, static.

    Raises:
      ValueError: if ``K < 2`` or a dataset's size is not divisible by ``K``
        (checked whenever ``dataset_ids`` is concrete, i.e. outside ``jit``).
    """
    if not isinstance(dataset_ids, jax.core.Tracer):
        _, counts = np.unique(np.asarray(dataset_ids), return_counts=True)
        for count in counts:
            check_fold_layout(int(count), num_folds)
    elif num_folds < 2:
        raise ValueError(f"IWCV needs K >= 2 folds, got K = {num_folds}")
    return _stratified_folds(key, jnp.asarray(dataset_ids), num_folds)


def _self_normalised(log_w, returns, use):
    """``sum R w / sum w`` over ``use``, in log space; 0 if nothing is used."""
    log_w = jnp.where(use, log_w, -jnp.inf)
    top = jnp.max(log_w)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    w = jnp.where(use, jnp.exp(log_w - top), 0.0)
    total = jnp.sum(w)
    mean = jnp.sum(w * returns) / jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, mean, 0.0)


def _importance_weighted_mean(log_w, returns, use):
    """``(1 / n) sum R w`` over ``use``, in log space (signed log-sum-exp)."""
    count = jnp.sum(use)
    log_terms = jnp.where(use & (returns != 0), log_w, -jnp.inf)
    log_abs, sign = jax.nn.logsumexp(
        log_terms, b=jnp.where(use, returns, 0.0), return_sign=True
    )
    value = sign * jnp.exp(log_abs - jnp.log(jnp.maximum(count, 1)))
    return jnp.where(count > 0, value, 0.0)


@partial(jax.jit, static_argnames=("num_folds", "normalizer"))
def iwcv_scores_from_stats(
    stats: EpisodeStats,
    returns_fit: jax.Array,
    returns_eval: jax.Array,
    log_p_behaviour: jax.Array,
    log_w_current: jax.Array,
    fold_ids: jax.Array,
    nu_grid: jax.Array,
    num_folds: int,
    normalizer: str = "stable",
    mask: jax.Array | None = None,
    sigma_floor: float | jax.Array = SIGMA_FLOOR,
) -> jax.Array:
    """:func:`iwcv_scores` from per-episode sufficient statistics: ``[G]``."""
    if normalizer not in NORMALIZERS:
        raise ValueError(f"normalizer must be one of {NORMALIZERS}, got {normalizer!r}")
    if mask is None:
        mask = jnp.ones(returns_fit.shape, bool)
    folds = jnp.arange(num_folds)
    validation = mask[None, :] & (fold_ids[None, :] == folds[:, None])  # [K, E]

    def fit(nu, held_out):
        return fit_from_stats(
            stats, returns_fit, log_w_current, nu, held_out, sigma_floor
        )

    k, sigma = jax.vmap(jax.vmap(fit, (None, 0)), (0, None))(
        nu_grid, mask[None, :] & ~validation
    )  # [G, K, b], [G, K]
    log_lik = jax.vmap(jax.vmap(trajectory_log_likelihood, (None, 0, 0)), (None, 0, 0))(
        stats, k, sigma
    )  # [G, K, E]
    log_w = log_lik - log_p_behaviour

    if normalizer == "pooled":
        # Each episode is validated by the fit of its own fold.
        own_fold = jnp.sum(jnp.where(validation, log_w, 0.0), axis=1)  # [G, E]
        return jax.vmap(_self_normalised, (0, None, None))(own_fold, returns_eval, mask)
    per_fold = {"stable": _self_normalised, "ordinary": _importance_weighted_mean}
    fold_score = jax.vmap(
        jax.vmap(per_fold[normalizer], (0, None, 0)), (0, None, None)
    )(log_w, returns_eval, validation)  # [G, K]
    return jnp.mean(fold_score, axis=1)


def iwcv_scores(
    phi: jax.Array,
    actions: jax.Array,
    returns_fit: jax.Array,
    returns_eval: jax.Array,
    log_p_behaviour: jax.Array,
    log_w_current: jax.Array,
    fold_ids: jax.Array,
    nu_grid: jax.Array,
    K: int,
    normalizer: str = "stable",
    mask: jax.Array | None = None,
    sigma_floor: float | jax.Array = SIGMA_FLOOR,
) -> jax.Array:
    """The K-fold IWCV score of AIW(nu) for every ``nu`` in the grid.

    Args:
      phi: ``[E, N, b]`` features; ``actions``: ``[E, N]`` actions as drawn.
      returns_fit: ``[E]`` EM weights ``R'(d)`` used by the regressions.
      returns_eval: ``[E]`` untransformed returns ``R(d)`` that are scored.
      log_p_behaviour: ``[E]`` log-likelihood of each episode under the policy
        that generated it.
      log_w_current: ``[E]`` log importance weights toward the current policy
        ``theta_L``, flattened by ``nu`` inside the fits.
      fold_ids: ``[E]`` ints in ``[0, K)``, e.g. from :func:`stratified_folds`.
      nu_grid: ``[G]`` candidate flattening parameters.
      K: number of folds (static).
      normalizer: ``"stable"``, ``"ordinary"`` or ``"pooled"`` (module doc).
      mask: optional ``[E]`` booleans switching episodes off.
      sigma_floor: lower bound on the fitted ``sigma``.

    Returns:
      ``[G]`` IWCV estimates of ``J(theta_{L+1}(nu))``.
    """
    return iwcv_scores_from_stats(
        episode_stats(phi, actions),
        returns_fit,
        returns_eval,
        log_p_behaviour,
        log_w_current,
        fold_ids,
        jnp.asarray(nu_grid),
        num_folds=K,
        normalizer=normalizer,
        mask=mask,
        sigma_floor=sigma_floor,
    )


def select_nu(scores: jax.Array, nu_grid: jax.Array) -> jax.Array:
    """``argmax_nu J(nu)``, ties going to the smallest ``nu``.

    Scores within ``64 eps |max|`` of the maximum count as tied. Real ties are
    common: while every buffered episode is on-policy (the first iteration) all
    importance weights are 1, every ``nu`` yields the same fit, and the scores
    differ only by rounding. Taking the least flattening then keeps the choice
    reproducible across backends, and prefers the lower-variance estimator.
    """
    best = jnp.max(scores)
    tolerance = 64 * jnp.finfo(scores.dtype).eps * jnp.abs(best)
    return nu_grid[jnp.argmax(scores >= best - tolerance)]
