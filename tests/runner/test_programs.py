"""The program cache's executable tier (:func:`r3jax.runner.programs.compiled`).

The scenario runs in processes of its own: JAX's persistent compilation cache
is set up once per process, and what the store must get right is what a
later process finds in it.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

#: Set up both caches under ``root``, then, for each action named, compile
#: the program through the store; print one JSON report per action.
STEPS = """
import json, sys, warnings
from pathlib import Path
import r3jax
r3jax.configure_cpu()
import jax, jax.numpy as jnp
from r3jax.runner import programs

root, actions = Path(sys.argv[1]), sys.argv[2:]
jax.config.update("jax_compilation_cache_dir", str(root / "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
programs.enable(root / "programs")
events = []
jax.monitoring.register_event_listener(lambda event, **_: events.append(event))

def program(x, y):
    return jnp.sin(jnp.concatenate([x, y]) * 2.0).sum() + jnp.outer(x, y).sum()

args = (jnp.arange(8.0), jnp.ones(8))
expected = float(jax.jit(program)(*args))
lowered = []
original_lower, machine = programs.lower, programs._machine()
source = programs._source_digest()
def counting_lower(*a, **k):
    lowered.append(1)
    return original_lower(*a, **k)
programs.lower = counting_lower
for action in actions:
    programs._machine, programs._source_digest = lambda: machine, lambda: source
    if action.startswith("edited"):  # r3jax's sources, not the program
        programs._source_digest = lambda: "edited"
    if action == "other machine":
        programs._machine = lambda: {**machine, "processor": ["another one"]}
    if action == "corrupt":
        for path in (root / "programs").glob("*.executable"):
            path.write_bytes(b"not an executable")
    lowered.clear(), events.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        value = float(programs.compiled(program, args, {"test": "executables"})(*args))
    print(json.dumps({
        "right": value == expected,
        "lowered": len(lowered),
        "cache_hits": events.count("/jax/compilation_cache/cache_hits"),
        "executables": len(list((root / "programs").glob("*.executable"))),
    "pointers": len(list((root / "programs").glob("*.pointer"))),
        "warnings": [str(w.message) for w in caught],
    }))
"""


@pytest.fixture(scope="module")
def steps(tmp_path_factory) -> dict[str, dict]:
    """``{action: report}``: a cold process, then a warm one that loads, has
    r3jax's sources edited, acts as another machine, and meets a corrupt
    executable."""
    root = tmp_path_factory.mktemp("stores")
    reports = {}
    second = ["warm", "edited", "edited, again", "other machine", "corrupt", "after"]
    for actions in (["cold"], second):
        done = subprocess.run(
            [sys.executable, "-c", STEPS, str(root), *actions],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        lines = done.stdout.splitlines()[-len(actions) :]
        reports.update(zip(actions, map(json.loads, lines), strict=True))
    assert all(report["right"] for report in reports.values()), reports
    return reports


def test_a_fresh_compile_stores_its_executable(steps):
    cold = steps["cold"]
    assert cold["lowered"] == 1 and cold["cache_hits"] == 0
    assert cold["executables"] == 1 and cold["pointers"] == 1
    assert not cold["warnings"]


def test_a_stored_executable_loads_and_runs_without_lowering(steps):
    warm = steps["warm"]
    assert warm["lowered"] == 0 and warm["cache_hits"] == 0 and not warm["warnings"]


def test_an_edit_that_leaves_the_module_finds_its_executable_after_lowering(steps):
    edited, again = steps["edited"], steps["edited, again"]
    assert edited["lowered"] == 1 and edited["cache_hits"] == 0  # no compile
    assert edited["executables"] == 1 and edited["pointers"] == 2
    assert again["lowered"] == 0 and not edited["warnings"] + again["warnings"]


def test_another_machine_does_not_load_this_ones_executable(steps):
    assert steps["other machine"]["lowered"] == 1


def test_an_executable_from_the_persistent_cache_is_not_stored(steps):
    """XLA:CPU serialises an executable that JAX loaded from its persistent
    cache without its code; stored, it would fail at its first call."""
    other = steps["other machine"]
    assert other["cache_hits"] == 1 and other["executables"] == 1


def test_a_corrupt_executable_warns_once_and_is_removed(steps):
    """It is then found through JAX's persistent cache, which holds its
    module (and is not stored again: see the test above)."""
    corrupt, after = steps["corrupt"], steps["after"]
    assert corrupt["lowered"] == 1 and corrupt["executables"] == 0
    assert corrupt["cache_hits"] == 1
    assert len(corrupt["warnings"]) == 1, corrupt["warnings"]
    assert "lowering instead" in corrupt["warnings"][0]
    # Both pointers now name a file that is gone: a miss, and no warning.
    assert after["pointers"] == 2
    assert after["lowered"] == 1 and not after["warnings"]


def test_a_stored_executable_for_other_arguments_is_refused_at_load(tmp_path):
    """A mismatch raises where :func:`programs.compiled` falls back, not at
    the call."""
    import jax
    import jax.numpy as jnp

    from r3jax.runner import programs

    path = tmp_path / "program.executable"
    args = (jnp.ones(3), {"b": jnp.ones(2, jnp.int32)})
    executable = jax.jit(lambda x, y: x.sum() + y["b"].sum()).lower(*args).compile()
    programs._store_executable(path, executable)
    assert programs._load_executable(path, args).in_tree == executable.in_tree
    for other in [
        (jnp.ones(4), {"b": jnp.ones(2, jnp.int32)}),  # a shape
        (jnp.ones(3), {"b": jnp.ones(2)}),  # a dtype
        (jnp.ones(3), {"c": jnp.ones(2, jnp.int32)}),  # the structure
    ]:
        with pytest.raises(ValueError, match="its arguments are not these"):
            programs._load_executable(path, other)
