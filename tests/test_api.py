"""The runner from Python: ``r3jax.run`` is the command, ``r3jax.load`` reads
a run back, and ``r3jax.trial_keys`` with the documented hyper-parameters of
each scenario reproduces the runner from the learning loop.

One tiny run through the command and the same config, as a dict, through
``r3jax.run`` (it loads the command's compiled program from the shared
cache); the reproduction compiles R^3's family once more."""

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pandas
import pytest

import r3jax
from r3jax.core import features
from r3jax.learn import basis_hyperparams, es, family, make_scenario_loop, r3_improver
from r3jax.learn.pg import pg_hyperparams
from r3jax.learn.reps import reps_hyperparams
from r3jax.runner import api, cells, cli, stages
from r3jax.runner.config import ConfigError, from_mapping
from r3jax.runner.kinds.iterated.config import scenarios
from r3jax.runner.store import RunDirectoryError

TINY = {
    "experiment": "tiny",
    "kind": "iterated",
    "trials": 2,
    "episodes": [5],
    "steps": 5,
    "iterations": 2,
    "eval_episodes": 4,
    "nu_grid": [0.0, 0.5, 1.0],
    "scenarios": ["NIW", "R3"],
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``(command's run directory, r3jax.run's result, its working folder)``:
    the command with ``--cache-dir``, ``r3jax.run`` with every default
    (``runs/tiny`` where it is started, the cache of ``R3JAX_CACHE_DIR``)."""
    tmp = tmp_path_factory.mktemp("api")
    path = tmp / "tiny.yaml"
    path.write_text(json.dumps(TINY))  # JSON is YAML
    cache = str(tmp / "cache")
    command = ["run", str(path), "--out", str(tmp / "cli"), "--cache-dir", cache]
    assert cli.main([*command, "--quiet"]) == 0
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    caches = []

    def enable(cache_dir, real=stages.enable_compilation_cache):
        caches.append(cache_dir)
        return real(cache_dir)

    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(elsewhere)
        patch.setenv("R3JAX_CACHE_DIR", cache)
        patch.setattr(stages, "enable_compilation_cache", enable)
        result = r3jax.run(dict(TINY), quiet=True)
    assert caches == [cache]
    return tmp / "cli", result, elsewhere


def test_the_arrays_are_bitwise_the_command_s(runs):
    command, result, _ = runs
    theirs = r3jax.load(command).arrays
    assert theirs.keys() == result.arrays.keys()
    for key, value in result.arrays.items():
        assert value.dtype == theirs[key].dtype, key
        assert value.tobytes() == theirs[key].tobytes(), key


def test_the_defaults_are_the_command_s(runs):
    # The run directory runs/<experiment> where it ran (the fixture checks
    # that the cache was R3JAX_CACHE_DIR's).
    _, result, elsewhere = runs
    assert result.directory == elsewhere / "runs" / "tiny"
    assert (result.directory / "summary.json").is_file()
    assert result.summary["experiment"] == "tiny"


def test_a_result_holds_the_run_directory_s_files(runs):
    command, _, _ = runs
    result = r3jax.load(command)
    assert result.summary == json.loads((command / "summary.json").read_text())
    assert result.summary["scenarios"] == ["NIW", "R3"]
    with np.load(command / "arrays.npz") as stored:
        assert sorted(result.arrays) == sorted(stored.files)
    assert result.arrays["M5/expected_return"].shape == (2, 2, 2, 1)  # S, T, L, A
    curves = result.curves
    assert isinstance(curves, pandas.DataFrame)
    pandas.testing.assert_frame_equal(curves, pandas.read_csv(command / "curves.csv"))
    assert len(curves) == 2 * 2 * 2  # a row per scenario, trial and iteration


def test_without_pandas_the_curves_are_rows(runs, monkeypatch):
    command, _, _ = runs
    expected = pandas.read_csv(command / "curves.csv").to_dict("records")
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas fails
    rows = r3jax.load(command).curves
    monkeypatch.undo()
    assert [list(row) for row in rows] == [list(row) for row in expected]
    for row, want in zip(rows, expected, strict=True):
        assert row["scenario"] in ("NIW", "R3") and isinstance(row["trial"], int)
        for name, value in row.items():
            assert value == pytest.approx(want[name], nan_ok=True), name


def test_load_refuses_a_directory_without_a_summary(tmp_path):
    for directory in (tmp_path, tmp_path / "missing"):
        with pytest.raises(RunDirectoryError, match="no summary.json") as caught:
            r3jax.load(directory)
        assert str(directory) in str(caught.value)
    (tmp_path / "summary.json").write_text("{not json")
    with pytest.raises(RunDirectoryError, match="summary.json: cannot be read"):
        r3jax.load(tmp_path)


@pytest.mark.parametrize(
    ("config", "options", "error", "needle"),
    [
        ({**TINY, "trial": 2}, {}, ConfigError, "<dict>: key 'trial': unknown key"),
        (TINY, {"overrides": ["trials=0"]}, ConfigError, "key 'trials'"),
        (TINY, {"overrides": ["nokey=1"]}, ConfigError, "names no key"),
        (TINY, {"devices": 3}, ConfigError, "key 'devices'"),
        (TINY, {"max_memory": "lots"}, ConfigError, "--max-memory"),
        (
            {**TINY, "task_params": {"mass": np.float64(1.0)}},
            {},
            ConfigError,
            "<dict>: key 'task_params': must hold only what YAML can",
        ),
        ("no-such-preset", {}, ConfigError, "nor a preset"),
        ("missing.yaml", {}, ConfigError, "missing.yaml: cannot read the file"),
        (TINY, {"out": ""}, RunDirectoryError, "--out: must not be empty"),
        (TINY, {"out": "a-file/run"}, RunDirectoryError, "is a file"),
        (TINY, {"cache_dir": ""}, RunDirectoryError, "--cache-dir: must not be"),
        (TINY, {"overrides": "trials=2"}, TypeError, "key=value strings"),
        (42, {}, TypeError, "a path, a preset's name or a mapping"),
    ],
)
def test_a_bad_input_raises_and_leaves_no_run_directory(
    config, options, error, needle, tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a-file").write_text("")
    before = sorted(tmp_path.iterdir())
    with pytest.raises(error) as caught:
        r3jax.run(config, **{"quiet": True, "cache_dir": "none", **options})
    assert needle in str(caught.value) and "\n" not in str(caught.value)
    assert sorted(tmp_path.iterdir()) == before


def test_overrides_apply_to_a_dict_and_leave_it_alone():
    given = {**TINY, "task_params": {"mass": 2.0}}
    copy = json.loads(json.dumps(given))
    config, source = api.load_config(given, ["trials=3", "task_params.dt=0.1"])
    assert source == "<dict>" and config.trials == 3
    assert config.task_params == {"mass": 2.0, "dt": 0.1}
    assert given == copy
    assert api.load_config({"kind": "iterated"})[0].experiment == "experiment"


def test_the_command_is_a_call_of_r3jax_run(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(api, "run", lambda config, **options: calls.append(options))
    argv = ["run", "smoke", "trials=2", "--out", "x", "--devices", "2", "--quiet"]
    assert cli.main([*argv, "--set", "steps=5", "--max-memory", "1G"]) == 0
    (options,) = calls
    assert options["out"] == "x" and options["overrides"] == ["trials=2", "steps=5"]
    assert options["devices"] == "2" and options["quiet"] and not options["force"]
    assert options["max_memory"] == "1G"


def test_the_trial_keys_are_the_runner_s():
    config = from_mapping({**TINY, "seed": 7, "episodes": [5, 10]})
    for m in config.episodes:
        ours = jax.random.key_data(r3jax.trial_keys(7, 2, m))
        runner = jax.random.key_data(cells.trial_keys(config, m))
        np.testing.assert_array_equal(ours, runner)
    five, ten = (jax.random.key_data(r3jax.trial_keys(7, 2, m)) for m in (5, 10))
    assert not np.array_equal(five, ten)  # each cell its own noise
    assert r3jax.trial_keys(7, 3, 5).shape == (3,)
    for bad in ({"seed": -1}, {"seed": 2**32}, {"trials": 0}, {"episodes": True}):
        arguments = {"seed": 0, "trials": 2, "episodes": 5, **bad}
        with pytest.raises(ValueError, match=next(iter(bad))):
            r3jax.trial_keys(**arguments)


def _documented(name: str, config, task):
    """The hyper-parameters docs/extending.md gives scenario ``name``."""
    rate, eps = config.optimizer["learning_rate"], config.reps_epsilon
    shared = dict(
        nu_grid=config.nu_grid,
        gamma=config.gamma,
        sigma_floor=config.sigma_floor,
        init_k=config.init_k,
        init_sigma=config.init_sigma,
    )
    searched = {**shared, "init_sigma": config.es_sigma_init}  # the ES learners'
    ones = (1.0,) * (len(config.age_decay_grid) if "R3-age" in config.scenarios else 1)
    r3 = dict(age_decay_grid=ones, **shared)
    table = {
        "NIW": lambda: r3jax.hyperparams(task, nu=0.0, **r3),
        "IW": lambda: r3jax.hyperparams(task, nu=1.0, **r3),
        "R3": lambda: r3jax.hyperparams(task, select_nu=True, **r3),
        "RWR": lambda: r3jax.hyperparams(task, reuse=False, **r3),
        "AIW": lambda: r3jax.hyperparams(task, nu=config.nu, **r3),
        "nu=0.3": lambda: r3jax.hyperparams(task, nu=0.3, **r3),
        "RWR-best": lambda: r3jax.hyperparams(task, best_n=config.best_n, **r3),
        "R3-age": lambda: r3jax.hyperparams(
            task, select_nu=True, **{**r3, "age_decay_grid": config.age_decay_grid}
        ),
        "R3-basis": lambda: basis_hyperparams(
            task,
            features.concatenate(
                config.feature_maps, task.obs_dim, task.num_subsystems
            )[1],
            select_nu=True,
            **shared,
        ),
        "PG": lambda: pg_hyperparams(task, reuse=False, learning_rate=rate, **shared),
        "AIW-PG": lambda: pg_hyperparams(
            task, select_nu=True, learning_rate=rate, **shared
        ),
        "PGPE": lambda: pg_hyperparams(task, reuse=False, learning_rate=rate, **shared),
        "IW-PGPE": lambda: pg_hyperparams(task, nu=1.0, learning_rate=rate, **shared),
        "AIW-PGPE": lambda: pg_hyperparams(
            task, select_nu=True, learning_rate=rate, **shared
        ),
        "REPS": lambda: reps_hyperparams(task, reuse=False, epsilon=eps, **shared),
        "IW-REPS": lambda: reps_hyperparams(task, nu=1.0, epsilon=eps, **shared),
        "AIW-REPS": lambda: reps_hyperparams(
            task, select_nu=True, epsilon=eps, **shared
        ),
        "CMA-ES": lambda: es.es_hyperparams(task, reuse=False, **searched),
        "SNES": lambda: es.es_hyperparams(task, reuse=False, **searched),
        "OpenES": lambda: es.open_es_hyperparams(
            task, learning_rate=config.open_es_learning_rate, reuse=False, **searched
        ),
    }
    return table[name]()


@pytest.mark.parametrize("with_age", [False, True])
def test_every_scenario_has_the_documented_hyperparams(with_age):
    names = [*(n for n in family.known_names() if n != "R3-age"), "nu=0.3"]
    names += ["R3-age"] if with_age else []
    config = from_mapping(
        {
            **TINY,
            "scenarios": names,
            # Not the defaults, so that the table's every key is seen read.
            "nu": 0.25,
            "best_n": 3,
            "gamma": 0.9,
            "sigma_floor": 0.01,
            "init_k": [0.01, 0.2],
            "init_sigma": 0.3,
            "feature_maps": ["linear", "quadratic"],
            "optimizer": {"name": "adam", "learning_rate": 0.02},
            "reps_epsilon": 0.3,
            "es_sigma_init": 0.15,
            "open_es_learning_rate": 0.2,
            "episodes": [10],  # OpenES's population must be even
        }
    )
    task, params = cells.make_task(config)
    for member, scenario in scenarios(config):
        name = scenario.name
        runner = member.hyperparams(config, task, params, scenario)
        documented = _documented(name, config, task)
        assert type(runner) is type(documented), name
        assert jax.tree.structure(runner) == jax.tree.structure(documented), name
        leaves = zip(jax.tree.leaves(runner), jax.tree.leaves(documented), strict=True)
        for got, want in leaves:
            np.testing.assert_array_equal(got, want, err_msg=name)
        static = member.static_config(config, task, 5)
        assert static.age_decay_grid_size == (
            len(config.age_decay_grid) if with_age and member.name == "r3" else 1
        )


def test_the_scenario_loop_over_the_family_is_bitwise_the_runner(runs):
    """docs/extending.md: ``make_scenario_loop`` over the stacked NIW and R3
    reproduces the run bitwise (``make_train`` alone to float32 rounding,
    which tests/test_docs.py checks on the smoke run)."""
    _, result, _ = runs
    static = r3jax.R3Config(
        task=r3jax.Plate(),
        iterations=2,
        episodes=5,
        steps=5,
        eval_episodes=4,
        normalizer="pooled",
    )
    grid = TINY["nu_grid"]
    scenarios = [
        r3jax.hyperparams(static.task, nu=0.0, nu_grid=grid),
        r3jax.hyperparams(static.task, select_nu=True, nu_grid=grid),
    ]
    hp = jax.tree.map(lambda *x: jnp.stack(x), *scenarios)
    loop = make_scenario_loop(static, r3_improver(static), improve_in_turn=True)
    keys = r3jax.trial_keys(0, 2, 5)
    _, metrics = jax.jit(loop.train)(keys, hp)
    ours = np.asarray(metrics.expected_return)
    assert ours.tobytes() == result.arrays["M5/expected_return"].tobytes()


def test_the_readme_s_pandas_block_reads_a_run_s_curves(runs, capsys):
    pytest.importorskip("pandas")
    from tests.test_readme import README, fenced

    (_, block), (_, printed) = fenced(README, "## Quick start")[1:3]
    _, result, _ = runs
    code = block.replace(
        '"runs/fig6/curves.csv"', repr(str(result.directory / "curves.csv"))
    )
    assert code != block
    exec(compile(code, "README.md", "exec"), {})
    table = capsys.readouterr().out.splitlines()
    # The README's layout (its run had IW too): columns, then the index names.
    assert table[0].split() == printed.splitlines()[0].split() == ["mean", "sem"]
    assert table[1].split() == printed.splitlines()[1].split() == ["M", "scenario"]
    assert [line.split()[-3] for line in table[2:]] == ["NIW", "R3"]
