"""Shared fixtures. Compiled functions are shared across tests by module scope."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import r3jax
from r3jax.core.policy import GaussianPolicy
from r3jax.core.returns import transform_returns
from r3jax.core.stats import episode_stats
from r3jax.learn.buffer import Buffer
from tests import reference

# Before any test computes (XLA reads its flags when the backend starts): the
# suite compiles many programs, so it uses the CPU settings of ``r3jax run``.
r3jax.configure_cpu()


#: The slowest test files (seconds of one worker on the project's 2-core
#: machine, from ``pytest --durations=0`` at r3jax 0.1.0), slowest first.
#: pytest-xdist hands whole files to its workers in collection order
#: (``--dist loadfile``, with its reordering by test count turned off in
#: pyproject.toml), so collecting these first ends the run with short files on
#: both workers instead of one long file on one. A file missing here only runs
#: later.
SLOW_FIRST = (
    "tests/runner/test_cli.py",  # 80 s
    "tests/learn/test_es.py",  # 48 s
    "tests/learn/test_r3_wam.py",  # 50 s
    "tests/runner/test_sweep_run.py",  # 48 s
    "tests/runner/test_parallel.py",  # 47 s
    "tests/test_docs.py",  # 47 s
    "tests/runner/test_families_run.py",  # 47 s
    "tests/core/test_iwcv.py",  # 41 s
    "tests/tasks/test_wam.py",  # 37 s
    "tests/learn/test_r3_variants.py",  # 36 s
    "tests/learn/test_r3.py",  # 32 s
    "tests/learn/test_reps.py",  # 24 s
    "tests/learn/test_r3_basis_loop.py",  # 23 s
    "tests/runner/test_metrics.py",  # 23 s
    "tests/runner/test_summary.py",  # 22 s
    "tests/learn/test_pgpe.py",  # 21 s
    "tests/learn/test_scenario_loop.py",  # 20 s
    "tests/learn/test_pg.py",  # 19 s
    "tests/learn/test_r3_basis.py",  # 18 s
    "tests/runner/test_plots.py",  # 17 s
    "tests/test_api.py",  # 17 s
    "tests/test_import.py",  # 17 s
    "tests/test_numpy_baseline.py",  # 16 s
    "tests/runner/test_programs.py",  # 15 s
    "tests/core/test_aiw.py",  # 14 s
    "tests/learn/test_termination.py",  # 13 s
    "tests/core/test_returns.py",  # 11 s
    "tests/tasks/test_contract.py",  # 9 s
    "tests/runner/test_config_fuzz.py",  # 7 s
)


def pytest_collection_modifyitems(items):
    rank = {path: i for i, path in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


@pytest.fixture
def x64():
    """Run the test body with ``jax_enable_x64`` on (float64 everywhere)."""
    with jax.enable_x64(True):
        yield


def random_problem(seed, num_episodes=10, num_steps=6, num_features=2, spread=1.0):
    """A random regression problem in float64 NumPy: returns a dict of arrays."""
    rng = np.random.default_rng(seed)
    phi = rng.normal(size=(num_episodes, num_steps, num_features))
    k_true = rng.normal(size=num_features)
    actions = phi @ k_true + 0.3 * rng.normal(size=(num_episodes, num_steps))
    returns_eval = -rng.uniform(0.5, 2.0, size=num_episodes)
    return dict(
        phi=phi,
        actions=actions,
        returns_fit=-1.0 / (1e-5 + returns_eval),
        returns_eval=returns_eval,
        log_w=spread * rng.normal(size=num_episodes),
        log_p_behaviour=rng.normal(size=num_episodes) - 5.0,
    )


def terminated_steps(num_episodes, num_steps, seed=0):
    """A step mask ``[E, N]`` of episodes that end early.

    Episode 0 ends after its first step, episode 1 runs to the end, and the
    others end at random lengths in ``[1, N]``.
    """
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, num_steps + 1, size=num_episodes)
    lengths[0], lengths[1] = 1, num_steps
    return np.arange(num_steps)[None, :] < lengths[:, None]


def poison_ended_steps(p, step_mask):
    """NaN into ``phi`` and ``actions`` after termination: must not matter."""
    ended = ~step_mask
    p = dict(p)
    p["phi"] = np.where(ended[..., None], np.nan, p["phi"])
    p["actions"] = np.where(ended, np.nan, p["actions"])
    return p


def one_subsystem_buffer(phi, actions, returns, log_p, gains, dataset_id, mask):
    """A :class:`Buffer` of one subsystem from raw float64 episodes: ``phi [C,
    N, b]``, ``actions [C, N]``, ``returns [C]``, ``log_p [C]`` (behaviour),
    ``gains [C, b]``, ``dataset_id [C]`` and ``mask [C]``."""
    stats = episode_stats(jnp.asarray(phi), jnp.asarray(actions))
    sub = lambda x: jnp.asarray(x)[:, None]  # noqa: E731  one subsystem: [C, 1, ...]
    return Buffer(
        stats=jax.tree.map(sub, stats),
        returns=sub(returns),
        em_weights=sub(transform_returns(jnp.asarray(returns))),
        log_p_behaviour=sub(np.asarray(log_p)),
        gains=sub(gains),
        dataset_id=jnp.asarray(dataset_id, jnp.int32),
        mask=jnp.asarray(mask),
    )


def fixed_buffer(seed, filled=3, datasets=4, m=5, steps=6, sigma=0.3):
    """A buffer of ``datasets * m`` slots, the first ``filled`` datasets full.

    Dataset ``l`` is drawn by its own policy ``k_l = k_0 + 0.1 l``: returns the
    buffer, the raw ``phi [C, N, 2]`` and ``actions [C, N]`` of its one
    subsystem, and a current policy near the newest behaviour policy.
    """
    rng = np.random.default_rng(seed)
    c = datasets * m
    dataset_id = np.arange(c) // m
    k_behaviour = np.array([-0.3, -0.2]) + 0.1 * dataset_id[:, None]
    phi = rng.normal(size=(c, steps, 2))
    actions = np.einsum("enb,eb->en", phi, k_behaviour)
    actions += sigma * rng.normal(size=(c, steps))
    returns = -rng.uniform(0.5, 2.0, size=c)
    log_p = [
        reference.log_p_trajectory(phi[e], actions[e], k_behaviour[e], sigma)
        for e in range(c)
    ]
    buffer = one_subsystem_buffer(
        phi, actions, returns, log_p, k_behaviour, dataset_id, dataset_id < filled
    )
    k_now = np.array([-0.3, -0.2]) + 0.1 * (filled - 1) + 0.05
    policy = GaussianPolicy(jnp.asarray(k_now)[None], jnp.full((1,), 0.8 * sigma))
    return buffer, phi, actions, policy


def fixed_gains_buffer(seed, filled=3, datasets=4, m=5, tau=0.3):
    """:func:`fixed_buffer` as PGPE records it: gains drawn per episode.

    Dataset ``l`` draws ``theta ~ N(eta_l, diag tau_l^2)`` with ``eta_l = eta_0
    + 0.1 l`` and ``tau_l = tau (1, 0.8) (1 - 0.1 l)``; ``log_p_behaviour`` is
    that density. Returns the buffer, the raw ``gains [C, 2]``, and the
    current hyper-policy near the newest behaviour's: ``(eta [1, 2], tau [1,
    2])``.
    """
    buffer, _, _, _ = fixed_buffer(seed, filled, datasets, m)
    rng = np.random.default_rng(seed + 1000)
    dataset_id = np.arange(datasets * m) // m
    eta = np.array([-0.3, -0.2]) + 0.1 * dataset_id[:, None]
    spread = tau * np.array([1.0, 0.8]) * (1 - 0.1 * dataset_id[:, None])
    gains = eta + spread * rng.normal(size=eta.shape)
    log_p = [
        reference.log_gain_density(gains[e], eta[e], spread[e])
        for e in range(len(gains))
    ]
    buffer = buffer._replace(
        gains=jnp.asarray(gains)[:, None],
        log_p_behaviour=jnp.asarray(log_p)[:, None],
    )
    eta_now = np.array([-0.3, -0.2]) + 0.1 * (filled - 1) + 0.05
    tau_now = 0.9 * spread[(filled - 1) * m]
    return buffer, gains, jnp.asarray(eta_now)[None], jnp.asarray(tau_now)[None]


def assert_run_arrays_finite(arrays, chooses_nu):
    """Every array of an unswept run (``arrays.npz``) is finite, except the
    IWCV curves of the scenarios that fix ``nu``: those are NaN, not computed.

    ``chooses_nu``: ``[S]`` booleans, in the config's scenario order.
    """
    fixed = ~np.asarray(chooses_nu, bool)
    for key, value in arrays.items():
        if key.endswith(("/iwcv", "/iwcv_age")):
            assert np.all(np.isnan(value[fixed])), key
            assert np.all(np.isfinite(value[~fixed])), key
        else:
            assert np.all(np.isfinite(value)), key
