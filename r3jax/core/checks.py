"""Argument checks for the public estimators :func:`~r3jax.core.aiw.aiw_fit`
and :func:`~r3jax.core.iwcv.iwcv_scores`.

Shapes and dtypes are static, so they are checked always, also while tracing
under ``jit`` or ``vmap``. Values can only be checked when an argument is
concrete (a NumPy or JAX array, a Python number: not a tracer); the checks
then raise ``ValueError`` naming the argument. Each function below skips the
value part for a traced argument.
"""

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x) -> bool:
    """Whether ``x`` holds values now (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def shape(name: str, x, expected: tuple) -> tuple:
    """Check ``x``'s shape against ``expected`` (``None`` matches any size);
    returns the shape. Sizes given as ``int`` must match exactly."""
    actual = np.shape(x)
    if len(actual) != len(expected) or any(
        want is not None and have != want
        for have, want in zip(actual, expected, strict=True)
    ):
        axes = ", ".join("?" if want is None else str(want) for want in expected)
        raise ValueError(f"{name} must have shape [{axes}], got {list(actual)}")
    return actual


def finite(name: str, x, where=None) -> None:
    """Every entry of a concrete ``x`` must be finite (only those where the
    optional boolean ``where``, broadcast to ``x``, is true)."""
    if is_concrete(x) and (where is None or is_concrete(where)):
        values = np.asarray(x)
        bad = ~np.isfinite(values)
        if where is not None:
            bad &= np.broadcast_to(np.asarray(where, bool), values.shape)
        if np.any(bad):
            raise ValueError(
                f"{name} must be finite: {int(np.sum(bad))} of {values.size} "
                "entries are NaN or infinite"
            )


def in_unit_interval(name: str, x) -> None:
    """Every entry of a concrete ``x`` must be finite and lie in [0, 1]."""
    finite(name, x)
    if is_concrete(x):
        values = np.asarray(x)
        if np.any((values < 0) | (values > 1)):
            raise ValueError(f"{name} must lie in [0, 1], got {values.tolist()}")


def _dtype(x) -> np.dtype:
    return np.dtype(x.dtype) if hasattr(x, "dtype") else np.asarray(x).dtype


def booleans(name: str, x) -> None:
    """``x`` (an optional mask) must have a boolean dtype."""
    if x is not None and _dtype(x) != np.bool_:
        raise ValueError(f"{name} must be booleans, got dtype {_dtype(x)}")


def fold_ids(name: str, ids, num_folds: int, mask=None) -> None:
    """Integer fold ids; when concrete, each used one in ``[0, num_folds)``."""
    if not np.issubdtype(_dtype(ids), np.integer):
        raise ValueError(f"{name} must be integers, got dtype {_dtype(ids)}")
    if is_concrete(ids) and (mask is None or is_concrete(mask)):
        values = np.asarray(ids)
        used = np.ones(values.shape, bool) if mask is None else np.asarray(mask)
        outside = used & ((values < 0) | (values >= num_folds))
        if np.any(outside):
            raise ValueError(
                f"{name} must lie in [0, K) = [0, {num_folds}), got "
                f"{sorted(set(values[outside].tolist()))}"
            )


def episodes(phi, actions, mask=None, step_mask=None) -> tuple[int, int]:
    """The per-step arguments every estimator takes: ``phi [E, N, b]``,
    ``actions [E, N]``, an optional episode ``mask [E]`` and ``step_mask [E,
    N]``; shapes and dtypes always, and finiteness of the steps left on when
    concrete (the steps after termination are never read). Returns ``(E, N)``.
    """
    num_episodes, num_steps, _ = shape("phi", phi, (None, None, None))
    shape("actions", actions, (num_episodes, num_steps))
    if mask is not None:
        shape("mask", mask, (num_episodes,))
        booleans("mask", mask)
    if step_mask is not None:
        shape("step_mask", step_mask, (num_episodes, num_steps))
        booleans("step_mask", step_mask)
    finite("phi", phi, where=None if step_mask is None else step_mask[..., None])
    finite("actions", actions, where=step_mask)
    return num_episodes, num_steps


def steps_usable(phi, actions, step_mask):
    """Traced: whether every step left on has finite ``phi`` and ``actions``."""
    alive = jnp.ones(jnp.shape(actions), bool) if step_mask is None else step_mask
    return jnp.all(jnp.isfinite(phi) | ~alive[..., None]) & jnp.all(
        jnp.isfinite(actions) | ~alive
    )
