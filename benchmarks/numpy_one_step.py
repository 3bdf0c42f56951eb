"""A plain-NumPy (float64) baseline of the program r3jax runs for ``kind: one_step``.

``python benchmarks/numpy_one_step.py configs/fig5.yaml [--set KEY=VALUE ...]
[--compare RUN_DIR]`` computes, for every sweep point and every ``M`` of a
one-step plate config (Figs. 4-5, :mod:`r3jax.runner.kinds.one_step`), what
r3jax's cell computes, one cell after another, vectorised with NumPy over
trials, the ``nu`` grid, folds and episodes. Per trial (Sec. 3.3):

1. the behaviour policy ``theta_{L-1} = (k_L - beta, sigma_L)``, ``beta ~
   U[0, perturbation]^b``, collects ``D^{L-1}``: ``M`` recorded episodes of
   ``N`` steps (``numpy_r3.collect``), their sufficient statistics ``Z [M,
   b^2 + b + 2]`` (``numpy_r3.episode_rows``), returns ``R(d)``, Eq. (9)'s
   ``R'(d) = -1 / (1e-5 + min(R(d), -2e-5))``, ``log P(d; theta_{L-1})`` and
   ``log w(d) = log P(d; theta_L) - log P(d; theta_{L-1})``;
2. AIW(nu) for every ``nu`` of the grid, ``c_d = R'(d) w(d)^nu`` formed in
   log space (Eq. (7), ``r3jax.core.aiw``'s ridge and ``sigma`` floor);
3. each fit's true ``J``: ``eval_episodes`` Monte Carlo episodes, the same
   starts and noise for every fit (common random numbers), returns summed on
   the fly (``numpy_r3.episode_returns``);
4. K-fold IWCV of AIW(nu) over the grid: per ``nu`` and fold, Eq. (7) fitted
   on the other folds, the validation episodes' log-weights ``log P(d;
   theta_k(nu)) - log P(d; theta_{L-1})``, scored with the ``stable``,
   ``ordinary`` and ``pooled`` normalisers (docs/design.md, D1-D3), and
   ``nu_iwcv`` by r3jax's tie rule (D12) on the config's normaliser.

The random inputs are r3jax's own draws (:func:`prepare_inputs`, JAX: the
kind's key chain, untimed), so both programs see the same ``beta``, starts,
noise and fold ids; call it in the x64 mode of the r3jax run compared (the
draws depend on the dtype). Prints one JSON line: the points and
``numpy_seconds``, the NumPy compute alone (:func:`run_cell`, summed over the
cells), as ``numpy_sweep.py`` does. With ``--compare RUN_DIR`` (an ``r3jax
run`` of the same config and ``--set``) the line also holds, per cell, the
largest absolute and relative difference of every float array from
``RUN_DIR/arrays.npz`` and how many trials chose the same ``nu``.
"""

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import numpy_r3, runner_cell  # noqa: E402
from benchmarks.numpy_r3 import (  # noqa: E402
    EPS,
    LOG_2PI,
    NORMALIZERS,
    RIDGE_EPS,
    TINY,
    TRANSFORM_OFFSET,
)
from r3jax.runner.config import load  # noqa: E402

#: The plate's constants, read from the point's task parameters.
PLATE_CONSTANTS = ("friction", "mass", "gravity", "dt", "action_limit", "action_cost")
#: Evaluation episodes per NumPy batch (whole trials of about this many): a
#: step's arrays then stay in cache. Batches of 8,192 ran a Fig. 5 cell's
#: 220,000 evaluation episodes 1.6x faster than one batch of all of them (best
#: of 3 on a busy 2-core host).
EVAL_BATCH_ROWS = 8192


@dataclass(frozen=True)
class Problem:
    """Everything one one-step cell needs besides its random inputs."""

    episodes: int  # M
    steps: int  # N
    folds: int  # K
    eval_episodes: int  # E
    normalizer: str  # the one that chooses nu_iwcv
    nu_grid: tuple[float, ...]  # [G]
    target_k: tuple[float, ...]  # k_L [b]
    target_sigma: float  # sigma_L, shared by theta_{L-1}
    sigma_floor: float
    # What numpy_r3.collect and numpy_r3.episode_returns read, under the same
    # names: the plate's constants (r3jax.tasks.plate.PlateParams) and gamma.
    plate: SimpleNamespace

    @classmethod
    def from_config(cls, config: Any, episodes: int, task_params: Any) -> "Problem":
        """From a ``OneStepConfig`` (plate task), one ``M`` and its task params."""
        if config.task != "plate":
            raise ValueError(f"the NumPy baseline covers the plate, not {config.task}")
        if config.return_transform != "paper":
            raise ValueError("the NumPy baseline covers return_transform: paper")
        plate = {name: float(getattr(task_params, name)) for name in PLATE_CONSTANTS}
        state_cost = tuple(float(q) for q in np.asarray(task_params.state_cost))
        return cls(
            episodes=episodes,
            steps=config.steps,
            folds=config.folds,
            eval_episodes=config.eval_episodes,
            normalizer=config.normalizer,
            nu_grid=tuple(float(nu) for nu in config.nu_grid),
            target_k=tuple(float(k) for k in config.target_k),
            target_sigma=float(config.target_sigma),
            sigma_floor=float(config.sigma_floor),
            plate=SimpleNamespace(
                **plate, state_cost=state_cost, gamma=float(config.gamma)
            ),
        )


class RandomInputs(NamedTuple):
    """Every random number of one cell, as r3jax draws it (``T`` trials)."""

    beta: np.ndarray  # [T, b] perturbation of the behaviour gains
    s1: np.ndarray  # [T, M, d] initial states of D^{L-1}'s episodes
    noise: np.ndarray  # [T, M, N] their standard normal action noise
    eval_s1: np.ndarray  # [T, E, d] initial states of the evaluation episodes
    eval_noise: np.ndarray  # [T, E, N] their action noise
    folds: np.ndarray  # [T, M] fold ids in [0, K)


# --------------------------------------------------------------------------
# Shared randomness (JAX; not part of the timed baseline)


def prepare_inputs(config: Any, point: Any, task: Any, episodes: int) -> RandomInputs:
    """Replay the random draws of ``kind: one_step``'s trial for one cell.

    Per trial key (``r3jax.runner.cells.trial_keys``): ``key_beta,
    key_dataset, key_folds, key_eval = split(key, 4)``; ``beta =
    uniform(key_beta, [1, b], maxval=perturbation)``; episode ``m`` of the
    dataset starts from ``split(key_dataset, M)[m]`` and evaluation episode
    ``e`` from ``split(key_eval, E)[e]``, each through r3jax's own
    ``episode_start`` (``task.reset`` and the ``[N, A]`` noise); the folds are
    ``stratified_folds(key_folds, zeros(M), K)``.

    Returns:
      :class:`RandomInputs` cast to float64 (fold ids int64), drawn in the
      dtype of the current ``jax_enable_x64`` mode.
    """
    import jax
    import jax.numpy as jnp

    from r3jax.core.iwcv import stratified_folds
    from r3jax.learn.rollout import episode_start
    from r3jax.runner.cells import trial_keys
    from r3jax.runner.kinds.one_step import point_params

    if task.num_subsystems != 1:
        raise ValueError("the NumPy baseline covers one subsystem (the plate)")
    params = point_params(point)
    steps, dtype = config.steps, params.target_sigma.dtype

    def starts(key, count):
        def one(key):
            state, noise = episode_start(key, task, params.task_params, steps, dtype)
            return state.obs[0], noise[:, 0]

        return jax.vmap(one)(jax.random.split(key, count))

    def trial(key):
        key_beta, key_dataset, key_folds, key_eval = jax.random.split(key, 4)
        shape = (1, params.target_k.shape[0])
        beta = jax.random.uniform(key_beta, shape, maxval=params.perturbation)[0]
        s1, noise = starts(key_dataset, episodes)
        eval_s1, eval_noise = starts(key_eval, config.eval_episodes)
        dataset_ids = jnp.zeros(episodes, jnp.int32)
        folds = stratified_folds(key_folds, dataset_ids, config.folds)
        return beta, s1, noise, eval_s1, eval_noise, folds

    drawn = jax.jit(jax.vmap(trial))(trial_keys(config, episodes))
    *floats, folds = (np.asarray(x) for x in drawn)
    return RandomInputs(*(x.astype(np.float64) for x in floats), folds.astype(np.int64))


# --------------------------------------------------------------------------
# Eq. (7) and the policy's likelihood, batched over any leading axes


def rss_coefficients(k: np.ndarray) -> np.ndarray:
    """``v [..., b^2 + b + 2]`` with ``Z_d . v = sq_d - 2 k.cross_d + k^T gram_d k``
    (``numpy_r3.rss_coef`` for gains ``k [..., b]``)."""
    lead = k.shape[:-1]
    outer = (k[..., :, None] * k[..., None, :]).reshape(*lead, -1)
    return np.concatenate(
        [outer, -2.0 * k, np.ones((*lead, 1)), np.zeros((*lead, 1))], axis=-1
    )


def log_likelihoods(z: np.ndarray, k: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """``log prod_n pi(a_n | s_n; k, sigma)`` of rows ``z [..., F]`` under
    ``k [..., b]``, ``sigma [...]`` (all broadcast): ``[...]``."""
    rss = np.maximum(np.sum(z * rss_coefficients(k), axis=-1), 0.0)
    return -z[..., -1] * (np.log(sigma) + 0.5 * LOG_2PI) - rss / (2.0 * sigma**2)


def solve_sums(sums: np.ndarray, b: int, sigma_floor: float):
    """Eq. (7) from weighted sums ``c @ Z``, ``sums [..., F]``: ``k [..., b]``,
    ``sigma [...]`` (``numpy_r3.solve``'s ridge and floor, batched)."""
    lead = sums.shape[:-1]
    gram = sums[..., : b * b].reshape(*lead, b, b)
    cross, sq, steps = sums[..., b * b : b * b + b], sums[..., -2], sums[..., -1]
    damping = RIDGE_EPS * EPS * np.trace(gram, axis1=-2, axis2=-1) / b + TINY
    ridged = gram + damping[..., None, None] * np.eye(b)
    k = np.linalg.solve(ridged, cross[..., None])[..., 0]
    rss = (
        sq - 2.0 * np.sum(k * cross, axis=-1) + np.einsum("...i,...ij,...j", k, gram, k)
    )
    used = steps > 0
    variance = np.where(used, np.maximum(rss, 0.0) / np.where(used, steps, 1.0), 0.0)
    return k, np.maximum(np.sqrt(variance), sigma_floor)


def weighted_fits(z: np.ndarray, log_c: np.ndarray, sigma_floor: float):
    """AIW fits of every row of weights ``log_c [T, ..., M]`` (``-inf``: left
    out) on the episodes ``z [T, M, F]``: ``c = exp(log c - max log c)``."""
    c, _ = shifted_weights(log_c)
    b = math.isqrt(z.shape[-1] - 2)
    return solve_sums(np.einsum("t...m,tmf->t...f", c, z), b, sigma_floor)


def shifted_weights(log_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``exp(log w - top)`` and ``top``, the largest finite ``log w`` of the
    last axis (0 where there is none: the weights are then all 0)."""
    top = np.max(log_w, axis=-1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    return np.exp(log_w - top), top[..., 0]


# --------------------------------------------------------------------------
# One cell


def iwcv_scores(p: Problem, z, log_c, log_p, returns, folds) -> dict[str, np.ndarray]:
    """K-fold IWCV of AIW(nu), every normaliser: ``{name: [T, G]}``.

    Args:
      p: the problem (``K``, ``sigma`` floor).
      z: ``[T, M, F]`` episode rows; ``log_p``: ``[T, M]`` ``log P(d;
        theta_{L-1})``; ``returns``: ``[T, M]`` the scored ``R(d)``.
      log_c: ``[T, G, M]`` the fits' log weights ``log R'(d) + nu log w(d)``.
      folds: ``[T, M]`` fold ids.
    """
    in_fold = folds[:, None, :] == np.arange(p.folds)[None, :, None]  # [T, K, M]
    train = np.where(in_fold[:, None], -np.inf, log_c[:, :, None, :])  # [T, G, K, M]
    k_fold, sigma_fold = weighted_fits(z, train, p.sigma_floor)  # [T, G, K, (b)]
    # Every episode validated by the fit that did not see it.
    own = folds[:, None, :]
    k_own = np.take_along_axis(k_fold, own[..., None], axis=2)  # [T, G, M, b]
    sigma_own = np.take_along_axis(sigma_fold, own, axis=2)  # [T, G, M]
    log_v = log_likelihoods(z[:, None], k_own, sigma_own) - log_p[:, None]
    w, _ = shifted_weights(log_v)
    scored = returns[:, None, :]
    pooled_total = np.sum(w, axis=-1)
    pooled = np.sum(w * scored, axis=-1) / np.where(pooled_total > 0, pooled_total, 1)
    # Per fold: sums of R w and of w, each scaled by the fold's own max weight.
    w_fold, top_fold = shifted_weights(
        np.where(in_fold[:, None], log_v[:, :, None], -np.inf)
    )
    weighted = np.sum(w_fold * scored[:, :, None], axis=-1)  # [T, G, K]
    total = np.sum(w_fold, axis=-1)
    count = np.sum(in_fold, axis=-1)[:, None, :]  # [T, 1, K]
    stable = weighted / np.where(total > 0, total, 1.0)
    nonzero = weighted != 0
    log_magnitude = np.log(np.where(nonzero, np.abs(weighted), 1.0)) + top_fold
    ordinary = np.where(
        nonzero,
        np.sign(weighted) * np.exp(log_magnitude - np.log(np.maximum(count, 1))),
        0.0,
    )

    def fold_mean(per_fold, used):
        n = np.sum(used, axis=-1)
        mean = np.sum(np.where(used, per_fold, 0.0), axis=-1) / np.maximum(n, 1)
        return np.where(n > 0, mean, 0.0)

    return {
        "stable": fold_mean(stable, total > 0),
        "ordinary": fold_mean(ordinary, np.broadcast_to(count > 0, ordinary.shape)),
        "pooled": np.where(pooled_total > 0, pooled, 0.0),
    }


def dataset(p: Problem, inputs: RandomInputs, behaviour_k: np.ndarray):
    """``D^{L-1}`` of every trial, collected with gains ``behaviour_k [T, b]``
    and ``sigma_L``: rows ``z [T, M, F]`` and returns ``R(d) [T, M]``."""
    trials, m = inputs.noise.shape[:2]
    obs, actions, rewards = numpy_r3.collect(
        p.plate,
        np.repeat(behaviour_k, m, axis=0).T,  # [b, T M]: each episode's gains
        p.target_sigma,
        inputs.s1.reshape(trials * m, -1),
        inputs.noise.reshape(trials * m, -1),
    )
    z = numpy_r3.episode_rows(obs, actions).reshape(trials, m, -1)
    returns = rewards @ p.plate.gamma ** np.arange(p.steps)
    return z, returns.reshape(trials, m)


def true_returns(p: Problem, inputs: RandomInputs, k: np.ndarray, sigma: np.ndarray):
    """Monte Carlo ``J`` of the fits ``k [T, G, b]``, ``sigma [T, G]``: ``[T,
    G]``. A trial's ``G`` fits share its ``E`` starts and noise (common random
    numbers); the ``G E`` episodes of whole trials run as one batch of about
    :data:`EVAL_BATCH_ROWS` rows."""
    trials, grid = sigma.shape
    e, b, d = p.eval_episodes, k.shape[-1], inputs.eval_s1.shape[-1]
    per_batch = max(1, EVAL_BATCH_ROWS // (grid * e))
    out = np.empty((trials, grid))
    for first in range(0, trials, per_batch):
        part = slice(first, first + per_batch)
        rows = (*sigma[part].shape, e)  # [T', G, E]
        returns = numpy_r3.episode_returns(
            p.plate,
            np.broadcast_to(k[part, :, None, :], (*rows, b)).reshape(-1, b).T,
            np.broadcast_to(sigma[part, :, None], rows).reshape(-1, 1),
            np.broadcast_to(inputs.eval_s1[part, None], (*rows, d)).reshape(-1, d),
            np.broadcast_to(inputs.eval_noise[part, None], (*rows, p.steps)).reshape(
                -1, p.steps
            ),
        )
        out[part] = returns.reshape(rows).mean(axis=-1)
    return out


def run_cell(p: Problem, inputs: RandomInputs) -> dict[str, np.ndarray]:
    """Every trial of one cell, named and shaped as r3jax's arrays: ``[T,
    G]`` ``true_return`` and ``iwcv_<normalizer>``, ``[T]`` ``nu_iwcv`` and
    ``clamped``, ``[T, b]`` ``beta``."""
    grid = np.asarray(p.nu_grid)
    target_k, sigma = np.asarray(p.target_k), p.target_sigma
    behaviour_k = target_k - inputs.beta  # [T, b]
    z, returns = dataset(p, inputs, behaviour_k)
    em_weights = -1.0 / (TRANSFORM_OFFSET + np.minimum(returns, -2 * TRANSFORM_OFFSET))
    log_p = log_likelihoods(z, behaviour_k[:, None, :], sigma)
    log_w = log_likelihoods(z, target_k, sigma) - log_p
    # nu log w, exactly 0 at nu = 0 (NIW never sees a weight).
    flattened = np.where(grid[:, None] == 0, 0.0, grid[:, None] * log_w[:, None, :])
    log_c = np.log(em_weights)[:, None, :] + flattened  # [T, G, M]
    k_fit, sigma_fit = weighted_fits(z, log_c, p.sigma_floor)  # [T, G, (b)]
    true_return = true_returns(p, inputs, k_fit, sigma_fit)

    scores = iwcv_scores(p, z, log_c, log_p, returns, inputs.folds)
    out = {"true_return": true_return, "beta": inputs.beta}
    out["nu_iwcv"] = np.array(
        [numpy_r3.select_nu(s, grid) for s in scores[p.normalizer]]
    )
    for normalizer in NORMALIZERS:
        out[f"iwcv_{normalizer}"] = scores[normalizer]
    out["clamped"] = np.mean(returns > -2 * TRANSFORM_OFFSET, axis=-1)
    return out


def agreement(ours: dict, arrays: Any, cell: str) -> dict:
    """Largest differences of ``ours`` from r3jax's arrays of ``cell``."""
    out = {}
    for key, value in ours.items():
        theirs = np.asarray(arrays[f"{cell}/{key}"])
        if key == "nu_iwcv":  # grid values, compared in r3jax's dtype
            out["nu_equal"] = int(np.sum(theirs == value.astype(theirs.dtype)))
            out["trials"] = int(value.size)
            continue
        theirs = theirs.astype(np.float64)
        gap = np.abs(theirs - value)
        out[key] = {
            "max_abs": float(gap.max()),
            "max_rel": float(np.max(gap / np.maximum(np.abs(value), TINY))),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("config")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--compare", metavar="RUN_DIR", help="an r3jax run to check")
    args = parser.parse_args()
    config = load(args.config, tuple(args.set))
    parts = runner_cell.setup(config, args.config)
    numpy_seconds, cells = 0.0, {}
    for m in config.episodes:
        per_point = []
        for point in parts.points:
            problem = Problem.from_config(point.config, m, point.task_params)
            inputs = prepare_inputs(point.config, point, parts.task, m)
            start = time.perf_counter()
            per_point.append(run_cell(problem, inputs))
            numpy_seconds += time.perf_counter() - start
        cells[m] = per_point
    line = {"points": len(parts.points), "numpy_seconds": numpy_seconds}
    if args.compare:
        arrays = np.load(Path(args.compare) / "arrays.npz")
        line["agreement"] = {}
        for m, per_point in cells.items():
            ours = per_point[0]
            if config.sweep:
                ours = {key: np.stack([p[key] for p in per_point]) for key in ours}
            line["agreement"][f"M{m}"] = agreement(ours, arrays, f"M{m}")
    print(json.dumps(line))


if __name__ == "__main__":
    main()
