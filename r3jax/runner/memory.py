"""What a cell's program will hold in memory, estimated from its shapes.

A config whose sizes cannot fit (``trials: 10**9``, ``eval_episodes:
10**7``, ``steps: 10**9``) would otherwise grow until the machine runs out of
memory, or abort inside XLA, after compiling for a while. Before anything is
compiled, the kind adds up the arrays a cell's program must hold at once,
from the config's static sizes and the task's state (``kind.memory``, with
the helpers here), and the runner
refuses a cell whose estimate exceeds the memory available (or
``--max-memory``), naming the estimate and the key that contributes most.

The estimate is a lower bound on the program's peak, not a model of XLA's
buffer assignment: it counts each large array once (float32), and the
runner refuses at a margin below the limit (:data:`HEADROOM`). Its job is to
catch sizes that are orders of magnitude off, early and with a clear answer.
"""

import math
import os
import re

import jax
import jax.numpy as jnp

from r3jax.learn.family import FLOAT, fold_split_key, held_out_fit_bytes

__all__ = ["FLOAT", "held_out_fit_bytes"]

#: Refuse when the estimate exceeds this fraction of the limit: XLA's
#: temporaries come on top of the arrays counted here.
HEADROOM = 0.5


def state_bytes(task) -> int:
    """Bytes of one task state (``reset``'s output), from its shapes alone."""
    params = task.default_params()
    state = jax.eval_shape(task.reset, jax.random.key(0), params)
    return sum(
        math.prod(leaf.shape) * jnp.dtype(leaf.dtype).itemsize
        for leaf in jax.tree.leaves(state)
    )


def split_by_folds(parts: dict, size: float, folds: int, split: int, key: str):
    """Add ``size`` bytes of an array over ``K`` folds and ``split`` episodes
    to ``parts``, under the key :func:`r3jax.learn.family.fold_split_key`
    charges it to."""
    parts[fold_split_key(folds, split, key)] += size


def cell_bytes(kind, config, task, num_points: int, episodes: int) -> dict[str, float]:
    """Estimated bytes of one cell's program, by the key that scales each part:
    the kind's estimate (``kind.memory``), a mapping ``{key: bytes}`` whose
    sum is the estimate. ``trials`` scales every part, so each part is
    attributed to the other key that makes it large."""
    return kind.memory(config, task, num_points, episodes)


def check_memory(kind, config, task, num_points: int, source: str, limit: str | None):
    """Refuse, before compiling, a cell too big for the memory (ConfigError).

    The estimate (:func:`cell_bytes`) is compared with :data:`HEADROOM` of
    ``--max-memory``, or of the memory available now; the message names the
    key that contributes most.
    """
    from r3jax.runner.config import ConfigError

    if limit is not None:
        try:
            total = parse_size(limit)
        except ValueError as error:
            raise ConfigError(source, "--max-memory", str(error)) from None
        where = f"--max-memory {limit}"
    else:
        total = available_bytes()
        where = "the memory available"
        if total is None:
            return
    for m in config.episodes:
        parts = cell_bytes(kind, config, task, num_points, m)
        need = sum(parts.values())
        if need > HEADROOM * total:
            key = max(parts, key=parts.get)
            raise ConfigError(
                source,
                key,
                f"a cell of M = {m} would hold about {human(need)} "
                f"({human(parts[key])} through {key}), more than "
                f"{HEADROOM:.0%} of {where} ({human(total)}): "
                f"reduce {key}, trials or the sweep, or raise --max-memory",
            )


def available_bytes() -> int | None:
    """The memory this process may still use: MemAvailable, else None."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


def parse_size(text: str) -> int:
    """``"8G"``, ``"512M"``, ``"1.5T"`` or a plain number of bytes."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?)i?B?\s*", text, re.I)
    if not match:
        raise ValueError(f"expected a size such as 8G or 512M, got {text!r}")
    value = float(match.group(1)) * _UNITS[match.group(2).upper()]
    if not value > 0:
        raise ValueError(f"a size must be positive, got {text!r}")
    return int(value)


def human(size: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if size < 1024 or unit == "PiB":
            return f"{size:.3g} {unit}"
        size /= 1024
    return f"{size:.3g} PiB"
