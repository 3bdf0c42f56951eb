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

and optionally a third:

* ``done``: ``[]`` bool, True once the episode has ended (in the style of Brax
  and gymnax). The transition that produced a ``done`` state is the episode's
  last decision: the loop masks every later step out of the sufficient
  statistics, the trajectory likelihoods and so every importance weight and
  IWCV score (``docs/design.md``, D11). Once a state reports ``done`` the
  episode stays over, whatever later states say (``reset`` returns a state
  that is not done). A task without the field
  never ends. Shapes stay static: ``step`` is still called for all ``N``
  steps, and the rewards it reports after termination still count in the
  return (the task decides what an ended episode pays: the arm charges -1 per
  remaining step, a task that should pay nothing returns zeros).

``obs`` may be a property computed from other fields. For speed, carry each
state component as its own leaf and build ``obs`` there: the plate's step
runs twice as fast with ``x`` and ``xdot`` as separate ``[A]`` arrays as with
one stacked ``[A, 2]`` field (:class:`r3jax.tasks.plate.PlateState`).

``params`` is a pytree of traced numbers (friction, initial-state ranges, ...),
so one compiled program serves a sweep over them. Both functions must be
vmappable over keys, states and actions.
"""

from typing import Any, Protocol

import jax
import jax.numpy as jnp


class Task(Protocol):
    """What the learning loop needs from a task.

    Optionally, ``subsystem_names: tuple[str, ...]`` (``A`` names) labels the
    subsystems in summaries and plots.
    """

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


def episode_done(state: Any) -> jax.Array:
    """``state.done`` as a bool array, or ``False`` for a task that never ends."""
    done = getattr(state, "done", None)
    if done is None:
        return jnp.zeros(jnp.shape(state.reward)[:-1], bool)
    return jnp.asarray(done, bool)


#: What :func:`check_task` requires of a task object.
PROTOCOL_MEMBERS = ("num_subsystems", "obs_dim", "default_params", "reset", "step")


def check_task(task: Any, name: str = "task") -> None:
    """Raise ``ValueError`` unless ``task`` has the protocol's members.

    Also checks that ``num_subsystems`` and ``obs_dim`` are positive integers
    and that the task is hashable (it is static configuration of a jitted
    program).
    """
    missing = [m for m in PROTOCOL_MEMBERS if not hasattr(task, m)]
    if missing:
        raise ValueError(
            f"{name} ({type(task).__name__}) lacks the task protocol's "
            f"{', '.join(missing)} (see r3jax.tasks.base)"
        )
    for member in ("default_params", "reset", "step"):
        if not callable(getattr(task, member)):
            raise ValueError(f"{name}: {member} must be callable")
    for member in ("num_subsystems", "obs_dim"):
        value = getattr(task, member)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(
                f"{name}: {member} must be a positive integer, got {value!r}"
            )
    try:
        hash(task)
    except TypeError:
        raise ValueError(f"{name} must be hashable: it is closed over by jit") from None


def subsystem_names(task: Any) -> tuple[str, ...]:
    """``task.subsystem_names`` if it has them, else ``("0", "1", ...)``."""
    names = getattr(task, "subsystem_names", None)
    if names is None:
        return tuple(str(i) for i in range(task.num_subsystems))
    return tuple(names)
