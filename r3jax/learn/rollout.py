"""Episodes of a task under a linear Gaussian policy, as ``lax.scan`` programs.

An episode starts from ``s_1 ~ P_1`` and takes ``N`` actions
``a_n = k^T phi(s_n) + sigma * eps_n``. The standard normal ``eps: [N, A]`` is
drawn from the episode's key independently of the policy, so two policies
rolled out with the same key see the same initial state and the same noise:
common random numbers, which is what makes the Monte Carlo comparison of
candidate policies in :func:`expected_return` sharp.

A task may end an episode early (``state.done``, :mod:`r3jax.tasks.base`).
Shapes stay static: all ``N`` steps are simulated, and ``Episodes.alive``
marks the decisions taken before termination; the rewards of every step count
in the return.
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.policy import GaussianPolicy, sample_action
from r3jax.tasks.base import Task, episode_done

Features = Callable[[jax.Array], jax.Array]


class Episodes(NamedTuple):
    """Recorded episodes; a leading batch axis ``[M, ...]`` when collected."""

    obs: jax.Array  # [N, A, d] states s_n at which the actions were taken
    actions: jax.Array  # [N, A] actions as drawn (before the task clips them)
    rewards: jax.Array  # [N, A] rewards r_n = R(s_n, a_n, s_{n+1})
    alive: jax.Array  # [N] bool: a_n was a decision (no earlier state was done)
    completed: jax.Array  # [] bool: no state of the episode, s_{N+1} included, was done


def alive_steps(done_after: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The step mask from the per-step termination flags.

    Args:
      done_after: ``[..., N]`` bools, ``done(s_{n+1})`` of each transition.

    Returns:
      ``(alive [..., N], completed [...])``: step ``n`` is alive when no state
      before ``s_n`` reported done (so the step that terminates an episode is
      its last decision, and a flag that drops back to False later changes
      nothing); ``completed`` when no state did, ``s_{N+1}`` included.
    """
    ended = jnp.cumsum(done_after, axis=-1) > 0  # [..., N] ended by s_{n+1}
    alive = jnp.concatenate([jnp.ones_like(ended[..., :1]), ~ended[..., :-1]], axis=-1)
    return alive, ~ended[..., -1]


def episode_start(key, task, params, num_steps, dtype) -> tuple[Any, jax.Array]:
    """An episode's randomness: ``s_1 ~ P_1`` and the noise ``eps: [N, A]``."""
    key_reset, key_noise = jax.random.split(key)
    noise = jax.random.normal(key_noise, (num_steps, task.num_subsystems), dtype)
    return task.reset(key_reset, params), noise


def _act(task, params, policy, features, state, eps):
    action = sample_action(policy, features(state.obs), eps)
    return action, task.step(state, action, params)


def rollout(
    key: jax.Array,
    task: Task,
    params: Any,
    policy: GaussianPolicy,
    features: Features,
    num_steps: int,
) -> Episodes:
    """One recorded episode of ``num_steps`` steps: leaves ``[N, A, ...]``."""
    state, noise = episode_start(key, task, params, num_steps, policy.sigma.dtype)
    return rollout_from(state, noise, task, params, policy, features)


def rollout_from(
    state: Any,
    noise: jax.Array,
    task: Task,
    params: Any,
    policy: GaussianPolicy,
    features: Features,
) -> Episodes:
    """A recorded episode from a drawn start (:func:`episode_start`)."""

    def step(state, eps):
        action, next_state = _act(task, params, policy, features, state, eps)
        record = (state.obs, action, next_state.reward, episode_done(next_state))
        return next_state, record

    _, (obs, actions, rewards, done_after) = jax.lax.scan(step, state, noise)
    return Episodes(obs, actions, rewards, *alive_steps(done_after))


class Evaluated(NamedTuple):
    """What the Monte Carlo estimate of ``J`` reads of unrecorded episodes."""

    returns: jax.Array  # [E, A] R(d), accumulated on the fly
    steps: jax.Array  # [E] decisions taken before termination (N if none ends)
    completed: jax.Array  # [E] bool: no state of the episode was done


def rollout_batch(
    states: Any,
    noise: jax.Array | tuple[jax.Array, ...],
    task: Task,
    params: Any,
    policy: GaussianPolicy,
    features: Features,
    num_recorded: int,
    gamma: float | jax.Array,
    policy_axis: int | None = None,
    time_major: bool = False,
) -> tuple[Episodes, Evaluated]:
    """A batch of ``B`` episodes from drawn starts, the first ``num_recorded``
    recorded and the others summarised on the fly.

    ``states``: ``[B, ...]`` starts and ``noise``: ``[B, N, A]``
    (:func:`episode_start`), or a tuple of parts ``[B_i, N, A]`` whose
    concatenation is the batch's noise: each step reads its slice of every
    part, so that a part fixed for a whole run (the evaluation's, in the
    loop) is not concatenated anew at every iteration. With ``time_major``
    every part is laid out ``[N, B_i, A]`` instead, as the step loop reads
    it: the loop draws the evaluation's noise so once per run, where a
    ``[B_i, N, A]`` part was transposed at every iteration;
    ``policy`` one for all (``policy_axis=None``) or
    one per episode (``policy_axis=0``, leaves ``[B, ...]``). Returns the
    recorded :class:`Episodes` ``[R, N, ...]`` (exactly :func:`rollout_from`'s)
    and, of the other ``B - R`` episodes, only what ``J`` needs
    (:class:`Evaluated`: the return as :func:`discounted_return` sums it, the
    steps taken, completion).

    One batch, one copy of the task's step in the compiled program (the MJX
    arm compiles for seconds per copy), but no record of the unrecorded
    episodes: writing ``[N, B, ...]`` records and transposing them to ``[B,
    N, ...]`` cost more than the evaluation's steps themselves
    (benchmarks/README.md, "Where the run phase goes").
    """
    r = num_recorded
    parts = noise if isinstance(noise, tuple) else (noise,)
    if not time_major:
        parts = tuple(jnp.swapaxes(part, 0, 1) for part in parts)  # [N, B_i, A]
    batch = sum(part.shape[1] for part in parts)
    num_sub, dtype = parts[0].shape[2], parts[0].dtype
    act = jax.vmap(
        lambda state, eps, policy: _act(task, params, policy, features, state, eps),
        (0, 0, policy_axis),
    )
    zero = jnp.zeros((batch - r,), bool)

    def step(carry, eps_parts):
        state, total, discount, ended, steps = carry
        eps = jnp.concatenate(eps_parts) if len(eps_parts) > 1 else eps_parts[0]
        action, next_state = act(state, eps, policy)
        done = episode_done(next_state)
        # The recorded episodes' observations from their own states: a task
        # whose obs is computed (the plate's stacks two leaves) then builds
        # the whole batch's only inside the policy's fused mean action.
        recorded = jax.tree.map(lambda x: x[:r], state)
        record = (recorded.obs, *(x[:r] for x in (action, next_state.reward, done)))
        steps = steps + (~ended).astype(steps.dtype)
        total = total + discount * next_state.reward[r:]
        carry = (next_state, total, discount * gamma, ended | done[r:], steps)
        return carry, record

    init = (
        states,
        jnp.zeros((batch - r, num_sub), dtype),
        jnp.ones((), dtype),
        zero,
        jnp.zeros(zero.shape, dtype),
    )
    carry, records = jax.lax.scan(step, init, parts)
    _, total, _, ended, steps = carry
    obs, actions, rewards, done_after = jax.tree.map(
        lambda x: jnp.swapaxes(x, 0, 1), records
    )
    episodes = Episodes(obs, actions, rewards, *alive_steps(done_after))
    return episodes, Evaluated(total, steps, ~ended)


def collect(
    key: jax.Array,
    task: Task,
    params: Any,
    policy: GaussianPolicy,
    features: Features,
    num_episodes: int,
    num_steps: int,
) -> Episodes:
    """``M`` independent recorded episodes: leaves ``[M, N, A, ...]``."""
    keys = jax.random.split(key, num_episodes)
    return jax.vmap(rollout, (0, None, None, None, None, None))(
        keys, task, params, policy, features, num_steps
    )


def discounted_return(
    key: jax.Array,
    task: Task,
    params: Any,
    policy: GaussianPolicy,
    features: Features,
    num_steps: int,
    gamma: float | jax.Array,
) -> jax.Array:
    """``R(d)`` of one episode, accumulated on the fly (nothing recorded): ``[A]``."""
    state, noise = episode_start(key, task, params, num_steps, policy.sigma.dtype)
    zero = jnp.zeros(task.num_subsystems, noise.dtype)

    def step(carry, eps):
        state, total, discount = carry
        _, next_state = _act(task, params, policy, features, state, eps)
        return (
            next_state,
            total + discount * next_state.reward,
            discount * gamma,
        ), None

    (_, total, _), _ = jax.lax.scan(
        step, (state, zero, jnp.ones((), noise.dtype)), noise
    )
    return total


def expected_return(
    key: jax.Array,
    task: Task,
    params: Any,
    policy: GaussianPolicy,
    features: Features,
    num_episodes: int,
    num_steps: int,
    gamma: float | jax.Array,
) -> jax.Array:
    """Monte Carlo estimate of ``J(theta)`` per subsystem: ``[A]``.

    ``J(theta) ~= (1 / E) sum_e R(d_e)`` over ``E = num_episodes`` episodes. Call
    it with the *same* ``key`` for every ``theta`` you compare: each episode
    then starts from the same state with the same noise (common random
    numbers), so differences between candidates are not drowned in sampling
    noise.
    """
    keys = jax.random.split(key, num_episodes)
    returns = jax.vmap(discounted_return, (0, None, None, None, None, None, None))(
        keys, task, params, policy, features, num_steps, gamma
    )
    return jnp.mean(returns, axis=0)
