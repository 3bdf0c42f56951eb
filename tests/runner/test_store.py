"""The run directory on its own: its lock, cell files and file modes."""

import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from r3jax.runner.store import RunDirectory, RunDirectoryError

REPO = Path(__file__).parents[2]
CONFIG = {"experiment": "fig6", "trials": 2}

# A second process that takes a run directory's lock and keeps it.
HOLDER = """\
import sys, time
from r3jax.runner.store import RunDirectory
directory = RunDirectory(sys.argv[1], {"experiment": "fig6", "trials": 2})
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
    (out / "cells").mkdir(parents=True)
    (out / "config.yaml").write_text("experiment: fig6\ntrials: 2\n")
    (out / "cells" / "M5.npz").write_bytes(b"a finished cell")
    holder(out)
    with pytest.raises(RunDirectoryError, match="another run"):
        RunDirectory(out, CONFIG, force=True)
    assert (out / "cells" / "M5.npz").read_bytes() == b"a finished cell"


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


def test_stored_programs_get_the_mode_the_umask_allows(tmp_path, umask_027):
    import jax.numpy as jnp

    from r3jax.runner import programs

    previous = programs._directory
    programs.enable(tmp_path / "programs")
    try:
        programs.lower(lambda x: x + 1, (jnp.ones(2),), {"test": "umask"})
    finally:
        programs._directory = previous
    (stored,) = (tmp_path / "programs").glob("*.jaxexport")
    assert stat.S_IMODE(stored.stat().st_mode) == 0o640


def test_force_removes_the_plots_of_an_earlier_run(tmp_path):
    out = tmp_path / "run"
    with RunDirectory(out, {"experiment": "fig4"}):
        (out / "fig4a_true_return.png").write_bytes(b"an earlier plot")
    with RunDirectory(out, CONFIG, force=True):
        assert not list(out.glob("*.png"))


def test_force_keeps_the_pngs_of_a_directory_that_is_no_run_directory(tmp_path):
    out = tmp_path / "pictures"
    out.mkdir()
    (out / "holiday.png").write_bytes(b"not ours")
    with RunDirectory(out, CONFIG, force=True):
        assert (out / "holiday.png").read_bytes() == b"not ours"
