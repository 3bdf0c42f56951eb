"""An example user task: the ball-on-plate of Sec. 3.3 on a plate with edges.

The ball rolls off once ``|x| > half_length``; the episode then ends (``done``)
and every remaining step pays ``fall_reward``. Run it with ``task:
experiments.finite_plate:FinitePlate`` (see configs/finite_plate.yaml).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp


class FinitePlateParams(NamedTuple):  # traced: a sweep may vary any field
    half_length: float = 0.6  # [m]; off beyond it
    fall_reward: float = -2.0  # per step once off
    init_low: tuple = (-0.5, 0.0)  # P_1 corners of (x, xdot)
    init_high: tuple = (0.5, 0.0)


class FinitePlateState(NamedTuple):
    obs: jax.Array  # [1, 2]: (x, xdot)
    reward: jax.Array  # [1]
    done: jax.Array  # []: the ball has left the plate


class FinitePlate:
    num_subsystems, obs_dim = 1, 2

    def default_params(self) -> FinitePlateParams:
        return FinitePlateParams(*map(jnp.asarray, FinitePlateParams()))

    def reset(self, key, params):
        low, high = params.init_low, params.init_high
        s = jax.random.uniform(key, (2,), minval=low, maxval=high)
        return FinitePlateState(s[None], jnp.zeros(1), jnp.array(False))

    def step(self, state, action, params):
        x, xdot = state.obs[0]
        angle = jnp.clip(action[0], -jnp.pi / 4, jnp.pi / 4)
        xdot = xdot + 0.05 * (-(0.5 / 3.0) * xdot - 9.8 * jnp.sin(angle))
        s = jnp.stack([x + 0.05 * xdot, xdot])
        done = state.done | (jnp.abs(s[0]) > params.half_length)
        reward = -(s[0] ** 2) - 0.5 * s[1] ** 2 - 0.1 * angle**2
        reward = jnp.where(done, params.fall_reward, reward)
        obs = jnp.where(done, state.obs, s[None])  # frozen once off
        return FinitePlateState(obs, reward[None], done)
