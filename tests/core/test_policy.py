"""The linear Gaussian policy of Eq. (4) and the returns of Eq. (9)."""

import math

import jax.numpy as jnp
import numpy as np

from r3jax.core.policy import (
    GaussianPolicy,
    affine_features,
    linear_features,
    log_likelihood,
    sample_action,
)
from r3jax.core.returns import discounted_returns, transform_returns
from tests import reference

POLICY = GaussianPolicy(
    k=jnp.array([[0.5, -0.25], [1.0, 2.0]]), sigma=jnp.array([0.2, 0.5])
)


def test_log_likelihood_matches_formula():
    phi = jnp.array([[0.3, -0.1], [0.2, 0.4]])  # [A, b]
    actions = jnp.array([0.1, 1.5])
    got = log_likelihood(POLICY, phi, actions)
    for a in range(2):
        expected = reference.log_pi(
            float(actions[a]),
            np.asarray(phi[a]),
            np.asarray(POLICY.k[a]),
            float(POLICY.sigma[a]),
        )
        np.testing.assert_allclose(got[a], expected, rtol=1e-6)


def test_sample_action_is_mean_plus_scaled_noise():
    phi = jnp.ones((2, 2))
    got = sample_action(POLICY, phi, jnp.array([1.0, -2.0]))
    np.testing.assert_allclose(got, [0.25 + 0.2, 3.0 - 1.0], rtol=1e-6)


def test_feature_maps():
    obs = jnp.arange(6.0).reshape(3, 1, 2)
    np.testing.assert_array_equal(linear_features(obs), obs)
    affine = affine_features(obs)
    assert affine.shape == (3, 1, 3)
    np.testing.assert_array_equal(affine[..., 2], 1.0)


def test_discounted_returns():
    rewards = jnp.array([[[-1.0], [-2.0], [-4.0]]])  # [E=1, N=3, A=1]
    got = discounted_returns(rewards, 0.5)
    np.testing.assert_allclose(got, [[-1.0 - 1.0 - 1.0]])


def test_transform_is_eq9_in_its_domain_and_clamped_outside():
    returns = jnp.array([-3.0, -0.1, -2e-5, -1e-5, 0.0, 5.0])
    got = np.asarray(transform_returns(returns))
    np.testing.assert_allclose(
        got[:2], -1.0 / (1e-5 + np.array([-3.0, -0.1])), rtol=1e-6
    )
    assert np.all(got > 0) and np.all(np.isfinite(got))
    np.testing.assert_allclose(got[2:], 1e5, rtol=1e-5)
    assert np.all(np.diff(got) >= 0), "the transform must not decrease with R"
    assert math.isclose(
        float(transform_returns(jnp.array(-1.0))), 1 / (1 - 1e-5), rel_tol=1e-6
    )
