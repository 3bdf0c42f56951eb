"""Episodic REPS (``r3jax.core.reps``, ``r3jax.learn.reps``) against plain
float64 NumPy: the dual, its minimiser, the weights, and one update's fit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3jax.core.reps import (
    reps_dual,
    reps_kl,
    reps_log_weights,
    reps_temperature,
)
from r3jax.learn.base import LearnerConfig
from r3jax.learn.reps import reps_hyperparams, reps_improver
from r3jax.learn.subsystem import buffer_folds
from r3jax.tasks.plate import Plate
from tests import reference
from tests.conftest import fixed_buffer

EPSILON = 0.5


# The float64 transcription: the survey's formulas as they read, sums over
# the episodes left in, nothing shifted (the test's returns keep exp(R / eta)
# in range).


def numpy_q(log_q, mask):
    q = np.where(mask, np.exp(log_q), 0.0)
    return q / q.sum()


def numpy_dual(eta, returns, q, epsilon):
    return eta * epsilon + eta * math.log(np.sum(q * np.exp(returns / eta)))


def numpy_weights(eta, returns, q):
    p = q * np.exp(returns / eta)
    return p / p.sum()


def numpy_kl(eta, returns, q):
    p = numpy_weights(eta, returns, q)
    used = p > 0
    return float(np.sum(p[used] * np.log(p[used] / q[used])))


def grid_minimiser(returns, q, epsilon):
    """``argmin g`` by brute force: a grid of 2001 ``log eta`` over ``[1e-3,
    1e3]``, then five finer grids around the best point."""
    low, high = math.log(1e-3), math.log(1e3)
    for _ in range(6):
        grid = np.linspace(low, high, 2001)
        values = [numpy_dual(math.exp(x), returns, q, epsilon) for x in grid]
        best = int(np.argmin(values))
        step = grid[1] - grid[0]
        low, high = grid[best] - 2 * step, grid[best] + 2 * step
    return math.exp(grid[best])


def newton_minimiser(returns, q, epsilon, start):
    """The root of ``g'(eta) = epsilon - KL`` by Newton in ``log eta``:
    ``d g' / d log eta = eta g''(eta) = Var_p(R) / eta^2``."""
    x = math.log(start)
    for _ in range(50):
        eta = math.exp(x)
        p = numpy_weights(eta, returns, q)
        variance = np.sum(p * returns**2) - np.sum(p * returns) ** 2
        x -= (epsilon - numpy_kl(eta, returns, q)) / (variance / eta**2)
    return math.exp(x)


def problem(seed, size=12, weighted=True, masked=True):
    rng = np.random.default_rng(seed)
    returns = -rng.uniform(0.5, 2.0, size)
    log_q = rng.normal(size=size) if weighted else np.zeros(size)
    mask = np.ones(size, bool)
    if masked:
        mask[[1, 4]] = False
        returns[1] = 50.0  # a masked-out episode must not set max R
    return returns, log_q, mask


CASES = [(0, False, False), (1, True, False), (2, False, True), (3, True, True)]


@pytest.mark.parametrize(("seed", "weighted", "masked"), CASES)
def test_the_dual_its_minimiser_and_the_weights_are_the_transcriptions(
    x64, seed, weighted, masked
):
    returns, log_q, mask = problem(seed, weighted=weighted, masked=masked)
    q = numpy_q(log_q, mask)
    used = returns[mask]  # the transcription sees only the episodes left in
    for eta in (0.05, 0.3, 2.0):
        np.testing.assert_allclose(
            reps_dual(eta, returns, log_q, EPSILON, mask),
            numpy_dual(eta, used, q[mask], EPSILON),
            rtol=1e-12,
        )
        np.testing.assert_allclose(
            reps_kl(eta, returns, log_q, mask),
            numpy_kl(eta, used, q[mask]),
            rtol=1e-10,
        )
    eta = float(reps_temperature(returns, log_q, EPSILON, mask))
    brute = grid_minimiser(used, q[mask], EPSILON)
    np.testing.assert_allclose(eta, brute, rtol=1e-5)
    np.testing.assert_allclose(
        eta, newton_minimiser(used, q[mask], EPSILON, brute), rtol=1e-9
    )
    # The bound holds, with equality, at the returned eta.
    assert numpy_kl(eta, used, q[mask]) <= EPSILON + 1e-12
    np.testing.assert_allclose(numpy_kl(eta, used, q[mask]), EPSILON, rtol=1e-9)
    log_p = np.asarray(reps_log_weights(returns, log_q, eta, mask))
    assert np.all(log_p[~mask] == -np.inf)
    np.testing.assert_allclose(
        np.exp(log_p[mask]), numpy_weights(eta, used, q[mask]), rtol=1e-10
    )


def test_a_shift_and_a_scale_of_the_returns(x64):
    returns, log_q, mask = problem(5)
    eta = reps_temperature(returns, log_q, EPSILON, mask)
    moved = 3.0 * returns + 40.0
    np.testing.assert_allclose(
        reps_temperature(moved, log_q, EPSILON, mask), 3.0 * eta, rtol=1e-9
    )
    np.testing.assert_allclose(
        reps_log_weights(moved, log_q, 3.0 * eta, mask),
        reps_log_weights(returns, log_q, eta, mask),
        rtol=1e-9,
    )


def test_the_cases_without_a_root(x64):
    # Every return equal: any eta gives p = q; eta is 0.
    log_q = np.log([0.1, 0.2, 0.3, 0.4])
    same = np.full(4, -1.0)
    assert float(reps_temperature(same, log_q, EPSILON)) == 0.0
    np.testing.assert_allclose(reps_log_weights(same, log_q, 0.0), log_q, rtol=1e-12)
    # epsilon >= KL_max = -log q(best): the bound never binds, all the
    # weight goes to the best episode.
    returns = np.array([-3.0, -2.0, -1.0, -0.5])
    eta = reps_temperature(returns, log_q, 1.0)  # -log 0.4 = 0.92
    assert 0 < float(eta) < 1e-10
    p = np.exp(np.asarray(reps_log_weights(returns, log_q, eta)))
    np.testing.assert_allclose(p, [0, 0, 0, 1], atol=1e-12)


def test_float32_keeps_the_bound_to_rounding():
    returns, log_q, mask = problem(6)
    returns32, log_q32 = np.float32(returns), np.float32(log_q)
    eta = reps_temperature(returns32, log_q32, EPSILON, mask)
    assert eta.dtype == jnp.float32
    q = numpy_q(log_q, mask)
    np.testing.assert_allclose(
        numpy_kl(float(eta), returns[mask], q[mask]), EPSILON, rtol=1e-5
    )


def test_epsilon_must_be_positive_where_it_is_concrete():
    returns, log_q, mask = problem(7)
    for bad in (0.0, -0.1):
        with pytest.raises(ValueError, match="^epsilon must be positive"):
            reps_temperature(returns, log_q, bad, mask)
        with pytest.raises(ValueError, match="^epsilon must be positive"):
            reps_dual(1.0, returns, log_q, bad, mask)
        with pytest.raises(ValueError, match="^epsilon must be positive"):
            reps_hyperparams(Plate(), epsilon=bad)
    # Traced, it is not checked: a sweep over it compiles.
    traced = jax.jit(lambda e: reps_temperature(returns, log_q, e, mask))
    assert np.isfinite(traced(0.3))


# One update of the improver, against the transcription.


@pytest.fixture(scope="module")
def update():
    """``improve`` of one buffer (3 of 4 datasets filled), jitted once in
    float64 for every scenario."""
    with jax.enable_x64(True):
        buffer, phi, actions, policy = fixed_buffer(0)
        config = LearnerConfig(task=Plate(), iterations=4, episodes=5, folds=5)
        improve = jax.jit(reps_improver(config).improve)
        key = jax.random.PRNGKey(3)
        return config, key, buffer, phi, actions, policy, improve


SCENARIOS = {
    "REPS": dict(reuse=False),
    "IW-REPS": dict(nu=1.0),
    "AIW-REPS": dict(select_nu=True, nu_grid=(0.0, 0.5, 1.0)),
}


def transcribed_fit(returns, log_w, use, phi, actions, nu):
    """``(eta, p, k, sigma)`` of REPS with sample weights ``w^nu`` on ``use``."""
    q = numpy_q(nu * log_w, use)
    start = grid_minimiser(returns[use], q[use], EPSILON)
    eta = newton_minimiser(returns[use], q[use], EPSILON, start)
    p = np.zeros_like(returns)
    p[use] = numpy_weights(eta, returns[use], q[use])
    k, sigma = reference.aiw_fit(phi, actions, p, np.zeros_like(p), 0.0, use)
    return eta, p, k, sigma


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_one_update_fits_the_weighted_least_squares(update, name):
    config, key, buffer, phi, actions, policy, improve = update
    with jax.enable_x64(True):
        hp = reps_hyperparams(Plate(), epsilon=EPSILON, **SCENARIOS[name])
        new_policy, _, info = improve(key, buffer, policy, (), hp)
        fold_ids, _ = buffer_folds(key, buffer, config)
    returns = np.asarray(buffer.returns[:, 0])
    filled = np.asarray(buffer.mask)
    k_now, sigma_now = np.asarray(policy.k[0]), float(policy.sigma[0])
    log_w = np.array(
        [
            reference.log_p_trajectory(phi[e], actions[e], k_now, sigma_now)
            - float(buffer.log_p_behaviour[e, 0])
            for e in range(len(returns))
        ]
    )
    ids = np.asarray(buffer.dataset_id)
    use = filled & (ids == ids[filled].max()) if name == "REPS" else filled
    if name == "AIW-REPS":
        # IWCV of the regression with each candidate's REPS weights, on the
        # returns less their largest (the normaliser is "stable").
        grid = (0.0, 0.5, 1.0)
        top = returns[use].max()
        scores = []
        for nu in grid:
            _, p, _, _ = transcribed_fit(returns, log_w, use, phi, actions, nu)
            log_p_behaviour = np.asarray(buffer.log_p_behaviour[:, 0])
            scores += list(
                reference.iwcv_scores(
                    phi,
                    actions,
                    p,
                    returns - top,
                    log_p_behaviour,
                    log_w,
                    np.asarray(fold_ids),
                    [0.0],
                    5,
                    "stable",
                    use,
                )  # fmt: skip
                + top
            )
        np.testing.assert_allclose(info.iwcv[0], scores, rtol=1e-9)
        nu = grid[int(np.argmax(scores))]
        assert float(info.nu[0]) == nu
    else:
        nu = 1.0 if name == "IW-REPS" else 0.0
        assert np.all(np.isnan(info.iwcv))
    eta, p, k, sigma = transcribed_fit(returns, log_w, use, phi, actions, nu)
    np.testing.assert_allclose(info.eta[0], eta, rtol=1e-9)
    np.testing.assert_allclose(info.kl[0], EPSILON, rtol=1e-9)
    np.testing.assert_allclose(info.em_ess[0], 1 / np.sum(p**2), rtol=1e-9)
    np.testing.assert_allclose(new_policy.k[0], k, rtol=1e-9)
    np.testing.assert_allclose(new_policy.sigma[0], sigma, rtol=1e-9)
