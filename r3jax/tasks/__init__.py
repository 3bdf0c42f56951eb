"""Tasks (environments) as pure ``reset`` / ``step`` functions.

A task controls ``A`` independent one-dimensional *subsystems* (the plate has
one; the Barrett WAM has two, roll and pitch). Each subsystem observes its own
state vector of size ``d`` and receives its own reward, so every array a task
returns carries a leading subsystem axis: ``obs: [A, d]``, ``reward: [A]``,
``action: [A]``. See :mod:`r3jax.tasks.base` for the protocol.
"""

from r3jax.tasks.base import Task
from r3jax.tasks.plate import Plate, PlateParams

__all__ = ["Task", "Plate", "PlateParams", "Wam", "WamParams"]


def __getattr__(name):
    # The arm task imports MuJoCo and MJX; load it only when asked for.
    if name in ("Wam", "WamParams"):
        from r3jax.tasks import wam

        return getattr(wam, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
