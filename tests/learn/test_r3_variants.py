"""RWR-best and R3-age: one improvement step against the float64 reference,
degenerate buffers, the machinery (vmap, keys) and learning on the plate."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3jax.core.iwcv import stratified_folds
from r3jax.learn.r3 import R3Config, best_episodes, hyperparams, make_r3, r3_improver
from r3jax.runner.cells import stack
from r3jax.tasks.plate import Plate
from tests import reference
from tests.conftest import fixed_buffer

TASK = Plate()
NU_GRID = (0.0, 0.3, 0.6, 1.0)
AGE_GRID = (0.5, 0.75, 1.0)
ONES = (1.0,) * len(AGE_GRID)
#: The improver alone, on hand-made buffers of 4 datasets of M = 5 episodes.
STEP = R3Config(
    task=TASK,
    iterations=4,
    episodes=5,
    folds=5,
    normalizer="pooled",
    age_decay_grid_size=len(AGE_GRID),
)
IMPROVE = r3_improver(STEP)
FLOOR = 1e-3


def hp(**kwargs):
    """Hyperparams on the grids above; every scenario's age grid has R entries
    (ones but R3-age's), as the runner builds them."""
    return hyperparams(
        TASK,
        **{"nu_grid": NU_GRID, "age_decay_grid": ONES, "sigma_floor": FLOOR, **kwargs},
    )


#: The new scenarios for the improver alone.
SCENARIOS = {
    "RWR-best": hp(best_n=5),
    "R3-age": hp(select_nu=True, age_decay_grid=AGE_GRID),
}
#: The whole loop on the plate, 10 iterations of M = 5: the learning runs
#: and the machinery tests share its two compiled programs.
LEARN = R3Config(
    task=TASK,
    iterations=10,
    episodes=5,
    eval_episodes=100,
    normalizer="pooled",
    age_decay_grid_size=len(AGE_GRID),
)
LOOP = make_r3(LEARN)
#: Its scenarios as the runner builds them (the default grid of 11 nu).
LOOP_SCENARIOS = {
    "NIW": hyperparams(TASK, age_decay_grid=ONES),
    "R3": hyperparams(TASK, select_nu=True, age_decay_grid=ONES),
    "RWR-best": hyperparams(TASK, best_n=10, age_decay_grid=ONES),
    "R3-age": hyperparams(TASK, select_nu=True, age_decay_grid=AGE_GRID),
}


@pytest.fixture(scope="module")
def improve_jit():
    return jax.jit(IMPROVE.improve)


@pytest.fixture(scope="module")
def train_jit():
    return jax.jit(LOOP.train)


@pytest.fixture(scope="module")
def plate_runs():
    """``(keys [T], metrics [S, T, L, ...])``: every scenario of
    :data:`LOOP_SCENARIOS`, 8 trials (seed 42), vmapped in one program."""
    keys = jax.random.split(jax.random.key(42), 8)
    train = jax.jit(jax.vmap(jax.vmap(LOOP.train, (0, None)), (None, 0)))
    return keys, train(keys, stack(list(LOOP_SCENARIOS.values())))[1]


def test_best_episodes_keeps_the_largest_and_breaks_ties_to_the_latest():
    em = jnp.array([3.0, 1.0, 3.0, 2.0, 3.0, 9.0])
    use = jnp.array([True, True, True, True, True, False])  # slot 5 is empty
    select = jax.jit(best_episodes)
    chosen = lambda n: np.flatnonzero(select(em, use, n)).tolist()  # noqa: E731
    assert chosen(2) == [2, 4]
    assert chosen(4) == [0, 2, 3, 4]
    assert chosen(0) == chosen(5) == chosen(100) == [0, 1, 2, 3, 4]
    for n in range(6):
        expected = reference.best_episodes(np.asarray(em), np.asarray(use), n)
        assert chosen(n) == np.flatnonzero(expected).tolist()


def test_best_episodes_matches_reference_on_random_ties_zeros_and_inf():
    # Buffers of 1 to 29 slots, padded to 29 so that one compile serves all:
    # the padding is empty slots holding values that would otherwise win.
    rng = np.random.default_rng(0)
    chosen = jax.jit(best_episodes)
    for trial in range(200):
        size = int(rng.integers(1, 30))
        values = (
            rng.normal(size=29),
            rng.integers(-2, 3, size=29).astype(float),
            rng.choice([0.0, -0.0, np.inf, 1.0, -1.0, 1e-30], size=29),
        )[trial % 3]
        em = np.asarray(values, np.float32)
        em[size:] = np.inf
        use = (rng.random(29) < 0.7) & (np.arange(29) < size)
        for n in (-1, 0, 1, int(rng.integers(0, size + 3)), size):
            expected = reference.best_episodes(em, use, n)
            np.testing.assert_array_equal(chosen(em, use, n), expected)


@pytest.mark.parametrize("best_n", [1, 4, 11])
def test_rwr_best_step_matches_reference(x64, improve_jit, best_n):
    """The fit on the ``n`` best of 15 filled slots (11 of them: ties none)."""
    buffer, phi, actions, policy = fixed_buffer(seed=best_n)
    hparams = hp(best_n=best_n)
    new, _, info = improve_jit(jax.random.key(0), buffer, policy, (), hparams)
    em, mask = np.asarray(buffer.em_weights[:, 0]), np.asarray(buffer.mask)
    chosen = reference.best_episodes(em, mask, best_n)
    k, sigma = reference.aiw_fit(phi, actions, em, np.zeros(20), 0.0, chosen)
    np.testing.assert_allclose(new.k[0], k, rtol=1e-6)
    np.testing.assert_allclose(new.sigma[0], max(sigma, FLOOR), rtol=1e-6)
    assert float(info.nu[0]) == 0.0
    np.testing.assert_allclose(info.ess[0], best_n, rtol=1e-12)


def test_rwr_best_with_n_at_least_the_buffer_is_niw(x64, improve_jit):
    buffer, _, _, policy = fixed_buffer(seed=3)
    key = jax.random.key(1)
    niw = improve_jit(key, buffer, policy, (), hp())
    for n in (15, 20):
        best = improve_jit(key, buffer, policy, (), hp(best_n=n))
        for a, b in zip(jax.tree.leaves(best), jax.tree.leaves(niw), strict=True):
            np.testing.assert_array_equal(a, b)


def _reference_log_w(buffer, phi, actions, policy):
    """``log w(d)`` toward the current policy, by the per-step loop."""
    k, sigma = np.asarray(policy.k[0]), float(policy.sigma[0])
    log_p = [
        reference.log_p_trajectory(phi[e], actions[e], k, sigma) for e in range(20)
    ]
    return np.asarray(log_p) - np.asarray(buffer.log_p_behaviour[:, 0])


@pytest.mark.parametrize(("nu0", "rho"), [(0.6, 0.5), (1.0, 0.75), (0.3, 1.0)])
def test_r3_age_fit_matches_reference(x64, improve_jit, nu0, rho):
    """AIW with ``nu_l = nu0 rho^(L-1-l)`` on a full buffer of 4 datasets."""
    buffer, phi, actions, policy = fixed_buffer(seed=11, filled=4)
    new, _, info = improve_jit(
        jax.random.key(0), buffer, policy, (), hp(nu=nu0, age_decay=rho)
    )
    mask = np.asarray(buffer.mask)
    ages = reference.dataset_ages(np.asarray(buffer.dataset_id), mask)
    assert ages == [2] * 5 + [1] * 5 + [0] * 10
    nu = reference.age_flattening(nu0, rho, ages)
    log_w = _reference_log_w(buffer, phi, actions, policy)
    em = np.asarray(buffer.em_weights[:, 0])
    k, sigma = reference.aiw_fit(phi, actions, em, log_w, nu, mask)
    np.testing.assert_allclose(new.k[0], k, rtol=1e-6)
    np.testing.assert_allclose(new.sigma[0], sigma, rtol=1e-6)
    assert (float(info.nu[0]), float(info.rho[0])) == (nu0, rho)


def test_r3_age_iwcv_grid_and_choice_match_reference(x64, improve_jit):
    """The ``G x R`` IWCV grid on 3 filled datasets of 4, its argmax and the
    refit at the chosen ``(nu0, rho)``, against plain loops."""
    buffer, phi, actions, policy = fixed_buffer(seed=12, filled=3)
    key = jax.random.key(6)
    new, _, info = improve_jit(
        key, buffer, policy, (), hp(select_nu=True, age_decay_grid=AGE_GRID)
    )
    mask, ids = np.asarray(buffer.mask), np.asarray(buffer.dataset_id)
    folds = np.asarray(stratified_folds(key, buffer.dataset_id, 5))
    ages = reference.dataset_ages(ids, mask)
    grid = [
        reference.age_flattening(nu0, rho, ages) for nu0 in NU_GRID for rho in AGE_GRID
    ]
    log_w = _reference_log_w(buffer, phi, actions, policy)
    em, returns = (np.asarray(x[:, 0]) for x in (buffer.em_weights, buffer.returns))
    log_p = np.asarray(buffer.log_p_behaviour[:, 0])
    scores = reference.iwcv_scores(
        phi, actions, em, returns, log_p, log_w, folds, grid, 5, "pooled", mask
    ).reshape(len(NU_GRID), len(AGE_GRID))
    np.testing.assert_allclose(info.iwcv_age[0], scores, rtol=1e-6)
    nu0, rho = reference.select_nu_and_rho(scores, NU_GRID, AGE_GRID)
    assert (float(info.nu[0]), float(info.rho[0])) == (nu0, rho)
    assert rho < 1.0, "choose a buffer whose argmax exercises rho < 1"
    column = AGE_GRID.index(rho)
    np.testing.assert_allclose(info.iwcv[0], scores[:, column], rtol=1e-6)
    nu = reference.age_flattening(nu0, rho, ages)
    k, sigma = reference.aiw_fit(phi, actions, em, log_w, nu, mask)
    np.testing.assert_allclose(new.k[0], k, rtol=1e-6)
    np.testing.assert_allclose(new.sigma[0], sigma, rtol=1e-6)


def test_r3_age_with_a_grid_of_ones_is_r3(x64, improve_jit):
    """``age_decay_grid = [1, 1, 1]`` (how R3 runs beside R3-age) and R3's own
    ``[1]`` give the same curve, choice and policy."""
    buffer, _, _, policy = fixed_buffer(seed=13, filled=3)
    key = jax.random.key(7)
    alone = dataclasses.replace(STEP, age_decay_grid_size=1)
    r3 = jax.jit(r3_improver(alone).improve)(
        key, buffer, policy, (), hp(select_nu=True, age_decay_grid=(1.0,))
    )
    beside = improve_jit(key, buffer, policy, (), hp(select_nu=True))
    np.testing.assert_array_equal(beside[2].nu, r3[2].nu)
    np.testing.assert_array_equal(beside[2].rho, 1.0)
    for a, b in zip(jax.tree.leaves(beside[0]), jax.tree.leaves(r3[0]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12)
    np.testing.assert_allclose(beside[2].iwcv, r3[2].iwcv, rtol=1e-12)
    for column in range(len(AGE_GRID)):
        np.testing.assert_allclose(
            beside[2].iwcv_age[..., column], r3[2].iwcv, rtol=1e-12
        )


def test_age_decay_grid_size_is_checked_when_tracing(improve_jit):
    buffer, _, _, policy = fixed_buffer(seed=14)
    with pytest.raises(ValueError, match="age_decay_grid_size"):
        improve_jit(jax.random.key(0), buffer, policy, (), hp(age_decay_grid=(1.0,)))


DEGENERATE = ("zero EM weights", "one episode", "sigma at its floor")


def _degenerate(case):
    buffer, _, _, policy = fixed_buffer(seed=5)
    if case == "zero EM weights":
        buffer = buffer._replace(em_weights=jnp.zeros_like(buffer.em_weights))
    elif case == "one episode":
        buffer = buffer._replace(mask=jnp.arange(20) == 0)
    else:
        # Behaviour and current sigma at the floor: every old episode's
        # log-weight is of order -1e5, and its weight underflows.
        buffer, _, _, policy = fixed_buffer(seed=5, sigma=FLOOR)
        policy = policy._replace(sigma=jnp.full((1,), FLOOR))
    return buffer, policy


@pytest.mark.parametrize("case", DEGENERATE)
@pytest.mark.parametrize("name", ["RWR-best", "R3-age"])
def test_degenerate_buffers_give_finite_policies(improve_jit, case, name):
    buffer, policy = _degenerate(case)  # float32, where underflow bites
    hparams = SCENARIOS[name]
    new, _, info = improve_jit(jax.random.key(0), buffer, policy, (), hparams)
    for leaf in jax.tree.leaves(new):
        assert np.all(np.isfinite(leaf)), case
    for field, leaf in info._asdict().items():
        if field.startswith("iwcv") and not hparams.select_nu:
            assert np.all(np.isnan(leaf)), (case, field)  # not computed
        else:
            assert np.all(np.isfinite(leaf)), (case, field)
    assert float(new.sigma[0]) >= FLOOR * (1 - 1e-6)


def test_best_n_bounds_the_effective_sample_size(improve_jit):
    # Both new paths at once: R3-age's grid on RWR-best's subset of 8.
    buffer, _, _, policy = fixed_buffer(seed=7)
    hparams = hp(select_nu=True, age_decay_grid=AGE_GRID, best_n=8)
    info = improve_jit(jax.random.key(2), buffer, policy, (), hparams)[2]
    assert 1.0 <= float(info.ess[0]) <= 8.0 + 1e-4


def test_scenarios_vmap_together_like_a_python_loop(train_jit, plate_runs):
    keys, batched = plate_runs
    for s, name in enumerate(LOOP_SCENARIOS):
        for t in range(2):
            single = train_jit(keys[t], LOOP_SCENARIOS[name])[1]
            for a, b in zip(
                jax.tree.leaves(batched), jax.tree.leaves(single), strict=True
            ):
                np.testing.assert_allclose(a[s, t], b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["RWR-best", "R3-age"])
def test_same_key_same_result(train_jit, name):
    a = train_jit(jax.random.key(4), LOOP_SCENARIOS[name])[1]
    b = train_jit(jax.random.key(4), LOOP_SCENARIOS[name])[1]
    c = train_jit(jax.random.key(5), LOOP_SCENARIOS[name])[1]
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.expected_return, c.expected_return)


def test_rwr_best_leaves_niw_once_the_buffer_exceeds_n(plate_runs):
    _, metrics = plate_runs
    names = list(LOOP_SCENARIOS)
    best, niw = (metrics.k[names.index(n)] for n in ("RWR-best", "NIW"))
    # The selection reads R', so RWR-best (n = 10) departs from NIW once the
    # buffer holds more than 10 episodes (theta_4 on), and not before.
    np.testing.assert_array_equal(best[:, :3], niw[:, :3])
    assert not np.array_equal(best[:, 3], niw[:, 3])
    ess = metrics.info.ess[names.index("RWR-best"), ..., 0]  # [T, L]
    np.testing.assert_allclose(ess, [[5] + [10] * 9] * 8, rtol=1e-5)


@pytest.fixture(scope="module")
def plate_gains(plate_runs):
    """``{scenario: [T] gain}``: mean J over the last 3 of 10 iterations minus
    J(theta_1), 8 trials (seed 42, M = 5)."""
    returns = np.asarray(plate_runs[1].expected_return[..., 0])  # [S, T, L]
    gains = returns[..., -3:].mean(axis=-1) - returns[..., 0]
    return dict(zip(LOOP_SCENARIOS, gains, strict=True))


def test_rwr_best_learns_on_the_plate(plate_gains):
    """RWR-best (n = 10) must gain clearly over theta_1.

    Measured: the mean gain is 0.37 (s.e. 0.04) and every trial gains; over
    seeds 7, 1, 2 it is 0.29, 0.39, 0.26. NIW gains 0.20 here; an inverted
    selection (the n *worst* episodes) loses 0.05 to 0.39 over those seeds,
    and uniform EM weights (R' ignored) lose 0.10.
    """
    gain = plate_gains["RWR-best"]
    assert gain.mean() > 0.2, f"mean gain {gain.mean():.3f}"
    assert (gain > 0).mean() >= 0.75


def test_r3_age_learns_on_the_plate(plate_gains):
    """R3-age (rho in {0.5, 0.75, 1}) must gain clearly over theta_1.

    Measured: the mean gain is 0.24 (s.e. 0.08), 7 of 8 trials gain, as R3's
    0.24 (R3-age's mean chosen rho is 0.94); over seeds 7, 1, 2 it is 0.28,
    0.34, 0.05. Uniform EM weights (R' ignored) give -0.04, half the trials
    losing. (On the plate, IWCV's argmin instead of its argmax still gains
    0.21: the reference tests, not this one, pin the selection down.)
    """
    gain = plate_gains["R3-age"]
    assert gain.mean() > 0.1, f"mean gain {gain.mean():.3f}"
    assert (gain > 0).mean() >= 0.75
