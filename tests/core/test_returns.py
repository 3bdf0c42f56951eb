"""The return transforms: ``exp`` against a float64 transcription, and a task
shifted by a constant that learns identically under it."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3jax.core.returns import (
    EXP_SCALE,
    clamped,
    exp_beta,
    exp_transform,
    score_reference,
    transform_returns,
    update_em_weights,
)
from r3jax.learn.r3 import R3Config, hyperparams, make_train
from r3jax.runner.cells import stack
from r3jax.tasks.plate import Plate
from tests import reference
from tests.conftest import random_problem


def exp_transform_64(returns, mask):
    """``exp(beta (R - max R))``, ``beta = c / std(R)`` over the masked
    returns (population std), 0 where masked out: float64, one by one."""
    used = [float(r) for r, m in zip(returns, mask, strict=True) if m]
    if len(used) < 2 or max(used) == min(used):
        beta = 0.0
    else:
        mean = sum(used) / len(used)
        std = (sum((r - mean) ** 2 for r in used) / len(used)) ** 0.5
        beta = EXP_SCALE / std
    top = max(used, default=0.0)
    pairs = zip(returns, mask, strict=True)
    weights = [np.exp(beta * (r - top)) if m else 0.0 for r, m in pairs]
    return beta, np.array(weights)


CASES = {
    "costs": (-np.random.default_rng(0).uniform(0.5, 3.0, 12), None),
    "rewards": (np.random.default_rng(1).uniform(10.0, 40.0, 12), None),
    "mixed sign, masked": (
        np.random.default_rng(2).normal(0.0, 5.0, 12),
        np.arange(12) % 3 != 0,
    ),
    "all equal": (np.full(6, 7.0), None),
    "one masked in": (np.array([3.0, -1.0, 2.0]), np.array([False, True, False])),
    "none masked in": (np.array([3.0, -1.0]), np.array([False, False])),
}


@pytest.mark.parametrize("case", CASES)
def test_exp_transform_matches_the_float64_transcription(case):
    returns, mask = CASES[case]
    mask = np.ones(len(returns), bool) if mask is None else mask
    beta, weights = exp_transform_64(returns, mask)
    r, m = jnp.asarray(returns, jnp.float32), jnp.asarray(mask)
    np.testing.assert_allclose(float(exp_beta(r, m)), beta, rtol=1e-5)
    got = np.asarray(exp_transform(r, m))
    np.testing.assert_allclose(got, weights, rtol=2e-5, atol=1e-30)
    if mask.any():  # the best fitted episode weighs 1, every other at most 1
        assert got[mask].max() == 1.0 and np.all(got[~mask] == 0.0)


def test_exp_weights_ignore_a_shift_and_batch_over_leading_axes():
    returns = -np.random.default_rng(3).uniform(0.5, 3.0, (2, 10))
    mask = np.arange(10) < 8
    shifted = np.asarray(exp_transform(jnp.asarray(returns + 300.0), mask))
    plain = np.asarray(exp_transform(jnp.asarray(returns), mask))
    np.testing.assert_allclose(shifted, plain, rtol=2e-3)
    for row in range(2):
        np.testing.assert_allclose(
            plain[row], exp_transform_64(returns[row], mask)[1], rtol=2e-5
        )


def test_paper_keeps_the_collected_weights_and_reports_the_clamp():
    returns = jnp.array([-3.0, -0.1, -2e-5, -1e-5, 0.0, 5.0])
    collected = transform_returns(returns)
    mask = jnp.ones(6, bool)
    assert update_em_weights("paper", returns, mask, collected) is collected
    np.testing.assert_array_equal(clamped(returns), [0, 0, 0, 1, 1, 1])
    with pytest.raises(ValueError, match="return_transform"):
        update_em_weights("linear", returns, mask, collected)


def test_score_reference_is_the_largest_return_only_where_it_cancels():
    returns, mask = jnp.array([-1.0, 4.0, 2.0]), jnp.array([True, False, True])
    for normalizer in ("stable", "pooled"):
        assert float(score_reference("exp", normalizer, returns, mask)) == 2.0
        assert float(score_reference("paper", normalizer, returns, mask)) == 0.0
    assert float(score_reference("exp", "ordinary", returns, mask)) == 0.0


@pytest.mark.parametrize("normalizer", ["stable", "ordinary", "pooled"])
def test_a_shift_moves_the_self_normalised_iwcv_scores_by_itself(normalizer):
    """docs/design.md, D23: ``stable`` and ``pooled`` scores of ``R + c`` are
    those of ``R`` plus ``c``, so their choice of ``nu`` ignores a shift;
    ``ordinary``'s move by ``c`` times each candidate's mean weight."""
    p = random_problem(4, num_episodes=10, spread=0.5)
    grid, folds, shift = np.linspace(0, 1, 5), np.arange(10) % 5, 50.0

    def scores(returns):
        return reference.iwcv_scores(
            p["phi"],
            p["actions"],
            p["returns_fit"],
            returns,
            p["log_p_behaviour"],
            p["log_w"],
            folds,
            grid,
            5,
            normalizer,
        )

    moved = scores(p["returns_eval"] + shift) - scores(p["returns_eval"])
    if normalizer == "ordinary":
        assert np.ptp(moved) > 1e-3
    else:
        np.testing.assert_allclose(moved, shift, rtol=1e-12)


class ShiftedParams(NamedTuple):
    plate: tuple
    shift: jax.Array  # added to every reward


class ShiftedPlate:
    """The plate with a constant added to every reward (a task parameter)."""

    num_subsystems, obs_dim = 1, 2
    plate = Plate()

    def __hash__(self):
        return hash(type(self))

    def __eq__(self, other):
        return type(self) is type(other)

    def default_params(self):
        return ShiftedParams(self.plate.default_params(), jnp.asarray(0.0))

    def reset(self, key, params):
        return self.plate.reset(key, params.plate)

    def step(self, state, action, params):
        after = self.plate.step(state, action, params.plate)
        return after._replace(reward=after.reward + params.shift)


#: Without IWCV's scoring of ``R - max R`` a shift of 100 changes R3's choices.
SHIFTS = (0.0, 100.0)
#: R3 (nu by IWCV), NIW, IW, RWR (no reuse) and RWR-best.
MODES = (
    dict(select_nu=True),
    dict(nu=0.0),
    dict(nu=1.0),
    dict(reuse=False),
    dict(best_n=6),
)


@pytest.fixture(scope="module")
def shifted_runs():
    """Every mode at both shifts, under ``exp``, one program: metrics
    ``[shift, mode, T, L, ...]``."""
    task = ShiftedPlate()
    config = R3Config(
        task=task,
        iterations=4,
        episodes=5,
        steps=8,
        eval_episodes=8,
        return_transform="exp",
    )
    hp = stack(
        [
            hyperparams(
                task,
                task_params=task.default_params()._replace(shift=jnp.asarray(shift)),
                nu_grid=np.linspace(0.0, 1.0, 6),
                **mode,
            )
            for shift in SHIFTS
            for mode in MODES
        ]
    )
    train = jax.vmap(jax.vmap(make_train(config), (0, None)), (None, 0))
    keys = jax.random.split(jax.random.key(7), 3)
    _, metrics = jax.jit(train)(keys, hp)
    shape = (len(SHIFTS), len(MODES))
    return config, jax.tree.map(
        lambda x: np.asarray(x).reshape(shape + x.shape[1:]), metrics
    )


def test_a_shifted_task_learns_identically_under_exp(shifted_runs):
    config, metrics = shifted_runs
    shift = SHIFTS[1] * sum(0.95**n for n in range(config.steps))
    plain, shifted = (jax.tree.map(lambda x, s=s: x[s], metrics) for s in (0, 1))
    # The same nu at every update (R3 chooses it; the others fix it).
    np.testing.assert_array_equal(shifted.info.nu, plain.info.nu)
    assert len(np.unique(plain.info.nu[0])) > 1  # R3 did choose
    np.testing.assert_allclose(shifted.k, plain.k, rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(shifted.sigma, plain.sigma, rtol=2e-3)
    np.testing.assert_allclose(
        shifted.expected_return, plain.expected_return + shift, atol=2e-3
    )
    # IWCV's curves are reported as scores of the returns themselves.
    chosen = plain.info.iwcv[0]
    np.testing.assert_allclose(shifted.info.iwcv[0], chosen + shift, atol=2e-3)
    np.testing.assert_allclose(shifted.info.em_ess, plain.info.em_ess, rtol=2e-3)
    assert np.all(metrics.info.clamped == 0.0)  # exp clamps nothing
