"""XLA settings for the CPU: what MJX needs, and faster compiles.

XLA's CPU "fusion emitters" make the compiled cost of an MJX kinematic chain grow
roughly exponentially with its length: on this project's 2-core machines a 7-joint
chain's ``mjx.kinematics`` took 93 ms with them and 0.5 ms with
``--xla_cpu_use_fusion_emitters=false`` (shared/DESIGN-NOTES.md). XLA reads
``XLA_FLAGS`` once, when JAX starts its backend (the first computation or device
query, not ``import jax``), so the flag has to be in the environment before that.
"""

import importlib.util
import os
import sys
import warnings

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
_FLAG_NAME = CPU_FLAG.split("=")[0]
_warned = False


def _backend_started() -> bool | None:
    """Whether JAX has started its backend; ``None`` when that cannot be told.

    jax 0.9 and 0.10 expose ``jax._src.xla_bridge.backends_are_initialized``;
    older and newer versions may not, hence the fallbacks.
    """
    try:
        from jax._src import xla_bridge
    except ImportError:
        return None
    probe = getattr(xla_bridge, "backends_are_initialized", None)
    if probe is not None:
        try:
            return bool(probe())
        except Exception:
            return None
    backends = getattr(xla_bridge, "_backends", None)
    return None if backends is None else len(backends) > 0


def ensure_cpu_flags() -> bool:
    """Put ``--xla_cpu_use_fusion_emitters=false`` into ``XLA_FLAGS`` in time.

    Appends the flag when ``XLA_FLAGS`` does not mention it yet and the backend
    has not started. A value the user set explicitly (``=true`` or ``=false``) is
    left alone. If the backend already started without the flag, the setting can
    no longer take effect: this warns once, saying what to do, and changes
    nothing.

    Returns:
        True when the flag is (or will be) in effect, False otherwise.
    """
    global _warned
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG_NAME in flags:
        return CPU_FLAG in flags.split()
    started = _backend_started()
    if started is False:
        os.environ["XLA_FLAGS"] = f"{flags} {CPU_FLAG}".strip()
        return True
    if not _warned:
        _warned = True
        state = "has already started" if started else "may have started"
        warnings.warn(
            f"The JAX backend {state} without XLA_FLAGS={CPU_FLAG}; MJX "
            "kinematic chains (the Barrett WAM task) will run about 100x slower "
            "on the CPU. Set the flag in the environment before starting Python "
            f"(export XLA_FLAGS='{CPU_FLAG}'), or import r3jax before the first "
            "JAX computation.",
            RuntimeWarning,
            stacklevel=2,
        )
    return False


def quiet_cpu_cache_warnings() -> None:
    """Hide XLA's C++ error log unless the user chose a level, before JAX loads.

    With JAX's persistent compilation cache on (the runner's default), every
    load of a cached CPU executable logs a screen-long "Target machine feature
    +prefer-no-gather is not supported" error although the entry was compiled
    on the same machine: the loader counts LLVM tuning preferences as ISA
    features (openxla/xla#44565). The entry is used all the same. The level is
    read when jaxlib loads, so this only acts while ``jax`` is not imported
    yet; set ``TF_CPP_MIN_LOG_LEVEL`` (e.g. to 0) to see XLA's C++ log again.
    """
    if "jax" not in sys.modules:
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


COMPILE_FLAG = "--xla_backend_optimization_level=2"


def _accelerator_plugin_installed() -> bool:
    # GPU and TPU support arrives as JAX plugins (the jax_plugins namespace)
    # or as libtpu.
    return any(importlib.util.find_spec(name) for name in ("jax_plugins", "libtpu"))


def prefer_fast_cpu_compiles() -> bool:
    """Let XLA's CPU backend optimise with LLVM -O2 instead of -O3.

    Measured on this project's 2-core CPU for one Fig. 6 cell (M = 20, 20
    trials, 3 scenarios; ``python benchmarks/plate_sweep.py``): XLA's compile
    falls from 2.4 s to 1.1 s, the run grows by about 5 %, and every choice of
    nu in the Fig. 6 sweep stays the same (returns move by float rounding,
    below 4e-5). Skipped when ``XLA_FLAGS`` already sets the level, when the
    backend has started, and when an accelerator plugin is installed (the flag
    is global and would apply to the GPU's code generator too).

    Returns:
        True when the flag is (or will be) in effect.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" in flags:
        return COMPILE_FLAG in flags.split()
    if _backend_started() is not False or _accelerator_plugin_installed():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {COMPILE_FLAG}".strip()
    return True
