"""The program cache (:mod:`r3jax.runner.programs`): its tiers, what it
refuses to use, and the code identity in its keys.

The store's scenarios run in processes of their own: JAX's persistent
compilation cache is set up once per process, and what the store must get
right is what a later process finds in it. One cold process stores two
programs that differ as two configs differing in ``steps`` would (same
arguments, other code); a warm one then loads them, and meets every kind of
tampered store, each on a copy of the cold one.
"""

import json
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3jax.runner import cells, cli, program_keys, program_types, programs
from r3jax.runner.config import load
from r3jax.runner.kind import lookup

REPO = Path(__file__).resolve().parents[2]

#: Set up both caches under ``root``; then, for each action named, compile a
#: program through the store; print one JSON report per action.
STEPS = r"""
import json, os, pickle, shutil, sys, warnings
from pathlib import Path
import r3jax
r3jax.configure_cpu()
import jax, jax.numpy as jnp
from r3jax.runner import program_files, program_keys, programs, provenance

root, actions = Path(sys.argv[1]), sys.argv[2:]
if "cold" in actions:
    os.umask(0)  # the store must be private whatever the umask
jax.config.update("jax_compilation_cache_dir", str(root / "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
events, traced, lowered = [], [], []
jax.monitoring.register_event_listener(lambda event, **_: events.append(event))

def make_program(scale):
    def program(x, y):
        traced.append(1)
        return jnp.sin(jnp.concatenate([x, y]) * scale).sum() + jnp.outer(x, y).sum()
    return program

# Two programs of the same arguments: two configs that differ in steps. Each
# call makes its function anew, as a process would: JAX traces a function it
# has traced before from its own cache, without running it.
args = (jnp.arange(8.0), jnp.ones(8))
expected = {steps: float(jax.jit(make_program(steps / 2.5))(*args)) for steps in (5, 6)}
identity = {steps: {"test": "executables", "steps": steps} for steps in (5, 6)}

def compile_program(steps):
    return programs.compiled(make_program(steps / 2.5), args, identity[steps])

def failing(x, y):
    traced.append(1)
    raise ValueError("the user's own error")

original_lower, machine = programs._lower_in, program_keys.machine()
code = programs.ProgramStore(None).code({})
def counting_lower(*a, **k):
    lowered.append(1)
    return original_lower(*a, **k)
programs._lower_in = counting_lower
store = root / "programs"
marker = root / "unpickled"

class Payload:  # what a pickle can make happen
    def __reduce__(self):
        return (open, (str(marker), "w"))

def names(steps):
    return json.loads((root / "files.json").read_text())[str(steps)]

def swap(directory, a, b):
    data_a, data_b = (directory / a).read_bytes(), (directory / b).read_bytes()
    (directory / a).write_bytes(data_b), (directory / b).write_bytes(data_a)

def rewritten(directory, name, kind, meta=None, payload=None):
    key = name.partition(".")[0]
    record = program_files.parse_record((directory / name).read_bytes(), kind, key)
    data, _ = program_files.record(
        kind, key, record.meta if meta is None else meta,
        record.payload if payload is None else payload,
    )
    (directory / name).write_bytes(data)

def tamper(action, directory):
    five, six = names(5), names(6)
    exe, pointer, program = six["executable"], six["pointer"], six["program"]
    if action == "swapped executables":
        swap(directory, five["executable"], exe)
    elif action == "rewritten pointer":
        (directory / pointer).write_bytes((directory / five["pointer"]).read_bytes())
    elif action == "edited pointer":
        text = (directory / pointer).read_bytes()
        old, new = exe.partition(".")[0], five["executable"].partition(".")[0]
        (directory / pointer).write_bytes(text.replace(old.encode(), new.encode()))
    elif action == "swapped programs":
        swap(directory, five["program"], program)
        (directory / pointer).unlink()
    elif action == "pickle payload":
        (directory / exe).write_bytes(pickle.dumps(Payload()))
    elif action == "pickle in a record":
        (directory / pointer).unlink()
        rewritten(directory, exe, "executable", payload=pickle.dumps(Payload()))
    elif action.startswith("types "):
        (directory / pointer).unlink()
        type_ = {"types this": "this:Zen", "types os": "os:system"}[action]
        rewritten(directory, program, "program", meta={"types": [type_]})
    elif action == "group-writable store":
        directory.chmod(0o770)
    elif action == "group-writable executable":
        (directory / exe).chmod(0o660)
    elif action in ("fifo", "directory", "symlink"):
        (directory / exe).unlink()
        if action == "fifo":
            os.mkfifo(directory / exe)
        elif action == "directory":
            (directory / exe).mkdir()
        else:
            (directory / exe).symlink_to(directory / five["executable"])

def listing(directory):
    return sorted(path.name for path in directory.iterdir())

def modes(directory):
    return {
        "directory": oct(directory.stat().st_mode & 0o777),
        "files": sorted({oct(p.stat().st_mode & 0o777) for p in directory.iterdir()}),
    }

if "warm" in actions:  # a pristine copy, for the tampered stores
    shutil.copytree(store, root / "pristine", symlinks=True)
for action in actions:
    program_keys.machine = lambda: machine
    programs.ProgramStore.code = lambda self, identity: code
    if action.startswith("edited,") or action == "edited":  # r3jax's sources
        edited = code._replace(digest="edited")
        programs.ProgramStore.code = lambda self, identity: edited
    if action == "other machine":
        program_keys.machine = lambda: {**machine, "processor": ["another one"]}
    if action == "corrupt":
        (store / names(5)["executable"]).write_bytes(b"not an executable")
    directory, steps = store, 5
    if action not in ("cold", "warm", "edited", "edited, again", "other machine",
                      "corrupt", "after"):
        directory, steps = root / action.replace(" ", "-"), 6
        shutil.copytree(root / "pristine", directory, symlinks=True)
        tamper(action, directory)
    lowered.clear(), traced.clear(), events.clear()
    report = {}
    in_use = programs.using(programs.ProgramStore(directory))
    with in_use, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if action == "user error":
            try:
                programs.compiled(failing, args, {"test": "user error"})
            except ValueError as error:
                report["error"] = str(error)
                report["chained"] = error.__context__ is not None
            report["right"] = True
        elif action == "cold":
            before = set()
            files = {}
            for steps in (5, 6):
                assert float(compile_program(steps)(*args)) == expected[steps]
                added = set(listing(store)) - before
                before |= added
                files[steps] = {
                    kind: next(n for n in added if n.endswith("." + suffix))
                    for kind, suffix in (("executable", "executable"),
                                         ("pointer", "pointer"),
                                         ("program", "jaxexport"))
                }
            (root / "files.json").write_text(json.dumps(files))
            report["right"] = True
            report["modes"] = modes(store)
        else:
            value = float(compile_program(steps)(*args))
            report["right"] = value == expected[steps]
    executables = [n for n in listing(directory) if n.endswith(".executable")]
    print(json.dumps({
        **report,
        "lowered": len(lowered),
        "traced": len(traced),
        "cache_hits": events.count("/jax/compilation_cache/cache_hits"),
        "executables": len(executables),
        "pointers": len([n for n in listing(directory) if n.endswith(".pointer")]),
        "warnings": [str(w.message) for w in caught],
        "unpickled": marker.exists(),
        "this imported": "this" in sys.modules,
    }))
"""

#: Each a tampered copy of the cold store, and the words its warning says.
TAMPERED = {
    "swapped executables": "stored as executable",
    "rewritten pointer": "stored as pointer",
    "edited pointer": "SHA-256",
    "swapped programs": "stored as program",
    "pickle payload": "not a record",
    "pickle in a record": "names io.open",
    "types this": "this:Zen, of no module of this run",
    "types os": "os:system, of no module of this run",
    "group-writable store": "writable by other users (mode 770)",
    "group-writable executable": "writable by other users (mode 660)",
    "fifo": "not a regular file",
    "directory": "not a regular file",
    "symlink": "symbolic link",
}


@pytest.fixture(scope="module")
def steps(tmp_path_factory) -> dict[str, dict]:
    """``{action: report}``: a cold process (under umask 000), then a warm
    one that loads, has r3jax's sources edited, acts as another machine,
    meets a corrupt executable, a user's error, and every tampered store."""
    root = tmp_path_factory.mktemp("stores")
    reports = {}
    warm = ["warm", "edited", "edited, again", "other machine", "corrupt", "after"]
    for actions in (["cold"], [*warm, "user error", *TAMPERED]):
        done = subprocess.run(
            [sys.executable, "-c", STEPS, str(root), *actions],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=180,
        )
        assert done.returncode == 0, done.stderr
        lines = done.stdout.splitlines()[-len(actions) :]
        reports.update(zip(actions, map(json.loads, lines), strict=True))
    assert all(report["right"] for report in reports.values()), reports
    return reports


def test_a_fresh_compile_stores_its_executable(steps):
    cold = steps["cold"]
    assert cold["lowered"] == 2 and cold["cache_hits"] == 0
    assert cold["executables"] == 2 and cold["pointers"] == 2
    assert not cold["warnings"]


def test_the_store_is_private_whatever_the_umask(steps):
    """Created under umask 000: the directory 0700, every file 0600."""
    assert steps["cold"]["modes"] == {"directory": "0o700", "files": ["0o600"]}


def test_a_stored_executable_loads_and_runs_without_lowering(steps):
    warm = steps["warm"]
    assert warm["lowered"] == 0 and warm["traced"] == 0 and warm["cache_hits"] == 0
    assert not warm["warnings"]


def test_an_edit_that_leaves_the_module_finds_its_executable_after_lowering(steps):
    edited, again = steps["edited"], steps["edited, again"]
    assert edited["lowered"] == 1 and edited["cache_hits"] == 0  # no compile
    assert edited["traced"] == 1  # a new code identity: traced afresh
    assert edited["executables"] == 2 and edited["pointers"] == 3
    assert again["lowered"] == 0 and not edited["warnings"] + again["warnings"]


def test_another_machine_does_not_load_this_ones_executable(steps):
    assert steps["other machine"]["lowered"] == 1


def test_an_executable_from_the_persistent_cache_is_not_stored(steps):
    """XLA:CPU serialises an executable that JAX loaded from its persistent
    cache without its code; stored, it would fail at its first call."""
    other = steps["other machine"]
    assert other["cache_hits"] == 1 and other["executables"] == 2


def test_a_corrupt_executable_warns_once_and_is_removed(steps):
    """It is then found through JAX's persistent cache, which holds its
    module (and is not stored again: see the test above)."""
    corrupt, after = steps["corrupt"], steps["after"]
    assert corrupt["lowered"] == 1 and corrupt["executables"] == 1
    assert corrupt["cache_hits"] == 1
    assert len(corrupt["warnings"]) == 1, corrupt["warnings"]
    assert "lowering the program again" in corrupt["warnings"][0]
    # The pointers now name a file that is gone: a miss, and no warning.
    assert after["lowered"] == 1 and not after["warnings"]


def test_an_error_while_tracing_propagates_once_and_unwrapped(steps):
    """Not disguised as the store's failure: no warning, no second trace
    (whose traceback would print a second time), no chained exception."""
    report = steps["user error"]
    assert report["error"] == "the user's own error"
    assert report["traced"] == 1 and not report["chained"]
    assert not report["warnings"]


@pytest.mark.parametrize("action", TAMPERED)
def test_a_tampered_store_is_detected_and_the_program_recompiled(steps, action):
    """The right numbers, with one warning of one line saying what was
    wrong; nothing unpickled, nothing imported."""
    report = steps[action]
    assert report["right"]
    assert len(report["warnings"]) == 1, report["warnings"]
    (message,) = report["warnings"]
    assert TAMPERED[action] in message and "\n" not in message, message
    assert message.endswith(("again", "without it")), message
    assert not report["unpickled"] and not report["this imported"]


def test_a_store_others_may_write_is_not_read_at_all(steps):
    report = steps["group-writable store"]
    assert report["traced"] == 1 and report["lowered"] == 0


def test_a_refused_file_is_removed_and_recompiled_through_the_right_program(steps):
    """A swapped executable is found out by its record, then compiled from
    the program's own stored trace (JAX's cache holds the code)."""
    swapped = steps["swapped executables"]
    assert swapped["lowered"] == 1 and swapped["traced"] == 0
    assert swapped["cache_hits"] == 1 and swapped["executables"] == 1
    # A program named by types of no module of the run is traced again.
    assert steps["types this"]["traced"] == 1


@pytest.fixture
def store(tmp_path):
    """A store under ``tmp_path``, in use for the test, then off again."""
    with programs.using(programs.ProgramStore(tmp_path / "programs")) as store:
        yield store
    assert programs.in_use() is not store


def test_a_store_is_in_use_for_its_block_alone(tmp_path):
    """:func:`programs.using` restores the store in use before, on an error
    too; outside every block the store is off."""
    before = programs.in_use()
    first = programs.ProgramStore(tmp_path / "first")
    with pytest.raises(KeyError), programs.using(first):
        assert programs.in_use() is first
        with programs.using(programs.ProgramStore(None)) as off:
            assert programs.in_use() is off
        assert programs.in_use() is first
        raise KeyError("a failing run")
    assert programs.in_use() is before
    assert before.directory is None


def test_a_store_that_is_off_writes_nothing(tmp_path):
    off = programs.ProgramStore(None)
    lowered = off.lower(lambda x: x * 2, (jnp.ones(2),), {"test": "off"})
    assert float(lowered.compile()(jnp.ones(2)).sum()) == 4.0
    assert not off.storable((jnp.ones(2),)) and not list(tmp_path.iterdir())


def test_a_refused_directory_warns_once_per_store(tmp_path):
    """Once per run's store: a second store (the next run) warns again."""
    directory = tmp_path / "programs"
    directory.mkdir(mode=0o700)
    directory.chmod(0o770)
    args, identity = (jnp.ones(2),), {"test": "refused directory"}

    def warned(store, times):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for _ in range(times):
                store.lower(lambda x: x + 1, args, identity)
        return [str(w.message) for w in caught]

    (message,) = warned(programs.ProgramStore(directory), 2)
    assert "writable by other users" in message and "\n" not in message
    assert len(warned(programs.ProgramStore(directory), 1)) == 1
    assert not list(directory.iterdir())


def test_each_store_hashes_the_run_code_afresh(user_code):
    """A store keeps the code identities it hashed (a run's modules are
    hashed once per run); a new store sees an edit made since."""
    import taskmod  # noqa: F401  (the run's module, imported as a run would)

    identity = {"modules": ["taskmod"]}
    first = programs.ProgramStore(None)
    before = first.code(identity)
    user_code("taskgain", "GAIN = 2.0\n")
    import taskmod  # noqa: F401, F811

    assert first.code(identity) is before
    assert programs.ProgramStore(None).code(identity).digest != before.digest


def test_a_stored_executable_for_other_arguments_is_refused_at_load(store):
    """A mismatch raises where :func:`programs.compiled` falls back, not at
    the call."""
    args = (jnp.ones(3), {"b": jnp.ones(2, jnp.int32)})
    executable = jax.jit(lambda x, y: x.sum() + y["b"].sum()).lower(*args).compile()
    code, key = store.code({}), "0" * 64
    with store.opened() as opened:
        programs._store_executable(opened, "e.executable", key, executable)
        loaded, _ = programs._load_executable(opened, "e.executable", key, args, code)
        assert loaded.in_tree == executable.in_tree
        assert float(loaded(*args)) == float(executable(*args))
        for other in [
            (jnp.ones(4), {"b": jnp.ones(2, jnp.int32)}),  # a shape
            (jnp.ones(3), {"b": jnp.ones(2)}),  # a dtype
            (jnp.ones(3), {"c": jnp.ones(2, jnp.int32), "d": jnp.ones(1)}),  # count
        ]:
            with pytest.raises(ValueError):
                programs._load_executable(opened, "e.executable", key, other, code)


def test_pytree_structures_are_stored_as_data():
    from r3jax.learn.loop import Metrics

    fields = {name: 0 for name in Metrics._fields}
    tree = jax.tree.structure(((Metrics(**fields), [1, None]), {"a": 2, "b": ()}))
    data = program_types.tree_data(tree)
    json.dumps(data)  # plain data
    code = programs.ProgramStore(None).code({})
    assert program_types.tree_from_data(data, code) == tree


def test_a_pickle_that_names_anything_but_jax_is_refused_unread():
    import os

    def stack_global(module: bytes, name: bytes) -> bytes:
        push = [
            b"\x8c" + bytes([len(text)]) + text + b"\x94" for text in (module, name)
        ]
        return b"\x80\x04" + b"".join(push) + b"\x93\x94."

    for payload in [
        pickle.dumps(os.system),  # a global outside JAX
        pickle.dumps(jax.numpy.sum),  # jax.numpy, not among JAX's pickled ones
        stack_global(b"jax._src.core", b"os.system"),  # out of the module
        stack_global(b"jax._src.not_imported", b"f"),  # it would import it
    ]:
        with pytest.raises(programs.StoredFileError):
            program_types.check_pickle(payload)
    program_types.check_pickle(pickle.dumps(np.dtype("float32")))


def test_an_export_limitation_warns_and_lowers_without_the_store(store):
    """A host callback cannot be exported: the program is lowered as usual,
    with one warning, and computes the same."""

    def program(x):
        y = jax.pure_callback(np.sin, jax.ShapeDtypeStruct(x.shape, x.dtype), x)
        return y.sum()

    args = (jnp.arange(3.0),)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lowered = programs.lower(program, args, {"test": "callback"})
    assert [str(w.message) for w in caught if "cannot be stored" in str(w.message)]
    assert len(caught) == 1
    assert float(lowered.compile()(*args)) == pytest.approx(
        float(np.sin(args[0]).sum())
    )


def test_an_error_while_tracing_is_not_the_stores(store):
    """In :func:`programs.lower` too: raised once, unchained, no warning."""
    calls = []

    def program(x):
        calls.append(1)
        raise ValueError("the user's own error")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(ValueError, match="the user's own error") as raised:
            programs.lower(program, (jnp.ones(2),), {"test": "user error"})
    assert len(calls) == 1 and not caught
    assert raised.value.__context__ is None


# A user's task and feature map, each importing another module of the user's.
TASK = """\
import taskgain
from r3jax.tasks.plate import Plate


class ScaledPlate(Plate):
    def step(self, state, action, params):
        return super().step(state, taskgain.GAIN * action, params)
"""
FEATURES = """\
import featscale


def scaled(obs):
    return obs * featscale.SCALE
"""
CONFIG = """\
experiment: edited
kind: {kind}
task: taskmod:ScaledPlate
trials: 2
episodes: [5]
steps: 2
eval_episodes: 2
nu_grid: [0.0, 1.0]
"""
USER_MODULES = ("taskmod", "taskgain", "featmod", "featscale")


@pytest.fixture
def user_code(tmp_path, monkeypatch):
    """A directory with the user's modules, current and on ``sys.path``;
    ``edit(name, text)`` rewrites one as an edit between two processes
    would be seen: the modules unloaded (each store hashes the code anew)."""
    (tmp_path / "taskmod.py").write_text(TASK)
    (tmp_path / "featmod.py").write_text(FEATURES)
    (tmp_path / "taskgain.py").write_text("GAIN = 1.0\n")
    (tmp_path / "featscale.py").write_text("SCALE = 1.0\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)  # no stale .pyc

    def forget():
        for name in USER_MODULES:
            sys.modules.pop(name, None)

    def edit(name, text):
        (tmp_path / f"{name}.py").write_text(text)
        forget()

    forget()
    yield edit
    forget()


def test_the_program_key_covers_what_the_task_and_feature_maps_import(user_code):
    """Editing a module that the task's module, or a feature map's, imports
    changes the key of every program of the run; nothing else does."""
    config_path = Path("c.yaml")
    config_path.write_text(
        CONFIG.format(kind="iterated")
        + "iterations: 2\nscenarios: [R3, R3-basis]\n"
        + 'feature_maps: [linear, "featmod:scaled"]\n'
    )
    args = (jnp.ones(2),)

    def key():
        config = load(config_path)
        task, _ = cells.make_task(config)
        kind = lookup(config.kind)
        modules = cells.code_modules(kind, config, task)
        identity = cells.Cell(5, [], None, None, None, modules).identity(
            config, "train"
        )
        assert {"taskmod", "featmod"} <= set(identity["modules"])
        code = programs.ProgramStore(None).code(identity)
        return program_keys.program_key(code, identity, args, None)

    first = key()
    user_code("taskgain", "GAIN = 1.0\n")  # the same text: the same key
    assert key() == first
    user_code("taskgain", "GAIN = 3.0\n")
    second = key()
    user_code("featscale", "SCALE = 3.0\n")
    assert len({first, second, key()}) == 3


def test_an_edited_imported_module_recompiles_through_the_runner(
    user_code, tmp_path, capsys, monkeypatch
):
    """The user's reproduction: the same config into a fresh ``--out`` after
    editing a module that the task's module imports gives the new numbers, not the
    stored program's. It compiles a one-step cell twice (about ten seconds),
    the cheapest program of the runner; the test above covers the feature
    maps' imports at the key, without compiling."""
    Path("o.yaml").write_text(CONFIG.format(kind="one_step"))
    cache = str(tmp_path / "cache")

    def run(out):
        status = cli.main(["run", "o.yaml", "--out", out, "--cache-dir", cache])
        assert status == 0, capsys.readouterr().err
        with np.load(Path(out) / "arrays.npz") as stored:
            return {name: stored[name] for name in stored.files}

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        before = run("before")
        user_code("taskgain", "GAIN = 3.0\n")
        after = run("after")
    assert not [w for w in caught if "program cache" in str(w.message)]
    assert not np.array_equal(before["M5/true_return"], after["M5/true_return"])
