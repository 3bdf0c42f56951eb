"""Every private or experimental JAX API that r3jax uses, each behind one accessor.

JAX may change or remove any of these in a release without notice. Keeping
them here means an upgrade has one module to read, and
``tests/test_jax_private.py`` checks each one by name, failing with the name
of the API that changed. Each was checked on jax and jaxlib
:data:`CHECKED_ON`.

Importing this module imports nothing of JAX: :mod:`r3jax._xla` imports it
before JAX loads, to read the environment as the user left it. Each accessor
imports what it needs when called.

The accessors, and the API each stands for:

* :func:`backends_started`: ``jax._src.xla_bridge.backends_are_initialized``
  (or, failing it, ``jax._src.xla_bridge._backends``);
* :func:`set_xla_log_level`: ``jax._src.lib.utils.absl_set_min_log_level``;
* :data:`PERSISTENT_CACHE_WRITE_EVENT`: the ``jax.monitoring`` event that
  ``jax._src.compilation_cache`` records as it writes an entry;
* :func:`serialize_executable`, :func:`deserialize_executable`:
  ``jax.experimental.serialize_executable``;
* :func:`executable_device_ids`:
  ``Compiled._executable._unloaded_executable.device_list``;
* :func:`kept_argument_indices`:
  ``Lowered._lowering.compile_args["kept_var_idx"]``;
* :func:`backend_platform`: ``Device.client.platform_version``;
* :data:`PICKLED_MODULES`: the modules JAX's pickle of an executable names;
* :func:`distributed_process_count`:
  ``jax._src.distributed.global_state.num_processes``;
* :func:`process_allgather`, :func:`broadcast_one_to_all`:
  ``jax.experimental.multihost_utils``.
"""

from typing import Any

#: The jax and jaxlib release every accessor here was checked on.
CHECKED_ON = "0.10.1"

#: What ``jax._src.compilation_cache`` records through ``jax.monitoring`` as
#: it writes a freshly compiled executable to the persistent cache (its name
#: says "misses"; it is recorded on the write, after a miss).
PERSISTENT_CACHE_WRITE_EVENT = "/jax/compilation_cache/cache_misses"

#: Prefixes of the modules whose globals JAX's own pickle of an executable
#: names (``jax._src`` classes, jaxlib's, and NumPy's dtypes).
PICKLED_MODULES = ("jax._src.", "jaxlib.", "numpy._core.", "numpy.core.")


def backends_started() -> bool | None:
    """Whether JAX has started its backend (the first computation or device
    query does; ``import jax`` does not); ``None`` when that cannot be told.

    ``jax._src.xla_bridge.backends_are_initialized()``, else the length of
    ``jax._src.xla_bridge._backends``: a release that has neither gives
    ``None``.
    """
    try:
        from jax._src import xla_bridge
    except ImportError:
        return None
    probe = getattr(xla_bridge, "backends_are_initialized", None)
    if probe is not None:
        try:
            return bool(probe())
        except Exception:  # noqa: BLE001  (a changed probe: cannot be told)
            return None
    backends = getattr(xla_bridge, "_backends", None)
    return None if backends is None else len(backends) > 0


def set_xla_log_level(level: int) -> None:
    """Set the minimum level of XLA's C++ (absl) log, after JAX has read
    ``TF_CPP_MIN_LOG_LEVEL``: ``jax._src.lib.utils.absl_set_min_log_level``.

    Raises:
      ImportError or AttributeError: a jaxlib without it.
    """
    from jax._src.lib import utils

    utils.absl_set_min_log_level(int(level))


def serialize_executable(compiled) -> tuple[bytes, Any, Any]:
    """``(payload, in_tree, out_tree)`` of a ``jax.stages.Compiled``:
    ``jax.experimental.serialize_executable.serialize`` (the payload is a
    pickle of XLA's code, naming :data:`PICKLED_MODULES`)."""
    from jax.experimental import serialize_executable as serializer

    return serializer.serialize(compiled)


def deserialize_executable(payload: bytes, in_tree, out_tree, devices: list):
    """The ``jax.stages.Compiled`` that :func:`serialize_executable` gave
    ``payload`` of, loaded onto ``devices``:
    ``jax.experimental.serialize_executable.deserialize_and_load``."""
    from jax.experimental import serialize_executable as serializer

    return serializer.deserialize_and_load(
        payload, in_tree, out_tree, execution_devices=devices
    )


def executable_device_ids(compiled) -> list[int]:
    """The ids of the devices a ``jax.stages.Compiled`` runs on, as
    :func:`serialize_executable` reads them:
    ``compiled._executable._unloaded_executable.device_list``.

    Raises:
      AttributeError: a release that keeps them elsewhere.
    """
    unloaded = compiled._executable._unloaded_executable
    return [device.id for device in unloaded.device_list]


def kept_argument_indices(lowered) -> set[int] | None:
    """Which flattened arguments a ``jax.stages.Lowered`` keeps (``jit``
    drops the unused ones), or ``None`` when the release does not say:
    ``lowered._lowering.compile_args["kept_var_idx"]``."""
    compile_args = getattr(getattr(lowered, "_lowering", None), "compile_args", {})
    return compile_args.get("kept_var_idx")


def backend_platform() -> list[str]:
    """``[platform, platform version]`` of the default backend, from its
    first device's client (``Device.client``, undocumented); starts the
    backend."""
    import jax

    client = jax.devices()[0].client
    return [client.platform, client.platform_version]


def distributed_process_count() -> int | None:
    """The process count ``jax.distributed.initialize`` connected, or
    ``None``: ``jax._src.distributed.global_state.num_processes``."""
    from jax._src.distributed import global_state

    return getattr(global_state, "num_processes", None)


def process_allgather(x):
    """``x`` of every process, concatenated along its first axis:
    ``jax.experimental.multihost_utils.process_allgather(x, tiled=True)``."""
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(x, tiled=True)


def broadcast_one_to_all(x):
    """Process 0's ``x`` on every process:
    ``jax.experimental.multihost_utils.broadcast_one_to_all``."""
    from jax.experimental import multihost_utils

    return multihost_utils.broadcast_one_to_all(x)
