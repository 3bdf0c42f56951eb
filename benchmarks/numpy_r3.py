"""A plain-NumPy (float64) baseline of the program r3jax runs for the Fig. 6 sweep.

It computes what ``jit(vmap(vmap(make_r3(config).train)))`` computes for one
sweep cell (one ``M``) of the ball-on-plate task (Sec. 3.3), the way a careful
researcher would write it without JAX: vectorised over episodes with NumPy,
Python loops over trials, scenarios, iterations, ``nu`` and folds. Per trial,
scenario and RWR iteration ``L`` (Secs. 2.4-3.2):

1. ``J(theta_L)``: ``eval_episodes`` Monte Carlo episodes under the trial's
   fixed evaluation states and noise (common random numbers), the return
   accumulated on the fly;
2. collect ``D^L``: ``M`` recorded episodes of ``N`` steps, plate dynamics with
   the drawn action clipped to ``|a| <= pi/4`` (docs/design.md, D6); per
   episode the sufficient statistics ``[vec(sum phi phi^T), sum a phi,
   sum a^2, N]`` (one row of a matrix ``Z``), the return ``R(d)``, the clamped
   Eq. (9) weight ``R'(d)`` and ``log P(d; theta_L)``;
3. K-fold IWCV of AIW(nu) over the whole ``nu`` grid (computed in every
   scenario, as r3jax does): per ``nu`` and fold, Eq. (7) fitted on the other
   folds from weighted sums ``c @ Z`` with ``c`` formed in log space, then the
   validation episodes' importance weights ``P(d; theta_k(nu)) / P(d;
   theta_l)``, scored with the ``pooled``, ``stable`` or ``ordinary``
   normaliser (docs/design.md, D1-D3); ``nu_hat`` by r3jax's tie rule (D12);
4. ``theta_{L+1} = AIW(nu)`` on all ``L M`` episodes, with the same ridge and
   ``sigma`` floor as ``r3jax.core.aiw``, and Kish's effective sample size.

The buffer grows: only the ``L M`` episodes collected so far are touched (r3jax
computes over its fixed capacity ``L_max M`` with a mask).

Randomness: :func:`prepare_inputs` replays r3jax's key chain with
``jax.random`` (untimed) and hands NumPy arrays to :func:`run_cell`, so both
programs see the same initial policy, initial states, action noise and fold
ids. Call it in the same ``jax_enable_x64`` mode as the r3jax run to be
compared: the draws depend on the dtype.
"""

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

LOG_2PI = math.log(2.0 * math.pi)
#: ``r3jax.core.returns.TRANSFORM_OFFSET``: ``R'(d) = -1 / (1e-5 + R(d))``.
TRANSFORM_OFFSET = 1e-5
#: ``r3jax.core.aiw.RIDGE_EPS``: relative ridge on the Gram matrix, in epsilons.
RIDGE_EPS = 16.0
#: ``r3jax.core.iwcv.select_nu``: scores within ``64 eps |max|`` are tied.
TIE_EPS = 64.0
EPS = np.finfo(np.float64).eps
TINY = np.finfo(np.float64).tiny
NORMALIZERS = ("stable", "ordinary", "pooled")


@dataclass(frozen=True)
class Problem:
    """Everything one sweep cell needs besides its random inputs (floats)."""

    iterations: int
    episodes: int
    steps: int
    folds: int
    normalizer: str
    eval_episodes: int
    gamma: float
    sigma_floor: float
    init_sigma: float
    nu_grid: tuple[float, ...]
    scenarios: tuple[tuple[float, bool], ...]  # (fixed nu, choose by IWCV)
    friction: float
    mass: float
    gravity: float
    dt: float
    action_limit: float
    state_cost: tuple[float, float]
    action_cost: float

    @classmethod
    def from_config(cls, config: Any, episodes: int, task_params: Any) -> "Problem":
        """From an ``IteratedConfig`` (plate task), one ``M`` and its task params."""
        from r3jax.runner.kinds.iterated.config import scenarios as config_scenarios

        if config.normalizer not in NORMALIZERS:
            raise ValueError(f"unknown normalizer {config.normalizer!r}")
        if episodes % config.folds:
            raise ValueError(f"M = {episodes} is not divisible by K = {config.folds}")
        scenarios = []
        for _, scenario in config_scenarios(config):
            # Only the scenarios this baseline transcribes: RWR, RWR-best and
            # R3-age fit other data than the whole buffer.
            name = scenario.name
            if name not in ("NIW", "IW", "R3", "AIW") and not name.startswith("nu="):
                raise ValueError(f"the NumPy baseline has no scenario {name!r}")
            nu = scenario.fixed_nu(config)  # None: chosen by IWCV
            scenarios.append((0.0 if nu is None else float(nu), nu is None))
        p = task_params
        return cls(
            iterations=config.iterations,
            episodes=episodes,
            steps=config.steps,
            folds=config.folds,
            normalizer=config.normalizer,
            eval_episodes=config.eval_episodes,
            gamma=float(config.gamma),
            sigma_floor=float(config.sigma_floor),
            init_sigma=float(config.init_sigma),
            nu_grid=tuple(float(nu) for nu in config.nu_grid),
            scenarios=tuple(scenarios),
            friction=float(p.friction),
            mass=float(p.mass),
            gravity=float(p.gravity),
            dt=float(p.dt),
            action_limit=float(p.action_limit),
            state_cost=tuple(float(q) for q in np.asarray(p.state_cost)),
            action_cost=float(p.action_cost),
        )


class RandomInputs(NamedTuple):
    """Every random number of one cell, as r3jax draws it (``T`` trials)."""

    k0: np.ndarray  # [T, b] initial gains theta_1
    s1: np.ndarray  # [T, L, M, d] initial states of the episodes of D^L
    noise: np.ndarray  # [T, L, M, N] standard normal action noise of D^L
    eval_s1: np.ndarray  # [T, E, d] initial states of the evaluation episodes
    eval_noise: np.ndarray  # [T, E, N] their action noise
    folds: np.ndarray  # [T, L, L_max M] fold ids drawn at iteration L


# --------------------------------------------------------------------------
# Shared randomness (JAX; not part of the timed baseline)


def prepare_inputs(config: Any, episodes: int, keys: Any = None) -> RandomInputs:
    """Replay r3jax's random draws for one cell and return them as NumPy arrays.

    The chain mirrors ``r3jax.learn.r3.make_r3`` and ``r3jax.learn.rollout``:
    per trial key, ``key_policy, key_eval, key_run = split(key, 3)``; the gains
    are ``uniform(key_policy, [A, b], low, high)``; the evaluation episodes use
    ``split(key_eval, E)``; iteration ``L`` takes ``key_run, key_collect,
    key_folds = split(key_run, 3)``, episode ``m`` of ``D^L`` uses
    ``split(key_collect, M)[m]``, and every episode key splits into
    ``key_reset`` (``task.reset``) and ``key_noise`` (``normal [N, A]``).
    Fold ids come from r3jax's own ``stratified_folds`` on the buffer's
    ``dataset_id`` array of the loop's buffer: slot ``i`` belongs to dataset
    ``i // M`` whether it is filled yet or not.

    Args:
      config: the cell's ``IteratedConfig`` (plate task).
      episodes: ``M``.
      keys: ``[T]`` trial keys; default ``r3jax.runner.cells.trial_keys``.

    Returns:
      :class:`RandomInputs` in the dtype of the current ``jax_enable_x64`` mode
      (float64 when it is on), cast to float64.
    """
    import jax
    import jax.numpy as jnp

    from benchmarks.runner_cell import r3_hyperparams, r3_static
    from r3jax.core.iwcv import stratified_folds
    from r3jax.runner.cells import make_task, trial_keys

    task, task_params = make_task(config)
    hp = jax.tree.map(lambda x: x[0], r3_hyperparams(config, task, task_params))
    cfg = r3_static(config, task, episodes)
    num_sub, num_feat = task.num_subsystems, cfg.num_features
    m, n, capacity = episodes, config.steps, cfg.capacity
    dtype = hp.init_sigma.dtype
    if keys is None:
        keys = trial_keys(config, episodes)

    def start(key):
        key_reset, key_noise = jax.random.split(key)
        noise = jax.random.normal(key_noise, (n, num_sub), dtype)
        return task.reset(key_reset, hp.task_params).obs, noise

    def trial(key):
        key_policy, key_eval, key_run = jax.random.split(key, 3)
        low, high = (jnp.broadcast_to(b, (num_sub, num_feat)) for b in hp.init_k)
        k0 = jax.random.uniform(key_policy, (num_sub, num_feat), dtype, low, high)
        eval_s1, eval_noise = jax.vmap(start)(
            jax.random.split(key_eval, config.eval_episodes)
        )
        dataset_id = (jnp.arange(capacity) // m).astype(jnp.int32)

        def iteration(key, i):
            key, key_collect, key_folds = jax.random.split(key, 3)
            s1, noise = jax.vmap(start)(jax.random.split(key_collect, m))
            folds = stratified_folds(key_folds, dataset_id, config.folds)
            return key, (s1, noise, folds)

        _, per_iteration = jax.lax.scan(
            iteration, key_run, jnp.arange(config.iterations)
        )
        return k0, eval_s1, eval_noise, per_iteration

    k0, eval_s1, eval_noise, (s1, noise, folds) = jax.jit(jax.vmap(trial))(keys)
    as_float = lambda x: np.asarray(x, np.float64)  # noqa: E731
    if num_sub != 1:
        raise ValueError("the NumPy baseline covers one subsystem (the plate)")
    return RandomInputs(
        k0=as_float(k0[:, 0]),
        s1=as_float(s1[..., 0, :]),
        noise=as_float(noise[..., 0]),
        eval_s1=as_float(eval_s1[..., 0, :]),
        eval_noise=as_float(eval_noise[..., 0]),
        folds=np.asarray(folds, np.int64),
    )


# --------------------------------------------------------------------------
# The plate and the policy (Sec. 3.3, Eq. (4)), vectorised over episodes


def collect(p: Problem, k, sigma, s1, noise):
    """Recorded episodes: ``obs [B, N, 2]``, ``actions [B, N]``, ``rewards [B, N]``.

    ``phi(s) = s``; the action is drawn as ``k . s + sigma eps`` and clipped only
    where the plate applies it.
    """
    batch, steps = noise.shape
    obs = np.empty((batch, steps, 2))
    actions = sigma * noise  # noise part of every action, completed per step
    rewards = np.empty((batch, steps))
    x, xdot = s1[:, 0], s1[:, 1]
    drag, (q0, q1) = p.friction / p.mass, p.state_cost
    for t in range(steps):
        obs[:, t, 0], obs[:, t, 1] = x, xdot
        action = k[0] * x + k[1] * xdot + actions[:, t]
        actions[:, t] = action
        angle = np.clip(action, -p.action_limit, p.action_limit)
        xdot = xdot + p.dt * (-drag * xdot - p.gravity * np.sin(angle))
        x = x + xdot * p.dt
        rewards[:, t] = -(q0 * x * x + q1 * xdot * xdot) - p.action_cost * angle**2
    return obs, actions, rewards


def mean_return(p: Problem, k, sigma, s1, noise) -> float:
    """Monte Carlo ``J(theta)``: the mean discounted return of the episodes."""
    return float(np.mean(episode_returns(p, k, sigma, s1, noise)))


def episode_returns(p, k, sigma, s1, noise) -> np.ndarray:
    """``R(d) [B]`` of every episode, accumulated on the fly (nothing recorded).

    ``s1 [B, 2]``, ``noise [B, N]``; ``k`` is ``[2]`` (one policy) or ``[2, B]``
    and ``sigma`` ``[]`` or ``[B, 1]`` (a policy per episode).
    """
    x, xdot = s1[:, 0], s1[:, 1]
    total = np.zeros_like(x)
    discount = 1.0
    drag, (q0, q1) = p.friction / p.mass, p.state_cost
    scaled_noise = sigma * noise
    for t in range(noise.shape[1]):
        angle = np.clip(
            k[0] * x + k[1] * xdot + scaled_noise[:, t], -p.action_limit, p.action_limit
        )
        xdot = xdot + p.dt * (-drag * xdot - p.gravity * np.sin(angle))
        x = x + xdot * p.dt
        reward = -(q0 * x * x + q1 * xdot * xdot) - p.action_cost * angle**2
        total += discount * reward
        discount *= p.gamma
    return total


def episode_rows(obs, actions) -> np.ndarray:
    """Per-episode sufficient statistics ``Z [B, b^2 + b + 2]``.

    Row: ``vec(sum_n phi phi^T)``, ``sum_n a phi``, ``sum_n a^2``, ``N``; then
    ``sum_d c_d Z_d`` is every weighted sum Eq. (7) needs, and ``Z @ rss_coef(k)``
    is every episode's residual sum of squares.
    """
    batch, steps, b = obs.shape
    gram = np.einsum("enb,enc->ebc", obs, obs).reshape(batch, b * b)
    cross = np.einsum("enb,en->eb", obs, actions)
    sq = np.einsum("en,en->e", actions, actions)
    return np.column_stack([gram, cross, sq, np.full(batch, float(steps))])


def rss_coef(k) -> np.ndarray:
    """``v`` with ``Z_d . v = sq_d - 2 k.cross_d + k^T gram_d k``."""
    return np.concatenate([np.outer(k, k).ravel(), -2.0 * k, [1.0, 0.0]])


def log_likelihood(z, k, sigma) -> np.ndarray:
    """``log prod_n pi(a_n | s_n; k, sigma)`` of every row of ``z``."""
    rss = np.maximum(z @ rss_coef(k), 0.0)
    return -z[:, -1] * (math.log(sigma) + 0.5 * LOG_2PI) - rss / (2.0 * sigma**2)


def solve(sums, b: int, sigma_floor: float):
    """Eq. (7) from weighted sums ``c @ Z`` (``r3jax.core.aiw`` ridge and floor)."""
    gram = sums[: b * b].reshape(b, b)
    cross, sq, steps = sums[b * b : b * b + b], sums[-2], sums[-1]
    damping = RIDGE_EPS * EPS * np.trace(gram) / b + TINY
    k = np.linalg.solve(gram + damping * np.eye(b), cross)
    rss = sq - 2.0 * k @ cross + k @ gram @ k
    variance = max(rss, 0.0) / steps if steps > 0 else 0.0
    return k, max(math.sqrt(variance), sigma_floor)


def weighted_fit(z, log_c, b: int, sigma_floor: float):
    """AIW fit with log-space weights: ``c = exp(log_c - max log_c)``."""
    if log_c.size == 0:
        return solve(np.zeros(z.shape[1]), b, sigma_floor)
    top = log_c.max()
    c = np.exp(log_c - (top if np.isfinite(top) else 0.0))
    return solve(c @ z, b, sigma_floor)


def _shifted(log_w):
    top = log_w.max()
    return np.exp(log_w - (top if np.isfinite(top) else 0.0)), top


def iwcv_score(normalizer: str, val_log_w, val_returns) -> float:
    """The IWCV score from each fold's validation log-weights and returns."""
    if normalizer == "pooled":
        w, _ = _shifted(np.concatenate(val_log_w))
        total = w.sum()
        return float(w @ np.concatenate(val_returns) / total) if total > 0 else 0.0
    per_fold = []
    for log_w, returns in zip(val_log_w, val_returns, strict=True):
        if log_w.size == 0:
            continue  # an empty fold is not averaged in (as in r3jax)
        w, top = _shifted(log_w)
        weighted = w @ returns
        if normalizer == "stable":
            total = w.sum()
            if total > 0:
                per_fold.append(weighted / total)
        elif weighted != 0:  # ordinary, by log magnitude to defer overflow
            top = top if np.isfinite(top) else 0.0
            log_mag = math.log(abs(weighted)) + top - math.log(log_w.size)
            per_fold.append(math.copysign(math.exp(log_mag), weighted))
        else:
            per_fold.append(0.0)
    return float(np.mean(per_fold)) if per_fold else 0.0


def select_nu(scores: np.ndarray, nu_grid: np.ndarray) -> float:
    """``argmax`` with r3jax's tie rule: within ``64 eps |max|``, smallest ``nu``."""
    best = scores.max()
    return float(nu_grid[np.argmax(scores >= best - TIE_EPS * EPS * abs(best))])


def flattened(log_w, nu: float):
    """``nu log w``, exactly 0 for ``nu = 0`` (NIW never sees a weight)."""
    return np.zeros_like(log_w) if nu == 0 else nu * log_w


def iwcv_scores(p: Problem, z, log_em, log_w, log_p, returns, folds) -> np.ndarray:
    """K-fold IWCV of AIW(nu) for every ``nu`` of ``p.nu_grid`` (Sec. 3.2): ``[G]``.

    Args:
      p: the problem (grid, ``K``, normaliser, ``sigma`` floor).
      z: ``[E, b^2 + b + 2]`` rows of :func:`episode_rows` of the buffer.
      log_em: ``[E]`` ``log R'(d)``; ``log_w``: ``[E]`` log importance weights
        toward the current policy (flattened by ``nu`` inside the fits).
      log_p: ``[E]`` ``log P(d; theta_l)`` under each generating policy.
      returns: ``[E]`` untransformed returns ``R(d)``, which are scored.
      folds: ``[E]`` fold ids in ``[0, K)`` (a fold may be empty).
    """
    b = math.isqrt(z.shape[1] - 2)
    parts = []  # per fold: training rows and weights, validation rows
    for fold in range(p.folds):
        train, val = folds != fold, folds == fold
        parts.append((z[train], log_em[train], log_w[train], z[val], log_p[val]))
    val_returns = [returns[folds == fold] for fold in range(p.folds)]
    scores = np.empty(len(p.nu_grid))
    for g, nu in enumerate(p.nu_grid):
        val_log_w = []
        for z_tr, log_em_tr, log_w_tr, z_val, log_p_val in parts:
            k_fold, sigma_fold = weighted_fit(
                z_tr, log_em_tr + flattened(log_w_tr, nu), b, p.sigma_floor
            )
            val_log_w.append(log_likelihood(z_val, k_fold, sigma_fold) - log_p_val)
        scores[g] = iwcv_score(p.normalizer, val_log_w, val_returns)
    return scores


# --------------------------------------------------------------------------
# The R^3 loop


def run_trial(
    p: Problem,
    inputs: RandomInputs,
    trial: int,
    fixed_nu: float,
    choose: bool,
    score_fixed: bool = False,
) -> dict[str, np.ndarray]:
    """One R^3 run (one trial of one scenario): metrics ``[L, ...]``.

    A scenario with a fixed ``nu`` (``choose`` false) computes no IWCV
    scores, and reports NaN, as r3jax does; ``score_fixed`` scores it all the
    same (what r3jax did before it skipped that work).
    """
    m, b = p.episodes, inputs.k0.shape[1]
    grid = np.asarray(p.nu_grid)
    capacity = p.iterations * m
    z_all = np.empty((capacity, b * b + b + 2))
    returns_all = np.empty(capacity)
    log_em_all = np.empty(capacity)
    log_p_all = np.empty(capacity)
    k, sigma = inputs.k0[trial].copy(), p.init_sigma
    eval_s1, eval_noise = inputs.eval_s1[trial], inputs.eval_noise[trial]
    out = {
        name: np.empty(p.iterations)
        for name in ("expected_return", "sample_return", "nu", "ess", "sigma")
    }
    out["iwcv"] = np.empty((p.iterations, grid.size))
    out["k"] = np.empty((p.iterations, b))

    for it in range(p.iterations):
        out["expected_return"][it] = mean_return(p, k, sigma, eval_s1, eval_noise)
        out["k"][it], out["sigma"][it] = k, sigma

        obs, actions, rewards = collect(
            p, k, sigma, inputs.s1[trial, it], inputs.noise[trial, it]
        )
        new = slice(it * m, (it + 1) * m)
        z_all[new] = episode_rows(obs, actions)
        returns = rewards @ p.gamma ** np.arange(p.steps)
        returns_all[new] = returns
        em_weights = -1.0 / (
            TRANSFORM_OFFSET + np.minimum(returns, -2 * TRANSFORM_OFFSET)
        )
        log_em_all[new] = np.log(em_weights)
        log_p_all[new] = log_likelihood(z_all[new], k, sigma)
        out["sample_return"][it] = returns.mean()

        used = (it + 1) * m
        z, log_em, log_p = z_all[:used], log_em_all[:used], log_p_all[:used]
        log_w = log_likelihood(z, k, sigma) - log_p
        if choose or score_fixed:
            scores = iwcv_scores(
                p,
                z,
                log_em,
                log_w,
                log_p,
                returns_all[:used],
                inputs.folds[trial, it, :used],
            )
            nu = select_nu(scores, grid) if choose else fixed_nu
        else:  # a fixed nu needs no IWCV
            scores, nu = np.full(grid.size, np.nan), fixed_nu
        log_w_nu = flattened(log_w, nu)
        k, sigma = weighted_fit(z, log_em + log_w_nu, b, p.sigma_floor)
        w, _ = _shifted(log_w_nu)
        out["nu"][it], out["iwcv"][it] = nu, scores
        out["ess"][it] = w.sum() ** 2 / (w @ w)
    return out


def run_cell(
    p: Problem, inputs: RandomInputs, score_fixed: bool = False
) -> dict[str, np.ndarray]:
    """All scenarios and trials of a cell, shaped like r3jax's ``Metrics``.

    Returns arrays ``[S, T, L, A, ...]`` (``A = 1``) named as the fields of
    ``r3jax.learn.r3.Metrics``.
    """
    runs = [
        [
            run_trial(p, inputs, t, nu, choose, score_fixed)
            for t in range(len(inputs.k0))
        ]
        for nu, choose in p.scenarios
    ]
    return {
        name: np.stack([np.stack([r[name] for r in row]) for row in runs])[
            :, :, :, None
        ]
        for name in runs[0][0]
    }


__all__ = [
    "Problem",
    "RandomInputs",
    "prepare_inputs",
    "iwcv_scores",
    "run_cell",
    "run_trial",
]
