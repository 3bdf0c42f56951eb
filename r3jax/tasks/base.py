"""The task protocol shared by the plate and the arm.

A task is an immutable, hashable Python object (so it can be closed over by a
jitted function) with two pure functions in the style of gymnax and Brax::

    state = task.reset(key, params)          # s_1 ~ P_1
    state = task.step(state, action, params)  # s_{n+1} ~ P_T(. | s_n, a_n)

``state`` is a pytree (a ``NamedTuple``) with at least two fields:

* ``obs``: ``[A, d]``, the state vector ``s`` of every subsystem, which is what
  the policy's features see;
* ``reward``: ``[A]``, ``R(s_n, a_n, s_{n+1})`` of the transition that produced
  this state (zeros after ``reset``).

``params`` is a pytree of traced numbers (friction, initial-state ranges, ...),
so one compiled program serves a sweep over them. Both functions must be
vmappable over keys, states and actions.
"""

from typing import Any, Protocol

import jax


class Task(Protocol):
    """What the learning loop needs from a task."""

    num_subsystems: int  # A: independent 1-D action dimensions
    obs_dim: int  # d: size of each subsystem's state vector

    def default_params(self) -> Any:
        """The paper's settings, as a pytree of arrays."""
        ...

    def reset(self, key: jax.Array, params: Any) -> Any:
        """Draw an initial state ``s_1 ~ P_1``; ``state.obs: [A, d]``."""
        ...

    def step(self, state: Any, action: jax.Array, params: Any) -> Any:
        """Apply ``action: [A]`` (as sampled; the task clips it) for one step."""
        ...
