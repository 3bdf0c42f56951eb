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
"""

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

TRIALS = "trials"


def _backend_started() -> bool:
    from r3jax._xla import _backend_started as started

    return bool(started())


def initialize_distributed(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    auto: bool = False,
) -> bool:
    """Call ``jax.distributed.initialize`` if so configured.

    Returns the number of processes (1 when not distributed), without starting
    JAX's backend.
    """
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    if not (coordinator or auto):
        return 1
    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=num_processes,
        process_id=process_id,
    )
    from jax._src.distributed import global_state

    return int(getattr(global_state, "num_processes", None) or num_processes or 1)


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
    return jax.tree.map(
        lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), tree
    )


def agree(flags: list[bool]) -> list[bool]:
    """Process 0's ``flags`` on every process (which cells are done)."""
    if jax.process_count() == 1:
        return flags
    mask = multihost_utils.broadcast_one_to_all(np.asarray(flags, bool))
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
