"""Config loading: every shipped config, and every kind of bad input."""

from pathlib import Path

import pytest

from r3jax.runner.config import ConfigError, IteratedConfig, load, to_mapping

CONFIGS = sorted((Path(__file__).parents[2] / "configs").glob("*.yaml"))


def test_configs_are_shipped():
    names = {path.stem for path in CONFIGS}
    assert {"fig4", "fig5", "fig6", "smoke"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    config = load(path)
    assert config.kind in ("one_step", "iterated")
    assert load(path) == config
    mapping = to_mapping(config)
    assert mapping["experiment"] == config.experiment


def _write(tmp_path, text, name="bad.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


BAD = {
    "unknown key": ("kind: iterated\ntrails: 3\n", "trails", "unknown key"),
    "wrong type": ("kind: iterated\ntrials: many\n", "trials", "must be an integer"),
    "float for int": ("kind: iterated\nsteps: 2.5\n", "steps", "must be an integer"),
    "nu above 1": ("kind: iterated\nnu_grid: [0.0, 1.5]\n", "nu_grid", "[0, 1]"),
    "nu below 0": ("kind: one_step\nnu_grid: [-0.1]\n", "nu_grid", "[0, 1]"),
    "K below 2": ("kind: iterated\nfolds: 1\nepisodes: [5]\n", "folds", "at least 2"),
    "M not divisible": (
        "kind: one_step\nepisodes: [5, 12]\n",
        "episodes",
        "not divisible",
    ),
    "zero trials": ("kind: iterated\ntrials: 0\n", "trials", "positive"),
    "zero iterations": ("kind: iterated\niterations: 0\n", "iterations", "positive"),
    "negative steps": ("kind: one_step\nsteps: -3\n", "steps", "positive"),
    "unknown kind": ("kind: fig7\n", "kind", "unknown kind"),
    "missing kind": ("experiment: fig6\ntrials: 3\n", "kind", "required"),
    "old task mapping": (
        "kind: iterated\ntask: {init_low: [0, 0]}\n",
        "task",
        "task_params",
    ),
    "AIW nu range": ("kind: iterated\nnu: 1.5\n", "nu", "[0, 1]"),
    "bad sweep mode": ("kind: iterated\nsweep_mode: cartesian\n", "sweep_mode", "grid"),
    "empty experiment name": ("kind: iterated\nexperiment: ''\n", "experiment", "name"),
    "unknown scenario": (
        "kind: iterated\nscenarios: [NIW, R4]\n",
        "scenarios",
        "unknown scenario",
    ),
    "scenario nu range": (
        "kind: iterated\nscenarios: [nu=2]\n",
        "scenarios",
        "[0, 1]",
    ),
    "key of another kind": (
        "kind: one_step\niterations: 3\n",
        "iterations",
        "unknown key",
    ),
    "unknown new scenario": (
        "kind: iterated\nscenarios: [R3, RWR-worst]\n",
        "scenarios",
        "unknown scenario",
    ),
    "best_n zero": ("kind: iterated\nbest_n: 0\n", "best_n", "[1, iterations * M"),
    "best_n above capacity": (
        "kind: iterated\niterations: 2\nepisodes: [5, 10]\n"
        "scenarios: [NIW, RWR-best]\nbest_n: 11\n",
        "best_n",
        "= 10]",
    ),
    "best_n not an integer": ("kind: iterated\nbest_n: 2.5\n", "best_n", "integer"),
    "age decay zero": (
        "kind: iterated\nage_decay_grid: [0.0, 1.0]\n",
        "age_decay_grid",
        "(0, 1]",
    ),
    "age decay above 1": (
        "kind: iterated\nage_decay_grid: [0.5, 1.5]\n",
        "age_decay_grid",
        "(0, 1]",
    ),
    "age decay empty": (
        "kind: iterated\nage_decay_grid: []\n",
        "age_decay_grid",
        "(0, 1]",
    ),
    "unknown normaliser": (
        "kind: iterated\nnormalizer: median\n",
        "normalizer",
        "one of",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_values_name_file_and_key(tmp_path, case):
    text, key, message = BAD[case]
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as error:
        load(path)
    assert error.value.key == key
    assert str(path) in str(error.value) and f"'{key}'" in str(error.value)
    assert message in str(error.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "nowhere.yaml")


def test_malformed_yaml(tmp_path):
    path = _write(tmp_path, "kind: iterated\ntrials: [3\n")
    with pytest.raises(ConfigError, match="malformed YAML at line"):
        load(path)


def test_not_a_mapping(tmp_path):
    with pytest.raises(ConfigError, match="mapping"):
        load(_write(tmp_path, "- fig6\n"))


def test_set_overrides(tmp_path):
    path = _write(tmp_path, "kind: iterated\ntrials: 3\n")
    config = load(
        path,
        (
            "trials=4",
            "episodes=[10]",
            "task_params.init_high=[1.0, 0.0]",
            "sweep.init_sigma=[0.1, 0.2]",
        ),
    )
    assert isinstance(config, IteratedConfig)
    assert config.trials == 4 and config.episodes == (10,)
    assert config.task_params == {"init_high": [1.0, 0.0]}
    assert config.sweep == {"init_sigma": [0.1, 0.2]}
    assert config.experiment == "bad"  # the file's name, when not given


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("trails=4", "names no key"),
        ("trials", "key=value"),
        ("trials=0", "positive"),
        ("seed.x=1", "only task_params and sweep"),
    ],
)
def test_bad_set(tmp_path, override, message):
    path = _write(tmp_path, "kind: iterated\n")
    with pytest.raises(ConfigError, match=message):
        load(path, (override,))


def test_new_scenarios_and_their_keys_load(tmp_path):
    text = (
        "kind: iterated\niterations: 2\nepisodes: [5]\nbest_n: 10\n"
        "scenarios: [NIW, R3, RWR-best, R3-age]\nage_decay_grid: [0.25, 1]\n"
    )
    config = load(_write(tmp_path, text))
    assert config.scenarios == ("NIW", "R3", "RWR-best", "R3-age")
    assert config.best_n == 10 and config.age_decay_grid == (0.25, 1.0)
    # best_n beyond the capacity matters only when RWR-best runs.
    load(_write(tmp_path, "kind: iterated\niterations: 1\nepisodes: [5]\nbest_n: 9\n"))
