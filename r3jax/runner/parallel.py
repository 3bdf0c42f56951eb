"""Scale-out through JAX's own sharding: trials over devices, processes over hosts.

A sweep cell is embarrassingly parallel across trials, so the runner shards
the trial axis of its single compiled program over a 1-D ``Mesh`` of devices
(``NamedSharding`` with ``PartitionSpec("trials")``) and lets XLA's SPMD
partitioner split every array that carries that axis; the scenario axis and
the hyper-parameters are replicated. No code path changes: one device, eight
GPUs, or several hosts run the same program.

* ``devices: auto`` uses every device: all accelerators, or on a CPU-only
  machine one CPU device per core, at most one per trial (XLA runs each CPU
  device on its own thread, and these small per-trial programs scale better
  across devices than inside one). ``devices: N`` uses the first ``N``
  devices (on the CPU it creates ``N`` CPU devices when JAX has not started
  yet).
* A trial count that does not divide the device count is padded with extra
  trials (their own keys), which are computed and then discarded: the real
  trials' results do not depend on the padding.
* Multi-host: with a coordinator address (``--coordinator`` or
  ``JAX_COORDINATOR_ADDRESS``), a process count and a process id
  (``--num-processes``/``JAX_NUM_PROCESSES``, ``--process-id``/
  ``JAX_PROCESS_ID``), or ``--distributed`` for JAX's cluster auto-detection
  (SLURM, Open MPI, ...), the runner calls ``jax.distributed.initialize``
  before anything else touches JAX. Every process runs the same cells in
  lockstep over the global mesh; process 0 decides which cells are already
  done, gathers the results and is the only one that writes the run directory.
  The settings are checked before JAX starts (:func:`distributed_settings`),
  and the processes must all have connected within ``--coordinator-timeout``
  seconds (``R3JAX_COORDINATOR_TIMEOUT``, default 300).
"""

import os
import threading
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from r3jax import _jax_private

TRIALS = "trials"


def _backend_started() -> bool:
    from r3jax._xla import _backend_started as started

    return bool(started())


class LaunchError(ValueError):
    """A bad setting of how the process starts (a multi-host option or its
    environment variable, ``XLA_FLAGS``), or processes that did not connect
    in time; the message names the option or the variable."""


#: Seconds the processes have to connect to the coordinator, by default.
DEFAULT_COORDINATOR_TIMEOUT = 300
#: JAX's own deadline for connecting comes this much later than r3jax's: when
#: it passes, XLA aborts the process, while r3jax's exits with one line.
JAX_DEADLINE_MARGIN = 30
#: ``jax.distributed.initialize`` passes the counts to C++ ints.
_LARGEST = 2**31 - 1


class Distributed(NamedTuple):
    """Checked arguments of ``jax.distributed.initialize``; ``None`` for what
    JAX is to detect (``--distributed``)."""

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    timeout: int  # seconds for every process to connect


def _setting(value, option: str, variable: str, environ) -> tuple[Any, str]:
    """The option's value, else the variable's (empty counts as unset), and
    how a message names where it came from."""
    if value is not None:
        return value, f"{option} {value}"
    text = environ.get(variable) or None
    return text, f"{variable}={text!r}"


def _integer(value, where: str, low: int) -> int:
    """``value`` (an int, or the text of one) as an int in ``[low, 2**31)``."""
    try:
        number = value if isinstance(value, int) else int(value.strip(), 10)
    except ValueError:
        number = None
    if number is None or not low <= number <= _LARGEST:
        raise LaunchError(f"{where}: must be an integer in [{low}, {_LARGEST}]")
    return number


def _address(text: str, where: str) -> str:
    """``HOST:PORT`` (``[v6 address]:PORT`` too), port in [1, 65535]."""
    host, colon, port = text.rpartition(":")
    if not (
        colon
        and host
        and not any(c.isspace() for c in text)
        and port.isascii()
        and port.isdigit()
        and 0 < int(port) < 65536
    ):
        raise LaunchError(f"{where}: expected HOST:PORT, with a port in [1, 65535]")
    return text


def distributed_settings(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    auto: bool = False,
    timeout: int | str | None = None,
    environ=os.environ,
) -> Distributed | None:
    """The multi-host settings, checked without starting JAX; ``None`` when
    the run is not distributed (no coordinator and not ``auto``).

    Each option falls back on its variable: ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` and
    ``R3JAX_COORDINATOR_TIMEOUT``; an empty variable counts as unset. Set
    ones are checked whether or not the run is distributed.

    Raises:
      LaunchError: naming the option or variable, for an address that is not
        ``HOST:PORT``, a process count below 1, a process id below 0 or not
        below the count, or a timeout that is not a positive integer.
    """
    coordinator, coordinator_where = _setting(
        coordinator, "--coordinator", "JAX_COORDINATOR_ADDRESS", environ
    )
    if coordinator is not None:
        coordinator = _address(coordinator, coordinator_where)
    count, count_where = _setting(
        num_processes, "--num-processes", "JAX_NUM_PROCESSES", environ
    )
    count = None if count is None else _integer(count, count_where, 1)
    rank, rank_where = _setting(process_id, "--process-id", "JAX_PROCESS_ID", environ)
    rank = None if rank is None else _integer(rank, rank_where, 0)
    if count is not None and rank is not None and rank >= count:
        raise LaunchError(f"{rank_where}: must lie in [0, {count}) for {count_where}")
    seconds, seconds_where = _setting(
        timeout, "--coordinator-timeout", "R3JAX_COORDINATOR_TIMEOUT", environ
    )
    seconds = (
        DEFAULT_COORDINATOR_TIMEOUT
        if seconds is None
        else _integer(seconds, seconds_where, 1)
    )
    if not (coordinator or auto):
        return None
    return Distributed(coordinator, count, rank, seconds)


def initialize_distributed(
    settings: Distributed | None,
    on_timeout: Callable[[str], Any] | None = None,
) -> int:
    """Call ``jax.distributed.initialize`` with ``settings``
    (:func:`distributed_settings`), unless they are ``None``.

    Returns the number of processes (1 when not distributed), without starting
    JAX's backend. When the processes have not all connected after
    ``settings.timeout`` seconds, JAX would abort the process (XLA's fatal
    error); with ``on_timeout``, that is called instead, from a thread of its
    own, with a one-line message, and must end the process (the command
    prints the line and exits with status 2; JAX's own deadline then comes
    :data:`JAX_DEADLINE_MARGIN` seconds later).

    Raises:
      LaunchError: for settings that JAX refuses.
    """
    if settings is None:
        return 1
    where = settings.coordinator and f"coordinator {settings.coordinator}"
    where = where or "the coordinator"
    message = (
        f"the processes did not all connect to {where} within {settings.timeout} "
        "s: start every process, with the same --coordinator and "
        "--num-processes, and check that the address is reachable from each "
        "(--coordinator-timeout or R3JAX_COORDINATOR_TIMEOUT sets the wait)"
    )
    connected = threading.Event()

    def give_up():
        if not connected.is_set():
            on_timeout(message)

    watchdog = threading.Timer(settings.timeout, give_up)
    watchdog.daemon = True
    if on_timeout is not None:
        watchdog.start()
    try:
        jax.distributed.initialize(
            coordinator_address=settings.coordinator,
            num_processes=settings.num_processes,
            process_id=settings.process_id,
            initialization_timeout=settings.timeout
            + (JAX_DEADLINE_MARGIN if on_timeout is not None else 0),
        )
    except (ValueError, TypeError, RuntimeError) as error:
        # JAX's own checks and the runtime's errors (a port in use, ...).
        from r3jax._importing import described

        raise LaunchError(
            f"jax.distributed.initialize with {where}: {described(error)}"
        ) from None
    finally:
        connected.set()
        watchdog.cancel()
    connected_processes = _jax_private.distributed_process_count()
    return int(connected_processes or settings.num_processes or 1)


def check_xla_flags() -> None:
    """Raise :class:`LaunchError` where ``XLA_FLAGS`` would make XLA abort or
    stop reading it (:func:`r3jax._xla.xla_flags_problem`); call it before
    anything starts JAX's backend."""
    from r3jax._xla import xla_flags_problem

    problem = xla_flags_problem()
    if problem is not None:
        raise LaunchError(problem)


def request_devices(
    devices: int | str, num_processes: int = 1, trials: int | None = None
) -> None:
    """On a CPU-only machine, create the CPU devices a config asks for.

    ``auto`` means one per core, but no more than there are ``trials`` (more
    devices would only compute padding trials). Must run before JAX's backend
    starts; afterwards (or when the user set the count) it does nothing, and
    :func:`trial_mesh` reports what is missing.
    """
    if _backend_started() or jax.config.jax_num_cpu_devices != -1:
        return
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    if devices == "auto":
        count = os.cpu_count() or 1
        if trials is not None:
            count = min(count, -(-trials // num_processes))
    else:  # N devices in total, spread over the processes
        count = -(-int(devices) // num_processes)
    jax.config.update("jax_num_cpu_devices", max(count, 1))


def trial_mesh(devices: int | str) -> Mesh:
    """A 1-D mesh over the devices a config asks for (axis ``"trials"``).

    Raises:
      ValueError: if more devices are asked for than exist.
    """
    available = jax.devices()
    count = len(available) if devices == "auto" else int(devices)
    if count > len(available):
        raise ValueError(
            f"asks for {count} devices but only {len(available)} are available"
        )
    processes = jax.process_count()
    if count % processes:
        raise ValueError(
            f"{count} devices cannot be spread evenly over {processes} processes"
        )
    # The same number of devices from every process, so that each holds shards.
    per_process = count // processes
    chosen = [
        device
        for process in range(processes)
        for device in [d for d in available if d.process_index == process][:per_process]
    ]
    if len(chosen) < count:
        raise ValueError(f"some process has fewer than {per_process} devices")
    # Auto axes: jax 0.10's make_mesh defaults to Explicit axes, which would
    # make every vmapped op spell out its sharding.
    return Mesh(np.asarray(chosen), (TRIALS,), axis_types=(AxisType.Auto,))


def trial_sharding(mesh: Mesh, axis: int) -> NamedSharding:
    """Arrays sharded along ``axis`` over the mesh's trial axis."""
    return NamedSharding(mesh, PartitionSpec(*([None] * axis), TRIALS))


def padded_trial_keys(keys: jax.Array, mesh: Mesh, pad_key: jax.Array) -> jax.Array:
    """Pad ``keys: [T]`` with fresh keys up to a multiple of the mesh size."""
    size = mesh.devices.size
    extra = -len(keys) % size
    if not extra:
        return keys
    return jnp.concatenate([keys, jax.random.split(pad_key, extra)])


def place(tree: Any, mesh: Mesh, trial_axis: int | None) -> Any:
    """Put ``tree`` on the mesh: sharded along ``trial_axis``, or replicated.

    Works in multi-process runs too: every process holds the whole host value
    and contributes the shards of its own devices.
    """

    def put(x):
        x = np.asarray(x)
        spec = [None] * x.ndim
        if trial_axis is not None:
            spec[trial_axis] = TRIALS
        sharding = NamedSharding(mesh, PartitionSpec(*spec))
        return jax.make_array_from_callback(
            x.shape, sharding, lambda index: x[index], dtype=x.dtype
        )

    return jax.tree.map(put, tree)


def to_host(tree: Any) -> Any:
    """Every leaf as a whole NumPy array on every process."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    return jax.tree.map(lambda x: np.asarray(_jax_private.process_allgather(x)), tree)


def agree(flags: list[bool]) -> list[bool]:
    """Process 0's ``flags`` on every process (which cells are done)."""
    if jax.process_count() == 1:
        return flags
    mask = _jax_private.broadcast_one_to_all(np.asarray(flags, bool))
    return [bool(flag) for flag in np.asarray(mask)]


def concurrent_cells(mesh: Mesh, pending: int) -> int:
    """How many cells to run at once: one per core on a CPU-only machine in a
    single process, else one at a time (multi-process cells must run in the
    same order everywhere, and an accelerator runs one program at a time).

    On the CPU, one cell's Python tracing then overlaps the other's XLA compile
    (which releases the GIL), which shortens a cold sweep without changing a
    bit of its arrays (benchmarks/README.md has the numbers).
    """
    if jax.process_count() > 1:
        return 1
    if mesh.devices.flat[0].platform != "cpu":
        return 1
    return max(1, min(pending, os.cpu_count() or 1))


def process_count() -> int:
    return jax.process_count()


def is_writer() -> bool:
    return jax.process_index() == 0
