"""The choice among IWCV scores (Sec. 3.2): ``nu_hat = argmax_nu J(nu)``.

:func:`select_nu` over a grid of ``nu``; :func:`select_nu_and_rho` over
R^3-age's ``G x R`` grid of ``(nu0, rho)`` (docs/design.md, D19);
:func:`select_basis_and_nu` over R^3-basis's feature maps and ``nu``. All
three share one notion of a tie (:func:`_tied`) and never choose a
non-finite score; they differ only in how a tie is broken. The scores come
from :mod:`r3jax.core.iwcv`.
"""

import jax
import jax.numpy as jnp

from r3jax.core import checks


def _tied(scores: jax.Array, candidate: jax.Array) -> jax.Array:
    """Booleans shaped like ``scores``: the candidates tied for the maximum.

    ``candidate`` (broadcast to ``scores``) says which entries may be chosen
    at all (a finite ``nu``). A tie is a finite score within
    ``64 eps |max|`` of the largest finite one; a non-finite score counts as
    ``-inf``. If no score is finite, every candidate ties.
    """
    valid = candidate & jnp.isfinite(scores)
    best = jnp.max(jnp.where(valid, scores, -jnp.inf))
    tolerance = 64 * jnp.finfo(scores.dtype).eps * jnp.abs(best)
    return jnp.where(jnp.any(valid), valid & (scores >= best - tolerance), candidate)


def select_nu(scores: jax.Array, nu_grid: jax.Array) -> jax.Array:
    """``argmax_nu J(nu)``, ties going to the smallest ``nu``.

    Args:
      scores: ``[G]`` IWCV scores, e.g. from
        :func:`r3jax.core.iwcv.iwcv_scores`.
      nu_grid: ``[G]`` the candidates they score, in any order.

    Scores within ``64 eps |max|`` of the maximum count as tied. Real ties are
    common: while every buffered episode is on-policy (the first iteration) all
    importance weights are 1, every ``nu`` yields the same fit, and the scores
    differ only by rounding. Taking the least flattening then keeps the choice
    reproducible across backends, and prefers the lower-variance estimator.

    A non-finite score (NaN, or an overflowed ``+-inf``) never wins: it counts
    as ``-inf``, as does the score of a NaN ``nu``. If no score is finite, all
    candidates tie and the smallest finite ``nu`` is returned (the least
    flattening: NIW when the grid holds 0); NaN only if no ``nu`` is finite.

    Raises:
      ValueError: if the shapes differ or are not ``[G]`` (checked at trace
        time).
    """
    (size,) = checks.shape("scores", scores, (None,))
    checks.shape("nu_grid", nu_grid, (size,))
    scores, nu_grid = jnp.asarray(scores), jnp.asarray(nu_grid)
    candidate = jnp.isfinite(nu_grid)
    tied = _tied(scores, candidate)
    smallest = jnp.min(jnp.where(tied, nu_grid, jnp.inf))
    return jnp.where(jnp.any(tied), smallest, jnp.nan).astype(nu_grid.dtype)


def select_nu_and_rho(
    scores: jax.Array, nu_grid: jax.Array, rho_grid: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The argmax ``(nu0, rho)`` of an IWCV grid ``scores: [G, R]``.

    Args:
      scores: ``[G, R]`` IWCV scores of the candidates ``(nu_grid[g],
        rho_grid[r])``.
      nu_grid: ``[G]``; rho_grid: ``[R]``.

    Returns:
      ``(nu0, rho, r)``: the chosen values and the column ``r`` of ``rho``.

    Ties (within ``64 eps |max|``, as in :func:`select_nu`) go to the smallest
    ``nu0`` and then to the largest ``rho``, by value: the least flattening,
    then the least difference between datasets (``rho = 1`` is R^3's common
    ``nu``). With ``nu0 = 0`` every ``rho`` gives the NIW fit, so such ties are
    real, and the choice then reports ``rho = 1`` when the grid holds it. With
    a single ``rho = 1`` this is :func:`select_nu`. As there, a non-finite
    score (or a candidate with a NaN ``nu0`` or ``rho``) never wins; if no
    score is finite, every finite candidate ties.
    """
    candidate = jnp.isfinite(nu_grid)[:, None] & jnp.isfinite(rho_grid)[None, :]
    tied = _tied(scores, candidate)
    nu0 = jnp.min(jnp.where(tied, nu_grid[:, None], jnp.inf))
    tied &= nu_grid[:, None] == nu0
    rho = jnp.max(jnp.where(tied, rho_grid[None, :], -jnp.inf))
    column = jnp.argmax(jnp.any(tied, axis=0) & (rho_grid == rho))
    return nu0, rho, column


def select_basis_and_nu(
    scores: jax.Array, nu_grid: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The argmax ``(m, nu)`` of an IWCV grid over feature maps: ``scores: [F, G]``.

    Args:
      scores: ``[F, G]`` IWCV scores of AIW(``nu_grid[g]``) on feature map
        ``m`` (R^3-basis, :mod:`r3jax.learn.r3_basis`).
      nu_grid: ``[G]``, in any order.

    Returns:
      ``(m, nu, g)``: the chosen map's index (int32), its ``nu`` and that
      ``nu``'s column ``g``.

    Ties (within ``64 eps |max|``, as in :func:`select_nu`) go to the earlier
    map, then to the smallest ``nu``: the caller lists the maps from the
    simplest (the paper's linear one) up, so that a richer basis has to earn
    its place, and within a map the choice is :func:`select_nu`'s. A
    non-finite score (or a NaN ``nu``) never wins; if no score is finite,
    every finite candidate ties, which gives the first map and its smallest
    ``nu``. With ``F = 1`` this is :func:`select_nu`.
    """
    candidate = jnp.broadcast_to(jnp.isfinite(nu_grid)[None, :], scores.shape)
    tied = _tied(scores, candidate)
    basis = jnp.argmax(jnp.any(tied, axis=1)).astype(jnp.int32)
    tied_nu = tied[basis]
    nu = jnp.min(jnp.where(tied_nu, nu_grid, jnp.inf))
    nu = jnp.where(jnp.any(tied_nu), nu, jnp.nan).astype(nu_grid.dtype)
    column = jnp.argmax(tied_nu & (nu_grid == nu))
    return basis, nu, column
