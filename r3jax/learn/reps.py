"""Episodic REPS as an improver, without and with R^3's sample reuse.

Per update and subsystem, the episodes the step uses (``D^L`` alone, or the
whole buffer ``D^1..D^L``) get sample weights ``q_i``, and the REPS weights
of :mod:`r3jax.core.reps` (docs/design.md, D25),

    q_i = w_i^nu / sum_j w_j^nu,    w_i = P(d_i; theta_L) / P(d_i; theta_l),
    p_i = q_i exp(R_i / eta*) / sum_j q_j exp(R_j / eta*),

``eta*`` the minimiser of the dual ``g(eta) = eta epsilon + eta log sum_i q_i
exp(R_i / eta)``, so that ``KL(p || q) <= epsilon`` (``hp.epsilon``), with
``R_i`` the untransformed return (REPS takes returns of any sign: the
config's ``return_transform`` is not read). ``theta_{L+1}`` is R^3's
closed-form weighted regression (:func:`r3jax.core.aiw.fit_from_stats`, Eq.
(7) from the buffer's sufficient statistics, ``k`` and ``sigma``, ``sigma``
floored) with ``p`` in place of Eq. (7)'s ``R'(d) w(d)^nu``: ``p`` already
holds ``w^nu``, so the fit flattens no further.

* ``hp.reuse`` false (REPS): ``D^L`` alone, on-policy, so ``q = 1 / M``:
  episodic REPS as the survey states it.
* ``hp.reuse`` true: the whole buffer, ``nu`` fixed (IW-REPS, ``nu = 1``)
  or chosen by K-fold IWCV (``hp.select_nu``; AIW-REPS).

``nu`` by IWCV, as R^3 chooses it: for each candidate of ``hp.nu_grid`` the
REPS weights ``p(nu)`` of the used episodes (``eta*(nu)`` from all of them,
as the ``exp`` transform sets its ``beta``, D23), then R^3's IWCV
(:func:`r3jax.core.iwcv.iwcv_scores_from_stats`) of the regression with
those weights: fitted on ``K - 1`` folds, scored on the held-out one with
the fitted policy's importance weight (D1) and the config's normaliser
(D2), on the returns less their largest (a shift REPS ignores; D23). R^3's
machinery takes the weights as its EM weights with ``nu = 0``, so it serves
unchanged; ``nu = argmax``, ties to the smallest (D12). The folds are
drawn, and the curve computed, only where a scenario chooses (D22).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.aiw import (
    effective_sample_size,
    fit_from_stats,
    flattened_log_weights,
    normalised_log_weights,
)
from r3jax.core.iwcv import iwcv_scores_from_stats, select_nu
from r3jax.core.policy import GaussianPolicy
from r3jax.core.reps import (
    check_epsilon,
    reps_kl,
    reps_log_weights,
    reps_temperature,
)
from r3jax.core.returns import score_reference
from r3jax.core.stats import trajectory_log_likelihood
from r3jax.learn.base import (
    LearnerConfig,
    check_hyperparams,
    learner_hyperparams,
    newest_dataset,
    per_subsystem,
    with_learner_fields,
)
from r3jax.learn.buffer import Buffer
from r3jax.learn.loop import Improver, Loop, make_loop
from r3jax.learn.subsystem import buffer_folds
from r3jax.tasks.base import Task


@with_learner_fields
class REPSHyperparams(NamedTuple):
    """Traced numbers of REPS, IW-REPS and AIW-REPS.

    The fields of :class:`r3jax.learn.base.LearnerHyperparams` (the loop's
    own; ``nu``, ``select_nu`` and ``nu_grid`` for the sample weights
    ``w^nu``; ``reuse`` false is REPS on ``D^L``), then REPS's own.

    Attributes:
      epsilon: the bound on ``KL(p || q)`` of every update, positive.
    """

    epsilon: jax.Array


def check_reps_hyperparams(hp: REPSHyperparams) -> REPSHyperparams:
    """``hp``, after :func:`r3jax.learn.base.check_hyperparams` and a check
    that a concrete ``epsilon`` is positive (``ValueError`` naming it)."""
    check_hyperparams(hp)
    check_epsilon(hp.epsilon)
    return hp


def reps_hyperparams(task: Task, *, epsilon: float = 0.5, **shared) -> REPSHyperparams:
    """:class:`REPSHyperparams` as arrays, checked
    (:func:`check_reps_hyperparams`).

    ``shared`` are the fields every learner shares
    (:func:`r3jax.learn.base.learner_hyperparams`: ``nu``, ``select_nu``,
    ``nu_grid``, ``gamma``, ``sigma_floor``, ``init_k``, ``init_sigma``,
    ``task_params``, ``reuse``), with their defaults.
    """
    fields = learner_hyperparams(task, **shared)._asdict()
    hp = REPSHyperparams(**fields, epsilon=jnp.asarray(epsilon, float))
    return check_reps_hyperparams(hp)


class REPSInfo(NamedTuple):
    """What the REPS improver reports on each update ``theta_L -> theta_{L+1}``."""

    nu: jax.Array  # [A] flattening of the sample weights w^nu (0 for REPS)
    eta: jax.Array  # [A] the temperature eta*, the dual's minimiser
    kl: jax.Array  # [A] KL(p || q) of the REPS weights, at most epsilon
    iwcv: jax.Array  # [A, G] IWCV curve over nu_grid (NaN where nu is fixed)
    ess: jax.Array  # [A] effective sample size of the sample weights q (w^nu)
    em_ess: jax.Array  # [A] effective sample size of the regression weights p


def reps_improver(config: LearnerConfig) -> Improver:
    """REPS, IW-REPS and AIW-REPS (module doc) as a stateless :class:`Improver`.

    ``config.folds`` and ``config.normalizer`` set the IWCV; with
    ``config.iwcv`` off no scenario chooses (``hp.nu`` is used).
    """

    def fold_layout(key, buffer, select):
        """R^3's folds over the buffer (:func:`buffer_folds`), drawn only
        where ``select`` holds (zeros otherwise: nothing reads them)."""
        if not config.iwcv:
            return jnp.zeros(buffer.dataset_id.shape, jnp.int32), None

        def draw(key):
            return buffer_folds(key, buffer, config)

        def skip(key):
            shapes = jax.eval_shape(draw, key)
            return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        return jax.lax.cond(select, draw, skip, key)

    def improve(key, buffer: Buffer, policy: GaussianPolicy, learner, hp):
        use = jnp.where(hp.reuse, buffer.mask, newest_dataset(buffer))
        select = hp.select_nu & config.iwcv
        fold_ids, fold_order = fold_layout(key, buffer, select)

        def one_subsystem(k, sigma, stats, returns, log_p_behaviour):
            log_w = trajectory_log_likelihood(stats, k, sigma) - log_p_behaviour

            def tempered(nu):
                """``(log q, eta*, log p)`` of the flattening ``nu``."""
                log_q = flattened_log_weights(log_w, nu)
                eta = reps_temperature(returns, log_q, hp.epsilon, use)
                return log_q, eta, reps_log_weights(returns, log_q, eta, use)

            def regression_weights(log_p):
                return normalised_log_weights(log_p, use)  # the largest is 1

            # REPS's weights ignore a constant added to every return; IWCV
            # scores R - max R where that shift is exact (D23).
            offset = score_reference("exp", config.normalizer, returns, use)

            def score(weights):
                return iwcv_scores_from_stats(
                    stats,
                    weights,
                    returns - offset,
                    log_p_behaviour,
                    log_w,
                    fold_ids,
                    jnp.zeros((1,), returns.dtype),  # p holds w^nu already
                    num_folds=config.folds,
                    normalizer=config.normalizer,
                    mask=use,
                    sigma_floor=hp.sigma_floor,
                    fold_order=fold_order,
                )[0]

            def curve():
                _, _, log_p = jax.vmap(tempered)(hp.nu_grid)
                return jax.vmap(score)(jax.vmap(regression_weights)(log_p))

            def not_computed():
                return jnp.full(hp.nu_grid.shape, jnp.nan, returns.dtype)

            scores = (
                jax.lax.cond(select, curve, not_computed)
                if config.iwcv
                else not_computed()
            )
            nu = jnp.where(select, select_nu(scores, hp.nu_grid), hp.nu)
            log_q, eta, log_p = tempered(nu)
            k_next, sigma_next = fit_from_stats(
                stats, regression_weights(log_p), log_w, 0.0, use, hp.sigma_floor
            )
            info = REPSInfo(
                nu=nu,
                eta=eta,
                kl=reps_kl(eta, returns, log_q, use),
                iwcv=scores + offset,
                ess=effective_sample_size(log_q, use),
                em_ess=effective_sample_size(log_p, use),
            )
            return (k_next, sigma_next), info

        per_sub = per_subsystem((buffer.stats, buffer.returns, buffer.log_p_behaviour))
        (k_next, sigma_next), info = jax.vmap(one_subsystem)(
            policy.k, policy.sigma, *per_sub
        )
        return GaussianPolicy(k_next, sigma_next), learner, info

    return Improver(lambda policy, hp: (), improve)  # no state of its own


def make_reps(config: LearnerConfig) -> Loop:
    """The loop of :mod:`r3jax.learn.loop` with the :func:`reps_improver`;
    each function checks a concrete ``hp`` first
    (:func:`check_reps_hyperparams`)."""
    loop = make_loop(config, reps_improver(config))

    def checked(function):
        # Every function of a Loop takes hp second.
        return lambda first, hp, *rest: function(
            first, check_reps_hyperparams(hp), *rest
        )

    return Loop(*(checked(function) for function in loop))


__all__ = [
    "REPSHyperparams",
    "REPSInfo",
    "check_reps_hyperparams",
    "make_reps",
    "reps_hyperparams",
    "reps_improver",
]
