"""R^3-basis's improvement step: the restriction to one map's block, one step
against the float64 reference, the joint argmax, degenerate buffers.

The whole loop (R^3 as the one-map case, vmap, keys, learning on the plate)
is in test_r3_basis_loop.py, so that each file compiles few programs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3jax.core.aiw import fit_from_stats
from r3jax.core.features import concatenate
from r3jax.core.iwcv import (
    iwcv_scores_from_stats,
    select_basis_and_nu,
    stratified_folds,
)
from r3jax.core.policy import GaussianPolicy
from r3jax.core.stats import trajectory_log_likelihood
from r3jax.learn.r3 import R3Config
from r3jax.learn.r3_basis import (
    basis_hyperparams,
    block_masks,
    initial_gain_bounds,
    r3_basis_improver,
    restrict_stats,
)
from r3jax.tasks.plate import Plate
from tests import reference
from tests.conftest import one_subsystem_buffer

TASK = Plate()
MAPS = ("linear", "linear+bias", "quadratic", "rbf")
FEATURES, BLOCKS = concatenate(MAPS, TASK.obs_dim)  # B = 2 + 3 + 5 + 9 = 19
NU_GRID = (0.0, 0.3, 0.6, 1.0)
FLOOR = 1e-3
#: The improver alone, on hand-made buffers of 4 datasets of M = 5 episodes.
STEP = R3Config(
    task=TASK,
    features=FEATURES,
    iterations=4,
    episodes=5,
    folds=5,
    normalizer="pooled",
)
IMPROVE = r3_basis_improver(STEP, BLOCKS)


def hp(**kwargs):
    return basis_hyperparams(
        TASK, BLOCKS, **{"nu_grid": NU_GRID, "sigma_floor": FLOOR, **kwargs}
    )


def basis_buffer(seed, maps=MAPS, filled=3, sigma=0.3, datasets=4, m=5, steps=6):
    """A one-subsystem buffer of ``datasets * m`` slots, ``filled`` datasets full.

    States ``s ~ U[-1, 1]^2``; dataset ``l`` acted with map ``l mod F`` of
    ``maps`` alone (random gains on its block, zeros elsewhere), and the
    current policy acts with the newest dataset's map. The return rewards
    actions near ``0.3 - 0.8 x``, which the maps with a bias fit best. Returns
    the buffer, ``phi [C, N, B]`` (by the NumPy maps) and ``actions [C, N]``,
    and the current policy.
    """
    rng = np.random.default_rng(seed)
    blocks = concatenate(maps, TASK.obs_dim)[1]
    slots = datasets * m
    dataset_id = np.arange(slots) // m
    obs = rng.uniform(-1.0, 1.0, size=(slots, steps, 2))
    phi = np.concatenate(
        [np.apply_along_axis(reference.FEATURES[name], -1, obs) for name in maps], -1
    )
    gains = np.zeros((slots, blocks[-1][1]))
    for e in range(slots):
        start, stop = blocks[dataset_id[e] % len(blocks)]
        gains[e, start:stop] = 0.3 * np.random.default_rng(dataset_id[e]).normal(
            size=stop - start
        )
    actions = np.einsum("enb,eb->en", phi, gains) + sigma * rng.normal(
        size=(slots, steps)
    )
    returns = -np.mean((actions - (0.3 - 0.8 * obs[..., 0])) ** 2, axis=1) - 0.1
    log_p = [
        reference.log_p_trajectory(phi[e], actions[e], gains[e], sigma)
        for e in range(slots)
    ]
    buffer = one_subsystem_buffer(
        phi, actions, returns, log_p, gains, dataset_id, dataset_id < filled
    )
    newest = (filled - 1) * m
    k_now = np.where(gains[newest] != 0, gains[newest] + 0.05, 0.0)
    policy = GaussianPolicy(jnp.asarray(k_now)[None], jnp.full((1,), 0.8 * sigma))
    return buffer, phi, actions, policy


@pytest.fixture(scope="module")
def improve_jit():
    return jax.jit(IMPROVE.improve)


def _one_subsystem(buffer):
    """The buffer's leaves of subsystem 0, ``[C, ...]``."""
    return jax.tree.map(lambda x: x[:, 0], buffer.stats)


@jax.jit
def _fits_by_block(stats, em_weights, returns, log_p, log_w, use):
    """Per map: AIW(0.6) and its log-likelihoods from the restricted stats and
    from the block's own, and (for the last, largest map) both IWCV curves.
    One program, since compiling per map and shape would take seconds."""
    fits = []
    for mask, (start, stop) in zip(block_masks(BLOCKS), BLOCKS, strict=True):
        restricted = restrict_stats(stats, jnp.asarray(mask))
        own = stats._replace(
            gram=stats.gram[:, start:stop, start:stop],
            cross=stats.cross[:, start:stop],
        )
        pair = []
        for s in (restricted, own):
            k, sigma = fit_from_stats(s, em_weights, log_w, 0.6, use, FLOOR)
            pair.append((k, sigma, trajectory_log_likelihood(s, k, sigma)))
        fits.append(pair)
    args = (em_weights, returns, log_p, log_w, jnp.arange(20) % 5, jnp.asarray(NU_GRID))
    kwargs = dict(num_folds=5, normalizer="stable", mask=use)
    curves = [iwcv_scores_from_stats(s, *args, **kwargs) for s in (restricted, own)]
    return fits, curves


def test_restricted_statistics_are_the_blocks_own(x64):
    """The claim the improver rests on: ``D G D + (I - D)``, ``D h`` fit the
    block alone, exactly 0 elsewhere, and score like the block's own stats."""
    buffer, _, _, policy = basis_buffer(seed=0)
    stats = _one_subsystem(buffer)
    log_p = buffer.log_p_behaviour[:, 0]
    log_w = trajectory_log_likelihood(stats, policy.k[0], policy.sigma[0]) - log_p
    fits, curves = _fits_by_block(
        stats, buffer.em_weights[:, 0], buffer.returns[:, 0], log_p, log_w, buffer.mask
    )
    for ((k, sigma, log_lik), own), (start, stop) in zip(fits, BLOCKS, strict=True):
        np.testing.assert_array_equal(k[:start], 0.0)
        np.testing.assert_array_equal(k[stop:], 0.0)
        np.testing.assert_allclose(k[start:stop], own[0], rtol=1e-9)
        np.testing.assert_allclose(sigma, own[1], rtol=1e-9)
        # So the log-likelihoods, which every held-out weight is made of.
        np.testing.assert_allclose(log_lik, own[2], rtol=1e-9)
    np.testing.assert_allclose(curves[0], curves[1], rtol=1e-9)


def test_step_matches_reference(x64, improve_jit):
    """Every map's IWCV curve (by its own features), the joint argmax and the
    refit on the chosen block, against plain loops."""
    buffer, phi, actions, policy = basis_buffer(seed=1)
    key = jax.random.key(3)
    new, _, info = improve_jit(key, buffer, policy, (), hp(select_nu=True))
    mask = np.asarray(buffer.mask)
    folds = np.asarray(stratified_folds(key, buffer.dataset_id, 5))
    k_now, sigma_now = np.asarray(policy.k[0]), float(policy.sigma[0])
    log_p = np.asarray(buffer.log_p_behaviour[:, 0])
    log_p_now = [
        reference.log_p_trajectory(phi[e], actions[e], k_now, sigma_now)
        for e in range(20)
    ]
    log_w = np.asarray(log_p_now) - log_p
    em, returns = (np.asarray(x[:, 0]) for x in (buffer.em_weights, buffer.returns))
    scores, chosen, nu, k, sigma = reference.r3_basis_step(
        phi, actions, em, returns, log_p, log_w, folds, NU_GRID, BLOCKS, 5,
        "pooled", mask,
    )  # fmt: skip
    np.testing.assert_allclose(info.iwcv_basis[0], scores, rtol=1e-6)
    assert (int(info.basis[0]), float(info.nu[0])) == (chosen, nu)
    assert chosen > 0 and nu > 0, "choose a buffer whose argmax is off the first map"
    np.testing.assert_allclose(info.iwcv[0], scores[chosen], rtol=1e-6)
    np.testing.assert_allclose(new.k[0], k, rtol=1e-6, atol=1e-12)
    assert np.all(np.asarray(new.k[0])[k == 0] == 0)
    np.testing.assert_allclose(new.sigma[0], max(sigma, FLOOR), rtol=1e-6)


def test_joint_argmax_ties_and_non_finite_scores():
    nu_grid = jnp.array([0.5, 0.0, 0.25])  # any order

    def pick(scores):
        chosen = select_basis_and_nu(jnp.asarray(scores), nu_grid)
        return tuple(float(x) for x in chosen)

    # A tie across maps goes to the earlier map; within it, to the smallest nu.
    assert pick([[1.0, 2.0, 2.0], [2.0, 0.0, 2.0]]) == (0.0, 0.0, 1.0)
    assert pick([[1.0, 0.0, 2.0], [2.0, 2.0, 0.0]]) == (0.0, 0.25, 2.0)
    assert pick([[1.0, 0.0, 0.0], [0.0, 0.0, 3.0]]) == (1.0, 0.25, 2.0)
    # NaN and +inf never win; with no finite score, the first map's smallest nu.
    assert pick([[np.nan, np.inf, 0.0], [1.0, np.nan, 0.0]]) == (1.0, 0.5, 0.0)
    assert pick(np.full((2, 3), np.nan)) == (0.0, 0.0, 1.0)
    for seed in range(5):
        scores = np.random.default_rng(seed).normal(size=(3, 3)).round(1)
        m, nu = reference.select_basis_and_nu(scores, [0.5, 0.0, 0.25])
        assert pick(scores)[:2] == (m, nu)


def test_initial_gains_lie_in_the_first_block():
    low, high = initial_gain_bounds(BLOCKS, -0.1, [0.1, 0.2])
    np.testing.assert_array_equal(low, [-0.1, -0.1] + [0.0] * 17)
    np.testing.assert_array_equal(high, [0.1, 0.2] + [0.0] * 17)
    low, _ = initial_gain_bounds(((0, 3), (3, 5)), np.ones((2, 3)), 1.0)
    assert low.shape == (2, 5) and np.all(low[:, 3:] == 0)
    with pytest.raises(ValueError, match="first map's size 2"):
        initial_gain_bounds(BLOCKS, 0.0, [0.1, 0.2, 0.3])
    for blocks in [(), ((0, 2), (3, 4)), ((1, 2),)]:
        with pytest.raises(ValueError, match="blocks"):
            initial_gain_bounds(blocks)


def test_config_is_checked():
    with pytest.raises(ValueError, match="cover 19 features; config.features gives 2"):
        r3_basis_improver(R3Config(task=TASK), BLOCKS)
    aged = R3Config(task=TASK, features=FEATURES, age_decay_grid_size=3)
    with pytest.raises(ValueError, match="age_decay_grid_size must be 1"):
        r3_basis_improver(aged, BLOCKS)


DEGENERATE = (
    "zero EM weights",
    "underflowing importance weights",
    "one episode",
    "sigma at its floor",
)


def _degenerate(case):
    buffer, _, _, policy = basis_buffer(seed=5)
    if case == "zero EM weights":
        buffer = buffer._replace(em_weights=jnp.zeros_like(buffer.em_weights))
    elif case == "underflowing importance weights":
        # log w below -1e4 for every episode, and 1e4 apart between datasets:
        # every w^nu (nu > 0) underflows, and only the log-space scaling keeps
        # the newest dataset's weight.
        shift = 1e4 * (1.0 + buffer.dataset_id[:, None])
        buffer = buffer._replace(log_p_behaviour=buffer.log_p_behaviour + shift)
    elif case == "one episode":
        buffer = buffer._replace(mask=jnp.arange(20) == 0)
    else:
        # Behaviour and current sigma at the floor: every old episode's
        # log-weight is of order -1e5, and its weight underflows.
        buffer, _, _, policy = basis_buffer(seed=5, sigma=FLOOR)
        policy = policy._replace(sigma=jnp.full((1,), FLOOR))
    return buffer, policy


@pytest.mark.parametrize("case", DEGENERATE)
def test_degenerate_buffers_give_finite_one_map_policies(improve_jit, case):
    buffer, policy = _degenerate(case)  # float32, where underflow bites
    hparams = hp(select_nu=True)
    new, _, info = improve_jit(jax.random.key(0), buffer, policy, (), hparams)
    for leaf in jax.tree.leaves((new, info)):
        assert np.all(np.isfinite(leaf)), case
    assert float(new.sigma[0]) >= FLOOR * (1 - 1e-6)
    start, stop = BLOCKS[int(info.basis[0])]
    assert np.all(np.asarray(new.k[0, :start]) == 0)
    assert np.all(np.asarray(new.k[0, stop:]) == 0)
    assert np.isin(info.nu, hparams.nu_grid).all()


def test_fixed_nu_stays_on_the_first_map(improve_jit):
    buffer, _, _, policy = basis_buffer(seed=6)
    new, _, info = improve_jit(jax.random.key(0), buffer, policy, (), hp(nu=0.3))
    assert (int(info.basis[0]), float(info.nu[0])) == (0, np.float32(0.3))
    assert np.all(np.asarray(new.k[0, 2:]) == 0)
