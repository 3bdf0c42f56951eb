"""What the policy-gradient learners share: the optimiser, the weighted
gradient and the choice of ``nu`` by IWCV over held-out optimiser steps.

PG / AIW-PG (:mod:`r3jax.learn.pg`, actions explored) and PGPE / IW-PGPE /
AIW-PGPE (:mod:`r3jax.learn.pgpe`, gains explored) differ only in what they
differentiate: the score functions ``s_d = grad log p(d)`` of each buffered
episode and the density that scores a held-out step. The rest is here.

The gradient of ``J`` at the current parameters from buffered episodes with
log importance weights ``log w(d)`` (current against behaviour density) and
flattening ``nu`` (Sec. 3.1):

    v_d = w(d)^nu,    c_d = v_d / sum_e v_e,
    g(nu) = sum_d c_d (R(d) - b) s_d,

over the used episodes, ``R(d)`` the untransformed return (docs/design.md,
D3). Self-normalising (the weighted-mean form) makes ``g`` independent of a
common scale of the weights, as Eq. (7) is (D5), so ``v`` is formed in log
space with its maximum subtracted and never under-flows as a whole; the
price is an ``O(1/n)`` bias. The baseline ``b`` is

* :func:`mean_baseline`, ``b = sum_d c_d R(d)`` (PG's), or
* :func:`variance_optimal_baseline`, ``b = sum_d v_d^2 R(d) |s_d|^2 / sum_d
  v_d^2 |s_d|^2``: the constant that minimises the trace of the variance of
  the importance-weighted estimator ``(1/n) sum_d v_d (R(d) - b) s_d``
  (Zhao, Hachiya, Tangkaratt, Morimoto and Sugiyama, Neural Computation
  25(6), 2013, for ``nu = 1``; Zhao, Hachiya, Niu and Sugiyama, Neural
  Networks 26, 2012, on-policy), estimated from the same episodes. It is
  homogeneous of degree zero in ``v``, so ``c`` may stand for ``v``.

One optimiser step ascends ``g`` (:func:`ascent`). :func:`ascend_with_iwcv`
chooses ``nu``: for each candidate of ``hp.nu_grid`` and fold ``k``, the
step from the other folds' gradient, taken from the same optimiser state,
gives parameters ``theta_k(nu)``; every used episode ``d`` is validated by
the step that did not see it, with weight ``p(d; theta_k(nu)) / p_l(d)``
against its behaviour density (docs/design.md, D1), scored by
:func:`r3jax.core.iwcv.held_out_score`. The optimiser is an optax factory
wrapped in :func:`optax.inject_hyperparams`, so the learning rate is a
traced leaf of its state (:func:`transformation`).
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from r3jax.core.aiw import (
    effective_sample_size,
    flattened_log_weights,
    normalised_log_weights,
)
from r3jax.core.iwcv import held_out_score, select_nu

#: ``baseline(c [E], returns [E], scores) -> b []``, scores a pytree of
#: ``[E, ...]`` leaves.
Baseline = Callable[[jax.Array, jax.Array, Any], jax.Array]


def transformation(
    optimizer: Callable[..., optax.GradientTransformation], learning_rate: jax.Array
) -> optax.GradientTransformation:
    """``optimizer(learning_rate=...)`` with the learning rate a traced leaf of
    its state, so that a sweep over it is one program."""
    return optax.inject_hyperparams(optimizer)(learning_rate=learning_rate)


def ascent(
    tx: optax.GradientTransformation, gradient: Any, opt_state: Any, params: Any
) -> tuple[Any, Any]:
    """One step of ``tx`` up ``gradient``: ``(new params, new state)``."""
    descent = jax.tree.map(jnp.negative, gradient)  # optax minimises
    updates, opt_state = tx.update(descent, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def log_scale_step(
    tx: optax.GradientTransformation,
    opt_state: Any,
    params: dict[str, jax.Array],
    location: str,
    log_scale: str,
    floor: jax.Array,
) -> Callable[[Any], tuple[tuple[jax.Array, jax.Array], Any]]:
    """``step(gradient) -> ((location, scale), opt_state)`` for ``params``
    holding a location and a log scale (``{"k", "log_sigma"}``, ``{"eta",
    "log_tau"}``): one :func:`ascent` from ``opt_state``, the scale
    exponentiated and floored at ``floor`` (docs/design.md, D7)."""

    def step(gradient):
        new, state = ascent(tx, gradient, opt_state, params)
        return (new[location], jnp.maximum(jnp.exp(new[log_scale]), floor)), state

    return step


def self_normalised_weights(log_v: jax.Array, use: jax.Array) -> jax.Array:
    """``c = v / sum v`` over ``use`` from ``log_v: [E]``; zeros when nothing
    carries weight (all unused or all ``-inf``)."""
    v = normalised_log_weights(log_v, use)
    total = jnp.sum(v)
    return v / jnp.where(total > 0, total, 1.0)


def squared_norms(scores: Any) -> jax.Array:
    """``|s_d|^2`` ``[E]`` over every parameter of a pytree of ``[E, ...]``."""
    return sum(
        jnp.sum(s.reshape(s.shape[0], -1) ** 2, axis=1) for s in jax.tree.leaves(scores)
    )


def mean_baseline(c: jax.Array, returns: jax.Array, scores: Any) -> jax.Array:
    """``b = sum_d c_d R(d)``: the weighted mean return."""
    return jnp.sum(c * returns)


def variance_optimal_baseline(
    c: jax.Array, returns: jax.Array, scores: Any
) -> jax.Array:
    """``b = sum_d c_d^2 R(d) |s_d|^2 / sum_d c_d^2 |s_d|^2`` (module doc).

    Where no used episode has a non-zero score, every ``b`` gives the same
    (zero) gradient; the weighted mean return is returned then, finite.
    """
    u = c**2 * squared_norms(scores)
    total = jnp.sum(u)
    optimal = jnp.sum(u * returns) / jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, optimal, mean_baseline(c, returns, scores))


def weighted_gradient(
    scores: Any,
    returns: jax.Array,
    log_v: jax.Array,
    use: jax.Array,
    baseline: Baseline = mean_baseline,
) -> Any:
    """``g = sum_d c_d (R(d) - b) s_d`` with ``c = v / sum v`` (module doc).

    Args:
      scores: pytree of ``[E, ...]`` score functions ``s_d``, one leaf per
        parameter stepped.
      returns: ``[E]`` returns ``R(d)``.
      log_v: ``[E]`` log weights, e.g. ``nu log w(d)``.
      use: ``[E]`` booleans.
      baseline: :func:`mean_baseline` or :func:`variance_optimal_baseline`.

    Returns:
      The gradient, shaped as one episode's ``scores``; zeros when nothing
      carries weight, or when every episode that does has the same return.
    """
    c = self_normalised_weights(log_v, use)
    advantage = c * (returns - baseline(c, returns, scores))
    # Equal returns carry no advantage, but ``b`` rounds off them by an ulp
    # or so, and Adam would turn that rounding into a full step.
    weighted = c > 0
    top = jnp.max(jnp.where(weighted, returns, -jnp.inf))
    advantage = jnp.where(
        top == jnp.min(jnp.where(weighted, returns, jnp.inf)), 0.0, advantage
    )
    return jax.tree.map(lambda s: jnp.tensordot(advantage, s, axes=1), scores)


class Ascent(NamedTuple):
    """One subsystem's step, and the report on it."""

    stepped: Any  # the learner's new parameters, as ``step`` returns them
    opt_state: Any  # the optimiser's state after the step
    nu: jax.Array  # [] flattening of the step
    iwcv: jax.Array  # [G] IWCV curve over hp.nu_grid (NaN where nu is fixed)
    ess: jax.Array  # [] effective sample size of the flattened weights w^nu
    grad_norm: jax.Array  # [] norm of the gradient in the stepped parameters


def ascend_with_iwcv(
    step: Callable[[Any], tuple[Any, Any]],
    log_density: Callable[[Any], jax.Array],
    scores: Any,
    returns: jax.Array,
    log_w: jax.Array,
    log_p_behaviour: jax.Array,
    use: jax.Array,
    fold_ids: jax.Array,
    hp,
    num_folds: int,
    normalizer: str,
    baseline: Baseline = mean_baseline,
) -> Ascent:
    """Choose ``nu`` (fixed, or by IWCV over held-out steps) and step, for one
    subsystem (module doc).

    Args:
      step: ``step(gradient) -> (stepped, opt_state)``: one optimiser step
        up ``gradient`` from the current parameters and optimiser state
        (both fixed by the caller), ``stepped`` a pytree of the new
        parameters (e.g. ``(k [b], sigma [])``, floors applied), as
        :func:`log_scale_step` builds it.
      log_density: ``log_density(stepped_per_episode) -> [E]``: each
        episode's log density under parameters given per episode (leaves of
        ``stepped`` with an episode axis in front).
      scores: pytree of ``[E, ...]`` score functions at the current
        parameters, shaped as ``step``'s gradient with an episode axis.
      returns: ``[E]`` untransformed returns ``R(d)``.
      log_w: ``[E]`` log importance weights of the current parameters.
      log_p_behaviour: ``[E]`` log density of each episode's behaviour.
      use: ``[E]`` booleans: the episodes the gradient reads.
      fold_ids: ``[E]`` ints in ``[0, K)``; every slot holds one, used or not.
      hp: traced numbers with ``nu``, ``select_nu`` and ``nu_grid [G]``.
      num_folds: ``K``; normalizer: IWCV's (static).
      baseline: :func:`mean_baseline` or :func:`variance_optimal_baseline`.
    """

    def ascend(nu, train):
        log_v = flattened_log_weights(log_w, nu)
        gradient = weighted_gradient(scores, returns, log_v, train, baseline)
        stepped, opt_state = step(gradient)
        return stepped, opt_state, gradient

    def iwcv_score(nu):
        held_out = jax.vmap(lambda f: ascend(nu, use & (fold_ids != f))[0])(
            jnp.arange(num_folds)
        )
        # Each episode is validated by the step that did not see it. Every
        # slot, used or not, names a fold, so every density stays finite.
        own = jax.tree.map(lambda x: x[fold_ids], held_out)
        return held_out_score(
            log_density(own) - log_p_behaviour,
            returns,
            fold_ids,
            num_folds,
            normalizer,
            use,
        )

    # NaN where nu is fixed; computed only where it is chosen when hp is not
    # batched (r3jax.learn.loop.make_scenario_loop's improve_in_turn).
    curve = jax.lax.cond(
        hp.select_nu,
        lambda: jax.vmap(iwcv_score)(hp.nu_grid),
        lambda: jnp.full(hp.nu_grid.shape, jnp.nan, returns.dtype),
    )
    nu = jnp.where(hp.select_nu, select_nu(curve, hp.nu_grid), hp.nu)
    stepped, opt_state, gradient = ascend(nu, use)
    return Ascent(
        stepped=stepped,
        opt_state=opt_state,
        nu=nu,
        iwcv=curve,
        ess=effective_sample_size(flattened_log_weights(log_w, nu), use),
        grad_norm=jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree.leaves(gradient))),
    )


__all__ = [
    "Ascent",
    "ascend_with_iwcv",
    "ascent",
    "log_scale_step",
    "mean_baseline",
    "self_normalised_weights",
    "squared_norms",
    "transformation",
    "variance_optimal_baseline",
    "weighted_gradient",
]
