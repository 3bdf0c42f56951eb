"""The linear Gaussian policy of Eq. (4), one independent model per subsystem.

For a subsystem with state ``s`` and features ``phi(s) = (phi_1(s), ..., phi_b(s))``

    pi(a | s; theta) = N(a; k^T phi(s), sigma^2),      theta = (k, sigma).

Several action dimensions are handled, as the paper suggests, by concatenating
independent one-dimensional models: ``k: [A, b]`` and ``sigma: [A]`` hold one
row per subsystem (the plate has ``A = 1``; the arm has roll and pitch).

Feature maps take a task's observation ``obs: [..., A, d]`` to
``phi: [..., A, b]``. The paper uses ``phi(s) = s`` (:func:`linear_features`).
To add a basis, write any pure function of that signature and pass it wherever
``features=`` is accepted; it must be hashable (a module-level function, or a
``functools.partial`` of one) because it is static configuration. Examples:

* a bias term: :func:`affine_features` appends a constant 1;
* radial basis functions: ``phi_i(s) = exp(-|s - c_i|^2 / (2 w^2))`` for
  centres ``c: [b, d]``, i.e. ``jnp.exp(-sum((obs[..., None, :] - c) ** 2, -1)
  / (2 * w**2))``, wrapped in ``functools.partial`` with ``c`` as a tuple.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp


class GaussianPolicy(NamedTuple):
    """Parameters of ``A`` independent linear Gaussian policies."""

    k: jax.Array  # [A, b] feature gains
    sigma: jax.Array  # [A] exploration standard deviations


def linear_features(obs: jax.Array) -> jax.Array:
    """``phi(s) = s``, the paper's choice: ``[..., A, d] -> [..., A, d]``."""
    return obs


def affine_features(obs: jax.Array) -> jax.Array:
    """``phi(s) = (s, 1)``: ``[..., A, d] -> [..., A, d + 1]``."""
    return jnp.concatenate([obs, jnp.ones_like(obs[..., :1])], axis=-1)


def mean_action(policy: GaussianPolicy, phi: jax.Array) -> jax.Array:
    """``k^T phi(s)`` per subsystem: ``phi: [..., A, b] -> [..., A]``."""
    return jnp.sum(policy.k * phi, axis=-1)


def sample_action(
    policy: GaussianPolicy, phi: jax.Array, noise: jax.Array
) -> jax.Array:
    """``a = k^T phi(s) + sigma * eps`` for standard normal ``noise: [..., A]``.

    Taking the noise as an argument (rather than a key) lets callers compare
    policies under common random numbers: the same ``eps`` for every ``theta``.
    """
    return mean_action(policy, phi) + policy.sigma * noise


def log_likelihood(
    policy: GaussianPolicy, phi: jax.Array, actions: jax.Array
) -> jax.Array:
    """``log pi(a | s; theta)`` of Eq. (4), elementwise: ``[..., A]``.

    Args:
      policy: ``k: [A, b]``, ``sigma: [A]``.
      phi: ``[..., A, b]`` features of the states.
      actions: ``[..., A]`` actions as drawn (before any clipping by the task).
    """
    z = (actions - mean_action(policy, phi)) / policy.sigma
    return -0.5 * z**2 - jnp.log(policy.sigma) - 0.5 * math.log(2 * math.pi)
