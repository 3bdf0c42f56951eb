"""Action-based policy gradients with sample reuse: PG and AIW-PG.

The paper's conclusion (Sec. 5) proposes its adaptive importance weights for
policy-gradient methods too. This is the plainest such learner: REINFORCE on
the same linear Gaussian policy (Eq. (4)), buffer and K-fold IWCV as R^3,
written as an :class:`r3jax.learn.loop.Improver` whose learner state is an
optax optimiser state.

Per episode, the score of the trajectory likelihood comes from the
sufficient statistics (:mod:`r3jax.core.stats`),

    grad_k     log P(d; theta) = (cross_d - gram_d k) / sigma^2,
    grad_sigma log P(d; theta) = (rss_d(k) - N_d sigma^2) / sigma^3,

and the step is taken in ``(k, log sigma)``, so that ``sigma`` stays
positive: ``grad_{log sigma} = sigma grad_sigma = rss_d(k) / sigma^2 - N_d``.
The new ``sigma`` is floored at ``sigma_floor`` (docs/design.md, D7).

The gradient of ``J`` at ``theta_L`` from buffered episodes drawn by
``theta_l`` uses the flattened importance weights of Sec. 3.1,
self-normalised, and the weighted mean return as a baseline:

    c_d = w(d)^nu / sum_e w(e)^nu,    b = sum_d c_d R(d),
    g(nu) = sum_d c_d (R(d) - b) grad log P(d; theta_L),

with ``R(d)`` the untransformed return (the objective; D3). One optimiser
step ascends ``g``. Self-normalising makes the step independent of a common
scale of the weights (as Eq. (7) is; D5), at the price of an ``O(1/n)`` bias.

* ``PG``: ``hp.reuse`` false, ``D^L`` alone: REINFORCE without reuse (all
  weights 1).
* ``AIW-PG``: the whole buffer, ``nu`` fixed, or chosen by K-fold IWCV
  (``hp.select_nu``): for each ``nu`` and fold ``k``, the step from the other
  folds' gradient (taken from the same optimiser state) gives
  ``theta_{L+1,k}(nu)``, scored on fold ``k`` by
  :func:`r3jax.core.iwcv.held_out_score` (D1, D2), as R^3 scores its fits.

The weighted gradient, the optimiser step and the IWCV over held-out steps
are :mod:`r3jax.learn.gradient`'s, shared with PGPE (:mod:`r3jax.learn.pgpe`).

The optimiser is an optax factory with a ``learning_rate`` argument (Adam by
default), wrapped in :func:`optax.inject_hyperparams` so that the learning
rate is a traced leaf of its state (``hp.learning_rate``): a sweep over it is
one program. The state, one per subsystem, is the loop's learner state; it
is not R^3's ``()``, so PG cannot share a scenario axis (one ``vmap``) with
the R^3 scenarios: the runner runs it as a family of its own
(:mod:`r3jax.runner.learners`), under the same trial keys.
"""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from r3jax.core.iwcv import stratified_folds
from r3jax.core.policy import GaussianPolicy
from r3jax.core.stats import EpisodeStats, residual_sums, trajectory_log_likelihood
from r3jax.learn.base import (
    LearnerConfig,
    check_hyperparams,
    checked_loop,
    learner_hyperparams,
    newest_dataset,
    per_subsystem,
    with_learner_fields,
)
from r3jax.learn.buffer import Buffer
from r3jax.learn.gradient import (
    ascend_with_iwcv,
    log_scale_step,
    mean_baseline,
    transformation,
    weighted_gradient,
)
from r3jax.learn.loop import Improver, Loop, make_loop
from r3jax.tasks.base import Task


@with_learner_fields
class PGHyperparams(NamedTuple):
    """Traced numbers of PG and AIW-PG (and of PGPE's three).

    The fields of :class:`r3jax.learn.base.LearnerHyperparams` (the loop's
    own, ``nu``, ``select_nu``, ``nu_grid``, ``sigma_floor``; ``reuse``
    false is PG), then the optimiser's.

    Attributes:
      learning_rate: the optimiser's step size.
    """

    learning_rate: jax.Array


def pg_hyperparams(
    task: Task, *, learning_rate: float = 0.05, **shared
) -> PGHyperparams:
    """:class:`PGHyperparams` as arrays, with the defaults of the R^3 runs.

    ``shared`` are the fields every learner shares
    (:func:`r3jax.learn.base.learner_hyperparams`: ``nu``, ``select_nu``,
    ``nu_grid``, ``gamma``, ``sigma_floor``, ``init_k``, ``init_sigma``,
    ``task_params``, ``reuse``), converted and checked as R^3's are;
    ``learning_rate`` must be positive.
    """
    fields = learner_hyperparams(task, **shared)._asdict()
    rate = jnp.asarray(learning_rate, float)
    return check_hyperparams(PGHyperparams(**fields, learning_rate=rate))


class PGInfo(NamedTuple):
    """What the PG improver reports on each update ``theta_L -> theta_{L+1}``."""

    nu: jax.Array  # [A] flattening parameter of the step
    iwcv: jax.Array  # [A, G] IWCV curve over nu_grid (NaN where nu is fixed)
    ess: jax.Array  # [A] effective sample size of the flattened weights w^nu
    grad_norm: jax.Array  # [A] norm of the gradient in (k, log sigma)


def score_functions(
    stats: EpisodeStats, k: jax.Array, sigma: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """``grad_k log P(d)`` ``[E, b]`` and ``grad_{log sigma} log P(d)`` ``[E]``.

    ``(cross_d - gram_d k) / sigma^2`` and ``rss_d(k) / sigma^2 - N_d``, over
    the steps each episode took.
    """
    grad_k = (stats.cross - jnp.einsum("ebc,c->eb", stats.gram, k)) / sigma**2
    grad_log_sigma = residual_sums(stats, k) / sigma**2 - stats.steps
    return grad_k, grad_log_sigma


def policy_gradient(
    grad_k: jax.Array,
    grad_log_sigma: jax.Array,
    returns: jax.Array,
    log_v: jax.Array,
    use: jax.Array,
) -> dict[str, jax.Array]:
    """``g = sum_d c_d (R(d) - b) grad log P(d)`` with ``c = v / sum v`` and
    ``b = sum_d c_d R(d)`` (:func:`r3jax.learn.gradient.weighted_gradient`).

    Args:
      grad_k, grad_log_sigma: :func:`score_functions` of the used episodes.
      returns: ``[E]`` returns ``R(d)``.
      log_v: ``[E]`` log weights, e.g. ``nu log w(d)``.
      use: ``[E]`` booleans.

    Returns:
      ``{"k": [b], "log_sigma": []}``; zeros when nothing carries weight.
    """
    scores = {"k": grad_k, "log_sigma": grad_log_sigma}
    return weighted_gradient(scores, returns, log_v, use, mean_baseline)


def pg_improver(
    config: LearnerConfig,
    optimizer: Callable[..., optax.GradientTransformation] = optax.adam,
) -> Improver:
    """PG and AIW-PG (module doc) as an :class:`Improver`.

    Args:
      config: static configuration; ``folds`` and ``normalizer`` set the IWCV.
      optimizer: an optax factory taking ``learning_rate`` (``optax.adam``,
        ``optax.sgd``, ...); the learning rate comes from ``hp``.

    The learner state is the optimiser's state, one per subsystem (leaves
    ``[A, ...]``).
    """

    def as_params(k, sigma):
        return {"k": k, "log_sigma": jnp.log(sigma)}

    def init(policy: GaussianPolicy, hp: PGHyperparams):
        tx = transformation(optimizer, hp.learning_rate)
        return jax.vmap(lambda k, s: tx.init(as_params(k, s)))(policy.k, policy.sigma)

    def step_and_choose(use, fold_ids, k, sigma, opt_state, hp, sub):
        """Choose ``nu`` and take one step for one subsystem."""
        stats, returns, log_p_behaviour = sub
        tx, params = transformation(optimizer, hp.learning_rate), as_params(k, sigma)
        grad_k, grad_log_sigma = score_functions(stats, k, sigma)

        def log_density(stepped):
            return trajectory_log_likelihood(stats, *stepped)

        result = ascend_with_iwcv(
            log_scale_step(tx, opt_state, params, "k", "log_sigma", hp.sigma_floor),
            log_density,
            {"k": grad_k, "log_sigma": grad_log_sigma},
            returns,
            trajectory_log_likelihood(stats, k, sigma) - log_p_behaviour,
            log_p_behaviour,
            use,
            fold_ids,
            hp,
            config.folds,
            config.normalizer,
            mean_baseline,
        )
        info = PGInfo(result.nu, result.iwcv, result.ess, result.grad_norm)
        return (*result.stepped, result.opt_state), info

    def improve(key, buffer: Buffer, policy: GaussianPolicy, opt_state, hp):
        use = jnp.where(hp.reuse, buffer.mask, newest_dataset(buffer))
        fold_ids = stratified_folds(key, buffer.dataset_id, config.folds)
        per_sub = per_subsystem((buffer.stats, buffer.returns, buffer.log_p_behaviour))
        (k, sigma, opt_state), info = jax.vmap(
            step_and_choose, (None, None, 0, 0, 0, None, 0)
        )(use, fold_ids, policy.k, policy.sigma, opt_state, hp, per_sub)
        return GaussianPolicy(k, sigma), opt_state, info

    return Improver(init, improve)


def make_pg(
    config: LearnerConfig,
    optimizer: Callable[..., optax.GradientTransformation] = optax.adam,
) -> Loop:
    """The loop of :mod:`r3jax.learn.loop` with the :func:`pg_improver`;
    each function checks a concrete ``hp`` first
    (:func:`r3jax.learn.base.checked_loop`)."""
    return checked_loop(make_loop(config, pg_improver(config, optimizer)))


__all__ = [
    "PGHyperparams",
    "PGInfo",
    "make_pg",
    "pg_hyperparams",
    "pg_improver",
    "policy_gradient",
    "score_functions",
]
