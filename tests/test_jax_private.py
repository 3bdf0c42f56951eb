"""The private and experimental JAX APIs r3jax uses (:mod:`r3jax._jax_private`)
still behave as they did on the release they were checked on.

Each API is exercised in a fresh process (the backend's start, the log level
and the persistent cache are the process's), which prints one verdict per
API; a test per API then fails naming the API that an upgrade changed. A
last test keeps every such use inside :mod:`r3jax._jax_private`.
"""

import ast
from pathlib import Path

import jax
import pytest

from r3jax import _jax_private
from tests.test_import import REPO, _env, _python

#: Exercise every accessor; print ``{api: "ok" or what went wrong}``.
CHECKS = r"""
import json, sys, tempfile, traceback

verdicts = {}

def check(api):
    def run(function):
        try:
            function()
            verdicts[api] = "ok"
        except Exception:
            verdicts[api] = traceback.format_exc(limit=3).strip()
        return function
    return run

# Loaded by its path: ``import r3jax`` would import JAX first.
import importlib.util
spec = importlib.util.spec_from_file_location(
    "jax_private", "REPO_ROOT/r3jax/_jax_private.py"
)
private = importlib.util.module_from_spec(spec)
spec.loader.exec_module(private)
verdicts["imports no JAX"] = "ok" if "jax" not in sys.modules else "imports jax"

import jax
import jax.numpy as jnp
import numpy as np

cache_dir = tempfile.mkdtemp()
jax.config.update("jax_compilation_cache_dir", cache_dir)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

@check("jax._src.xla_bridge.backends_are_initialized")
def _():
    from jax._src import xla_bridge
    assert callable(xla_bridge.backends_are_initialized), "gone"
    assert private.backends_started() is False, "True before any computation"
    jnp.ones(1).block_until_ready()
    assert private.backends_started() is True, "False after a computation"

@check("jax._src.lib.utils.absl_set_min_log_level")
def _():
    private.set_xla_log_level(3)

@check("/jax/compilation_cache/cache_misses")
def _():
    events = []
    jax.monitoring.register_event_listener(lambda event, **_: events.append(event))
    jax.jit(lambda x: jnp.sin(x) * 3.25).lower(jnp.ones(5)).compile()
    assert private.PERSISTENT_CACHE_WRITE_EVENT in events, events

# The cache directory is new: every compile below is fresh, not loaded from
# it (XLA:CPU serialises a loaded executable without its code).
@check("jax.experimental.serialize_executable")
def _():
    args = (jnp.arange(4.0),)
    compiled = jax.jit(lambda x: jnp.cos(x).sum() + 7.5).lower(*args).compile()
    payload, in_tree, out_tree = private.serialize_executable(compiled)
    assert isinstance(payload, bytes), type(payload)
    loaded = private.deserialize_executable(
        payload, in_tree, out_tree, [jax.devices()[0]]
    )
    assert float(loaded(*args)) == float(compiled(*args))

@check("JAX's pickle of an executable names jax._src, jaxlib, numpy")
def _():
    from r3jax.runner.program_types import check_pickle
    compiled = jax.jit(lambda x: x * 2.0).lower(jnp.arange(3.0)).compile()
    payload, _, _ = private.serialize_executable(compiled)
    check_pickle(payload)  # raises naming a global outside PICKLED_MODULES

@check("Compiled._executable._unloaded_executable.device_list")
def _():
    compiled = jax.jit(lambda x: x + 1).lower(jnp.ones(2)).compile()
    assert private.executable_device_ids(compiled) == [jax.devices()[0].id]

@check("Lowered._lowering.compile_args['kept_var_idx']")
def _():
    lowered = jax.jit(lambda x, y: x * 2).lower(jnp.ones(2), jnp.ones(3))
    assert private.kept_argument_indices(lowered) == {0}

@check("Device.client.platform_version")
def _():
    platform, version = private.backend_platform()
    assert platform == jax.default_backend(), platform
    assert isinstance(version, str) and version, version

@check("jax._src.distributed.global_state.num_processes")
def _():
    from jax._src.distributed import global_state
    assert hasattr(global_state, "num_processes"), "gone"
    assert private.distributed_process_count() in (None, 1)

@check("jax.experimental.multihost_utils")
def _():
    x = np.arange(3)
    assert np.array_equal(np.asarray(private.process_allgather(x)), x)
    flags = np.array([True, False])
    assert np.array_equal(np.asarray(private.broadcast_one_to_all(flags)), flags)

print(json.dumps(verdicts))
"""

APIS = [
    "imports no JAX",
    "jax._src.xla_bridge.backends_are_initialized",
    "jax._src.lib.utils.absl_set_min_log_level",
    "/jax/compilation_cache/cache_misses",
    "jax.experimental.serialize_executable",
    "JAX's pickle of an executable names jax._src, jaxlib, numpy",
    "Compiled._executable._unloaded_executable.device_list",
    "Lowered._lowering.compile_args['kept_var_idx']",
    "Device.client.platform_version",
    "jax._src.distributed.global_state.num_processes",
    "jax.experimental.multihost_utils",
]


@pytest.fixture(scope="module")
def verdicts() -> dict[str, str]:
    """``{api: "ok" or what went wrong}``, from a fresh process."""
    return _python(CHECKS.replace("REPO_ROOT", str(REPO)), _env())


@pytest.mark.parametrize("api", APIS)
def test_the_private_jax_api_still_works(verdicts, api):
    verdict = verdicts.get(api, "not checked")
    assert verdict == "ok", (
        f"{api} is not what r3jax._jax_private expects in jax {jax.__version__} "
        f"(checked on {_jax_private.CHECKED_ON}); update that module:\n{verdict}"
    )


#: Attributes of JAX's objects that no public API names.
PRIVATE_ATTRIBUTES = {"_executable", "_unloaded_executable", "_lowering", "_backends"}


def _private_uses(path: Path) -> list[str]:
    """``line: what`` for each import of ``jax._src`` or ``jax.experimental``
    and each private attribute of JAX's objects in the file at ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.Attribute) and node.attr in PRIVATE_ATTRIBUTES:
            names = [f"jax._src:.{node.attr}"]
        else:
            continue
        for name in names:
            if name.startswith(("jax._src", "jax.experimental")):
                found.append(f"{node.lineno}: {name}")
    return found


def test_every_private_jax_api_is_used_through_the_one_module():
    uses = {
        str(path.relative_to(REPO)): _private_uses(path)
        for path in sorted((REPO / "r3jax").rglob("*.py"))
        if path.name != "_jax_private.py"
    }
    assert not {path: found for path, found in uses.items() if found}
