"""XLA settings for the CPU: what MJX needs, and faster compiles.

XLA's CPU "fusion emitters" make the compiled cost of an MJX kinematic chain
grow roughly exponentially with its length, so the Barrett WAM task needs
``--xla_cpu_use_fusion_emitters=false``; LLVM -O2 instead of XLA's default -O3
makes r3jax's CPU compiles faster at a small cost in run time (numbers for
both in benchmarks/README.md). XLA reads ``XLA_FLAGS`` once, when JAX starts
its backend (the first computation or device query, not ``import jax``), so
the flags have to be in the environment before that.

Importing r3jax changes none of these settings. :func:`configure_cpu` applies
all of them, for code that opts in (the ``r3jax run`` command and the tests
do); building the arm task (:class:`r3jax.tasks.wam.Wam`) applies the MJX flag
alone, and importing it applies nothing.
"""

import importlib.util
import os
import re
import sys
import warnings

from r3jax import _jax_private

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
COMPILE_FLAG = "--xla_backend_optimization_level=2"
LOG_LEVEL_VAR = "TF_CPP_MIN_LOG_LEVEL"
QUIET_LOG_LEVEL = "3"
# ``import jax`` sets TF_CPP_MIN_LOG_LEVEL to this when it is unset.
_JAX_DEFAULT_LOG_LEVEL = "1"
_UNKNOWN = object()
# TF_CPP_MIN_LOG_LEVEL as the user left it, read while JAX is not loaded yet
# (``import r3jax`` imports this module first); _UNKNOWN when JAX came first.
_log_level_before_jax = (
    os.environ.get(LOG_LEVEL_VAR) if "jax" not in sys.modules else _UNKNOWN
)
_warned: set[str] = set()


def _backend_started() -> bool | None:
    """Whether JAX has started its backend; ``None`` when that cannot be told
    (:func:`r3jax._jax_private.backends_started`)."""
    return _jax_private.backends_started()


def _accelerator_plugin_installed() -> bool:
    # GPU and TPU support arrives as JAX plugins (the jax_plugins namespace)
    # or as libtpu.
    return any(importlib.util.find_spec(name) for name in ("jax_plugins", "libtpu"))


#: What is lost when a flag misses the backend's start, for the warning.
_CONSEQUENCES = {
    CPU_FLAG: "MJX kinematic chains (the Barrett WAM task) will run about 100x "
    "slower on the CPU",
    COMPILE_FLAG: "CPU compiles will use XLA's slower default, LLVM -O3",
}


def _warn_too_late(flags: list[str], started: bool | None, stacklevel: int) -> None:
    """Warn, once per flag, that ``flags`` can no longer take effect."""
    flags = [flag for flag in flags if flag not in _warned]
    if not flags:
        return
    _warned.update(flags)
    state = "has already started" if started else "may have started"
    wanted = " ".join(flags)
    warnings.warn(
        f"The JAX backend {state} without XLA_FLAGS={wanted}; "
        + "; ".join(_CONSEQUENCES[flag] for flag in flags)
        + ". Set the flags in the environment before starting Python (export "
        f"XLA_FLAGS='{wanted}'), or call r3jax.configure_cpu() before the first "
        "JAX computation.",
        RuntimeWarning,
        stacklevel=stacklevel + 1,
    )


#: What XLA's parser of ``XLA_FLAGS`` skips between flags.
_WHITESPACE = " \t\r\n"
#: One flag as XLA reads ``XLA_FLAGS`` (``xla/parse_flags_from_env.cc``, then
#: tsl's flag parser): ``--name``, ``--name=value``, or a value in single
#: quotes or in double quotes (with backslash escapes), up to whitespace.
_FLAG = re.compile(
    r"""--[A-Za-z0-9_][-A-Za-z0-9_]*"""
    r"""(?:=(?:'[^']*'|"(?:\\.|[^"\\])*"|[^'" \t\r\n][^ \t\r\n]*)?)?"""
    r"""(?=[ \t\r\n]|$)"""
)


def names_a_flag_file(flags: str) -> bool:
    """Whether XLA reads ``flags`` (an ``XLA_FLAGS`` value) as the name of a
    file of flags: it does so when the value is not empty and does not start,
    after whitespace, with ``-``."""
    stripped = flags.lstrip(_WHITESPACE)
    return bool(stripped) and not stripped.startswith("-")


def xla_flags_problem(flags: str | None = None) -> str | None:
    """What XLA would abort on, or silently ignore, in ``XLA_FLAGS`` (or in
    ``flags``), read without starting XLA; ``None`` when its syntax is sound.

    XLA reads the variable once, as its backend starts, and aborts the process
    on a file it cannot read or a flag it does not know, and stops reading at
    the first item that is not a flag (ignoring the rest, r3jax's flags
    included). Checked: a value that names a file (it does not start with
    ``--``) names one that can be read, and every item of the value or of
    that file is ``--name`` or ``--name=value`` (a value may be quoted).
    Whether XLA knows each name and accepts each value cannot be told
    without starting XLA, in a process of its own: those still abort there,
    with XLA's own message.
    """
    value = os.environ.get("XLA_FLAGS", "") if flags is None else flags
    where = f"XLA_FLAGS={value!r}"
    text = value
    if names_a_flag_file(value):
        try:
            with open(value, "rb") as handle:
                text = handle.read().decode("utf-8", "replace")
        except OSError as error:
            return (
                f"{where}: XLA reads a value that does not start with -- as the "
                f"name of a file of flags, and this one cannot be read "
                f"({error.strerror or error})"
            )
        where = f"the file of flags that XLA_FLAGS names ({value!r})"
    position = len(text) - len(text.lstrip(_WHITESPACE))
    while position < len(text):
        match = _FLAG.match(text, position)
        if match is None:
            item = re.split(f"[{_WHITESPACE}]", text[position:], maxsplit=1)[0]
            return f"{where}: {item!r} is not a flag of the form --name or --name=value"
        rest = text[match.end() :]
        position = len(text) - len(rest.lstrip(_WHITESPACE))
    return None


def _add_flag(flag: str, *, cpu_only: bool = False) -> tuple[bool, bool]:
    """Append ``flag`` to ``XLA_FLAGS`` unless it is set or it is too late.

    A value the user set for the same option is left alone, and so is an
    ``XLA_FLAGS`` that names a file of flags (:func:`names_a_flag_file`),
    since anything appended to it would name no file. Returns ``(in effect,
    too late)``: whether the flag is (or will be) in effect, and whether it is
    not because the backend has (or may have) started. ``cpu_only`` skips the
    flag when an accelerator plugin is installed.
    """
    name = flag.split("=")[0]
    flags = os.environ.get("XLA_FLAGS", "")
    if names_a_flag_file(flags):
        return False, False
    if name in flags:
        return flag in flags.split(), False
    if cpu_only and _accelerator_plugin_installed():
        return False, False
    if _backend_started() is not False:
        return False, True
    os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
    return True, False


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
    in_effect, too_late = _add_flag(CPU_FLAG)
    if too_late:
        _warn_too_late([CPU_FLAG], _backend_started(), stacklevel=2)
    return in_effect


def _user_chose_log_level() -> bool:
    level = os.environ.get(LOG_LEVEL_VAR)
    if level is None:
        return False
    if level != _JAX_DEFAULT_LOG_LEVEL:
        return True
    # "1" is also what ``import jax`` writes there when the variable is unset:
    # it is the user's only if it was there before JAX loaded.
    return _log_level_before_jax not in (None, _UNKNOWN)


def quiet_cpu_cache_warnings() -> bool:
    """Hide XLA's C++ log below FATAL, unless the user chose a level.

    With JAX's persistent compilation cache on (the runner's default), every
    load of a cached CPU executable logs a screen-long "Target machine feature
    +prefer-no-gather is not supported" error although the entry was compiled
    on the same machine: the loader counts LLVM tuning preferences as ISA
    features (openxla/xla#44565). The entry is used all the same.

    Before JAX loads, this sets ``TF_CPP_MIN_LOG_LEVEL=3`` unless the variable
    is set. Afterwards the variable has been read already (and ``import jax``
    sets it to 1 when unset), so this sets XLA's level directly, through
    jaxlib's ``absl_set_min_log_level`` (:mod:`r3jax._jax_private`), unless
    the user had set the variable before JAX loaded (or to anything but 1);
    the variable is updated to match.
    Set ``TF_CPP_MIN_LOG_LEVEL`` (e.g. to 0) to see XLA's C++ log again.

    Returns:
        True when the quiet level is (or will be) in effect.
    """
    if "jax" not in sys.modules:
        os.environ.setdefault(LOG_LEVEL_VAR, QUIET_LOG_LEVEL)
        return os.environ[LOG_LEVEL_VAR] == QUIET_LOG_LEVEL
    if _user_chose_log_level():
        return os.environ[LOG_LEVEL_VAR] == QUIET_LOG_LEVEL
    try:
        _jax_private.set_xla_log_level(int(QUIET_LOG_LEVEL))
    except Exception:  # noqa: BLE001  (a jaxlib without it: leave the log as is)
        return False
    os.environ[LOG_LEVEL_VAR] = QUIET_LOG_LEVEL
    return True


def prefer_fast_cpu_compiles() -> bool:
    """Let XLA's CPU backend optimise with LLVM -O2 instead of -O3.

    For r3jax's programs XLA then compiles much faster, the compiled code runs
    a little slower, and the choices of nu in the Fig. 6 sweep stay the same
    (returns move by float rounding; benchmarks/README.md has the numbers).
    Skipped when ``XLA_FLAGS`` already sets the level, when the backend has
    started, and when an accelerator plugin is installed (the flag is global
    and would apply to the GPU's code generator too).

    Returns:
        True when the flag is (or will be) in effect.
    """
    return _add_flag(COMPILE_FLAG, cpu_only=True)[0]


def configure_cpu() -> dict[str, bool]:
    """Apply r3jax's CPU settings; call it before the first JAX computation.

    ``import r3jax`` changes no global setting. Research code that wants what
    ``r3jax run`` uses calls this once, early:

    * ``--xla_cpu_use_fusion_emitters=false`` in ``XLA_FLAGS``
      (:func:`ensure_cpu_flags`), which MJX needs on the CPU;
    * ``--xla_backend_optimization_level=2`` in ``XLA_FLAGS``
      (:func:`prefer_fast_cpu_compiles`): faster compiles for slightly slower
      code, on CPU-only machines;
    * XLA's C++ log quietened (:func:`quiet_cpu_cache_warnings`), which hides
      a spurious error on every load from the persistent compilation cache.

    Settings the user made (a flag in ``XLA_FLAGS``, a ``TF_CPP_MIN_LOG_LEVEL``)
    win. The flags are read when JAX starts its backend: called after that,
    this warns once, saying what to do, and the flags do not take effect.

    Returns:
        ``{"no_fusion_emitters": bool, "llvm_o2": bool, "quiet_log": bool}``:
        which settings are (or will be) in effect.
    """
    fusion, fusion_late = _add_flag(CPU_FLAG)
    fast, fast_late = _add_flag(COMPILE_FLAG, cpu_only=True)
    late = [
        flag
        for flag, too_late in ((CPU_FLAG, fusion_late), (COMPILE_FLAG, fast_late))
        if too_late
    ]
    if late:
        _warn_too_late(late, _backend_started(), stacklevel=2)
    return {
        "no_fusion_emitters": fusion,
        "llvm_o2": fast,
        "quiet_log": quiet_cpu_cache_warnings(),
    }
