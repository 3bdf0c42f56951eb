"""``kind: one_step``: one AIW update from one dataset (the protocol of Figs. 4-5).

Sec. 3.3: the target ``theta_L = (k_L, sigma_L)`` is fixed; ``D^{L-1}`` holds
``M`` episodes of ``theta_{L-1} = (k_L - beta, sigma_L)``, ``beta ~ U[0,
perturbation]^b``; AIW(nu) is fitted from it for every ``nu`` on the grid, and
each fit's true ``J`` is estimated by Monte Carlo under common random numbers,
beside its K-fold IWCV estimate (all three normalisers). NIW (``nu = 0``), IW
(``nu = 1``) and AIW+IWCV (``nu`` chosen by IWCV) are read off the same
arrays for every ``M`` (Fig. 5).

Per cell the arrays are ``[P, T, G]`` (sweep points, trials, ``nu`` grid;
no ``P`` axis without a sweep): ``true_return``, ``iwcv_<normalizer>``; and
``[P, T]``: ``nu_iwcv`` and ``clamped`` (the share of the dataset's returns
that Eq. (9) clamped; 0 under ``return_transform: exp``), with ``beta: [P, T,
b]``. The EM weights are ``return_transform``'s, over the ``M`` episodes.
"""

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from r3jax.core.aiw import fit_from_stats
from r3jax.core.iwcv import (
    NORMALIZERS,
    iwcv_scores_from_stats,
    select_nu,
    stratified_folds,
)
from r3jax.core.policy import GaussianPolicy, linear_features
from r3jax.core.returns import clamped, score_reference, update_em_weights
from r3jax.core.stats import trajectory_log_likelihood
from r3jax.learn.loop import record_dataset
from r3jax.learn.rollout import expected_return
from r3jax.runner import memory as estimate
from r3jax.runner.cells import (
    Cell,
    CellResult,
    cell_name,
    over_points,
    sharded_trial_keys,
    stack,
    with_key_data,
)
from r3jax.runner.config import BaseConfig, ConfigError, positive
from r3jax.runner.parallel import place, to_host


@dataclass(frozen=True)
class OneStepConfig(BaseConfig):
    """``kind: one_step`` (Figs. 4 and 5): AIW(nu) fitted once, from
    ``D^{L-1}`` alone (Sec. 3.3). Needs a task with one subsystem.

    Attributes:
      target_k: gains ``k_L`` of the fixed target policy ``theta_L`` (one per
        feature of the task's state).
      target_sigma: its ``sigma_L`` (shared by ``theta_{L-1}``).
      perturbation: ``k_{L-1} = k_L - beta`` with ``beta ~ U[0, perturbation]``
        elementwise.
    """

    target_k: tuple[float, ...] = (0.5, 0.5)
    target_sigma: float = 0.2
    perturbation: float = 0.2


CONFIG = OneStepConfig
#: The keys a sweep may vary in one program (besides ``task_params.<name>``).
TRACED = ("target_k", "target_sigma", "perturbation", "gamma", "sigma_floor")


def config_class(raw: dict, source: str) -> type:
    return OneStepConfig


def traced_keys(config) -> tuple[str, ...]:
    return TRACED


def validate(config: OneStepConfig, fail, directory) -> None:
    positive(config, "target_sigma", fail)
    if config.perturbation < 0:
        fail("perturbation", f"must be non-negative, got {config.perturbation}")


def code(config, directory) -> tuple:
    """No user code beyond the task."""
    return ()


def labels(config) -> dict[str, list]:
    return {}


#: No iterations: no ``metrics.jsonl``, and ``--tensorboard`` is refused.
metric_rows = None


def memory(config, task, num_points: int, episodes: int) -> dict[str, float]:
    """One dataset of ``M`` recorded episodes; the evaluation accumulates each
    of the ``G x E`` episodes' return on the fly; IWCV holds ``[G, M, K]``
    one-hot folds and the held-out fits
    (:func:`r3jax.learn.family.held_out_fit_bytes`)."""
    runs = num_points * config.trials
    a, d = task.num_subsystems, task.obs_dim
    n, m, e = config.steps, episodes, config.eval_episodes
    grid, folds, float_bytes = len(config.nu_grid), config.folds, estimate.FLOAT
    state = estimate.state_bytes(task)
    parts = {
        "eval_episodes": runs * grid * e * (state + 2 * a * float_bytes),
        "steps": runs * m * n * a * (d + 3) * float_bytes,
        "episodes": runs * m * state,
        "folds": estimate.held_out_fit_bytes(config, task, runs),
    }
    size = runs * grid * folds * m * float_bytes
    estimate.split_by_folds(parts, size, folds, m, "episodes")
    return parts


class OneStepParams(NamedTuple):
    """The traced numbers of one sweep point."""

    target_k: jax.Array  # [b]
    target_sigma: jax.Array  # []
    perturbation: jax.Array  # []
    gamma: jax.Array  # []
    sigma_floor: jax.Array  # []
    task_params: Any


def check(config: OneStepConfig, task, source: str) -> None:
    """What this kind needs of the task: one subsystem, ``b`` target gains."""
    if task.num_subsystems != 1:
        raise ConfigError(
            source,
            "task",
            f"kind one_step needs a task with one subsystem; {config.task} has "
            f"{task.num_subsystems}",
        )
    if len(config.target_k) != task.obs_dim:
        raise ConfigError(
            source,
            "target_k",
            f"must hold {task.obs_dim} gains (one per feature), got "
            f"{list(config.target_k)}",
        )


def point_params(point) -> OneStepParams:
    config = point.config
    return OneStepParams(
        target_k=jnp.asarray(config.target_k),
        target_sigma=jnp.asarray(config.target_sigma),
        perturbation=jnp.asarray(config.perturbation),
        gamma=jnp.asarray(config.gamma),
        sigma_floor=jnp.asarray(config.sigma_floor),
        task_params=point.task_params,
    )


def make_trial(config: OneStepConfig, task, episodes: int):
    """``trial(key, params) -> dict`` of one Fig. 4 trial (one subsystem)."""
    features = linear_features
    nu_grid = jnp.asarray(config.nu_grid)

    def trial(key, p: OneStepParams):
        key_beta, key_dataset, key_folds, key_eval = jax.random.split(key, 4)
        target = GaussianPolicy(k=p.target_k[None, :], sigma=p.target_sigma[None])
        beta = jax.random.uniform(key_beta, target.k.shape, maxval=p.perturbation)
        behaviour = target._replace(k=target.k - beta)
        data = record_dataset(
            key_dataset,
            task,
            p.task_params,
            behaviour,
            features,
            episodes,
            config.steps,
            p.gamma,
        )
        # One subsystem: drop the subsystem axis.
        stats = jax.tree.map(lambda x: x[:, 0], data.stats)
        returns, mask = data.returns[:, 0], data.mask
        transform = config.return_transform
        em_weights = update_em_weights(transform, returns, mask, data.em_weights[:, 0])
        log_p_behaviour = data.log_p_behaviour[:, 0]
        log_w = (
            trajectory_log_likelihood(stats, target.k[0], target.sigma[0])
            - log_p_behaviour
        )

        def fit(nu):
            return fit_from_stats(stats, em_weights, log_w, nu, None, p.sigma_floor)

        k, sigma = jax.vmap(fit)(nu_grid)  # [G, b], [G]

        def true_return(k, sigma):
            policy = GaussianPolicy(k[None], sigma[None])
            return expected_return(
                key_eval,
                task,
                p.task_params,
                policy,
                features,
                config.eval_episodes,
                config.steps,
                p.gamma,
            )[0]

        out = {"true_return": jax.vmap(true_return)(k, sigma), "beta": beta[0]}
        folds = stratified_folds(
            key_folds, jnp.zeros(episodes, jnp.int32), config.folds
        )
        for normalizer in NORMALIZERS:
            # Scored less a constant that the choice ignores (D23), reported
            # plus it.
            offset = score_reference(transform, normalizer, returns, mask)
            scores = iwcv_scores_from_stats(
                stats,
                em_weights,
                returns - offset if transform == "exp" else returns,
                log_p_behaviour,
                log_w,
                folds,
                nu_grid,
                num_folds=config.folds,
                normalizer=normalizer,
                sigma_floor=p.sigma_floor,
            )
            if normalizer == config.normalizer:
                out["nu_iwcv"] = select_nu(scores, nu_grid)
            out[f"iwcv_{normalizer}"] = (
                scores + offset if transform == "exp" else scores
            )
        share = jnp.mean(clamped(returns).astype(returns.dtype))
        out["clamped"] = share if transform == "paper" else jnp.zeros_like(share)
        return out

    return trial


def run_cell(config, task, cell: Cell) -> CellResult:
    """Every point and trial of one ``M`` in one compiled program."""
    points, episodes, mesh = cell.points, cell.episodes, cell.mesh
    swept = bool(config.sweep)
    params = (
        stack([point_params(p) for p in points]) if swept else point_params(points[0])
    )
    trial = make_trial(config, task, episodes)
    program = over_points(jax.vmap(trial, (0, None)), swept, (None, 0))
    label = (
        f"{config.experiment} {cell_name(episodes)} ({len(points)} point(s) x "
        f"{config.trials} trials)"
    )
    args = (sharded_trial_keys(config, episodes, mesh), place(params, mesh, None))
    out, _, compile_s, run_s = cell.timed_call(
        with_key_data(program), args, label, cell.identity(config, "one-step")
    )
    trial_axis = 1 if swept else 0
    arrays = {
        k: np.take(v, np.arange(config.trials), axis=trial_axis)
        for k, v in to_host(out).items()
    }
    return CellResult(arrays, compile_s, run_s)


from r3jax.runner.kinds.one_step.report import (  # noqa: E402  (after the program)
    CLAMPED_AXES,
    ESTIMATORS,
    METADATA,
    SWEEP_KEYS,
    TABLE_HEADER,
    csv_rows,
    estimator_returns,
    heat_maps,
    metadata,
    panels,
    summarise_point,
    sweep_panels,
    sweep_summary,
    table_rows,
    watched,
)

__all__ = [
    "CLAMPED_AXES",
    "CONFIG",
    "ESTIMATORS",
    "METADATA",
    "SWEEP_KEYS",
    "TABLE_HEADER",
    "OneStepConfig",
    "check",
    "code",
    "config_class",
    "csv_rows",
    "estimator_returns",
    "heat_maps",
    "labels",
    "memory",
    "metadata",
    "metric_rows",
    "panels",
    "run_cell",
    "summarise_point",
    "sweep_panels",
    "sweep_summary",
    "table_rows",
    "traced_keys",
    "validate",
    "watched",
]
