"""Shared fixtures. Compiled functions are shared across tests by module scope."""

import jax
import numpy as np
import pytest

import r3jax

# Before any test computes (XLA reads its flags when the backend starts): the
# suite compiles many programs, so it uses the CPU settings of ``r3jax run``.
r3jax.configure_cpu()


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
