"""Config loading: every shipped config, and every kind of bad input."""

import os
import threading
from pathlib import Path

import pytest

from r3jax.learn.families.pg import DEFAULT_OPTIMIZER, optimizer_factory
from r3jax.runner import safe_yaml
from r3jax.runner.config import ConfigError, load, to_mapping
from r3jax.runner.kinds.iterated import IteratedConfig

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


def test_the_default_optimizer_is_one_the_check_would_accept():
    # Validation skips the default (so that a run without gradient learners
    # never imports optax); that holds only while the default is valid.
    assert optimizer_factory(DEFAULT_OPTIMIZER["name"]) is not None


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
    "nu grid unsorted": (
        "kind: iterated\nnu_grid: [0.0, 1.0, 0.5]\n",
        "nu_grid",
        "must increase",
    ),
    "nu grid repeats": (
        "kind: one_step\nnu_grid: [0.0, 0.5, 0.5]\n",
        "nu_grid",
        "without repeats",
    ),
    "M repeats": ("kind: one_step\nepisodes: [5, 5]\n", "episodes", "repeat"),
    "devices beyond trials": (
        "kind: iterated\ntrials: 3\ndevices: 1000\n",
        "devices",
        "at most one device per trial",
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
    "optimiser unknown": (
        "kind: iterated\noptimizer: {name: not_an_optimiser}\n",
        "optimizer.name",
        "not an optax optimiser",
    ),
    "optimiser without a learning rate": (
        "kind: iterated\noptimizer: {name: scale_by_adam}\n",
        "optimizer.name",
        "taking a learning_rate",
    ),
    "optimiser name not a string": (
        "kind: iterated\noptimizer: {name: 3}\n",
        "optimizer.name",
        "not an optax optimiser",
    ),
    "optimiser private name": (
        "kind: iterated\noptimizer: {name: __class__}\n",
        "optimizer.name",
        "not an optax optimiser",
    ),
    "optimiser unknown key": (
        "kind: iterated\noptimizer: {name: adam, momentum: 0.9}\n",
        "optimizer.momentum",
        "unknown key",
    ),
    "learning rate negative": (
        "kind: iterated\noptimizer: {learning_rate: -0.1}\n",
        "optimizer.learning_rate",
        "must be positive",
    ),
    "learning rate not a number": (
        "kind: iterated\noptimizer: {learning_rate: fast}\n",
        "optimizer.learning_rate",
        "must be a number",
    ),
    "learning rate infinite": (
        "kind: iterated\noptimizer: {learning_rate: .inf}\n",
        "optimizer.learning_rate",
        "finite",
    ),
    "feature map unknown": (
        "kind: iterated\nscenarios: [R3-basis]\nfeature_maps: [linear, splines]\n",
        "feature_maps",
        "splines",
    ),
    # Checked whether or not R3-basis runs (the default scenarios do not).
    "feature map unknown without R3-basis": (
        "kind: iterated\nfeature_maps: [linear, splines]\n",
        "feature_maps",
        "unknown feature map 'splines'",
    ),
    "feature map path malformed without R3-basis": (
        "kind: iterated\nfeature_maps: [linear, 'my-maps:cubic']\n",
        "feature_maps",
        "expected package.module:Name",
    ),
    "feature map path without a name": (
        "kind: iterated\nfeature_maps: ['my_maps:']\n",
        "feature_maps",
        "expected package.module:Name",
    ),
    # optax's, and taking a learning_rate, but not drivable by PG and PGPE.
    "optimiser needing more settings": (
        "kind: iterated\noptimizer: {name: dpsgd}\n",
        "optimizer.name",
        "'dpsgd' cannot be driven by the gradient learners: init(params) raised "
        "TypeError",
    ),
    "optimiser needing the loss function": (
        "kind: iterated\noptimizer: {name: lbfgs}\n",
        "optimizer.name",
        "'lbfgs' cannot be driven by the gradient learners",
    ),
    "optimiser failing on a scalar parameter": (
        "kind: iterated\noptimizer: {name: sm3}\n",
        "optimizer.name",
        "'sm3' cannot be driven by the gradient learners: update(updates, state, "
        "params) raised IndexError",
    ),
    "optimiser state class": (
        "kind: iterated\noptimizer: {name: ScaleByZoomLinesearchState}\n",
        "optimizer.name",
        "cannot be driven by the gradient learners",
    ),
    "feature maps repeat": (
        "kind: iterated\nfeature_maps: [linear, linear]\n",
        "feature_maps",
        "repeat",
    ),
    "feature maps empty": (
        "kind: iterated\nfeature_maps: []\n",
        "feature_maps",
        "at least one",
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


def test_a_feature_map_module_is_imported_only_when_r3_basis_runs(tmp_path):
    # Nothing imports a module that does not exist; R3-basis would.
    text = "kind: iterated\nfeature_maps: [linear, no_such_module_r3jax:cubic]\n"
    path = _write(tmp_path, text)
    assert load(path).feature_maps[1] == "no_such_module_r3jax:cubic"
    with pytest.raises(ConfigError, match="cannot import") as error:
        load(path, ("scenarios=[R3, R3-basis]",))
    assert error.value.key == "feature_maps"


@pytest.mark.parametrize("name", ["sgd", "rmsprop", "adamw", "lion"])
def test_optimisers_the_gradient_learners_drive_are_accepted(tmp_path, name):
    path = _write(tmp_path, f"kind: iterated\noptimizer: {{name: {name}}}\n")
    assert load(path).optimizer["name"] == name
    assert optimizer_factory(name) is not None


@pytest.mark.parametrize("name", ["lion", "sm3", "lbfgs"])
def test_the_optimiser_check_agrees_with_pg_itself(name):
    """PG's whole loop, traced (jax.eval_shape) with the optimiser over two
    iterations, fails exactly when the check refuses the optimiser."""
    import jax
    import optax

    from r3jax.learn.families.pg import optimizer_problem
    from r3jax.learn.pg import make_pg, pg_hyperparams
    from r3jax.learn.r3 import R3Config
    from r3jax.tasks.plate import Plate

    task = Plate()
    static = R3Config(task=task, iterations=2, episodes=5, steps=3, eval_episodes=4)
    loop = make_pg(static, getattr(optax, name))
    hp = pg_hyperparams(task, nu_grid=(0.0, 1.0), select_nu=True)
    try:
        jax.eval_shape(loop.train, jax.random.key(0), hp)
    except Exception:  # noqa: BLE001  (whatever PG raises on it)
        assert optimizer_problem(name) is not None
    else:
        assert optimizer_problem(name) is None


def _blocked_fifo(tmp_path):
    path = tmp_path / "fifo.yaml"
    os.mkfifo(path)
    return path


@pytest.mark.parametrize(
    ("make", "kind"),
    [
        (_blocked_fifo, "a FIFO"),
        (lambda tmp_path: tmp_path, "a directory"),
        (lambda tmp_path: Path(os.devnull), "a character device"),
    ],
    ids=["fifo", "directory", "device"],
)
def test_a_file_that_is_not_regular_is_refused_without_blocking(tmp_path, make, kind):
    path = make(tmp_path)
    outcome = []

    def read():
        try:
            load(path)
        except ConfigError as error:
            outcome.append(error)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout=10)
    if reader.is_alive():  # blocked in open(): a writer lets it go on
        os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        reader.join(timeout=10)
        pytest.fail(f"reading {kind} blocked")
    assert outcome and outcome[0].key is None
    assert f"is {kind}" in str(outcome[0]) and str(path) in str(outcome[0])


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
        ("seed.x=1", "only task_params, sweep, optimizer have sub-keys"),
    ],
)
def test_bad_set(tmp_path, override, message):
    path = _write(tmp_path, "kind: iterated\n")
    with pytest.raises(ConfigError, match=message):
        load(path, (override,))


def _laughs(levels: int = 9, width: int = 10) -> str:
    """A flow list of anchors ``l0 .. l{levels}``, each a list of ``width``
    uses of the previous one: it expands to more than ``width ** levels``
    scalars, in about ``60 * levels`` bytes."""
    items = ["&l0 [" + ", ".join(["lol"] * width) + "]"]
    for level in range(1, levels + 1):
        uses = ", ".join([f"*l{level - 1}"] * width)
        items.append(f"&l{level} [{uses}]")
    return "[" + ", ".join(items) + "]"


@pytest.mark.parametrize(
    ("body", "key"),
    [
        ("task_params: {init_low: BOMB}\n", "task_params"),  # under a mapping
        ("task_params: {a: BOMB}\n", "task_params"),
        ("episodes: BOMB\n", "episodes"),  # a list value
        ("nu_grid: [0.0, BOMB]\n", "nu_grid"),
    ],
)
def test_nested_aliases_are_refused_before_they_expand(tmp_path, body, key):
    # About 1 KB that expands to 10^9 scalars once anything walks it.
    text = "kind: iterated\n" + body.replace("BOMB", _laughs())
    assert len(text) < 1200
    with pytest.raises(ConfigError, match="expands to more than") as error:
        load(_write(tmp_path, text))
    assert error.value.key == key


def test_nested_aliases_in_a_set_value_are_refused(tmp_path):
    path = _write(tmp_path, "kind: iterated\n")
    with pytest.raises(ConfigError, match="expands to more than") as error:
        load(path, (f"task_params.init_low={_laughs()}",))
    assert error.value.key == "task_params.init_low"


def test_a_recursive_alias_is_refused(tmp_path):
    path = _write(tmp_path, "kind: iterated\ntask_params: &a {init_low: *a}\n")
    with pytest.raises(ConfigError, match="recursive") as error:
        load(path)
    assert error.value.key == "task_params"


def test_deep_nesting_is_refused(tmp_path):
    path = _write(tmp_path, "kind: iterated\ntask_params: " + "[" * 5000 + "]" * 5000)
    with pytest.raises(ConfigError, match="nests deeper") as error:
        load(path)
    assert error.value.key == "task_params"


def test_a_file_over_the_size_limit_is_refused_before_parsing(tmp_path):
    path = _write(tmp_path, "kind: iterated\n" + "# padding\n" * 110_000)
    with pytest.raises(ConfigError, match="larger than"):
        load(path)


def test_a_binary_file_is_refused(tmp_path):
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"kind: iterated\n\xff\xfe\x00\x81garbage")
    with pytest.raises(ConfigError, match="not UTF-8") as error:
        load(path)
    assert str(path) in str(error.value)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("kind: iterated\nseed: 2001-13-45\n", "seed"),  # resolves as a date
        ("kind: iterated\nseed: " + "9" * 5000 + "\n", "seed"),  # int(str) limit
        ("kind: iterated\ntrials: !!int abc\n", "trials"),
    ],
)
def test_values_yaml_cannot_construct_are_config_errors(tmp_path, text, key):
    with pytest.raises(ConfigError, match="cannot be read") as error:
        load(_write(tmp_path, text))
    assert error.value.key == key


def test_exponent_numbers_without_a_dot_are_numbers(tmp_path):
    # YAML 1.1 reads 1e-3 as a string; a config means the number.
    path = _write(tmp_path, "kind: iterated\nsigma_floor: 1e-3\ngamma: 9.5E-1\n")
    config = load(path, ("task_params.init_high=[1e0, -0e5]",))
    assert config.sigma_floor == 0.001 and config.gamma == 0.95
    assert config.task_params == {"init_high": [1.0, -0.0]}
    assert safe_yaml.load("[1e3x, 1e3, 1_0e1, .5e1]") == ["1e3x", 1000.0, 100.0, 5.0]


@pytest.mark.parametrize(
    ("experiment", "override", "key", "message"),
    [
        ("fig6", "init_sigma=.nan", "init_sigma", "finite"),
        ("fig6", "init_sigma=.inf", "init_sigma", "finite"),
        ("fig6", "sigma_floor=.nan", "sigma_floor", "finite"),
        ("fig6", "init_k=[0.0, .nan]", "init_k", "finite"),
        ("fig6", "gamma=-.inf", "gamma", "finite"),
        ("fig4", "target_sigma=.nan", "target_sigma", "finite"),
        ("fig4", "perturbation=.nan", "perturbation", "finite"),
        ("fig4", "target_k=[1e40, 0.0]", "target_k", "finite"),  # inf in float32
        pytest.param(
            "fig4", "perturbation=1" + "0" * 400, "perturbation", "finite", id="10**400"
        ),
        ("fig6", "sigma_floor=1e-50", "sigma_floor", "positive"),  # 0 in float32
        ("fig4", "target_sigma=1e-46", "target_sigma", "positive"),
    ],
)
def test_numbers_must_be_finite_and_in_their_domain(
    tmp_path, experiment, override, key, message
):
    kind = "iterated" if experiment == "fig6" else "one_step"
    path = _write(tmp_path, f"kind: {kind}\n")
    with pytest.raises(ConfigError, match=message) as error:
        load(path, (override,))
    assert error.value.key == key


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("seed=1180591620717411303424", "seed"),  # 2**70: OverflowError in JAX
        ("seed=4294967296", "seed"),  # 2**32: JAX would run seed 0 again
        ("seed=-1", "seed"),  # JAX would run seed 2**32 - 1
        ("trials=2147483648", "trials"),
        ("episodes=[5, 4294967300]", "episodes"),
        ("devices=9223372036854775808", "devices"),
    ],
)
def test_integers_must_fit_what_jax_takes(tmp_path, override, key):
    path = _write(tmp_path, "kind: iterated\n")
    with pytest.raises(ConfigError) as error:
        load(path, (override,))
    assert error.value.key == key


def test_the_largest_seed_loads(tmp_path):
    assert load(_write(tmp_path, "kind: iterated\n"), ("seed=4294967295",)).seed


@pytest.mark.parametrize(
    ("text", "override", "key"),
    [
        (
            "kind: iterated\ntask_params: [1, 2]\n",
            "task_params.init_low=[0, 0]",
            "task_params",
        ),
        ("kind: iterated\ntask_params: 3\n", "task_params.mass=1", "task_params"),
        ("kind: iterated\n", "task_params.=1", "task_params."),
        ("kind: [iterated]\n", "trials=3", "kind"),  # unhashable
        ("kind: {a: 1}\n", "task_params.mass=1", "kind"),
        ("kind: iterated\nexperiment: [fig6]\n", "trials=3", "experiment"),
    ],
)
def test_overrides_meet_malformed_values_with_a_config_error(
    tmp_path, text, override, key
):
    with pytest.raises(ConfigError) as error:
        load(_write(tmp_path, text), (override,))
    assert error.value.key == key


def test_an_odd_key_is_quoted_so_the_message_stays_on_one_line(tmp_path):
    with pytest.raises(ConfigError) as error:
        load(_write(tmp_path, 'kind: iterated\n"two\\nlines": 1\n'))
    assert error.value.key == "two\nlines" and "\n" not in str(error.value)
    with pytest.raises(ConfigError, match="key 7: unknown key"):
        load(_write(tmp_path, "kind: iterated\n7: 1\n"))


def test_a_huge_bad_value_is_abbreviated_in_the_message(tmp_path):
    items = ", ".join(["lol"] * 5000)
    path = _write(tmp_path, f"kind: iterated\ntrials: [{items}]\n")
    with pytest.raises(ConfigError, match="must be an integer") as error:
        load(path)
    assert len(str(error.value)) < 200 + len(str(path))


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


def test_a_nul_byte_in_the_config_path_is_one_config_error():
    with pytest.raises(ConfigError, match="NUL byte"):
        load("fig6\0.yaml")


def test_a_nul_byte_in_the_cache_dir_is_one_line(tmp_path, capsys, monkeypatch):
    from r3jax.runner import cli

    monkeypatch.chdir(tmp_path)
    config = tmp_path / "c.yaml"
    config.write_text("kind: iterated\n")
    assert cli.main(["run", str(config), "--cache-dir", "a\0b"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "NUL byte" in err and "Traceback" not in err
    assert not (tmp_path / "runs").exists()
