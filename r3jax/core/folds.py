"""The folds of importance-weighted cross-validation (Sec. 3.2).

The buffer ``D^{1:L}`` of ``L`` datasets of ``M`` episodes each is split into
``K`` folds, each holding ``M/K`` episodes of every dataset ``D^l``
(docs/design.md, D8): :func:`stratified_folds` for any ``dataset_ids``,
:func:`blocked_stratified_folds` and :func:`blocked_fold_order` for the
learning loop's layout, where slot ``i`` holds dataset ``i // M``.

The estimator of :mod:`r3jax.core.iwcv` reads the folds through one of two
layouts (:func:`arranged_folds`), which answer the same questions (each
fold's maximum, sums and count; each episode's own fold's value):
:class:`EpisodeMajorFolds`, the episodes as given with a one-hot ``[E, K]``,
for any fold ids, and :class:`FoldMajorFolds`, the episodes fold by fold,
``[K, E/K]``, where every fold holds ``E/K`` (the loop's buffer).
"""

import operator
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from r3jax.core import checks


def _integer_folds(num_folds, name: str) -> int:
    """``num_folds`` as an ``int`` of at least 2, or ``ValueError`` naming
    ``name`` (a bool is not a number of folds)."""
    if isinstance(num_folds, bool | np.bool_):
        raise ValueError(f"{name} must be an integer, got {num_folds!r}")
    try:
        num_folds = operator.index(num_folds)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {num_folds!r}") from None
    if num_folds < 2:
        raise ValueError(
            f"{name} must be at least 2 (IWCV needs K >= 2 folds), got {num_folds}"
        )
    return num_folds


def _check_divides(episodes_per_dataset: int, num_folds: int) -> None:
    """Raise ``ValueError`` unless the integer ``num_folds`` divides ``M``."""
    if episodes_per_dataset % num_folds:
        raise ValueError(
            f"M = {episodes_per_dataset} episodes per dataset is not divisible by "
            f"K = {num_folds} folds: every fold must hold M/K episodes of every "
            "dataset"
        )


def check_num_folds(num_folds, num_episodes: int, name: str = "K") -> int:
    """``num_folds`` as an ``int``, or ``ValueError`` naming ``name``: ``K``
    must be an integer in ``[2, E]``, ``E`` the number of episodes split into
    folds. More folds than episodes leave folds empty, and R^3's held-out fits
    hold ``[K, K]`` arrays per candidate ``nu``: ``K = 2 10^5`` would ask for
    terabytes."""
    num_folds = _integer_folds(num_folds, name)
    if num_folds > num_episodes:
        raise ValueError(
            f"{name} = {num_folds} folds exceed the E = {num_episodes} episodes "
            "they split"
        )
    return num_folds


def check_fold_layout(episodes_per_dataset: int, num_folds, name: str = "K") -> None:
    """Raise ``ValueError`` unless ``num_folds`` is an integer ``K >= 2`` that
    divides ``M`` (docs/design.md, D8), and so ``K <= M``."""
    _check_divides(episodes_per_dataset, _integer_folds(num_folds, name))


@partial(jax.jit, static_argnames="num_folds")
def _stratified_folds(key, dataset_ids, num_folds):
    # Shuffle within each dataset, then deal its episodes round-robin to folds.
    order = jnp.lexsort((jax.random.uniform(key, dataset_ids.shape), dataset_ids))
    sorted_ids = dataset_ids[order]
    first_of_dataset = jnp.searchsorted(sorted_ids, sorted_ids, side="left")
    rank_in_dataset = jnp.arange(dataset_ids.shape[0]) - first_of_dataset
    folds = jnp.zeros(dataset_ids.shape, jnp.int32)
    return folds.at[order].set((rank_in_dataset % num_folds).astype(jnp.int32))


def stratified_folds(key: jax.Array, dataset_ids: jax.Array, K: int) -> jax.Array:
    """Random fold ids ``[E]`` with ``M/K`` episodes of every dataset in each fold.

    Args:
      key: PRNG key.
      dataset_ids: ``[E]`` integers naming the dataset ``D^l`` of each episode.
      K: the number of folds, static.

    Raises:
      ValueError: if ``dataset_ids`` is not ``[E]``, ``K`` is not an integer
        in ``[2, E]`` (also under ``jit``: both are static), or a dataset's
        size is not divisible by ``K`` (checked whenever ``dataset_ids`` is
        concrete, i.e. outside ``jit``).
    """
    (num_episodes,) = checks.shape("dataset_ids", dataset_ids, (None,))
    K = check_num_folds(K, num_episodes)
    if checks.is_concrete(dataset_ids):
        _, counts = np.unique(np.asarray(dataset_ids), return_counts=True)
        for count in counts:
            _check_divides(int(count), K)
    return _stratified_folds(key, jnp.asarray(dataset_ids), K)


def _block_ranks(key, num_datasets, per_dataset):
    """``[L, M]``: each episode's rank by ``(draw, index)`` within its block,
    the position a stable sort of the layout ``arange(L M) // M`` gives it."""
    u = jax.random.uniform(key, (num_datasets * per_dataset,))
    u = u.reshape(num_datasets, per_dataset)
    index = jnp.arange(per_dataset)
    before = (u[:, None, :] < u[:, :, None]) | (
        (u[:, None, :] == u[:, :, None]) & (index[None, :] < index[:, None])
    )
    return jnp.sum(before, axis=2, dtype=jnp.int32)


@partial(jax.jit, static_argnames=("num_datasets", "per_dataset", "num_folds"))
def blocked_stratified_folds(
    key: jax.Array, num_datasets: int, per_dataset: int, num_folds: int
) -> jax.Array:
    """:func:`stratified_folds` of the layout ``dataset_ids = arange(L M) // M``.

    The same fold ids ``[L M]`` as ``stratified_folds(key, jnp.arange(L * M)
    // M, K)`` (the same draws, the same ranks), without a sort over the
    whole buffer: each episode's rank within its dataset counts the ``M``
    draws of its own block. This is the layout of the learning loop's buffer
    (:func:`r3jax.learn.buffer.empty_buffer`), where the sort was a few
    percent of a Fig. 6 run (benchmarks/README.md, "Where the run phase
    goes"). ``K`` must divide ``M`` (not checked here).
    """
    rank = _block_ranks(key, num_datasets, per_dataset)
    return (rank % num_folds).reshape(num_datasets * per_dataset)


@partial(jax.jit, static_argnames=("num_datasets", "per_dataset", "num_folds"))
def blocked_fold_order(
    key: jax.Array, num_datasets: int, per_dataset: int, num_folds: int
) -> jax.Array:
    """``[K, L M / K]``: the slots of each fold of :func:`blocked_stratified_folds`
    (same arguments), row ``k`` holding fold ``k``'s, dataset by dataset.

    :func:`r3jax.core.iwcv.iwcv_scores_from_stats` takes it to find each
    fold's maxima by rows instead of masking all ``L M`` episodes per fold.
    """
    m, k = per_dataset, num_folds
    rank = _block_ranks(key, num_datasets, m)  # [L, M]
    # The slot of each rank r = q K + f within its block: [L, M].
    slot_of_rank = jnp.sum(
        jnp.where(rank[:, None, :] == jnp.arange(m)[None, :, None], jnp.arange(m), 0),
        axis=2,
    )
    slots = slot_of_rank + m * jnp.arange(num_datasets)[:, None]
    return slots.reshape(num_datasets, m // k, k).transpose(2, 0, 1).reshape(k, -1)


def _finite_or_zero(top):
    """A maximum as a shift: ``-inf`` (nothing to take it over) becomes 0."""
    return jnp.where(jnp.isfinite(top), top, 0.0)


class EpisodeMajorFolds(NamedTuple):
    """The episodes as given, ``[E]``: fold ``k`` is column ``k`` of the
    one-hot ``in_fold``, and a per-fold sum is a product over all ``E``
    episodes, ``O(K E)`` work. Any fold ids.

    The methods below are the whole of what the estimator asks of a layout;
    :class:`FoldMajorFolds` answers the same questions, row by row. Every
    ``log_v`` handed to them is ``-inf`` (every flag ``False``) where unused.
    """

    used: jax.Array  # [E] bool
    in_fold: jax.Array  # [E, K] bool: used, and in fold k

    def arrange(self, x):
        """An ``[E, ...]`` argument in this layout: as it is."""
        return x

    def arrange_candidates(self, nu_grid):
        """``[G]`` or ``[G, E]`` candidates in this layout: as they are."""
        return nu_grid

    def maxima(self, log_v):
        """Per-fold maxima ``[K]`` of ``log_v``, and each episode's own fold's,
        shaped like ``log_v``. Empty folds give 0, a harmless shift."""
        # Reduce along the minor (episode) axis of a [K, E] layout: much faster
        # on the CPU than along the major axis of [E, K].
        top = jnp.max(jnp.where(self.in_fold.T, log_v[None, :], -jnp.inf), axis=1)
        top = _finite_or_zero(top)
        return top, self.own(top)

    def own(self, per_fold):
        """``[K, ...]`` per-fold values at each episode of the fold: ``[E, ...]``."""
        return self.in_fold.astype(per_fold.dtype) @ per_fold

    def weighted_sums(self, c, tree):
        """``sum_{d in k} c_d x_d`` of every ``[E, ...]`` leaf: ``[K, ...]``."""
        weights = self.in_fold.T * c[None, :]  # [K, E]
        return jax.tree.map(lambda x: jnp.tensordot(weights, x, axes=1), tree)

    def totals(self, v):
        """``sum_{d in k} v_d``: ``[K]``."""
        return v @ self.in_fold

    def counts(self):
        """The number of used episodes in each fold: ``[K]``."""
        return jnp.sum(self.in_fold, axis=0)

    def any_in_fold(self, flags):
        """Whether any episode of fold ``k`` is flagged: ``[K]``."""
        return jnp.any(self.in_fold & flags[:, None], axis=0)

    def flat(self, x):
        """One value per episode as one vector ``[E]``, in any order."""
        return x


class FoldMajorFolds(NamedTuple):
    """The episodes fold by fold, ``[K, E/K]``: row ``k`` is fold ``k``'s
    slots ``order[k]`` (e.g. :func:`blocked_fold_order`). A per-fold sum
    reads its own row and an episode meets its fold's value by broadcasting,
    ``O(E)`` work instead of ``O(K E)``. The methods are
    :class:`EpisodeMajorFolds`'s, in this layout; the sums add up in another
    order, so scores agree with it to float rounding, not bit for bit."""

    used: jax.Array  # [K, n] bool, in the rows' layout
    order: jax.Array  # [K, n] int: the slots of each fold

    def arrange(self, x):
        return x[self.order]

    def arrange_candidates(self, nu_grid):
        # One nu per candidate and episode: [G, E] -> [G, K, n].
        return nu_grid[:, self.order] if nu_grid.ndim == 2 else nu_grid

    def maxima(self, log_v):
        top = _finite_or_zero(jnp.max(log_v, axis=1))  # [K]
        return top, self.own(top)

    def own(self, per_fold):
        return per_fold[:, None]

    def weighted_sums(self, c, tree):
        return jax.tree.map(lambda x: jnp.einsum("kn,kn...->k...", c, x), tree)

    def totals(self, v):
        return jnp.sum(v, axis=1)

    def counts(self):
        return jnp.sum(self.used, axis=1)

    def any_in_fold(self, flags):
        return jnp.any(flags, axis=1)

    def flat(self, x):
        return x.reshape(-1)


def arranged_folds(
    fold_ids: jax.Array,
    mask: jax.Array,
    num_folds: int,
    fold_order: jax.Array | None,
) -> EpisodeMajorFolds | FoldMajorFolds:
    """The folds of the used episodes, in the layout that reads them fastest.

    Args:
      fold_ids: ``[E]`` ints in ``[0, K)``; mask: ``[E]`` booleans, the
        episodes used; num_folds: ``K``.
      fold_order: ``None``, or ``[K, E/K]``: the slots of each fold as
        ``fold_ids`` has them (:func:`blocked_fold_order`); then the folds
        are read by rows.
    """
    if fold_order is not None:
        return FoldMajorFolds(mask[fold_order], fold_order)
    in_fold = mask[:, None] & (fold_ids[:, None] == jnp.arange(num_folds))
    return EpisodeMajorFolds(mask, in_fold)
