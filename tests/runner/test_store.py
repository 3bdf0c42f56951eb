"""The run directory on its own: its lock, manifest, cell files and file modes."""

import errno
import hashlib
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from r3jax.runner import safe_yaml
from r3jax.runner.store import (
    MANIFEST_NAME,
    RunDirectory,
    RunDirectoryError,
    atomic_write,
    check_run_path,
)

REPO = Path(__file__).parents[2]
CONFIG = {"experiment": "fig6", "trials": 2}

# A second process that takes a run directory's lock, as a run does, and keeps
# it (the lock alone: what the directory holds stays as it is).
HOLDER = """\
import sys, time
from pathlib import Path
from r3jax.runner.lock import DirectoryLock
Path(sys.argv[1]).mkdir(parents=True, exist_ok=True)
DirectoryLock(Path(sys.argv[1]) / ".lock").acquire()
print("held", flush=True)
time.sleep(600)
"""


@pytest.fixture
def holder(tmp_path):
    """``start(path)``: a process holding ``path``'s lock; killed at the end."""
    procs = []

    def start(path):
        proc = subprocess.Popen(
            [sys.executable, "-c", HOLDER, str(path)],
            stdout=subprocess.PIPE,
            text=True,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
        procs.append(proc)
        assert proc.stdout.readline() == "held\n"
        return proc

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()


def test_a_second_run_directory_is_refused_while_one_is_open(tmp_path):
    out = tmp_path / "run"
    with RunDirectory(out, CONFIG):
        with pytest.raises(RunDirectoryError, match=f"pid {os.getpid()}"):
            RunDirectory(out, CONFIG)
    with RunDirectory(out, CONFIG):  # released by the first one's exit
        pass


def test_the_lock_excludes_another_process_and_dies_with_it(tmp_path, holder):
    out = tmp_path / "run"
    proc = holder(out)
    with pytest.raises(RunDirectoryError, match="another run") as error:
        RunDirectory(out, CONFIG)
    assert f"pid {proc.pid}" in str(error.value) and str(out) in str(error.value)
    assert "\n" not in str(error.value)
    proc.send_signal(signal.SIGKILL)  # no clean-up runs: the kernel drops the lock
    proc.wait()
    with RunDirectory(out, CONFIG, force=True):
        pass


def test_a_refused_run_deletes_nothing(tmp_path, holder):
    out = tmp_path / "run"
    with RunDirectory(out, CONFIG) as directory:
        directory.save_cell("M5", {"x": np.zeros(3)}, 1.0, 2.0)
    cell = (out / "cells" / "M5.npz").read_bytes()
    holder(out)
    with pytest.raises(RunDirectoryError, match="another run"):
        RunDirectory(out, CONFIG, force=True)
    assert (out / "cells" / "M5.npz").read_bytes() == cell


def test_a_directory_holding_only_a_lock_file_is_a_fresh_run_directory(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / ".lock").write_text("12345\n")
    with RunDirectory(out, CONFIG):
        assert (out / "config.yaml").exists()


@pytest.fixture
def umask_027():
    previous = os.umask(0o027)
    yield
    os.umask(previous)


def test_files_get_the_mode_the_umask_allows(tmp_path, umask_027):
    out = tmp_path / "run"
    with RunDirectory(out, CONFIG) as directory:
        directory.save_cell("M5", {"x": np.zeros(3)}, 1.0, 2.0)
    for path in (out / "config.yaml", out / "cells" / "M5.npz"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o640, path


def test_stored_programs_are_private_whatever_the_umask(tmp_path, umask_027):
    # The store holds machine code and pickles: 0o600, not the umask's 0o640.
    import jax.numpy as jnp

    from r3jax.runner import programs

    store = programs.ProgramStore(tmp_path / "programs")
    store.lower(lambda x: x + 1, (jnp.ones(2),), {"test": "umask"})
    (stored,) = (tmp_path / "programs").glob("*.jaxexport")
    assert stat.S_IMODE(stored.stat().st_mode) == 0o600


def _png_writer(*names):
    """A ``write_plots`` for :meth:`RunDirectory.finish` writing ``names``."""

    def write_plots(path):
        paths = [path / name for name in names]
        for png in paths:
            atomic_write(png, lambda f: f.write(b"a plot"))
        return paths

    return write_plots


def _finished(out, config=CONFIG, **code):
    """A run directory holding one cell, finished, with one plot."""
    with RunDirectory(out, config, **code) as directory:
        directory.save_cell("M5", {"x": np.zeros(3)}, 1.0, 2.0)
        cells = {"M5": directory.load_cell("M5")[0]}
        write_plots = _png_writer("fig6_M5.png")
        directory.finish(cells, {}, write_plots, "a,b\n", plots=["fig6_M5.png"])


R3JAX_WROTE = (
    "summary.json",
    "arrays.npz",
    "curves.csv",
    "fig6_M5.png",
    "cells/M5.npz",
)


def test_force_removes_exactly_what_r3jax_wrote(tmp_path):
    out = tmp_path / "run"
    _finished(out)
    mine = {
        "notes.txt": b"the user's notes",
        "holiday.png": b"the user's picture",
        "cells/M7.npz": b"the user's cell",
    }
    for name, data in mine.items():
        (out / name).write_bytes(data)
    (out / ".summary.json.abc123.tmp").write_bytes(b"left by a killed write")
    with RunDirectory(out, CONFIG, force=True):
        for name in R3JAX_WROTE:
            assert not (out / name).exists(), name
        assert not (out / ".summary.json.abc123.tmp").exists()
        for name, data in mine.items():
            assert (out / name).read_bytes() == data, name
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest["written"] == ["config.yaml"]


def test_force_removes_the_cells_folder_once_empty(tmp_path):
    out = tmp_path / "run"
    _finished(out)
    with RunDirectory(out, CONFIG, force=True):
        assert not (out / "cells").exists()


OLD_RUN = {  # what an r3jax without the manifest left, or a user's own folder
    "config.yaml": b"experiment: fig6\ntrials: 2\n",
    "summary.json": b"{}",
    "arrays.npz": b"arrays",
    "holiday.png": b"not ours",
    "cells/M5.npz": b"a cell",
}


@pytest.mark.parametrize("force", [False, True])
def test_a_directory_without_a_manifest_is_refused_and_left_alone(tmp_path, force):
    out = tmp_path / "pictures"
    (out / "cells").mkdir(parents=True)
    for name, data in OLD_RUN.items():
        (out / name).write_bytes(data)
    with pytest.raises(RunDirectoryError) as error:
        RunDirectory(out, CONFIG, force=force)
    message = str(error.value)
    assert "not an r3jax run directory" in message and MANIFEST_NAME in message
    assert str(out) in message and "\n" not in message
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == sorted(
        [*OLD_RUN, "cells"]
    )  # no .lock, no manifest: nothing written
    for name, data in OLD_RUN.items():
        assert (out / name).read_bytes() == data


@pytest.mark.parametrize(
    "manifest",
    [
        b"not json",
        b"{}",
        b'{"format": 2}',
        b"\xff\xfe",
        b"[" * 100_000,
    ],
)
def test_a_manifest_r3jax_did_not_write_is_refused(tmp_path, manifest):
    out = tmp_path / "run"
    _finished(out)
    (out / MANIFEST_NAME).write_bytes(manifest)
    with pytest.raises(RunDirectoryError, match="not a readable r3jax run manifest"):
        RunDirectory(out, CONFIG, force=True)
    assert (out / "summary.json").exists()


@pytest.mark.parametrize(
    "name", ["../victim", "/victim", "cells/../../victim", ".lock", "a\\b"]
)
def test_force_never_deletes_a_listed_path_outside_the_run(tmp_path, name):
    out = tmp_path / "run"
    _finished(out)
    victim = tmp_path / "victim"
    victim.write_text("precious")
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    manifest["written"].append(name)
    (out / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(RunDirectoryError, match="not a readable r3jax run manifest"):
        RunDirectory(out, CONFIG, force=True)
    assert victim.read_text() == "precious" and (out / "summary.json").exists()


def _code(version="1.0", **files):
    """A code identity of ``files`` (name: content digest)."""
    from r3jax.runner.provenance import CodeIdentity

    files = {"r3jax/a.py": "1", "r3jax/b.py": "2", "/home/me/task.py": "3", **files}
    digest = hashlib.sha256(json.dumps([version, files]).encode()).hexdigest()
    return CodeIdentity(version, digest, files)


@pytest.mark.parametrize(
    ("after", "named"),
    [
        (_code(**{"/home/me/task.py": "edited"}), "(/home/me/task.py changed since"),
        (
            _code(**{"r3jax/a.py": "x", "r3jax/b.py": "y", "/home/me/task.py": "z"}),
            "(/home/me/task.py and 2 more changed since",
        ),
        (_code(**{"/home/me/helper.py": "new"}), "(/home/me/helper.py changed"),
        (_code(version="1.1"), "(r3jax 1.0 is now 1.1 since"),
    ],
)
def test_a_changed_code_identity_is_refused_unless_forced(tmp_path, after, named):
    out = tmp_path / "run"
    _finished(out, code=_code())
    with pytest.raises(RunDirectoryError) as error:
        RunDirectory(out, CONFIG, code=after)
    assert named in str(error.value) and "--force" in str(error.value)
    assert (out / "summary.json").exists() and (out / "cells" / "M5.npz").exists()
    with RunDirectory(out, CONFIG, code=after, force=True):
        pass
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest["code_digest"] == after.digest
    assert manifest["code_files"] == after.files
    with RunDirectory(out, CONFIG, code=after):  # the same code again: reused
        pass


def test_config_yaml_records_the_code_and_stays_a_config(tmp_path):
    out = tmp_path / "run"
    code = _code()
    with RunDirectory(out, CONFIG, code=code):
        pass
    text = (out / "config.yaml").read_text()
    assert text.startswith("# ") and code.digest in text and "r3jax 1.0" in text
    assert safe_yaml.load(text) == CONFIG


def _copy_cell(source_dir, name, target_dir, as_name=None):
    target = target_dir.cells_dir / f"{as_name or name}.npz"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source_dir.cell_path(name), target)
    return target


@pytest.mark.parametrize(
    ("other", "code", "as_name", "why"),
    [
        (dict(CONFIG, seed=1), None, None, "computed with seed 1, not 0"),
        (dict(CONFIG, seed=0, trials=3), None, None, "computed for another config"),
        (dict(CONFIG, seed=0), _code(version="2.0"), None, "computed by other code"),
        (dict(CONFIG, seed=0), None, "M20", "it holds cell M5, not M20"),
    ],
)
def test_a_cell_of_another_run_or_cell_is_refused(tmp_path, other, code, as_name, why):
    ours = RunDirectory(tmp_path / "ours", dict(CONFIG, seed=0), code=_code())
    theirs = RunDirectory(tmp_path / "theirs", other, code=code or _code())
    with ours, theirs:
        theirs.save_cell("M5", {"x": np.zeros(3)}, 1.0, 2.0)
        copied = _copy_cell(theirs, "M5", ours, as_name)
        with pytest.raises(RunDirectoryError) as error:
            ours.load_cell(as_name or "M5")
    message = str(error.value)
    assert str(copied) in message and "is not a cell of this run" in message
    assert why in message and "--force" in message


def test_a_cell_reads_back_in_its_own_run(tmp_path):
    with RunDirectory(tmp_path / "run", CONFIG) as directory:
        directory.save_cell("M5", {"x": np.arange(3.0)}, 1.0, 2.0)
        arrays, compile_s, run_s = directory.load_cell("M5")
    np.testing.assert_array_equal(arrays["x"], np.arange(3.0))
    assert set(arrays) == {"x"} and (compile_s, run_s) == (1.0, 2.0)
    with RunDirectory(tmp_path / "run", CONFIG) as directory:  # reopened
        assert directory.load_cell("M5")[0].keys() == {"x"}


def _symlink(lock, victim):
    victim.write_text("precious")
    lock.symlink_to(victim)


LOCKS_REFUSED = {
    "a symbolic link": _symlink,
    "a FIFO": lambda lock, victim: os.mkfifo(lock),
    "a directory": lambda lock, victim: lock.mkdir(),
}


@pytest.mark.parametrize("what", sorted(LOCKS_REFUSED))
def test_a_lock_that_is_not_a_regular_file_is_refused(tmp_path, what):
    out, victim = tmp_path / "run", tmp_path / "victim"
    _finished(out)
    (out / ".lock").unlink()
    LOCKS_REFUSED[what](out / ".lock", victim)
    with pytest.raises(RunDirectoryError) as error:
        RunDirectory(out, CONFIG, force=True)
    message = str(error.value)
    assert f"{out / '.lock'} is {what}, not a regular file" in message
    assert "\n" not in message and (out / "summary.json").exists()
    if victim.exists():
        assert victim.read_text() == "precious"  # not truncated to a pid


def test_the_lock_is_opened_without_following_a_link_made_after_the_look(
    tmp_path, monkeypatch
):
    # The window between lstat and open: a link made there is not followed.
    from r3jax.runner import lock

    out, victim = tmp_path / "run", tmp_path / "victim"
    out.mkdir()
    victim.write_text("precious")
    (out / ".lock").symlink_to(victim)
    regular = os.stat_result((stat.S_IFREG | 0o644, *[0] * 9))
    monkeypatch.setattr(lock.os, "lstat", lambda path: regular)
    with pytest.raises(RunDirectoryError, match="is a symbolic link"):
        RunDirectory(out, CONFIG)
    assert victim.read_text() == "precious"


def test_a_failed_write_is_one_line_naming_the_file(tmp_path, monkeypatch):
    out = tmp_path / "run"
    with RunDirectory(out, CONFIG) as directory:
        directory.save_cell("M5", {"x": np.zeros(3)}, 1.0, 2.0)
        full_disk(monkeypatch, out / "cells" / "M10.npz")
        with pytest.raises(RunDirectoryError) as error:
            directory.save_cell("M10", {"x": np.zeros(3)}, 1.0, 2.0)
        assert directory.load_cell("M5")[0].keys() == {"x"}  # kept
    message = str(error.value)
    assert message.startswith(f"{out / 'cells' / 'M10.npz'}: cannot write it (")
    assert os.strerror(errno.ENOSPC) in message and "\n" not in message
    assert not list(out.rglob("*.tmp")) and not (out / "cells" / "M10.npz").exists()


def full_disk(monkeypatch, target: Path) -> None:
    """Make every atomic write of ``target`` fail half-way with ``ENOSPC``,
    through the real :func:`atomic_write` (which must remove its temporary
    file), in the store and in the plots."""
    from r3jax.runner import plots, store

    real = store.atomic_write

    def failing(path, write, *args, **kwargs):
        if Path(path) != target:
            return real(path, write, *args, **kwargs)

        def half_then_full(handle):
            handle.write(b"half" if "b" in handle.mode else "half")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        return real(path, half_then_full, *args, **kwargs)

    monkeypatch.setattr(store, "atomic_write", failing)
    monkeypatch.setattr(plots, "atomic_write", failing)


@pytest.mark.parametrize("out", ["a\x00b", "runs/a\x00b"])
def test_an_out_with_a_nul_byte_is_one_line(out):
    with pytest.raises(RunDirectoryError) as error:
        check_run_path(Path(out))
    assert "--out" in str(error.value) and "NUL byte" in str(error.value)
    assert "\x00" not in str(error.value)
