"""The plain-NumPy baseline (``benchmarks/numpy_r3.py``) against r3jax, in float64.

The benchmark's speed-up is only meaningful while the baseline computes what
r3jax computes. On a tiny Fig. 6 setting (2 trials, M = 5, 3 iterations, a
3-point nu grid, 16 evaluation episodes, the same random inputs replayed from
r3jax's keys) every nu choice must match and ``J(theta_L)``, the IWCV curves
and the policies must agree to 1e-8; the IWCV scorer must match r3jax's for
all three normalisers on a masked buffer with unevenly filled folds.
"""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import numpy_r3
from benchmarks.runner_cell import r3_hyperparams, r3_static
from r3jax.core.iwcv import iwcv_scores_from_stats, stratified_folds
from r3jax.core.stats import EpisodeStats
from r3jax.learn.r3 import make_r3
from r3jax.runner.cells import make_task, trial_keys
from r3jax.runner.config import load

CONFIG = load(
    Path(__file__).resolve().parent.parent / "configs" / "fig6.yaml",
    (
        "trials=2",
        "episodes=[5]",
        "iterations=3",
        "nu_grid=[0.0, 0.5, 1.0]",
        "eval_episodes=16",
    ),
)
M = 5


@pytest.fixture(scope="module")
def both():
    """``(r3jax metrics, NumPy metrics)`` of the tiny cell, float64 on both sides."""
    with jax.enable_x64(True):
        task, task_params = make_task(CONFIG)
        r3 = make_r3(r3_static(CONFIG, task, M))
        program = jax.jit(jax.vmap(jax.vmap(r3.train, (0, None)), (None, 0)))
        hp = r3_hyperparams(CONFIG, task, task_params)
        metrics = program(trial_keys(CONFIG, M), hp)[1]
        expected = {name: np.asarray(v) for name, v in metrics.arrays().items()}
        inputs = numpy_r3.prepare_inputs(CONFIG, M)
    problem = numpy_r3.Problem.from_config(CONFIG, M, task_params)
    return expected, numpy_r3.run_cell(problem, inputs)


def test_same_nu_choices(both):
    expected, actual = both
    np.testing.assert_array_equal(actual["nu"], expected["nu"])
    # The comparison is not vacuous: R^3 moves away from nu = 0 somewhere.
    r3 = CONFIG.scenarios.index("R3")
    assert np.any(actual["nu"][r3] > 0)


@pytest.mark.parametrize(
    "name", ["expected_return", "sample_return", "iwcv", "k", "sigma", "ess"]
)
def test_same_numbers(both, name):
    expected, actual = both
    assert actual[name].shape == expected[name].shape
    np.testing.assert_allclose(actual[name], expected[name], rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("normalizer", ["pooled", "stable", "ordinary"])
def test_iwcv_scores_match_r3jax(x64, normalizer):
    rng = np.random.default_rng(7)
    capacity, used, steps = 20, 10, 6
    obs = rng.normal(size=(capacity, steps, 2))
    actions = obs @ np.array([-0.4, 0.2]) + 0.3 * rng.normal(size=(capacity, steps))
    z = numpy_r3.episode_rows(obs, actions)
    returns = -rng.uniform(0.5, 2.0, size=capacity)
    log_em = np.log(-1.0 / (1e-5 + returns))
    log_p = rng.normal(size=capacity) - 5.0
    log_w = 2.0 * rng.normal(size=capacity)
    # Filled slots hold datasets 0 and 1; empty slots keep id 0, as in the
    # r3jax buffer, so the folds of dataset 0 come out uneven (some empty).
    slot = np.arange(capacity)
    ids = jnp.asarray(np.where(slot < used, slot // 5, 0), jnp.int32)
    folds = np.asarray(stratified_folds(jax.random.key(3), ids, 5))
    mask = slot < used
    assert len(set(folds[:5])) < 5  # dataset 0 is not spread over all folds
    stats = EpisodeStats(
        gram=jnp.asarray(z[:, :4].reshape(capacity, 2, 2)),
        cross=jnp.asarray(z[:, 4:6]),
        sq=jnp.asarray(z[:, 6]),
        steps=jnp.asarray(z[:, 7]),
    )
    grid = (0.0, 0.3, 0.7, 1.0)
    expected = iwcv_scores_from_stats(
        stats,
        jnp.exp(log_em),
        returns,
        log_p,
        log_w,
        jnp.asarray(folds),
        jnp.asarray(grid),
        num_folds=5,
        normalizer=normalizer,
        mask=jnp.asarray(mask),
        sigma_floor=1e-3,
    )
    problem = dataclasses.replace(
        numpy_r3.Problem.from_config(CONFIG, M, make_task(CONFIG)[1]),
        nu_grid=grid,
        normalizer=normalizer,
    )
    actual = numpy_r3.iwcv_scores(
        problem,
        z[mask],
        log_em[mask],
        log_w[mask],
        log_p[mask],
        returns[mask],
        folds[mask],
    )
    np.testing.assert_allclose(actual, np.asarray(expected), rtol=1e-9)
