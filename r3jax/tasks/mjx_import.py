"""MuJoCo MJX, imported on first use rather than when a task module loads.

mujoco-mjx 3.17 prints "Failed to import warp" to stdout as it is imported,
when the optional MuJoCo Warp backend is absent; r3jax never uses Warp. So
that importing :mod:`r3jax.tasks.wam` leaves stdout alone, the task asks
:func:`load_mjx` for the module when it builds or steps its physics, and the
first import's stdout is dropped there.
"""

import contextlib
import io
import sys
import threading
from types import ModuleType

# Cells are traced side by side, in threads: one swap of sys.stdout at a time.
_IMPORTING = threading.Lock()


def load_mjx() -> ModuleType:
    """``mujoco.mjx``, imported (its stdout dropped) if it is not yet."""
    with _IMPORTING:
        module = sys.modules.get("mujoco.mjx")
        if module is None:
            with contextlib.redirect_stdout(io.StringIO()):
                from mujoco import mjx as module
        return module
