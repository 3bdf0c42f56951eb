"""The keys of a run's cells and trials, from the config's seed alone.

Every scenario and sweep point of a cell runs trial ``t`` from the same key
(common random numbers). :func:`trial_keys` is public as
:func:`r3jax.trial_keys`, so that research code can reproduce a runner's
scenario with :func:`r3jax.make_train`.
"""

import operator

import jax


def trial_keys(seed: int, trials: int, episodes: int) -> jax.Array:
    """The ``[trials]`` keys the runner gives the trials of the cell ``M =
    episodes`` of a config with this ``seed``.

    Every scenario and sweep point of the cell runs trial ``t`` from
    ``keys[t]`` (common random numbers), so ``jax.vmap(make_train(config),
    (0, None))(keys, hp)`` with a scenario's ``hp`` repeats its runs. They
    depend on ``M`` because each cell draws from its own key,
    ``fold_in(key(seed), M)``, then split into ``trials``: a cell's numbers
    stay the same whichever other cells the config lists (``episodes: [5]``
    and ``episodes: [5, 20]`` give ``M = 5`` the same arrays), and two cells
    never share noise.

    Raises:
      ValueError: for a seed outside [0, 2**32) (the runner's range), or a
        count that is not a positive integer.
    """
    trials = _integer("trials", trials, 1)
    return jax.random.split(cell_key(seed, episodes), trials)


def cell_key(seed: int, episodes: int) -> jax.Array:
    """The root key of the runner's cell ``M = episodes``, from which
    :func:`trial_keys` splits the trials' keys."""
    seed = _integer("seed", seed, 0, 2**32)
    return jax.random.fold_in(jax.random.key(seed), _integer("episodes", episodes, 1))


def _integer(name: str, value, low: int, high: int | None = None) -> int:
    """``value`` as an ``int`` in ``[low, high)``, else ``ValueError``."""
    try:
        number = None if isinstance(value, bool) else operator.index(value)
    except TypeError:
        number = None
    if number is None or number < low or (high is not None and number >= high):
        where = f"in [{low}, {high})" if high is not None else f"at least {low}"
        raise ValueError(f"{name} must be an integer {where}, got {value!r}")
    return number
