"""R^3 as one compiled program: ``make_train(config) -> train(key, hparams)``.

Each iteration ``L = 1, 2, ...`` of Sec. 3 (per subsystem, all in one step):

1. collect ``D^L``: ``M`` episodes of ``N`` steps with the current policy
   ``theta_L``, and record each episode's sufficient statistics, returns
   ``R(d)``, EM weights ``R'(d)`` (Eq. (9)) and ``log P(d; theta_L)``;
2. append them to the buffer that holds ``D^1, ..., D^L``;
3. choose the flattening parameter ``nu``: fixed (NIW ``nu = 0``, IW ``nu = 1``,
   or any value), or by K-fold IWCV over a grid (R^3, Sec. 3.2);
4. refit ``theta_{L+1} = AIW(nu)`` on the whole buffer with the importance
   weights ``w = P(d; theta_L) / P(d; theta_l)`` (Eq. (7)).

Alongside, ``J(theta_L)`` is estimated by Monte Carlo with one evaluation key
per trial (common random numbers across iterations and scenarios).

Static configuration (:class:`R3Config`: shapes and loop lengths) is separate
from traced hyper-parameters (:class:`Hyperparams`: ``nu``, ``gamma``, the
``sigma`` floor, the initial-policy ranges, the task's parameters), so a single
compiled program serves ``jax.vmap`` over trials *and* over scenarios::

    train = make_train(config)
    metrics = jax.jit(jax.vmap(jax.vmap(train, (0, None)), (None, 0)))(
        trial_keys, stacked_hparams)[1]                # [S, T, L, ...]
"""

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.aiw import (
    SIGMA_FLOOR,
    effective_sample_size,
    fit_from_stats,
    flattened_log_weights,
    log_em_weights,
)
from r3jax.core.iwcv import (
    NORMALIZERS,
    check_fold_layout,
    iwcv_scores_from_stats,
    select_nu,
    stratified_folds,
)
from r3jax.core.policy import GaussianPolicy, linear_features
from r3jax.core.returns import discounted_returns, transform_returns
from r3jax.core.stats import episode_stats, trajectory_log_likelihood
from r3jax.learn.buffer import Buffer, append, empty_buffer
from r3jax.learn.rollout import Episodes, collect, episode_start, rollout_from
from r3jax.tasks.base import Task


@dataclass(frozen=True)
class R3Config:
    """Static configuration: everything that fixes shapes or loop lengths.

    Attributes:
      task: the task (``Plate()``, ``Wam()``, ...).
      features: feature map ``obs [..., A, d] -> phi [..., A, b]``.
      iterations: number of RWR iterations ``L``.
      episodes: episodes per iteration ``M``; must be divisible by ``folds``.
      steps: steps per episode ``N``.
      folds: ``K`` of the K-fold IWCV.
      normalizer: IWCV normaliser, ``"stable"``, ``"ordinary"`` or ``"pooled"``.
      eval_episodes: Monte Carlo episodes per estimate of ``J(theta_L)``.
      nu_grid_size: number ``G`` of IWCV candidates in ``Hyperparams.nu_grid``.
    """

    task: Task
    features: Callable[[jax.Array], jax.Array] = field(default=linear_features)
    iterations: int = 30
    episodes: int = 5
    steps: int = 20
    folds: int = 5
    normalizer: str = "stable"
    eval_episodes: int = 300
    nu_grid_size: int = 11

    def __post_init__(self):
        for name in (
            "iterations",
            "episodes",
            "steps",
            "eval_episodes",
            "nu_grid_size",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        check_fold_layout(self.episodes, self.folds)
        if self.normalizer not in NORMALIZERS:
            raise ValueError(
                f"normalizer must be one of {NORMALIZERS}, got {self.normalizer!r}"
            )

    @property
    def capacity(self) -> int:
        return self.iterations * self.episodes

    @property
    def num_features(self) -> int:
        probe = jnp.zeros((self.task.num_subsystems, self.task.obs_dim))
        return jax.eval_shape(self.features, probe).shape[-1]


class Hyperparams(NamedTuple):
    """Traced numbers: a sweep vmaps over these without recompiling.

    Attributes:
      nu: fixed flattening parameter, used when ``select_nu`` is false.
      select_nu: choose ``nu`` by IWCV over ``nu_grid`` (R^3) instead.
      nu_grid: ``[G]`` IWCV candidates.
      gamma: discount factor.
      sigma_floor: lower bound on every learned ``sigma``.
      init_k_low, init_k_high: the initial gains are ``k ~ U[low, high]``
        elementwise (scalars or ``[A, b]``).
      init_sigma: initial ``sigma`` (scalar or ``[A]``).
      task_params: the task's parameter pytree.
    """

    nu: jax.Array
    select_nu: jax.Array
    nu_grid: jax.Array
    gamma: jax.Array
    sigma_floor: jax.Array
    init_k_low: jax.Array
    init_k_high: jax.Array
    init_sigma: jax.Array
    task_params: Any


def hyperparams(
    task: Task,
    *,
    nu: float = 0.0,
    select_nu: bool = False,
    nu_grid=tuple(i / 10 for i in range(11)),
    gamma: float = 0.95,
    sigma_floor: float = SIGMA_FLOOR,
    init_k_low=0.0,
    init_k_high=0.1,
    init_sigma=0.2,
    task_params: Any = None,
) -> Hyperparams:
    """:class:`Hyperparams` with the paper's defaults, as arrays."""
    as_array = jnp.asarray
    return Hyperparams(
        nu=as_array(nu, float),
        select_nu=as_array(select_nu, bool),
        nu_grid=as_array(nu_grid, float),
        gamma=as_array(gamma, float),
        sigma_floor=as_array(sigma_floor, float),
        init_k_low=as_array(init_k_low, float),
        init_k_high=as_array(init_k_high, float),
        init_sigma=as_array(init_sigma, float),
        task_params=task.default_params() if task_params is None else task_params,
    )


class TrainState(NamedTuple):
    policy: GaussianPolicy  # theta_L
    buffer: Buffer  # D^1, ..., D^{L-1}
    iteration: jax.Array  # L - 1, counting from 0
    key: jax.Array
    eval_key: jax.Array  # fixed for the whole run: common random numbers


class Metrics(NamedTuple):
    """What one iteration reports; the loop stacks them to ``[L, ...]``."""

    expected_return: jax.Array  # [A] Monte Carlo J(theta_L), untransformed
    sample_return: jax.Array  # [A] mean R(d) over the M episodes of D^L
    nu: jax.Array  # [A] flattening parameter used for theta_{L+1}
    iwcv: jax.Array  # [A, G] IWCV curve over nu_grid (computed in every mode)
    ess: jax.Array  # [A] effective sample size of the flattened weights w^nu
    em_ess: jax.Array  # [A] effective sample size of the regression weights R' w^nu
    k: jax.Array  # [A, b] gains of theta_L
    sigma: jax.Array  # [A] sigma of theta_L
    expected_return_se: jax.Array  # [] Monte Carlo s.e. of J summed over subsystems
    eval_steps: jax.Array  # [] mean decisions per evaluation episode (N if none end)
    eval_completed: jax.Array  # [] fraction of evaluation episodes that never ended


class R3(NamedTuple):
    """The algorithm as pure functions over :class:`TrainState`."""

    init: Callable[[jax.Array, Hyperparams], TrainState]
    update: Callable[[TrainState, Hyperparams], tuple[TrainState, Metrics]]
    run: Callable[[TrainState, Hyperparams, int], tuple[TrainState, Metrics]]
    train: Callable[[jax.Array, Hyperparams], tuple[TrainState, Metrics]]


def record_dataset(
    key: jax.Array,
    task: Task,
    task_params: Any,
    policy: GaussianPolicy,
    features: Callable[[jax.Array], jax.Array],
    num_episodes: int,
    num_steps: int,
    gamma: jax.Array,
) -> Buffer:
    """Collect a dataset ``D`` of ``M`` episodes with ``policy`` and summarise it
    (:func:`summarise_dataset`)."""
    episodes = collect(
        key, task, task_params, policy, features, num_episodes, num_steps
    )
    return summarise_dataset(episodes, policy, features, gamma)


def summarise_dataset(
    episodes: Episodes,
    policy: GaussianPolicy,
    features: Callable[[jax.Array], jax.Array],
    gamma: jax.Array,
) -> Buffer:
    """A :class:`Buffer` of the ``M`` recorded ``episodes`` of ``policy``.

    All slots masked in, ``dataset_id`` 0; per subsystem, the sufficient
    statistics, returns ``R(d)``, EM weights ``R'(d)`` and ``log P(d; policy)``,
    the last two over the steps taken before the episode terminated.
    """
    num_episodes = episodes.actions.shape[0]
    phi = features(episodes.obs)  # [M, N, A, b]
    # Per subsystem; the steps after termination are masked out (D11).
    stats = jax.vmap(episode_stats, (2, 2, None), 1)(
        phi, episodes.actions, episodes.alive
    )
    returns = discounted_returns(episodes.rewards, gamma)  # [M, A]
    log_p = jax.vmap(trajectory_log_likelihood, (1, 0, 0), 1)(
        stats, policy.k, policy.sigma
    )
    return Buffer(
        stats=stats,
        returns=returns,
        em_weights=transform_returns(returns),
        log_p_behaviour=log_p,
        dataset_id=jnp.zeros(num_episodes, jnp.int32),
        mask=jnp.ones(num_episodes, bool),
    )


def _per_subsystem(tree):
    """Swap ``[C, A, ...]`` leaves to ``[A, C, ...]`` for a vmap over subsystems."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tree)


def make_r3(config: R3Config) -> R3:
    """Build R^3's ``init``, ``update``, chunked ``run`` and whole ``train``."""
    task, features = config.task, config.features
    num_sub, num_feat = task.num_subsystems, config.num_features
    m, n = config.episodes, config.steps

    def init(key: jax.Array, hp: Hyperparams) -> TrainState:
        key_policy, key_eval, key_run = jax.random.split(key, 3)
        dtype = hp.init_sigma.dtype
        low = jnp.broadcast_to(hp.init_k_low, (num_sub, num_feat))
        high = jnp.broadcast_to(hp.init_k_high, (num_sub, num_feat))
        k = jax.random.uniform(key_policy, (num_sub, num_feat), dtype, low, high)
        sigma = jnp.broadcast_to(hp.init_sigma, (num_sub,))
        return TrainState(
            policy=GaussianPolicy(k, sigma),
            buffer=empty_buffer(config.capacity, m, num_sub, num_feat, dtype),
            iteration=jnp.zeros((), jnp.int32),
            key=key_run,
            eval_key=key_eval,
        )

    def choose_and_fit(buffer, k, sigma, fold_ids, hp, sub):
        """Steps 3 and 4 for one subsystem (``sub`` holds its ``[C]`` leaves)."""
        stats, returns, em_weights, log_p_behaviour = sub
        log_w = trajectory_log_likelihood(stats, k, sigma) - log_p_behaviour
        scores = iwcv_scores_from_stats(
            stats,
            em_weights,
            returns,
            log_p_behaviour,
            log_w,
            fold_ids,
            hp.nu_grid,
            num_folds=config.folds,
            normalizer=config.normalizer,
            mask=buffer.mask,
            sigma_floor=hp.sigma_floor,
        )
        nu = jnp.where(hp.select_nu, select_nu(scores, hp.nu_grid), hp.nu)
        k_next, sigma_next = fit_from_stats(
            stats, em_weights, log_w, nu, buffer.mask, hp.sigma_floor
        )
        ess = effective_sample_size(flattened_log_weights(log_w, nu), buffer.mask)
        em_ess = effective_sample_size(
            log_em_weights(em_weights, log_w, nu), buffer.mask
        )
        return k_next, sigma_next, nu, scores, ess, em_ess

    def update(state: TrainState, hp: Hyperparams) -> tuple[TrainState, Metrics]:
        key, key_collect, key_folds = jax.random.split(state.key, 3)
        policy = state.policy

        # D^L and the Monte Carlo evaluation of theta_L run as one batch of
        # rollouts, so the compiled program holds one copy of the task's step
        # (the MJX arm compiles for many seconds per copy). The evaluation
        # starts use the same keys at every iteration (common random numbers)
        # and are drawn apart from D^L's, so XLA hoists them out of the loop.
        def starts(keys):
            return jax.vmap(episode_start, (0, None, None, None, None))(
                keys, task, hp.task_params, n, policy.sigma.dtype
            )

        starts_collect = starts(jax.random.split(key_collect, m))
        starts_eval = starts(jax.random.split(state.eval_key, config.eval_episodes))
        first_states, noise = jax.tree.map(
            lambda a, b: jnp.concatenate([a, b]), starts_collect, starts_eval
        )
        episodes = jax.vmap(rollout_from, (0, 0, None, None, None, None))(
            first_states, noise, task, hp.task_params, policy, features
        )
        collected = jax.tree.map(lambda x: x[:m], episodes)
        batch = summarise_dataset(collected, policy, features, hp.gamma)
        batch = batch._replace(dataset_id=jnp.full(m, state.iteration, jnp.int32))
        evaluated = discounted_returns(episodes.rewards[m:], hp.gamma)  # [E, A]
        evaluated_total = jnp.sum(evaluated, axis=1)  # [E]
        num_eval, dtype = config.eval_episodes, evaluated.dtype
        buffer = append(state.buffer, batch, state.iteration * m)

        fold_ids = stratified_folds(key_folds, buffer.dataset_id, config.folds)
        per_sub = _per_subsystem(
            (buffer.stats, buffer.returns, buffer.em_weights, buffer.log_p_behaviour)
        )
        k_next, sigma_next, nu, scores, ess, em_ess = jax.vmap(
            choose_and_fit, (None, 0, 0, None, None, 0)
        )(buffer, policy.k, policy.sigma, fold_ids, hp, per_sub)

        metrics = Metrics(
            expected_return=jnp.mean(evaluated, axis=0),
            sample_return=jnp.mean(batch.returns, axis=0),
            nu=nu,
            iwcv=scores,
            ess=ess,
            em_ess=em_ess,
            k=policy.k,
            sigma=policy.sigma,
            expected_return_se=jnp.std(evaluated_total, ddof=min(1, num_eval - 1))
            / jnp.sqrt(num_eval),
            eval_steps=jnp.mean(jnp.sum(episodes.alive[m:], axis=1, dtype=dtype)),
            eval_completed=jnp.mean(episodes.completed[m:].astype(dtype)),
        )
        next_state = TrainState(
            policy=GaussianPolicy(k_next, sigma_next),
            buffer=buffer,
            iteration=state.iteration + 1,
            key=key,
            eval_key=state.eval_key,
        )
        return next_state, metrics

    def run(state: TrainState, hp: Hyperparams, num_iterations: int):
        """``num_iterations`` updates in one ``lax.scan`` (a chunk of a run)."""
        return jax.lax.scan(
            lambda s, _: update(s, hp), state, None, length=num_iterations
        )

    def train(key: jax.Array, hp: Hyperparams) -> tuple[TrainState, Metrics]:
        """The whole run of ``config.iterations`` iterations."""
        return run(init(key, hp), hp, config.iterations)

    return R3(init, update, run, train)


def make_train(config: R3Config) -> Callable[[jax.Array, Hyperparams], Any]:
    """``train(key, hparams) -> (final TrainState, Metrics [L, ...])``."""
    return make_r3(config).train


__all__ = [
    "R3Config",
    "Hyperparams",
    "hyperparams",
    "TrainState",
    "Metrics",
    "make_r3",
    "make_train",
    "record_dataset",
    "summarise_dataset",
]
