"""Cells, and what every experiment kind uses to run one: the task, the sweep's
points, trial keys, and timed compiles.

A *cell* is one value of ``M`` (the only listed key that changes static
shapes). Each cell runs all of its sweep points, scenarios and trials in one
jitted call; nothing loops in Python over them, nor over iterations, ``nu`` or
folds, except that an iterated run may be cut into compiled chunks of
iterations so that progress can be reported between them. A kind
(:mod:`r3jax.runner.kind`) is handed a :class:`Cell` and returns a
:class:`~r3jax.runner.kind.CellResult`.
"""

import contextlib
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from r3jax import tasks
from r3jax.runner import keys as cell_keys
from r3jax.runner import programs, provenance
from r3jax.runner.config import (
    BaseConfig,
    ConfigError,
    config_dir,
    shown,
    to_mapping,
)
from r3jax.runner.kind import CellResult, cell_name
from r3jax.runner.parallel import padded_trial_keys, place

Report = Callable[[str], None]
__all__ = ["CellResult", "Cell", "Point", "Timeline", "cell_name"]


def make_task(config: BaseConfig, source: str = "<config>") -> tuple[Any, Any]:
    """The task named by ``config.task`` and its parameters, with the config's
    ``task_params`` overrides.

    Raises:
      ConfigError: for a task that cannot be made or breaks the task
        contract (key ``task``; :func:`r3jax.tasks.base.check_contract`), and
        for an override that names no parameter, has the wrong shape or is
        not finite in the parameter's dtype (key ``task_params.<name>``).
    """
    try:
        task = tasks.make(config.task, config_dir(source))
    except ValueError as error:
        raise ConfigError(source, "task", str(error)) from None
    return task, task_params(task, config.task_params, source)


def task_params(task, overrides: dict, source: str = "<config>", prefix="task_params"):
    """``task.default_params()`` with ``overrides`` (by field name) applied."""
    params = task.default_params()
    fields = getattr(params, "_fields", None)
    if fields is None and overrides:
        raise ConfigError(
            source, prefix, "this task's parameters are not a NamedTuple of fields"
        )
    updates = {}
    for name, value in overrides.items():
        key = f"{prefix}.{name}"
        if name not in fields:
            known = ", ".join(fields)
            raise ConfigError(source, key, f"unknown task parameter (known: {known})")
        default = jnp.asarray(getattr(params, name))
        updates[name] = _task_parameter(value, default, source, key)
    return params._replace(**updates) if updates else params


def validate_task_params(
    task, params, point: dict, source: str = "<config>", prefix="task_params"
) -> None:
    """``task.validate_params(params)``, if the task has it, as a ConfigError.

    The task raises ``ValueError`` whose message begins with the field's name
    (:mod:`r3jax.core.domains`); the error names ``prefix.<field>``, or
    ``sweep.prefix.<field>`` with the value when the sweep ``point`` sets it,
    as :func:`r3jax.runner.sweep.point_config` names a swept key. A message
    that begins with no field names ``prefix`` alone.
    """
    validate = getattr(task, "validate_params", None)
    if not callable(validate):
        return
    try:
        validate(params)
    except ValueError as error:
        message = str(error)
        named = [
            name
            for name in getattr(params, "_fields", ())
            if message.startswith(name)
            and not message[len(name) : len(name) + 1].isidentifier()
        ]
        if not named:
            raise ConfigError(source, prefix, message) from None
        field = max(named, key=len)
        key, rest = f"{prefix}.{field}", message[len(field) :].lstrip(" :")
        if key in point:
            rest = f"value {shown(point[key])}: {rest}"
            key = f"sweep.{key}"
        raise ConfigError(source, key, rest) from None


def _task_parameter(value: Any, default: jax.Array, source: str, key: str):
    """``value`` as an array of the default's shape and dtype, or ConfigError:
    it must hold only numbers, finite as given and in that dtype (``1e40`` is
    ``inf`` in float32)."""

    def numeric(x):
        if isinstance(x, list | tuple):
            return all(numeric(item) for item in x)
        return isinstance(x, int | float) and not isinstance(x, bool)

    shape = list(default.shape)
    not_finite = f"must be finite numbers in {default.dtype}, got {shown(value)}"
    try:
        if not numeric(value):
            raise ValueError
        exact = np.asarray(value, np.float64)
    except OverflowError:  # an integer beyond float64
        raise ConfigError(source, key, not_finite) from None
    except ValueError:  # not numbers, or a ragged list
        raise ConfigError(source, key, f"must be numeric, got {shown(value)}") from None
    if list(exact.shape) != shape:
        raise ConfigError(source, key, f"must have shape {shape}, got {shown(value)}")
    with np.errstate(over="ignore"):
        array = exact.astype(default.dtype)
    if not (np.all(np.isfinite(exact)) and np.all(np.isfinite(array))):
        raise ConfigError(source, key, not_finite)
    return jnp.asarray(array)


def stack(trees: list) -> Any:
    """Stack pytrees of equal structure along a new leading axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


class Point(NamedTuple):
    """One sweep point of a cell (:mod:`r3jax.runner.sweep`)."""

    values: dict  # {key: value} as the sweep lists them; {} when unswept
    config: BaseConfig  # the config with those values set
    task_params: Any  # the task's parameter pytree at this point


def make_points(
    kind, config: BaseConfig, task, source: str = "<config>"
) -> list[Point]:
    """Every sweep point of ``config`` (one, ``{}``, without a sweep), checked,
    its task parameters by the task's ``validate_params`` too."""
    from r3jax.runner.sweep import point_config, sweep_points

    points = []
    for values in sweep_points(kind, config, source):
        resolved = point_config(kind, config, values, source)
        params = task_params(task, resolved.task_params, source)
        validate_task_params(task, params, values, source)
        points.append(Point(values, resolved, params))
    return points


def code_modules(kind, config: BaseConfig, task, source: str = "<config>") -> tuple:
    """The modules a run's own code starts from, sorted: the task's class's
    and, for a task given as ``package.module:Name``, that module (it may
    build the task with arguments of its own); the kind's, for a user's kind;
    and those defining the user objects the kind's programs call
    (``kind.code``: feature maps, learners). r3jax's own are among them and
    harmless: :mod:`r3jax.runner.provenance` hashes r3jax whole, and follows
    the others' imports."""
    named = [
        path.partition(":")[0] for path in (config.task, config.kind) if ":" in path
    ]
    defining = provenance.defining_modules(
        task, kind, *kind.code(config, config_dir(source))
    )
    return tuple(sorted({*named, *defining}))


def code_identity(kind, config, task, source: str = "<config>"):
    """The run's code identity (:func:`r3jax.runner.provenance.code_identity`):
    r3jax's own files, and the user's modules the run starts from
    (:func:`code_modules`; ``source`` is the config's file)."""
    return provenance.code_identity(code_modules(kind, config, task, source))


class Timeline:
    """``(label, phase, start, end)`` of every compile and run of one run,
    ``time.perf_counter()`` seconds; the runner stores them relative to its
    start (``summary.json["timing"]["timeline"]``), so that a benchmark can
    tell the run phase from the rest even when cells compile and run side by
    side."""

    def __init__(self):
        self.records: list[tuple[str, str, float, float]] = []
        self._lock = threading.Lock()  # cells record from their threads

    def timed(self, label: str, phase: str, call):
        """``call()``, its result and seconds, recorded; any phase but
        ``"compile"`` holds :data:`EXECUTION` (its wait not counted)."""
        with contextlib.nullcontext() if phase == "compile" else EXECUTION:
            start = time.perf_counter()
            out = call()
            end = time.perf_counter()
        with self._lock:
            self.records.append((label, phase, start, end))
        return out, end - start


#: Held while a compiled program runs. Cells compile side by side
#: (:func:`for_each_cell`) but run one at a time: every program already spans
#: all the mesh's devices, so a second one would only compete for the same
#: cores and the same intra-op thread pool, on which jaxlib's batched kernels
#: wait (a batched LAPACK solve hung that way; see
#: :func:`r3jax.core.aiw.looped_solve_spd`). A process-wide lock, not a run's
#: state: it is free between runs.
EXECUTION = threading.Lock()


class Cell(NamedTuple):
    """What a kind's ``run_cell`` is handed: one value of ``M`` and how to run it.

    Attributes:
      episodes: ``M``.
      points: the sweep's points (one, ``{}``, without a sweep).
      report: the run's progress (:class:`r3jax.runner.metrics.Progress`;
        called with a line, and ``.record(rows)`` for learning curves).
      mesh: the devices the trial axis is sharded over.
      timeline: where its compiles and runs are recorded.
      modules: the run's own modules (:func:`code_modules`), whose code
        identity the program store adds to each program's key.
    """

    episodes: int
    points: list
    report: Any
    mesh: Any
    timeline: Timeline
    modules: tuple[str, ...]

    def identity(self, config: BaseConfig, role: str) -> dict:
        """What names one of the cell's programs in
        :mod:`r3jax.runner.programs`: the resolved config less the seed (it
        only changes the inputs), the cell, the program's role, and the
        run's own modules."""
        resolved = to_mapping(config)
        resolved.pop("seed")
        return {
            "config": resolved,
            "cell": self.episodes,
            "role": role,
            "modules": list(self.modules),
        }

    def timed_call(
        self, function, args, label: str, identity: dict, out_shardings=None
    ):
        """Compile ``function`` for ``args``, run it, and time both phases:
        ``(out, compiled, compile_seconds, run_seconds)``."""
        self.report(f"{label}: compiling")
        compiled, compile_seconds = self.timeline.timed(
            label,
            "compile",
            lambda: programs.compiled(function, args, identity, out_shardings),
        )
        self.report(f"{label}: compiled in {compile_seconds:.1f} s; running")
        out, run_seconds = self.timeline.timed(
            label, "run", lambda: jax.block_until_ready(compiled(*args))
        )
        return out, compiled, compile_seconds, run_seconds


def over_points(function, swept: bool, in_axes, num_points: int | None = None):
    """``function`` vmapped over a leading sweep-point axis, when there is one.

    Without a sweep the program has no point axis at all, so an unswept run
    is exactly the program it was before sweeps existed. ``num_points`` is
    needed when no argument has the axis (every leaf shared,
    :func:`shared_across_points`).
    """
    return jax.vmap(function, in_axes, axis_size=num_points) if swept else function


def shared_across_points(stacked) -> tuple[Any, Any]:
    """``(tree, in_axes)`` for :func:`over_points` of a point-stacked pytree.

    A leaf equal at every point (the sweep did not touch it) is unstacked,
    its ``in_axes`` entry ``None``; the others keep their point axis
    (``0``). Under the ``vmap`` over points a shared leaf then stays
    unbatched, so that a ``lax.cond`` on it (R^3's ``select_nu``) still
    branches instead of computing both sides.
    """
    leaves, treedef = jax.tree.flatten(stacked)
    tree, axes = [], []
    for leaf in leaves:
        values = np.asarray(leaf)
        shared = values.shape[0] > 0 and bool(np.all(values == values[:1]))
        tree.append(leaf[0] if shared else leaf)
        axes.append(None if shared else 0)
    return treedef.unflatten(tree), treedef.unflatten(axes)


def trial_keys(config: BaseConfig, episodes: int) -> jax.Array:
    """``[T]`` keys of a cell: independent of the other cells, shared by every
    scenario and sweep point (the public :func:`r3jax.trial_keys`)."""
    return cell_keys.trial_keys(config.seed, config.trials, episodes)


def sharded_trial_keys(config: BaseConfig, episodes: int, mesh) -> jax.Array:
    """The cell's trial keys as raw key data ``[T_padded, ...]``, sharded over
    the mesh (padding trials draw from a key no real trial uses)."""
    pad_key = jax.random.fold_in(cell_keys.cell_key(config.seed, episodes), 2**31 - 1)
    keys = padded_trial_keys(trial_keys(config, episodes), mesh, pad_key)
    return place(jax.random.key_data(keys), mesh, 0)


def with_key_data(program):
    """``program(keys, *rest)`` as a function of raw key data (shardable)."""
    return lambda key_data, *rest: program(jax.random.wrap_key_data(key_data), *rest)


def for_each_cell(run_one, pending: list[int], workers: int) -> None:
    """``run_one(m)`` for every pending cell, ``workers`` at a time.

    XLA releases the GIL while it compiles and runs, so on a CPU-only machine
    one cell's Python tracing overlaps another's compile. When one
    cell fails or Ctrl-C arrives, the cells not yet started are cancelled and
    the running ones finish and are saved (a compiled call cannot be
    interrupted in any case) before the error propagates.
    """
    if workers <= 1:
        for m in pending:
            run_one(m)
        return
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="r3jax-cell")
    try:
        for future in [pool.submit(run_one, m) for m in pending]:
            future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
