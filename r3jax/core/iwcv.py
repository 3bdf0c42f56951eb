"""Importance-weighted K-fold cross-validation of the flattening parameter (Sec. 3.2).

The buffer ``D^{1:L}`` is split into ``K`` folds, each holding ``M/K`` episodes
of every dataset ``D^l`` (:func:`stratified_folds`). For each candidate ``nu``
and fold ``k``, AIW(nu) is fitted on the other folds, giving
``theta_{L+1,k}(nu)``, and its expected return is estimated on fold ``k`` with
the importance weight of the *fitted* policy against the policy that generated
each validation episode (docs/design.md, D1),

    w(d) = P(d; theta_{L+1,k}(nu)) / P(d; theta_l),
    J_k(nu) = (1 / eta_k) sum_{d in fold k} R(d) w(d),

where ``R(d)`` is the untransformed return (D3). The normaliser
(D2) is one of

* ``"stable"`` (the paper's): ``eta_k = sum_{d in fold k} w(d)``, i.e. a
  self-normalised average inside each fold; ``J = mean_k J_k``. With a single
  validation episode per fold, ``J_k`` is that episode's own return whatever
  ``nu`` is, and the selection degenerates;
* ``"ordinary"``: ``eta_k`` = the number of validation episodes in fold ``k``;
  ``J = mean_k J_k``. Unbiased but heavy-tailed; evaluated in log space, it can
  still reach +-inf when the weights themselves overflow;
* ``"pooled"``: one self-normalised average over the validation episodes of all
  folds, ``J = sum_k sum_{d in k} R w / sum_k sum_{d in k} w``.

``nu_hat = argmax_nu J(nu)``, ties going to the smallest ``nu`` whatever the
grid's order, and a non-finite score never chosen (:func:`select_nu`). All
``G x K`` fits and scores are vectorised: one call, no Python loop over ``nu``
or folds.

A candidate may also be one ``nu`` per episode (a row of an ``[G, E]`` grid,
in :func:`iwcv_scores_from_stats`): Sec. 3.1's flattening "different for each
``D^l``". R^3-age scores the ``G x R`` grid ``nu_l = nu0 rho^(L - 1 - l)``
this way and picks its argmax with :func:`select_nu_and_rho`
(docs/design.md, D19).

Input contract of :func:`iwcv_scores` (:mod:`r3jax.core.checks`): with
concrete arguments (outside ``jit``) it raises ``ValueError`` naming the
argument for ``K`` not an integer in ``[2, E]``, fold ids that are not
integers or (for used episodes) lie outside ``[0, K)``, NaN or infinite
entries, ``nu`` outside [0, 1], or wrong shapes. Under ``jit`` or ``vmap``
only shapes, dtypes and the static ``K`` are checked, at trace time; input
the checks would have refused gives NaN scores instead of zeros or finite
wrong ones, and :func:`select_nu` passes over them.
:func:`iwcv_scores_from_stats`, which the compiled learning loop calls,
checks only its (static) normaliser; each check is made once on the way
from a public function to the arithmetic.

One implementation (:func:`iwcv_scores_from_stats`) computes every score,
in either of two layouts of the folds: the episodes as given, with a one-hot
``[E, K]`` of the folds (any fold ids), or fold by fold, ``[K, E/K]``, where
``fold_order`` lists each fold's slots (the learning loop's buffer). The
folds themselves are :mod:`r3jax.core.folds`'; the choice of ``nu`` is
:mod:`r3jax.core.selection`'s. Both are importable from here.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from r3jax.core import checks
from r3jax.core.aiw import SIGMA_FLOOR, log_em_weights, solve_weighted_stats
from r3jax.core.folds import (
    arranged_folds,
    blocked_fold_order,
    blocked_stratified_folds,
    check_fold_layout,
    check_num_folds,
    stratified_folds,
)
from r3jax.core.selection import select_basis_and_nu, select_nu, select_nu_and_rho
from r3jax.core.stats import EpisodeStats, episode_stats, trajectory_log_likelihood

__all__ = [
    "NORMALIZERS",
    "blocked_fold_order",
    "blocked_stratified_folds",
    "check_fold_layout",
    "check_normalizer",
    "check_num_folds",
    "held_out_score",
    "iwcv_scores",
    "iwcv_scores_from_stats",
    "select_basis_and_nu",
    "select_nu",
    "select_nu_and_rho",
    "stratified_folds",
]

NORMALIZERS = ("stable", "ordinary", "pooled")


def check_normalizer(normalizer: str) -> None:
    """Raise ``ValueError`` unless ``normalizer`` is one of :data:`NORMALIZERS`."""
    if normalizer not in NORMALIZERS:
        raise ValueError(f"normalizer must be one of {NORMALIZERS}, got {normalizer!r}")


def _self_normalised(log_w, returns, use):
    """``sum R w / sum w`` over ``use``, in log space; 0 if nothing is used."""
    log_w = jnp.where(use, log_w, -jnp.inf)
    top = jnp.max(log_w)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    w = jnp.where(use, jnp.exp(log_w - top), 0.0)
    total = jnp.sum(w)
    mean = jnp.sum(w * returns) / jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, mean, 0.0)


def _held_out_fits(folds, stats, log_c, sigma_floor):
    """AIW fits without each fold: ``k [K, b]``, ``sigma [K]``, from the
    regression weights ``log c: [E]`` (``-inf`` where unused), in ``folds``'
    layout.

    Each fold's weighted statistics are summed once, normalised by the fold's
    own largest weight; the training sums without fold ``k`` then combine the
    other non-empty folds' sums rescaled to their common maximum. That is
    exact (Eq. (7) is scale-free) and never under-flows a whole training set,
    and it costs ``O(E b^2)`` per ``nu`` instead of ``O(K E b^2)``.
    """
    fold_top, own_top = folds.maxima(log_c)  # [K], one per episode
    c = jnp.exp(log_c - own_top)  # 0 where log_c = -inf (masked out)
    fold_sums = folds.weighted_sums(c, stats)  # leaves [K, ...]
    nonempty = folds.any_in_fold(jnp.isfinite(log_c))  # [K]
    num_folds = fold_top.shape[0]
    others = ~jnp.eye(num_folds, dtype=bool) & nonempty[None, :]
    train_top = jnp.max(jnp.where(others, fold_top[None, :], -jnp.inf), axis=1)
    train_top = jnp.where(jnp.isfinite(train_top), train_top, 0.0)
    scale = jnp.where(others, jnp.exp(fold_top[None, :] - train_top[:, None]), 0.0)
    train_sums = jax.tree.map(lambda x: jnp.tensordot(scale, x, axes=1), fold_sums)
    return jax.vmap(solve_weighted_stats, (0, None))(train_sums, sigma_floor)


def _score(folds, log_w, returns, normalizer):
    """The IWCV score ``[]`` from validation log-weights ``log_w`` and
    returns, in ``folds``' layout."""
    used = folds.used
    log_v = jnp.where(used, log_w, -jnp.inf)
    if normalizer == "pooled":
        return _self_normalised(
            folds.flat(log_v), folds.flat(returns), folds.flat(used)
        )
    fold_top, own_top = folds.maxima(log_v)
    w = jnp.where(used, jnp.exp(log_v - own_top), 0.0)  # scaled per fold
    weighted = folds.totals(w * returns)  # [K]  sum_{d in k} R w / exp(top_k)
    total = folds.totals(w)
    return _combine_folds(weighted, total, folds.counts(), fold_top, normalizer)


def _combine_folds(weighted, total, count, fold_top, normalizer):
    """The score from each fold's ``sum R w`` and ``sum w`` (both scaled by
    ``exp(-fold_top)``) and its validation count: ``[K]`` each."""
    if normalizer == "stable":
        per_fold = weighted / jnp.where(total > 0, total, 1.0)
        used = total > 0
    else:  # ordinary: (1 / n_k) sum R w, by its log magnitude to defer overflow
        log_magnitude = (
            jnp.log(jnp.abs(weighted)) + fold_top - jnp.log(jnp.maximum(count, 1))
        )
        per_fold = jnp.where(weighted != 0, jnp.sign(weighted), 0.0) * jnp.exp(
            jnp.where(weighted != 0, log_magnitude, 0.0)
        )
        used = count > 0
    used_count = jnp.sum(used)
    mean = jnp.sum(jnp.where(used, per_fold, 0.0)) / jnp.maximum(used_count, 1)
    return jnp.where(used_count > 0, mean, 0.0)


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
    fold_order: jax.Array | None = None,
) -> jax.Array:
    """:func:`iwcv_scores` from per-episode sufficient statistics: ``[G]``.

    ``nu_grid`` is ``[G]`` (one ``nu`` per candidate) or ``[G, E]`` (one per
    candidate and episode); the other arguments are as in :func:`iwcv_scores`.
    ``fold_order``: optionally ``[K, E/K]``, the episodes of each fold as
    ``fold_ids`` has them (every fold holding ``E/K``, e.g.
    :func:`blocked_fold_order`); every per-fold sum then reads the fold's
    own row instead of a one-hot ``[E, K]`` product over all ``E``
    episodes: the same scores to float rounding, for a fifth of the work at
    ``K = 5`` (benchmarks/README.md, "Where the run phase goes").
    """
    check_normalizer(normalizer)
    if mask is None:
        mask = jnp.ones(returns_fit.shape, bool)
    folds = arranged_folds(fold_ids, mask, num_folds, fold_order)
    per_episode = (stats, returns_fit, returns_eval, log_p_behaviour, log_w_current)
    stats, returns_fit, returns_eval, log_p_behaviour, log_w_current = jax.tree.map(
        folds.arrange, per_episode
    )
    used = folds.used

    def score(nu):
        log_c = jnp.where(
            used, log_em_weights(returns_fit, log_w_current, nu), -jnp.inf
        )
        k, sigma = _held_out_fits(folds, stats, log_c, sigma_floor)
        # Every episode is validated by the fit that did not see it; masked-out
        # episodes get sigma = 1 only to keep their (unused) terms finite.
        own_sigma = jnp.where(used, folds.own(sigma), 1.0)
        log_lik = trajectory_log_likelihood(stats, folds.own(k), own_sigma)
        return _score(folds, log_lik - log_p_behaviour, returns_eval, normalizer)

    return jax.vmap(score)(folds.arrange_candidates(jnp.asarray(nu_grid)))


def held_out_score(
    log_w: jax.Array,
    returns: jax.Array,
    fold_ids: jax.Array,
    num_folds: int,
    normalizer: str = "stable",
    mask: jax.Array | None = None,
) -> jax.Array:
    """One IWCV score ``[]`` from validation log-weights, for any learner.

    Args:
      log_w: ``[E]`` ``log P(d; theta_k) - log P(d; theta_l)``, where
        ``theta_k`` is the policy learned *without* the fold ``k`` that holds
        ``d`` (D1), and ``theta_l`` the policy that drew ``d``.
      returns: ``[E]`` untransformed returns ``R(d)`` (D3).
      fold_ids: ``[E]`` ints in ``[0, K)``; num_folds: ``K``, an integer in
        ``[2, E]`` (static; ``ValueError`` otherwise).
      normalizer: ``"stable"``, ``"ordinary"`` or ``"pooled"`` (module doc).
      mask: optional ``[E]`` booleans switching episodes off.

    :func:`iwcv_scores_from_stats` is this for AIW's held-out fits; a policy
    gradient learner (:mod:`r3jax.learn.pg`) scores its held-out steps so.
    """
    check_normalizer(normalizer)
    num_folds = check_num_folds(num_folds, np.shape(returns)[0], "num_folds")
    if mask is None:
        mask = jnp.ones(returns.shape, bool)
    return _score(
        arranged_folds(fold_ids, mask, num_folds, None), log_w, returns, normalizer
    )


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
    step_mask: jax.Array | None = None,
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
      fold_ids: ``[E]`` integers in ``[0, K)``, e.g. from
        :func:`stratified_folds`; those of masked-out episodes are ignored.
      nu_grid: ``[G]`` candidate flattening parameters in [0, 1], any order.
      K: number of folds, an integer in ``[2, E]`` (static).
      normalizer: ``"stable"``, ``"ordinary"`` or ``"pooled"`` (module doc).
      mask: optional ``[E]`` booleans switching episodes off.
      sigma_floor: lower bound on the fitted ``sigma``.
      step_mask: optional ``[E, N]`` booleans, ``False`` for the steps after
        an episode terminated: the fits and the validation likelihoods (and so
        the weights) run over the steps taken. ``log_p_behaviour`` and
        ``log_w_current`` must be computed over the same steps.

    Every entry of the six ``[E...]`` float arrays must be finite, masked out
    or not (a masked-out entry still enters the sums, with weight zero).

    Returns:
      ``[G]`` IWCV estimates of ``J(theta_{L+1}(nu))``. Under ``jit``, where
      values cannot be checked, every score is NaN if an entry of those arrays
      is not finite or a used fold id lies outside ``[0, K)``, and the score
      of a non-finite ``nu`` is NaN: :func:`select_nu` never chooses a NaN.

    Raises:
      ValueError: naming the argument, for ``K`` not an integer in ``[2,
        E]``, an unknown normaliser,
        wrong shapes, non-integer fold ids or a non-boolean mask (also under
        ``jit``), and, for each argument that is concrete, non-finite entries,
        fold ids outside ``[0, K)`` or ``nu`` outside [0, 1].
    """
    # The normaliser is iwcv_scores_from_stats' to check.
    per_episode = {
        "returns_fit": returns_fit,
        "returns_eval": returns_eval,
        "log_p_behaviour": log_p_behaviour,
        "log_w_current": log_w_current,
    }
    num_episodes, _ = checks.episodes(phi, actions, mask, step_mask)
    num_folds = check_num_folds(K, num_episodes)
    for name, x in {**per_episode, "fold_ids": fold_ids}.items():
        checks.shape(name, x, (num_episodes,))
    # A candidate is one nu, or one nu per episode (a row of [G, E]).
    grid_shape = (None,) if np.ndim(nu_grid) < 2 else (None, num_episodes)
    checks.shape("nu_grid", nu_grid, grid_shape)
    checks.fold_ids("fold_ids", fold_ids, num_folds, mask)
    for name, x in per_episode.items():
        checks.finite(name, x)
    checks.in_unit_interval("nu_grid", nu_grid)
    nu_grid = jnp.asarray(nu_grid)
    scores = iwcv_scores_from_stats(
        episode_stats(phi, actions, step_mask),
        returns_fit,
        returns_eval,
        log_p_behaviour,
        log_w_current,
        fold_ids,
        nu_grid,
        num_folds=num_folds,
        normalizer=normalizer,
        mask=mask,
        sigma_floor=sigma_floor,
    )
    arguments = (phi, actions, *per_episode.values(), fold_ids, mask, step_mask)
    if all(checks.is_concrete(x) for x in (*arguments, nu_grid)):
        return scores  # the value checks above have passed on every value
    usable = _usable(
        (phi, actions),
        tuple(per_episode.values()),
        fold_ids,
        mask,
        step_mask,
        nu_grid,
        num_folds,
    )
    return jnp.where(usable, scores, jnp.nan)


@partial(jax.jit, static_argnames="num_folds")
def _usable(per_step, per_episode, fold_ids, mask, step_mask, nu_grid, num_folds):
    """``[G]``: whether each score was computed from usable input (the
    traced counterpart of :func:`iwcv_scores`'s value checks). The steps after
    termination are never read, so they may hold anything."""
    used = jnp.ones(fold_ids.shape, bool) if mask is None else mask
    ok = jnp.all(~used | ((fold_ids >= 0) & (fold_ids < num_folds)))
    ok &= checks.steps_usable(*per_step, step_mask)
    for x in per_episode:
        ok &= jnp.all(jnp.isfinite(x))
    # One flag per candidate, whether it is one nu or one per episode.
    return ok & jnp.all(jnp.isfinite(nu_grid.reshape(nu_grid.shape[0], -1)), axis=1)
