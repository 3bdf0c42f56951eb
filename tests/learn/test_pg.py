"""PG and AIW-PG: REINFORCE from sufficient statistics against the float64
reference, the IWCV curve, the optax state, degenerate buffers, the machinery
(vmap, keys) and learning on the plate."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from r3jax.core.iwcv import stratified_folds
from r3jax.learn.pg import make_pg, pg_hyperparams, pg_improver, score_functions
from r3jax.learn.r3 import R3Config
from r3jax.runner.cells import stack
from r3jax.tasks.plate import Plate
from tests import reference
from tests.conftest import fixed_buffer

TASK = Plate()
NU_GRID = (0.0, 0.5, 1.0)
FLOOR = 1e-3
STEP = R3Config(task=TASK, iterations=4, episodes=5, folds=5, normalizer="pooled")
SGD = pg_improver(STEP, optax.sgd)
ADAM = pg_improver(STEP)
#: The whole loop on the plate, 10 iterations of M = 5: the learning runs and
#: the machinery tests share its two compiled programs.
LEARN = R3Config(
    task=TASK, iterations=10, episodes=5, eval_episodes=100, normalizer="pooled"
)
LOOP = make_pg(LEARN)
LOOP_SCENARIOS = {
    "PG": pg_hyperparams(TASK, learning_rate=0.05, reuse=False),
    "AIW-PG": pg_hyperparams(TASK, learning_rate=0.02, select_nu=True),
}


def hp(**kwargs):
    return pg_hyperparams(
        TASK,
        **{"nu_grid": NU_GRID, "sigma_floor": FLOOR, "learning_rate": 0.01, **kwargs},
    )


@pytest.fixture(scope="module")
def sgd_step():
    return jax.jit(SGD.improve)


@pytest.fixture(scope="module")
def adam_step():
    return jax.jit(ADAM.improve)


@pytest.fixture(scope="module")
def train_jit():
    return jax.jit(LOOP.train)


@pytest.fixture(scope="module")
def plate_runs():
    """``(keys [T], (final state, metrics) [S, T, ...])``: PG and AIW-PG, 8
    trials (seed 42), vmapped in one program."""
    keys = jax.random.split(jax.random.key(42), 8)
    train = jax.jit(jax.vmap(jax.vmap(LOOP.train, (0, None)), (None, 0)))
    return keys, train(keys, stack(list(LOOP_SCENARIOS.values())))


def _raw(buffer, phi, actions, policy):
    """The float64 NumPy view of a fixed buffer and its current policy."""
    k, sigma = np.asarray(policy.k[0]), float(policy.sigma[0])
    log_p_now = [
        reference.log_p_trajectory(phi[e], actions[e], k, sigma) for e in range(20)
    ]
    log_p = np.asarray(buffer.log_p_behaviour[:, 0])
    return dict(
        k=k,
        sigma=sigma,
        returns=np.asarray(buffer.returns[:, 0]),
        log_p=log_p,
        log_w=np.asarray(log_p_now) - log_p,
        mask=np.asarray(buffer.mask),
    )


def test_score_functions_match_the_per_step_loop(x64):
    buffer, phi, actions, policy = fixed_buffer(seed=20)
    stats = jax.tree.map(lambda x: x[:, 0], buffer.stats)
    grad_k, grad_log_sigma = score_functions(stats, policy.k[0], policy.sigma[0])
    for e in range(20):
        gk, gs = reference.grad_log_p_trajectory(
            phi[e], actions[e], np.asarray(policy.k[0]), float(policy.sigma[0])
        )
        np.testing.assert_allclose(grad_k[e], gk, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(grad_log_sigma[e], gs, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(("nu", "reuse"), [(0.0, False), (0.5, True), (1.0, True)])
def test_one_sgd_step_matches_reference(x64, sgd_step, nu, reuse):
    """PG (D^L alone) and AIW-PG at a fixed nu: one SGD step from the gradient
    of the flattened, self-normalised weights with the weighted-mean baseline."""
    buffer, phi, actions, policy = fixed_buffer(seed=21)
    hparams = hp(nu=nu, reuse=reuse)
    state = SGD.init(policy, hparams)
    new, _, info = sgd_step(jax.random.key(0), buffer, policy, state, hparams)
    r = _raw(buffer, phi, actions, policy)
    mask = r["mask"] & (reuse | (np.asarray(buffer.dataset_id) == 2))
    gradient = reference.policy_gradient(
        phi, actions, r["returns"], r["log_w"], nu, r["k"], r["sigma"], mask
    )
    k, sigma = reference.sgd_step(r["k"], r["sigma"], gradient, 0.01, FLOOR)
    np.testing.assert_allclose(new.k[0], k, rtol=1e-6)
    np.testing.assert_allclose(new.sigma[0], sigma, rtol=1e-6)
    norm = np.sqrt(np.sum(gradient[0] ** 2) + gradient[1] ** 2)
    np.testing.assert_allclose(info.grad_norm[0], norm, rtol=1e-6)


def test_aiw_pg_iwcv_curve_and_choice_match_reference(x64, sgd_step):
    buffer, phi, actions, policy = fixed_buffer(seed=22)
    key = jax.random.key(3)
    hparams = hp(select_nu=True)
    state = SGD.init(policy, hparams)
    new, _, info = sgd_step(key, buffer, policy, state, hparams)
    r = _raw(buffer, phi, actions, policy)
    folds = np.asarray(stratified_folds(key, buffer.dataset_id, 5))
    scores = reference.pg_iwcv_scores(
        phi, actions, r["returns"], r["log_p"], r["log_w"], folds, NU_GRID,
        r["k"], r["sigma"], 5, 0.01, FLOOR, r["mask"],
    )  # fmt: skip
    np.testing.assert_allclose(info.iwcv[0], scores, rtol=1e-6)
    nu = NU_GRID[int(np.argmax(scores))]
    assert float(info.nu[0]) == nu
    gradient = reference.policy_gradient(
        phi, actions, r["returns"], r["log_w"], nu, r["k"], r["sigma"], r["mask"]
    )
    k, _ = reference.sgd_step(r["k"], r["sigma"], gradient, 0.01, FLOOR)
    np.testing.assert_allclose(new.k[0], k, rtol=1e-6)


def test_the_optax_state_carries_the_traced_learning_rate(x64, adam_step):
    """Adam's first step is ``lr * g / (|g| + eps)``, about ``lr * sign(g)``,
    with the learning rate read from ``hp``; its count advances."""
    buffer, phi, actions, policy = fixed_buffer(seed=23)
    r = _raw(buffer, phi, actions, policy)
    gradient = reference.policy_gradient(
        phi, actions, r["returns"], r["log_w"], 0.5, r["k"], r["sigma"], r["mask"]
    )
    for lr in (0.01, 0.03):
        hparams = hp(nu=0.5, learning_rate=lr)
        state = ADAM.init(policy, hparams)
        new, state, _ = adam_step(jax.random.key(0), buffer, policy, state, hparams)
        np.testing.assert_allclose(
            new.k[0] - r["k"], lr * np.sign(gradient[0]), rtol=1e-6
        )
        np.testing.assert_allclose(
            np.log(new.sigma[0] / r["sigma"]), lr * np.sign(gradient[1]), rtol=1e-6
        )
        assert int(state.count[0]) == 1
        np.testing.assert_allclose(state.hyperparams["learning_rate"], lr)


DEGENERATE = ("equal returns", "one episode", "sigma at its floor")


@pytest.mark.parametrize("case", DEGENERATE)
def test_degenerate_buffers_give_finite_policies(adam_step, case):
    buffer, _, _, policy = fixed_buffer(seed=24)
    if case == "equal returns":  # no advantage anywhere: the policy stays
        buffer = buffer._replace(returns=jnp.full_like(buffer.returns, -1.0))
    elif case == "one episode":  # its own baseline: no advantage either
        buffer = buffer._replace(mask=jnp.arange(20) == 0)
    else:
        buffer, _, _, policy = fixed_buffer(seed=24, sigma=FLOOR)
        policy = policy._replace(sigma=jnp.full((1,), FLOOR))
    hparams = hp(select_nu=True)
    state = ADAM.init(policy, hparams)
    new, state, info = adam_step(jax.random.key(0), buffer, policy, state, hparams)
    for leaf in jax.tree.leaves((new, state, info)):
        assert np.all(np.isfinite(leaf)), case
    assert float(new.sigma[0]) >= FLOOR * (1 - 1e-6)
    if case != "sigma at its floor":
        np.testing.assert_allclose(info.grad_norm, 0.0, atol=1e-6)
        np.testing.assert_allclose(new.k, policy.k, atol=1e-6)


def test_vmap_matches_a_python_loop(train_jit, plate_runs):
    keys, (state, metrics) = plate_runs
    batched = (state.policy, state.learner, metrics)
    for s, hparams in enumerate(LOOP_SCENARIOS.values()):
        for t in range(2):
            state, metrics = train_jit(keys[t], hparams)
            single = (state.policy, state.learner, metrics)
            for a, b in zip(
                jax.tree.leaves(batched), jax.tree.leaves(single), strict=True
            ):
                np.testing.assert_allclose(a[s, t], b, rtol=1e-5, atol=1e-6)


def test_same_key_same_result(train_jit):
    hparams = LOOP_SCENARIOS["AIW-PG"]
    a = train_jit(jax.random.key(6), hparams)
    b = train_jit(jax.random.key(6), hparams)
    c = train_jit(jax.random.key(7), hparams)
    for x, y in zip(jax.tree.leaves(a[1:]), jax.tree.leaves(b[1:]), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[1].expected_return, c[1].expected_return)
    # The optimiser's state is the learner state, carried across iterations.
    np.testing.assert_array_equal(a[0].learner.count, LEARN.iterations)


def test_pg_and_aiw_pg_learn_on_the_plate(plate_runs):
    """Ten iterations (M = 5, 8 trials, seed 42, Adam) must gain over theta_1.

    Measured: PG (lr 0.05, no reuse) gains 0.21 on average (median 0.26),
    AIW-PG (lr 0.02, nu by IWCV) 0.13 (median 0.24); over seeds 7, 1, 2, 3
    their mean gains are 0.26 to 0.40 and 0.19 to 0.37. With the gradient's
    sign flipped they lose 2.5 and 0.5; with the returns replaced by noise
    their mean gains are -0.12 and -0.06 (medians 0.10 and 0.08).
    """
    returns = np.asarray(plate_runs[1][1].expected_return[..., 0])  # [S, T, L]
    gains = returns[..., -3:].mean(axis=-1) - returns[..., 0]
    for name, gain in zip(LOOP_SCENARIOS, gains, strict=True):
        assert gain.mean() > 0.05, f"{name}: mean gain {gain.mean():.3f}"
        assert np.median(gain) > 0.15, f"{name}: median gain {np.median(gain):.3f}"


@pytest.mark.parametrize("nu", [0.0, 1.0])
def test_one_adam_step_matches_reference(x64, adam_step, nu):
    """One Adam step from a fresh state, against Adam's first step written by
    hand (its moments and bias corrections), from the reference gradient."""
    buffer, phi, actions, policy = fixed_buffer(seed=26)
    hparams = hp(nu=nu, learning_rate=0.02)
    state = ADAM.init(policy, hparams)
    new, _, info = adam_step(jax.random.key(0), buffer, policy, state, hparams)
    r = _raw(buffer, phi, actions, policy)
    grad_k, grad_log_sigma = reference.policy_gradient(
        phi, actions, r["returns"], r["log_w"], nu, r["k"], r["sigma"], r["mask"]
    )
    params = [*r["k"], np.log(r["sigma"])]
    stepped = reference.adam_first_step(params, [*grad_k, grad_log_sigma], 0.02)
    np.testing.assert_allclose(new.k[0], stepped[:2], rtol=1e-6)
    np.testing.assert_allclose(new.sigma[0], np.exp(stepped[2]), rtol=1e-6)
    norm = np.sqrt(np.sum(grad_k**2) + grad_log_sigma**2)
    np.testing.assert_allclose(info.grad_norm[0], norm, rtol=1e-6)


@pytest.mark.parametrize("case", ["weights underflow", "weights zero"])
def test_vanishing_importance_weights_give_finite_policies(adam_step, case):
    """Behaviour log densities of 1e30 (every ``log w`` near -1e30, so that
    ``exp`` under-flows) or infinite (``log w = -inf``: no weight at all)."""
    buffer, _, _, policy = fixed_buffer(seed=27)
    huge = 1e30 if case == "weights underflow" else np.inf
    buffer = buffer._replace(log_p_behaviour=jnp.full_like(buffer.returns, huge))
    hparams = hp(select_nu=True)
    state = ADAM.init(policy, hparams)
    new, state, info = adam_step(jax.random.key(0), buffer, policy, state, hparams)
    for leaf in jax.tree.leaves((new, state, info)):
        assert np.all(np.isfinite(leaf)), case
    assert float(new.sigma[0]) >= FLOOR * (1 - 1e-6)


def test_equal_returns_leave_the_policy_where_it_is(adam_step):
    """Whatever the weights, equal returns carry no advantage: the baseline
    rounds off them by an ulp, which Adam must not turn into a step of size
    lr (before the guard, 60 of 90 such buffers moved)."""
    hparams = hp(select_nu=True)
    for seed in range(5):
        buffer, _, _, policy = fixed_buffer(seed=seed)
        for value in (-0.37, -2.9):
            equal = buffer._replace(returns=jnp.full_like(buffer.returns, value))
            state = ADAM.init(policy, hparams)
            new, _, _ = adam_step(jax.random.key(seed), equal, policy, state, hparams)
            np.testing.assert_array_equal(new.k, policy.k)
            np.testing.assert_array_equal(new.sigma, policy.sigma)
