"""The ``r3jax run`` command end to end: outputs, errors, resume, reproducibility."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from r3jax._xla import _accelerator_plugin_installed
from r3jax.runner import cells, cli
from r3jax.runner.kind import lookup
from r3jax.tasks.plate import PlateState
from tests.runner.test_config import _laughs
from tests.runner.test_store import HOLDER

REPO = Path(__file__).parents[2]
TINY = """\
experiment: {experiment}
kind: {kind}
trials: 2
episodes: [5, 10]
steps: 5
eval_episodes: 4
nu_grid: [0.0, 0.5, 1.0]
"""
TINY_ITERATED = TINY + "iterations: 2\n"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """One persistent compilation cache for every test here: compile once."""
    return str(tmp_path_factory.mktemp("jax-cache"))


@pytest.fixture
def run(cache_dir, capsys):
    """``run(config_path, out, *extra) -> (status, stdout, stderr)``, in process."""

    def invoke(config, out, *extra):
        status = cli.main(
            ["run", str(config), "--out", str(out), "--cache-dir", cache_dir, *extra]
        )
        captured = capsys.readouterr()
        return status, captured.out, captured.err

    return invoke


def _config(tmp_path, experiment="fig6", extra=""):
    iterated = experiment in ("fig6", "fig9")
    text = (TINY_ITERATED if iterated else TINY).format(
        experiment=experiment, kind="iterated" if iterated else "one_step"
    )
    path = tmp_path / f"{experiment}.yaml"
    path.write_text(text + extra)
    return path


def _arrays(out):
    with np.load(out / "arrays.npz") as stored:
        return {key: stored[key] for key in stored.files}


@pytest.fixture(scope="module")
def fig6_run(tmp_path_factory, cache_dir):
    tmp = tmp_path_factory.mktemp("fig6")
    config = _config(tmp)
    out = tmp / "run"
    assert (
        cli.main(
            ["run", str(config), "--out", str(out), "--cache-dir", cache_dir, "--quiet"]
        )
        == 0
    )
    return config, out


def test_fig6_outputs(fig6_run):
    _, out = fig6_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["experiment"] == "fig6" and summary["iterations"] == 2
    assert summary["M"] == [5, 10]
    for m in ("5", "10"):
        assert set(summary["return"][m]) == {"NIW", "IW", "R3"}
        assert len(summary["return"][m]["R3"]) == 2
        assert len(summary["nu_chosen"][m]) == 2
    assert set(summary["timing"]["cells"]) == {"M5", "M10"}
    arrays = _arrays(out)
    assert arrays["M5/expected_return"].shape == (3, 2, 2, 1)  # [S, T, L, A]
    assert arrays["M10/iwcv"].shape == (3, 2, 2, 1, 3)
    for name in ("fig6_M5.png", "fig6_M10.png"):
        assert (out / name).read_bytes().startswith(PNG_MAGIC)
    assert (out / "config.yaml").exists()


def test_same_config_and_seed_reproduce_identical_arrays(fig6_run, run, tmp_path):
    config, out = fig6_run
    status, _, _ = run(config, tmp_path / "again", "--quiet")
    assert status == 0
    first, second = _arrays(out), _arrays(tmp_path / "again")
    assert first.keys() == second.keys()
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)


def test_resume_skips_finished_cells_and_force_recomputes(fig6_run, run, tmp_path):
    config, out = fig6_run
    status, stdout, _ = run(config, out)
    assert status == 0
    assert stdout.count("already done, skipped") == 2
    (out / "cells" / "M10.npz").unlink()
    status, stdout, _ = run(config, out)
    assert stdout.count("already done, skipped") == 1 and "M10: done" in stdout
    status, stdout, _ = run(config, out, "--force")
    assert status == 0 and "skipped" not in stdout


def test_interrupt_keeps_finished_cells_and_the_next_run_resumes(
    run, tmp_path, monkeypatch
):
    config, out = _config(tmp_path), tmp_path / "run"
    kind = lookup("iterated")
    real = kind.run_cell
    calls = []

    def interrupted_after_first_cell(*args, **kwargs):
        calls.append(args[2].episodes)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(kind, "run_cell", interrupted_after_first_cell)
    status, _, stderr = run(config, out, "--quiet")
    assert status == 130 and "rerun to resume" in stderr
    assert (out / "cells" / "M5.npz").exists()
    assert not (out / "summary.json").exists() and not (out / "arrays.npz").exists()
    monkeypatch.setattr(kind, "run_cell", real)
    status, stdout, _ = run(config, out)
    assert status == 0 and "M5: already done" in stdout
    assert (out / "summary.json").exists()


#: Three scenarios of R^3's family, as fig6's defaults (NIW, IW, R3): its
#: M = 5 program, compiled already, with nu=0.5 that no default names.
SCENARIOS = "scenarios=[NIW, nu=0.5, R3]"
SET_SCENARIOS = {"NIW", "nu=0.5", "R3"}


def test_set_overrides_reach_the_run(run, tmp_path):
    config, out = _config(tmp_path), tmp_path / "run"
    status, _, _ = run(
        config,
        out,
        "--quiet",
        "--set",
        "episodes=[5]",
        "--set",
        SCENARIOS,
    )
    assert status == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["M"] == [5] and set(summary["return"]["5"]) == SET_SCENARIOS
    assert "episodes:\n- 5\n" in (out / "config.yaml").read_text()


def test_a_different_config_is_refused_in_the_same_directory(fig6_run, run):
    config, out = fig6_run
    status, _, stderr = run(config, out, "--set", "trials=3")
    assert status == 2 and "different config" in stderr and "trials" in stderr


@pytest.mark.parametrize("experiment", ["fig4", "fig5"])
def test_one_step_experiments(run, tmp_path, experiment):
    config, out = _config(tmp_path, experiment), tmp_path / "run"
    status, stdout, _ = run(config, out)
    assert status == 0
    summary = json.loads((out / "summary.json").read_text())
    # One kind, both figures' fields: Fig. 4's curves over nu, Fig. 5's by M.
    assert summary["experiment"] == experiment and summary["kind"] == "one_step"
    assert summary["nu"] == [0.0, 0.5, 1.0] and summary["M"] == [5, 10]
    assert len(summary["true_return"]["5"]) == 3 and len(summary["iwcv"]["10"]) == 3
    assert set(summary["return"]) == {"NIW", "IW", "AIW+IWCV"}
    assert len(summary["return"]["IW"]) == 2 and len(summary["nu_chosen"]) == 2
    for panel in ("true_return", "iwcv", "by_M"):
        assert (out / f"{experiment}_{panel}.png").read_bytes().startswith(PNG_MAGIC)


BAD_INPUTS = {
    "unknown key": ("kind: iterated\nbogus: 1\n", (), "'bogus'"),
    "wrong type": ("kind: iterated\ntrials: x\n", (), "'trials'"),
    "nu range": ("kind: iterated\nnu_grid: [2]\n", (), "'nu_grid'"),
    "K < 2": ("kind: iterated\nfolds: 1\n", (), "'folds'"),
    "M % K": ("kind: iterated\nepisodes: [7]\n", (), "'episodes'"),
    "non-positive": ("kind: iterated\nsteps: 0\n", (), "'steps'"),
    "kind": ("kind: fig8\n", (), "'kind'"),
    "scenario": ("kind: iterated\nscenarios: [XX]\n", (), "'scenarios'"),
    "malformed": ("kind: [fig6\n", (), "malformed YAML"),
    "--set": ("kind: iterated\n", ("--set", "nope=1"), "'nope'"),
    "task parameter": (
        "kind: iterated\ntask_params: {mass: [1, 2]}\n",
        (),
        "'task_params.mass'",
    ),
    "task unknown parameter": (
        "kind: iterated\ntask_params: {colour: 1}\n",
        (),
        "'task_params.colour'",
    ),
    "task name": ("kind: iterated\ntask: trampoline\n", (), "'task'"),
    "task path that does not import": (
        "kind: iterated\ntask: no_such_module:Task\n",
        (),
        "cannot import",
    ),
    "task path without the object": (
        "kind: iterated\ntask: experiments.finite_plate:Nothing\n",
        (),
        "no attribute",
    ),
    "task lacking the protocol": (
        "kind: iterated\ntask: experiments.finite_plate:FinitePlateParams\n",
        (),
        "lacks the task protocol",
    ),
    "one_step on several subsystems": (
        "kind: one_step\ntask: tests.runner.test_cli:TwoPlates\n",
        (),
        "one subsystem",
    ),
    "target_k length": ("kind: one_step\ntarget_k: [0.5]\n", (), "'target_k'"),
    "sweep key names nothing": (
        "kind: iterated\nsweep: {sigma0: [0.1]}\n",
        (),
        "'sweep.sigma0'",
    ),
    "sweep key changes shapes": (
        "kind: iterated\nsweep: {iterations: [2, 3]}\n",
        (),
        "'sweep.iterations'",
    ),
    "sweep task parameter shape": (
        "kind: iterated\nsweep: {task_params.init_high: [[1.0]]}\n",
        (),
        "'task_params.init_high'",
    ),
    "nested aliases": (
        f"kind: iterated\ntask_params: {{init_low: {_laughs()}}}\n",
        (),
        "'task_params': the YAML expands",
    ),
    "nested aliases in --set": (
        "kind: iterated\n",
        ("--set", f"task_params.init_low={_laughs()}"),
        "'task_params.init_low'",
    ),
    "binary file": (b"kind: iterated\n\x00\xff\x81", (), "not UTF-8"),
    "NaN": ("kind: iterated\n", ("--set", "init_sigma=.nan"), "'init_sigma'"),
    "task NaN": (
        "kind: iterated\n",
        ("--set", "task_params.init_low=[.nan, 0]"),
        "'task_params.init_low': must be finite",
    ),
    "task inf in float32": (
        "kind: iterated\n",
        ("--set", "task_params.init_low=[-1e40, 0]"),
        "'task_params.init_low': must be finite numbers in float32",
    ),
    "seed 2**70": ("kind: iterated\nseed: 1180591620717411303424\n", (), "'seed'"),
    "target_k too long": (
        "kind: one_step\ntarget_k: [0.5, 0.5, 0.5]\n",
        (),
        "'target_k': must hold 2 gains",
    ),
    "target_k empty": ("kind: one_step\ntarget_k: []\n", (), "'target_k'"),
    "eval_episodes too big for memory": (
        "kind: iterated\n",
        ("--set", "eval_episodes=10000000"),
        "'eval_episodes': a cell of M = 5 would hold about",
    ),
    "steps too big for memory": (
        "kind: iterated\n",
        ("--set", "steps=1000000000"),
        "'eval_episodes'",  # 300 evaluation episodes of 10^9 steps dominate
    ),
    "iterations too big for memory": (
        "kind: iterated\n",
        ("--set", "iterations=10000000"),
        "'iterations'",
    ),
    "trials too big for memory": (
        "kind: one_step\n",
        ("--set", "trials=1000000000"),
        "reduce eval_episodes, trials or the sweep",
    ),
    "a cell over --max-memory": (
        "kind: iterated\n",
        ("--max-memory", "1M"),
        "more than 50% of --max-memory 1M",
    ),
    "a malformed --max-memory": (
        "kind: iterated\n",
        ("--max-memory", "lots"),
        "'--max-memory': expected a size",
    ),
    "task not a number": (
        "kind: iterated\ntask_params: {init_low: [true, 0]}\n",
        (),
        "'task_params.init_low': must be numeric",
    ),
    "an unknown scenario": (
        "kind: iterated\nscenarios: [R3, PGPE-2]\n",
        (),
        "'scenarios': unknown scenario 'PGPE-2'",
    ),
    "an unknown feature map": (
        "kind: iterated\nscenarios: [R3-basis]\nfeature_maps: [linear, cubic]\n",
        (),
        "'feature_maps'",
    ),
    "an optimiser optax does not have": (
        "kind: iterated\nscenarios: [PG]\noptimizer: {name: adamax2}\n",
        (),
        "'optimizer.name': 'adamax2' is not an optax optimiser",
    ),
    "a zero learning rate": (
        "kind: iterated\noptimizer: {name: sgd, learning_rate: 0}\n",
        (),
        "'optimizer.learning_rate': must be positive",
    ),
    "a negative learning rate in a sweep": (
        "kind: iterated\nsweep: {optimizer.learning_rate: [0.1, -0.1]}\n",
        (),
        "'sweep.optimizer.learning_rate': value -0.1: must be positive",
    ),
    "best_n above the capacity": (
        "kind: iterated\niterations: 2\nepisodes: [5]\nscenarios: [RWR-best]\n"
        "best_n: 11\n",
        (),
        "'best_n': must lie in [1, iterations * M = 10]",
    ),
}


class TwoPlates:
    """A task with two subsystems, for the one_step refusal above: otherwise
    it follows the contract, which is checked first."""

    num_subsystems, obs_dim = 2, 2

    def default_params(self):
        return {}

    def reset(self, key, params):
        return PlateState(*[jnp.zeros(2)] * 3)  # obs [2, 2], reward [2]

    def step(self, state, action, params):
        return state


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_exits_2_with_one_line_and_no_run_directory(run, tmp_path, case):
    text, extra, needle = BAD_INPUTS[case]
    config = tmp_path / "bad.yaml"
    if isinstance(text, bytes):
        config.write_bytes(text)
    else:
        config.write_text(text)
    status, stdout, stderr = run(config, tmp_path / "out", *extra)
    assert status == 2
    assert stderr.count("\n") == 1 and needle in stderr and str(config) in stderr
    assert "Traceback" not in stderr
    assert not (tmp_path / "out").exists()


def _in_a_new_process(cwd, *args, timeout=300):
    """``python -m r3jax run ARGS`` as a user runs it, from ``cwd``."""
    return subprocess.run(
        [sys.executable, "-m", "r3jax", "run", *map(str, args)],
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        cwd=cwd,
        timeout=timeout,
    )


def test_missing_file_in_a_subprocess_has_no_traceback(tmp_path):
    result = _in_a_new_process(
        tmp_path, tmp_path / "missing.yaml", "--out", tmp_path / "out"
    )
    assert result.returncode == 2
    assert "missing.yaml" in result.stderr and "cannot read" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()


def test_smoke_config_through_the_console_command(tmp_path, cache_dir):
    """The shipped smoke sweep, as a user runs it: a fresh process."""
    result = _in_a_new_process(
        tmp_path,
        REPO / "configs" / "smoke.yaml",
        "--out",
        tmp_path / "smoke",
        "--cache-dir",
        cache_dir,
    )
    assert result.returncode == 0, result.stderr
    assert "compiling" in result.stdout and "R3" in result.stdout
    summary = json.loads((tmp_path / "smoke" / "summary.json").read_text())
    assert summary["experiment"] == "smoke"
    assert (tmp_path / "smoke" / "smoke_M5.png").read_bytes().startswith(PNG_MAGIC)
    assert "drawing process failed" not in result.stderr  # drawn apart


def test_chunked_run_matches_the_whole_run(fig6_run, run, tmp_path):
    config, out = fig6_run
    status, stdout, _ = run(
        config, tmp_path / "chunked", "--set", "chunk=1", "--set", "episodes=[5]"
    )
    assert status == 0 and "iteration 1/2" in stdout and "iteration 2/2" in stdout
    whole, chunked = _arrays(out), _arrays(tmp_path / "chunked")
    for key, value in chunked.items():
        np.testing.assert_allclose(value, whole[key], rtol=1e-5, atol=1e-6, err_msg=key)


#: What :mod:`r3jax.runner.programs` stores per program, by file suffix.
KINDS_STORED = ("jaxexport", "executable")


def test_traced_programs_are_stored_and_reused(fig6_run, cache_dir, run, tmp_path):
    """The program cache holds the cells' programs and executables; a run
    that loads them reproduces the traced run's arrays bitwise."""
    store = Path(cache_dir) / "r3jax-programs"
    stored = {kind: sorted(store.glob(f"*.{kind}")) for kind in KINDS_STORED}
    for kind in KINDS_STORED:
        assert len(stored[kind]) >= 2, kind  # the two cells of the tiny sweep
    config, out = fig6_run
    status, _, _ = run(config, tmp_path / "from-store", "--quiet")
    assert status == 0
    assert {kind: sorted(store.glob(f"*.{kind}")) for kind in KINDS_STORED} == stored
    first, second = _arrays(out), _arrays(tmp_path / "from-store")
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)


def test_the_command_applies_the_cpu_settings_itself(tmp_path):
    """``r3jax run`` calls ``r3jax.configure_cpu()`` before it reads the config
    (``import r3jax`` sets nothing): XLA_FLAGS and the log level are set even
    when the config is then refused."""
    code = (
        "import json, os\n"
        "from r3jax.runner import cli\n"
        "status = cli.main(['run', 'missing.yaml'])\n"
        "names = ('XLA_FLAGS', 'TF_CPP_MIN_LOG_LEVEL')\n"
        "print(json.dumps([status, *(os.environ.get(name) for name in names)]))\n"
    )
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("XLA_FLAGS", "TF_CPP_MIN_LOG_LEVEL")
    }
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=dict(env, PYTHONPATH=str(REPO)),
        cwd=tmp_path,
        timeout=120,
    )
    status, flags, log_level = json.loads(done.stdout.splitlines()[-1])
    assert status == 2, done.stderr
    assert "--xla_cpu_use_fusion_emitters=false" in flags.split()
    if not _accelerator_plugin_installed():
        assert "--xla_backend_optimization_level=2" in flags.split()
    assert log_level == "3"


def _refused(status, stderr, *needles):
    """The bad-input contract: status 2, one line, no traceback."""
    assert status == 2, stderr
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    for needle in needles:
        assert needle in stderr, stderr


@pytest.mark.parametrize("where", ["a file", "under a file"])
def test_out_that_cannot_be_a_directory_is_refused(run, tmp_path, where):
    config = _config(tmp_path)
    blocker = tmp_path / "blocker"
    blocker.write_text("not a directory")
    out = blocker if where == "a file" else blocker / "deeper" / "run"
    status, _, stderr = run(config, out)
    _refused(status, stderr, f"--out {out}", "is a file, not a directory")
    assert blocker.read_text() == "not a directory"


def test_unwritable_out_is_refused(run, tmp_path, monkeypatch):
    config, parent = _config(tmp_path), tmp_path / "locked"
    parent.mkdir(mode=0o500)
    if os.geteuid() == 0:  # root may write anyway: answer as for anyone else
        access = os.access
        monkeypatch.setattr(
            os, "access", lambda p, mode: Path(p) != parent and access(p, mode)
        )
    try:
        status, _, stderr = run(config, parent / "run")
        _refused(status, stderr, "not writable")
        assert not (parent / "run").exists()
    finally:
        parent.chmod(0o700)


def test_a_run_directory_that_cannot_be_created_is_one_line(run, tmp_path, monkeypatch):
    # What check_run_path cannot foresee (a read-only file system, a race):
    # the OSError from creating the directory is still the one-line refusal.
    import pathlib

    out, mkdir = tmp_path / "run", pathlib.Path.mkdir

    def refuse(self, *args, **kwargs):
        if self == out:
            raise PermissionError(13, "Permission denied")
        return mkdir(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "mkdir", refuse)
    status, _, stderr = run(_config(tmp_path), out)
    _refused(status, stderr, "cannot use the run directory", "Permission denied")


def test_a_cache_dir_under_a_file_is_refused(tmp_path, capsys):
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    cache = blocker / "cache"
    status = cli.main(
        ["run", str(_config(tmp_path)), "--out", str(tmp_path / "run")]
        + ["--cache-dir", str(cache)]
    )
    _refused(status, capsys.readouterr().err, f"--cache-dir {cache}")
    assert not (tmp_path / "run").exists()


def _wrong_shapes(cell):
    with np.load(cell) as stored:
        payload = {key: stored[key] for key in stored.files}
    payload["expected_return"] = payload["expected_return"][:, :1]  # one trial
    np.savez(cell, **payload)  # the old digest, if any, no longer matches


def _without_digest(cell):
    with np.load(cell) as stored:
        payload = {key: stored[key] for key in stored.files if key != "_digest"}
    np.savez(cell, **payload)


CORRUPT_CELLS = {
    "empty": lambda cell: cell.write_bytes(b""),
    "truncated": lambda cell: cell.write_bytes(cell.read_bytes()[:500]),
    "not npz": lambda cell: cell.write_bytes(b"garbage" * 100),
    "wrong shapes": _wrong_shapes,
    "no digest": _without_digest,
}


@pytest.mark.parametrize("case", sorted(CORRUPT_CELLS))
def test_a_corrupt_cell_is_refused_not_merged(fig6_run, run, tmp_path, case):
    config, finished = fig6_run
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    (out / "summary.json").unlink()
    cell = out / "cells" / "M5.npz"
    CORRUPT_CELLS[case](cell)
    status, _, stderr = run(config, out, "--quiet")
    _refused(status, stderr, str(cell), "corrupt", "--force")
    assert not (out / "summary.json").exists()


def test_an_unreadable_config_in_the_run_directory_is_one_line(fig6_run, run, tmp_path):
    config, finished = fig6_run
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    (out / "config.yaml").write_bytes(b"\xff\xfe binary")
    status, _, stderr = run(config, out, "--quiet")
    _refused(status, stderr, str(out / "config.yaml"), "--force")


def test_a_run_directory_held_by_another_run_is_refused(fig6_run, run, tmp_path):
    config, _ = fig6_run
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    try:
        assert holder.stdout.readline() == "held\n"
        status, _, stderr = run(config, out, "--quiet")
        _refused(status, stderr, "another run", f"pid {holder.pid}", str(out))
        assert not (out / "cells").exists()
    finally:
        holder.kill()  # SIGKILL: the lock goes with the process
        holder.wait()
    status, _, stderr = run(config, out, "--quiet", "--force")
    assert status == 0, stderr
    assert (out / "summary.json").exists()


@pytest.mark.parametrize("option", ["--out", "--devices", "--cache-dir"])
def test_an_empty_option_is_refused_not_ignored(tmp_path, capsys, monkeypatch, option):
    monkeypatch.chdir(tmp_path)  # where an ignored --out would make runs/
    argv = ["run", str(_config(tmp_path)), option, ""]
    if option != "--out":
        argv += ["--out", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    stderr = capsys.readouterr().err
    _refused(exit_.value.code, stderr, option, "must not be empty")
    assert not (tmp_path / "run").exists() and not (tmp_path / "runs").exists()


def test_an_empty_cache_dir_variable_counts_as_unset(monkeypatch):
    monkeypatch.setenv("R3JAX_CACHE_DIR", "")
    assert cli._parser().parse_args(["run", "c.yaml"]).cache_dir is None
    monkeypatch.setenv("R3JAX_CACHE_DIR", "none")
    assert cli._parser().parse_args(["run", "c.yaml"]).cache_dir == "none"


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"]])
def test_help_is_plain_text(capsys, argv):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert "``" not in text and ":func:" not in text
    assert "exit status: 0 on success; 2 for a bad config" in " ".join(text.split())


def test_summary_and_config_record_the_code(fig6_run, run):
    from r3jax.runner import provenance, store

    config, out = fig6_run
    summary = json.loads((out / "summary.json").read_text())
    manifest = json.loads((out / store.MANIFEST_NAME).read_text())
    assert summary["r3jax_version"] == provenance.version()
    assert summary["code_digest"] == manifest["code_digest"]
    assert len(summary["code_digest"]) == 64
    assert manifest["code_files"]["r3jax/runner/store.py"]
    assert summary["code_digest"] in (out / "config.yaml").read_text()
    # config.yaml is a config r3jax runs: the same one, so both cells resume.
    status, stdout, stderr = run(out / "config.yaml", out)
    assert status == 0, stderr
    assert stdout.count("already done, skipped") == 2


EDITED_TASK = "r3jax_edited_task_module"


def test_an_edited_task_module_is_refused_in_its_run_directory(
    run, tmp_path, monkeypatch
):
    module = tmp_path / f"{EDITED_TASK}.py"
    module.write_text(
        "from r3jax.tasks.plate import Plate\n\n\nclass MyPlate(Plate):\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    extra = f"task: {EDITED_TASK}:MyPlate\n"
    config, out = _config(tmp_path, extra=extra), tmp_path / "run"
    status, _, stderr = run(config, out, "--quiet", "--set", "episodes=[5]")
    assert status == 0, stderr
    with module.open("a") as source:
        source.write("# an edit that could change every number\n")
    status, _, stderr = run(config, out, "--quiet", "--set", "episodes=[5]")
    _refused(status, stderr, "other code", f"{module.resolve()} changed", "--force")


def test_force_on_a_directory_that_is_no_run_deletes_nothing(run, tmp_path):
    out = tmp_path / "mine"
    (out / "cells").mkdir(parents=True)
    mine = ("summary.json", "arrays.npz", "cells/M5.npz", "fig6_M5.png")
    for name in mine:
        (out / name).write_text(f"the user's {name}")
    status, _, stderr = run(_config(tmp_path), out, "--force")
    _refused(status, stderr, str(out), "not an r3jax run directory", "--out")
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == sorted(
        [*mine, "cells"]
    )
    for name in mine:
        assert (out / name).read_text() == f"the user's {name}"


#: The run directory's files that a full disk may refuse, and whether the run
#: resumes from both cells (False: M10 is recomputed, and refused as it is
#: saved).
FULL_DISK = {
    "config.yaml": True,
    "cells/M10.npz": False,
    "arrays.npz": True,
    "curves.csv": True,
    "fig6_M5.png": True,
    "summary.json": True,
}


def _cell_files(out):
    """The finished cells' files of run directory ``out``."""
    return sorted((out / "cells").glob("*.npz"))


@pytest.mark.parametrize("name", sorted(FULL_DISK))
def test_a_full_disk_is_one_line_and_keeps_the_finished_cells(
    fig6_run, run, tmp_path, monkeypatch, name
):
    from tests.runner.test_store import full_disk

    config, finished = fig6_run
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    (out / "summary.json").unlink()
    if not FULL_DISK[name]:
        (out / "cells" / "M10.npz").unlink()
    kept = {
        path: path.read_bytes() for path in (out / "config.yaml", *_cell_files(out))
    }
    full_disk(monkeypatch, out / name)
    status, _, stderr = run(config, out, "--quiet")
    _refused(status, stderr, f"{out / name}: cannot write it", "No space left")
    assert not list(out.rglob("*.tmp")) and not (out / "summary.json").exists()
    assert {path: path.read_bytes() for path in kept} == kept
    if not FULL_DISK[name]:  # M10 was computed in vain; M5 is still reused
        monkeypatch.undo()
        status, stdout, stderr = run(config, out)
        assert status == 0 and "M5: already done" in stdout, stderr


def test_a_full_disk_on_a_new_run_directory_is_one_line(run, tmp_path, monkeypatch):
    from r3jax.runner.store import MANIFEST_NAME
    from tests.runner.test_store import full_disk

    out = tmp_path / "run"
    full_disk(monkeypatch, out / MANIFEST_NAME)
    status, _, stderr = run(_config(tmp_path), out, "--quiet")
    _refused(status, stderr, f"{out / MANIFEST_NAME}: cannot write it")
    assert sorted(p.name for p in out.iterdir()) == [".lock"]


@pytest.mark.parametrize(
    "name", [".", "..", "a/b", "a\\b", "a\x00b", "a\nb", "\x1b[31mred", "a\x7fb"]
)
def test_an_experiment_name_that_is_no_file_name_is_refused(
    tmp_path, monkeypatch, capsys, name
):
    monkeypatch.chdir(tmp_path)  # where runs/<experiment> would go
    config = tmp_path / "bad.yaml"
    config.write_text(f"kind: iterated\nexperiment: {json.dumps(name)}\n")
    status = cli.main(["run", str(config), "--cache-dir", "none"])
    _refused(status, capsys.readouterr().err, str(config), "'experiment'")
    assert os.listdir(tmp_path) == ["bad.yaml"]


def test_an_out_with_a_nul_byte_is_one_line(run, tmp_path):
    status, _, stderr = run(_config(tmp_path), tmp_path / "a\x00b")
    _refused(status, stderr, "--out", "NUL byte")
    assert "\x00" not in stderr


def test_positional_overrides_reach_the_run_as_set_does(run, tmp_path):
    # Those of test_set_overrides_reach_the_run: its programs, compiled already.
    config, out = _config(tmp_path), tmp_path / "run"
    # After options, as the fixture puts them; straight after the config below.
    status, _, stderr = run(config, out, "episodes=[5]", "--quiet", SCENARIOS)
    assert status == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["M"] == [5] and set(summary["return"]["5"]) == SET_SCENARIOS


def test_positional_overrides_keep_their_order_ahead_of_set():
    args = cli.parse(
        ["run", "c.yaml", "trials=4", "--force", "seed=2", "--set", "trials=3", "a=b"]
    )
    assert args.config == "c.yaml" and args.force
    assert args.set == ["trials=4", "seed=2", "a=b", "trials=3"]


@pytest.mark.parametrize(
    "extra, example",
    [
        (["--trials", "4"], "e.g. trials=4"),
        (["--eval-episodes=4"], "e.g. eval_episodes=4"),
        (["--trials"], "e.g. trials=VALUE"),
        (["trials"], "--set key=value"),
    ],
)
def test_an_unknown_argument_suggests_an_override(
    tmp_path, capsys, monkeypatch, extra, example
):
    monkeypatch.chdir(tmp_path)  # where runs/<experiment> would go
    with pytest.raises(SystemExit) as exit_:
        cli.main(["run", str(_config(tmp_path)), *extra])
    stderr = capsys.readouterr().err
    unrecognized = f"unrecognized arguments: {' '.join(extra)};"
    _refused(exit_.value.code, stderr, unrecognized, "key=value after the config")
    assert "--set key=value" in stderr and example in stderr
    assert not (tmp_path / "runs").exists()


BESIDE_TASK = "r3jax_task_beside_its_config"
BESIDE_MAPS = "r3jax_maps_beside_their_config"


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    """``(configs, cwd)``: a folder for a config and its modules, and another
    one made the working directory; ``sys.path`` is restored afterwards."""
    monkeypatch.setattr(sys, "path", list(sys.path))  # the lookup extends it
    configs, cwd = tmp_path / "configs", tmp_path / "elsewhere"
    configs.mkdir()
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return configs, cwd


def test_a_task_beside_its_config_runs_from_another_directory(fig6_run, run, elsewhere):
    # fig6_run: the plate's M = 5 program, which XLA has compiled already.
    configs, cwd = elsewhere
    (configs / f"{BESIDE_TASK}.py").write_text(
        "from r3jax.tasks.plate import Plate\n\n\nclass MyPlate(Plate):\n    pass\n"
    )
    config = _config(configs, extra=f"task: {BESIDE_TASK}:MyPlate\n")
    status, _, stderr = run(config, cwd / "run", "--quiet", "episodes=[5]")
    assert status == 0, stderr
    summary = json.loads((cwd / "run" / "summary.json").read_text())
    assert summary["task"] == f"{BESIDE_TASK}:MyPlate"


def test_feature_maps_beside_their_config_are_found_and_hashed(elsewhere):
    from r3jax.runner.config import load

    configs, _ = elsewhere
    module = configs / f"{BESIDE_MAPS}.py"
    module.write_text("def doubled(obs):\n    return 2.0 * obs\n")
    config = _config(configs, extra=f"feature_maps: [linear, {BESIDE_MAPS}:doubled]\n")
    # Imported while the config is checked only where R3-basis runs...
    load(config, ("scenarios=[R3, R3-basis]",))
    # ...and for the run's code identity whether it runs or not.
    loaded = load(config)
    task, _ = cells.make_task(loaded, str(config))
    code = cells.code_identity(lookup(loaded.kind), loaded, task, str(config))
    assert str(module.resolve()) in code.files


def test_a_module_in_neither_place_names_both(run, elsewhere):
    configs, cwd = elsewhere
    config = _config(configs, extra="task: r3jax_no_such_module_anywhere:Task\n")
    status, _, stderr = run(config, cwd / "run")
    _refused(
        status,
        stderr,
        "cannot import 'r3jax_no_such_module_anywhere': not in the working "
        f"directory ({cwd.resolve()}) or beside the config ({configs.resolve()})",
    )
    assert not (cwd / "run").exists()


def test_a_module_beside_its_config_that_fails_to_import_says_why(run, elsewhere):
    configs, cwd = elsewhere
    (configs / "r3jax_task_needing_more.py").write_text("import r3jax_absent_dep\n")
    config = _config(configs, extra="task: r3jax_task_needing_more:Task\n")
    status, _, stderr = run(config, cwd / "run")
    _refused(
        status,
        stderr,
        "cannot import 'r3jax_task_needing_more' (ModuleNotFoundError: No module "
        "named 'r3jax_absent_dep')",
    )
