"""Policy gradients with parameter-based exploration and sample reuse: PGPE,
IW-PGPE and AIW-PGPE.

PGPE (Sehnke, Osendorfer, Rueckstiess, Graves, Peters and Schmidhuber,
"Parameter-exploring policy gradients", Neural Networks 23(4), 2010) explores
in the space of gains instead of actions. Per subsystem, a hyper-policy

    theta ~ p(theta; rho) = N(theta; eta, diag tau^2),    theta, eta, tau: [b],

draws each episode's gains, and the episode acts deterministically with them
(the linear policy of Eq. (4) with ``k = theta``, ``sigma = 0``;
:func:`explore`). The return is then a function of ``theta`` alone, and the
scores of ``log p(theta; rho)`` replace REINFORCE's per-step sums:

    grad_eta     log p(theta; rho) = (theta - eta) / tau^2,
    grad_log_tau log p(theta; rho) = (theta - eta)^2 / tau^2 - 1,

elementwise over ``b``; the step is taken in ``(eta, log tau)`` so that
``tau`` stays positive, and the new ``tau`` is floored at ``sigma_floor``
(docs/design.md, D7).

Sample reuse (Zhao, Hachiya, Tangkaratt, Morimoto and Sugiyama, "Efficient
sample reuse in policy gradients with parameter-based exploration", Neural
Computation 25(6), 2013): an episode ``d`` of the buffer drew its gains
``theta_d`` from an earlier hyper-policy ``rho_l``, whose log density the
loop records (``Buffer.log_p_behaviour``), so its importance weight needs no
trajectory at all,

    log w(d) = log p(theta_d; rho_L) - log p(theta_d; rho_l).

With the flattened weights ``v_d = w(d)^nu`` (Sec. 3.1 of the R^3 paper) and
``c_d = v_d / sum_e v_e``, the gradient of :mod:`r3jax.learn.gradient` is

    g = sum_d c_d (R(d) - b) grad log p(theta_d; rho_L),
    b = sum_d v_d^2 R(d) |grad log p(theta_d; rho_L)|^2
        / sum_d v_d^2 |grad log p(theta_d; rho_L)|^2,

``R(d)`` the untransformed return (D3). ``b`` is Zhao et al.'s
variance-minimising constant baseline for the importance-weighted estimator
(their ``b* = E[R w^2 |grad log p|^2] / E[w^2 |grad log p|^2]``, estimated by
sums over the same episodes), with ``w`` replaced by the flattened ``v``, and
``|.|^2`` summed over the parameters actually stepped, ``(eta, log tau)``:
Zhao et al. write it for ``(eta, tau)``, where the ``tau`` score is ``grad_log_tau
/ tau``, but the variance the baseline should minimise is that of the
gradient the optimiser follows. Self-normalising ``c`` makes ``g`` blind to a
common scale of the weights (as Eq. (7) is; D5): a weight can under-flow,
the set of them cannot (at an ``O(1/n)`` bias that Zhao et al.'s plain
``1/n`` average does not have).

* ``PGPE``: ``hp.reuse`` false, ``D^L`` alone (weights 1): Sehnke et al.'s
  PGPE with the optimal baseline of Zhao, Hachiya, Niu and Sugiyama (Neural
  Networks 26, 2012).
* ``IW-PGPE``: the whole buffer, ``nu = 1`` (Zhao et al. 2013).
* ``AIW-PGPE``: the whole buffer, ``nu`` chosen by K-fold IWCV over
  ``hp.nu_grid`` (``hp.select_nu``): for each ``nu`` and fold ``k``, the
  step from the other folds' gradient, from the same optimiser state, gives
  ``rho_{L+1,k}(nu)``; a validation episode ``d`` is scored with ``log w =
  log p(theta_d; rho_{L+1,k}(nu)) - log p(theta_d; rho_l)`` by
  :func:`r3jax.core.iwcv.held_out_score` (D1, D2), as AIW-PG scores its
  held-out steps.

All three are one improver with different traced ``hp``
(:class:`r3jax.learn.pg.PGHyperparams`, built by
:func:`r3jax.learn.pg.pg_hyperparams`), so they ``vmap`` together. The
learner state (:class:`PGPEState`) is ``tau`` and the optimiser's state; the
loop's ``TrainState.policy`` is ``GaussianPolicy(k=eta, sigma=rms_b(tau))``,
so ``Metrics.k`` is ``eta`` and ``Metrics.sigma`` is the root-mean-square
exploration scale of the gains, not an action noise. Every gain starts at
``tau = hp.init_sigma``, so the loop's initial ``sigma`` is that same number.
"""

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from r3jax.core.iwcv import stratified_folds
from r3jax.core.policy import GaussianPolicy
from r3jax.learn.base import LearnerConfig, checked_loop, newest_dataset, per_subsystem
from r3jax.learn.buffer import Buffer
from r3jax.learn.gradient import (
    ascend_with_iwcv,
    log_scale_step,
    transformation,
    variance_optimal_baseline,
)
from r3jax.learn.loop import Improver, Loop, make_loop
from r3jax.learn.pg import PGHyperparams


class PGPEState(NamedTuple):
    """The PGPE learner's state; ``eta`` is the loop's ``policy.k``."""

    tau: jax.Array  # [A, b] the hyper-policy's standard deviations
    opt_state: Any  # optax state over {"eta": [b], "log_tau": [b]}, leaves [A, ...]


class PGPEInfo(NamedTuple):
    """What the PGPE improver reports on each update ``rho_L -> rho_{L+1}``."""

    nu: jax.Array  # [A] flattening parameter of the step
    iwcv: jax.Array  # [A, G] IWCV curve over nu_grid (NaN where nu is fixed)
    ess: jax.Array  # [A] effective sample size of the flattened weights w^nu
    grad_norm: jax.Array  # [A] norm of the gradient in (eta, log tau)
    tau: jax.Array  # [A, b] the hyper-policy's tau after the step


def gain_log_density(theta: jax.Array, eta: jax.Array, tau: jax.Array) -> jax.Array:
    """``log N(theta; eta, diag tau^2)``, summed over the last axis ``b``.

    ``theta``, ``eta``, ``tau``: ``[..., b]``, broadcast against each other.
    """
    z = (theta - eta) / tau
    return jnp.sum(-0.5 * z**2 - jnp.log(tau) - 0.5 * math.log(2 * math.pi), -1)


def gain_scores(
    theta: jax.Array, eta: jax.Array, tau: jax.Array
) -> dict[str, jax.Array]:
    """``grad_eta`` and ``grad_log_tau`` of ``log p(theta; eta, tau)``.

    ``(theta - eta) / tau^2`` and ``(theta - eta)^2 / tau^2 - 1``, each shaped
    as ``theta`` (``[E, b]`` for ``E`` episodes).
    """
    deviation = theta - eta
    return {"eta": deviation / tau**2, "log_tau": (deviation / tau) ** 2 - 1.0}


def explore(
    key: jax.Array, policy: GaussianPolicy, state: PGPEState, hp: PGHyperparams
) -> tuple[GaussianPolicy, jax.Array]:
    """One episode's draw: ``theta = eta + tau * eps``, ``eps ~ N(0, I)``.

    Args:
      key: PRNG key.
      policy: the loop's policy, ``k = eta: [A, b]``.
      state: the learner's :class:`PGPEState` (``tau: [A, b]``).
      hp: unused (the :class:`r3jax.learn.loop.Improver` signature).

    Returns:
      ``(GaussianPolicy(theta, zeros [A]), log p(theta; eta, tau) [A])``.
    """
    eta, tau = policy.k, state.tau
    theta = eta + tau * jax.random.normal(key, tau.shape, tau.dtype)
    # The same function as the improver's, so that an on-policy weight is 1.
    log_q = gain_log_density(theta, eta, tau)
    return GaussianPolicy(theta, jnp.zeros(theta.shape[:1], theta.dtype)), log_q


def root_mean_square(tau: jax.Array) -> jax.Array:
    """``sqrt(mean_b tau^2)``: ``[A, b] -> [A]``, the loop's ``sigma``."""
    return jnp.sqrt(jnp.mean(tau**2, axis=-1))


def pgpe_improver(
    config: LearnerConfig,
    optimizer: Callable[..., optax.GradientTransformation] = optax.adam,
) -> Improver:
    """PGPE, IW-PGPE and AIW-PGPE (module doc) as an :class:`Improver`.

    Args:
      config: static configuration; ``folds`` and ``normalizer`` set the IWCV.
      optimizer: an optax factory taking ``learning_rate`` (``optax.adam``,
        ``optax.sgd``, ...); the learning rate comes from ``hp``.

    The learner state is a :class:`PGPEState`; its ``explore`` is
    :func:`explore`.
    """

    def as_params(eta, tau):
        return {"eta": eta, "log_tau": jnp.log(tau)}

    def init(policy: GaussianPolicy, hp: PGHyperparams) -> PGPEState:
        tx = transformation(optimizer, hp.learning_rate)
        tau = jnp.broadcast_to(policy.sigma[:, None], policy.k.shape)
        return PGPEState(
            tau, jax.vmap(lambda e, t: tx.init(as_params(e, t)))(policy.k, tau)
        )

    def step_and_choose(use, fold_ids, eta, tau, opt_state, hp, sub):
        """Choose ``nu`` and take one step for one subsystem."""
        gains, returns, log_p_behaviour = sub  # [C, b], [C], [C]
        tx, params = transformation(optimizer, hp.learning_rate), as_params(eta, tau)

        def log_density(stepped):
            return gain_log_density(gains, *stepped)

        result = ascend_with_iwcv(
            log_scale_step(tx, opt_state, params, "eta", "log_tau", hp.sigma_floor),
            log_density,
            gain_scores(gains, eta, tau),
            returns,
            gain_log_density(gains, eta, tau) - log_p_behaviour,
            log_p_behaviour,
            use,
            fold_ids,
            hp,
            config.folds,
            config.normalizer,
            variance_optimal_baseline,
        )
        eta_new, tau_new = result.stepped
        info = PGPEInfo(result.nu, result.iwcv, result.ess, result.grad_norm, tau_new)
        return (eta_new, tau_new, result.opt_state), info

    def improve(key, buffer: Buffer, policy: GaussianPolicy, state: PGPEState, hp):
        use = jnp.where(hp.reuse, buffer.mask, newest_dataset(buffer))
        fold_ids = stratified_folds(key, buffer.dataset_id, config.folds)
        per_sub = per_subsystem((buffer.gains, buffer.returns, buffer.log_p_behaviour))
        (eta, tau, opt_state), info = jax.vmap(
            step_and_choose, (None, None, 0, 0, 0, None, 0)
        )(use, fold_ids, policy.k, state.tau, state.opt_state, hp, per_sub)
        policy = GaussianPolicy(eta, root_mean_square(tau))
        return policy, PGPEState(tau, opt_state), info

    return Improver(init, improve, explore)


def make_pgpe(
    config: LearnerConfig,
    optimizer: Callable[..., optax.GradientTransformation] = optax.adam,
) -> Loop:
    """The loop of :mod:`r3jax.learn.loop` with the :func:`pgpe_improver`;
    each function checks a concrete ``hp`` first
    (:func:`r3jax.learn.base.checked_loop`)."""
    return checked_loop(make_loop(config, pgpe_improver(config, optimizer)))


__all__ = [
    "PGPEInfo",
    "PGPEState",
    "explore",
    "gain_log_density",
    "gain_scores",
    "make_pgpe",
    "pgpe_improver",
]
