"""R^3-basis: K-fold IWCV chooses the feature map and ``nu`` together.

Sec. 3.2 closes: "the above IWCV scheme can be used also for choosing the type
and number of basis functions ``{phi_i(s)}_{i=1}^b`` in the Gaussian policy
model (4)". R^3-basis does so among ``F`` candidate maps (by name,
:mod:`r3jax.core.features`):

* the loop runs with ``config.features`` the concatenation of the maps
  (:func:`r3jax.core.features.concatenate`), ``phi: [..., A, B]`` with ``B =
  sum_m b_m``, and the policy's gains ``k: [A, B]`` are zero outside the block
  ``[start_m, stop_m)`` of the map ``m`` in use, so the policy acts with that
  map alone;
* at each iteration, per subsystem, the sufficient statistics are restricted
  to each map's block (:func:`restrict_stats`): with ``D = diag(block mask)``,

      gram -> D G D + (I - D),        cross -> D h,

  so the Gram matrix is block-diagonal, ``G_mm`` on the block and the identity
  off it, and Eq. (7) gives ``k = G_mm^-1 h_m`` on the block and exactly 0
  elsewhere (where its equations read ``(sum_d c_d) k = 0``). The residuals,
  the fitted ``sigma``, and so every held-out likelihood and IWCV score, are
  then those of map ``m`` alone: one ``vmap`` over the maps scores all ``F x
  G`` candidates with R^3's IWCV, on arrays of one static shape;
* ``(m, nu)`` is the joint argmax of the ``[F, G]`` scores
  (:func:`r3jax.core.iwcv.select_basis_and_nu`: ties to the earlier map, then
  the smallest ``nu``; a non-finite score is never chosen), and
  ``theta_{L+1}`` is AIW(``nu``) refitted on block ``m``.

The importance weights need no change: every policy, whatever its map, is a
density over the same actions, and its gains zero outside its block make
``k^T phi`` its own map's mean. ``hp`` is R^3's :class:`Hyperparams` with
``age_decay_grid`` of size 1 (one ``nu`` for every dataset; ``age_decay_grid``
and ``age_decay`` are not read). With ``hp.select_nu`` false neither is chosen:
``nu = hp.nu`` on the first map, R^3's fixed-``nu`` scenarios (NIW, IW) on the
first map's features. ``hp.reuse`` and ``hp.best_n`` act as in R^3.

With the one map ``[linear]``, R^3-basis is R^3 exactly: the restriction is
the identity, the argmax is :func:`r3jax.core.iwcv.select_nu`'s and the refit
is R^3's (the tests check every iteration's numbers for equality). The initial
gains must lie in the first map's block: :func:`initial_gain_bounds` builds
``hp.init_k`` so (zero bounds elsewhere give zero gains, since the loop draws
``k ~ U[low, high]`` entry by entry)::

    features, blocks = r3jax.core.features.concatenate(
        ["linear", "quadratic", "rbf"], task.obs_dim, task.num_subsystems)
    config = R3Config(task=task, features=features, ...)
    loop = make_r3_basis(config, blocks)
    hp = basis_hyperparams(task, blocks, select_nu=True)
    state, metrics = jax.jit(loop.train)(key, hp)    # metrics.info.basis [L, A]
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from r3jax.core.domains import check_range
from r3jax.core.features import Blocks
from r3jax.core.iwcv import select_basis_and_nu
from r3jax.core.stats import EpisodeStats
from r3jax.learn.base import R3Config
from r3jax.learn.loop import Improver, Loop, make_loop, num_features
from r3jax.learn.r3 import Hyperparams, hyperparams
from r3jax.learn.subsystem import (
    SubsystemData,
    iwcv_curve,
    refit,
    reported_scores,
    subsystem_improver,
)
from r3jax.tasks.base import Task


class R3BasisInfo(NamedTuple):
    """What R^3-basis reports on each update; the shared fields are R3Info's."""

    nu: jax.Array  # [A] flattening parameter used for theta_{L+1}
    basis: jax.Array  # [A] int: index of the feature map of theta_{L+1}
    iwcv: jax.Array  # [A, G] IWCV curve over nu_grid of the chosen map
    iwcv_basis: jax.Array  # [A, F, G] IWCV scores of every map and nu
    ess: jax.Array  # [A] effective sample size of the flattened weights w^nu
    em_ess: jax.Array  # [A] effective sample size of the regression weights R' w^nu
    clamped: jax.Array  # [A] share of D^L's returns Eq. (9) clamped (0 under exp)


def check_blocks(blocks: Blocks, num_features: int | None = None) -> None:
    """Raise ``ValueError`` unless ``blocks`` tile ``[0, B)`` in order.

    ``num_features``: ``B`` of the loop's features, if known.
    """
    if not blocks:
        raise ValueError("R3-basis needs the blocks of at least one feature map")
    start = 0
    for block in blocks:
        if len(block) != 2 or block[0] != start or block[1] <= block[0]:
            raise ValueError(
                f"blocks must be consecutive, non-empty (start, stop) pairs from 0, "
                f"got {blocks!r}"
            )
        start = block[1]
    if num_features is not None and start != num_features:
        raise ValueError(
            f"the blocks cover {start} features; config.features gives "
            f"{num_features} (use the features of the same concatenate call)"
        )


def block_masks(blocks: Blocks) -> np.ndarray:
    """``[F, B]`` booleans: row ``m`` is true on map ``m``'s columns."""
    check_blocks(blocks)
    masks = np.zeros((len(blocks), blocks[-1][1]), bool)
    for m, (start, stop) in enumerate(blocks):
        masks[m, start:stop] = True
    return masks


def restrict_stats(stats: EpisodeStats, mask: jax.Array) -> EpisodeStats:
    """The statistics of the features ``mask`` keeps, padded to ``B``.

    ``gram -> D G D + (I - D)`` and ``cross -> D h`` for ``D = diag(mask)``
    (``mask: [B]`` booleans), per episode: Eq. (7) then gives the kept block's
    own fit and exactly 0 elsewhere, and ``rss`` of such a ``k`` is the block's
    own. ``sq`` and ``steps`` do not depend on the features. ``gram: [..., B,
    B]``, ``cross: [..., B]``.
    """
    keep = mask.astype(stats.gram.dtype)
    gram = stats.gram * (keep[:, None] * keep[None, :]) + jnp.diag(1.0 - keep)
    return stats._replace(gram=gram, cross=stats.cross * keep)


def initial_gain_bounds(blocks: Blocks, low=0.0, high=0.1):
    """``hp.init_k``'s bounds that start on the first map.

    Args:
      blocks: the maps' columns, from :func:`r3jax.core.features.concatenate`.
      low, high: the first map's bounds: scalars, or arrays whose last axis is
        its size ``b_0`` (``[b_0]`` or ``[A, b_0]``).

    Returns:
      ``(low, high)``, NumPy arrays ``[..., B]`` equal to the given bounds on
      the first block and 0 elsewhere: the loop draws ``k ~ U[low, high]``
      entry by entry, so the gains outside the first block are 0.
    """
    check_blocks(blocks)
    start, stop = blocks[0]

    def embed(bound):
        bound = np.asarray(bound, np.float64)
        if bound.ndim == 0:
            bound = np.full(stop - start, bound)
        if bound.shape[-1] != stop - start:
            raise ValueError(
                f"an initial-gain bound must be a scalar or end in the first "
                f"map's size {stop - start}, got shape {bound.shape}"
            )
        padded = np.zeros((*bound.shape[:-1], blocks[-1][1]))
        padded[..., start:stop] = bound
        return padded

    return embed(low), embed(high)


def basis_hyperparams(
    task: Task, blocks: Blocks, *, init_k=(0.0, 0.1), **kwargs
) -> Hyperparams:
    """R^3's :func:`r3jax.learn.r3.hyperparams` with the initial gains
    ``init_k = (low, high)`` on the first map (:func:`initial_gain_bounds`);
    ``kwargs`` go to it unchanged."""
    check_range("init_k", init_k)
    return hyperparams(task, init_k=initial_gain_bounds(blocks, *init_k), **kwargs)


def r3_basis_improver(config: R3Config, blocks: Blocks) -> Improver:
    """AIW with the feature map and ``nu`` chosen jointly by IWCV (module doc).

    Args:
      config: R^3's static configuration; ``config.features`` must be the
        concatenation whose columns ``blocks`` names, and
        ``config.age_decay_grid_size`` 1.
      blocks: ``[(start, stop)]`` of each map (static ints), in the order that
        breaks ties: the simplest first.

    Raises:
      ValueError: for blocks that do not tile ``config.features``' columns, an
        age grid of another size, or (when tracing) an ``hp.age_decay_grid``
        whose size is not 1.
    """
    check_blocks(blocks, num_features(config))
    if config.age_decay_grid_size != 1:
        raise ValueError(
            "R3-basis uses one nu for every dataset: age_decay_grid_size must "
            f"be 1, got {config.age_decay_grid_size}"
        )
    masks = block_masks(blocks)  # [F, B]

    def choose_and_fit(data: SubsystemData, hp: Hyperparams):
        if hp.age_decay_grid.shape != (1,):
            raise ValueError(
                f"hp.age_decay_grid has shape {hp.age_decay_grid.shape}; "
                "R3-basis needs (1,)"
            )

        def restricted(mask):
            return data._replace(stats=restrict_stats(data.stats, mask))

        def curve(mask):
            return iwcv_curve(config, restricted(mask), hp.nu_grid, hp.sigma_floor)

        scores = jax.vmap(curve)(jnp.asarray(masks))  # [F, G]
        basis, nu, _ = select_basis_and_nu(scores, hp.nu_grid)
        basis = jnp.where(hp.select_nu, basis, 0)
        nu = jnp.where(hp.select_nu, nu, hp.nu)
        # Every map's refit at the chosen nu, then the chosen map's: F small
        # fits beside IWCV's F x G x K, over constant masks. (Restricting by
        # the traced masks[basis] instead let XLA fuse the fit differently,
        # and one map's run then left R^3's by an ulp.)
        refits = jax.vmap(lambda mask: refit(restricted(mask), nu, hp.sigma_floor))(
            jnp.asarray(masks)
        )
        k_next, sigma_next, ess, em_ess = (x[basis] for x in refits)
        # The solve already gives 0 off the block; the mask makes that a
        # guarantee, which the next iteration's one-map policy relies on.
        k_next = jnp.where(jnp.asarray(masks)[basis], k_next, 0.0)
        reported = reported_scores(config, data, scores)
        info = R3BasisInfo(
            nu, basis, reported[basis], reported, ess, em_ess, data.clamped
        )
        return (k_next, sigma_next), info

    return subsystem_improver(config, choose_and_fit)


def make_r3_basis(config: R3Config, blocks: Blocks) -> Loop:
    """R^3-basis's ``init``, ``update``, chunked ``run`` and whole ``train``.

    ``config.features`` and ``blocks`` come from one call of
    :func:`r3jax.core.features.concatenate`; the hyper-parameters from
    :func:`basis_hyperparams` (module doc).
    """
    return make_loop(config, r3_basis_improver(config, blocks))


__all__ = [
    "R3BasisInfo",
    "basis_hyperparams",
    "block_masks",
    "initial_gain_bounds",
    "make_r3_basis",
    "r3_basis_improver",
    "restrict_stats",
]
