"""Parameter domains: the declarative checks, the arm's, the runner's refusals
and the public API's (nu, K, counts), all before anything compiles."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3jax.core.domains import POSITIVE, Interval, check_field, check_fields
from r3jax.core.iwcv import iwcv_scores, stratified_folds
from r3jax.learn import pg, pgpe
from r3jax.learn.r3 import R3Config, check_hyperparams, hyperparams, make_train
from r3jax.runner import cli
from r3jax.runner.cells import make_points, make_task
from r3jax.runner.config import from_mapping
from r3jax.runner.kind import lookup
from r3jax.tasks.plate import Plate
from tests.conftest import random_problem

PLATE = Plate()
TINY = "kind: iterated\ntrials: 2\nepisodes: [5]\nsteps: 3\niterations: 2\n"
TINY += "eval_episodes: 4\nnu_grid: [0.0, 0.5, 1.0]\n"


# The mechanism.


def test_bounds_are_compared_in_the_value_dtype():
    half_turn = Interval(0.0, np.pi / 2, low_open=True)
    check_field("a", np.float32(np.pi / 2), half_turn)  # above pi/2 in float64
    with pytest.raises(ValueError, match="a must lie in"):
        check_field("a", np.float64(np.float32(np.pi / 2)), half_turn)
    with pytest.raises(ValueError, match="m must be positive"):
        check_field("m", np.float32(1e-50), POSITIVE)  # 0 in float32
    with pytest.raises(ValueError, match="m must be positive, got nan"):
        check_field("m", np.nan, POSITIVE)


def test_elementwise_bounds_and_unnamed_fields():
    class Params(NamedTuple):
        angle: tuple = (0.0, 0.0)
        free: float = -1e9  # no domain: not checked

    joint = Interval((-1.0, -2.0), (1.0, 2.0))
    check_fields(Params((0.5, -1.5)), {"angle": joint})
    with pytest.raises(ValueError, match=r"angle must lie in \[low, high\] elem"):
        check_fields(Params((0.5, 2.5)), {"angle": joint})


def test_traced_values_are_not_checked():
    def traced(mass):
        check_field("mass", mass, POSITIVE)
        return mass

    assert float(jax.jit(traced)(0.0)) == 0.0
    np.testing.assert_array_equal(jax.vmap(traced)(jnp.zeros(2)), 0.0)


# The arm.


@pytest.fixture(scope="module")
def wam():
    from r3jax.tasks.wam import Wam

    return Wam()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("init_low", 0.1, "init_low must not exceed init_high"),
        ("rim_radius", 0.0, "rim_radius must be positive"),
        ("state_cost", [1.0, -1.0], "state_cost must be non-negative"),
        ("action_cost", -1.0, "action_cost must be non-negative"),
        ("init_angle", [0.15, 2.0], "init_angle must lie in"),  # beyond the elbow
    ],
)
def test_wam_refuses_params_outside_their_domain(wam, field, value, message):
    params = wam.default_params()
    wam.validate_params(params)
    dtype = jnp.asarray(getattr(params, field)).dtype
    with pytest.raises(ValueError, match=message):
        wam.validate_params(params._replace(**{field: jnp.asarray(value, dtype)}))


# The runner: one line naming the key, exit 2, no run directory.

RUNNER_REFUSALS = {
    "plain": ("task_params: {mass: 0}\n", "'task_params.mass': must be positive"),
    "ordered": (
        "task_params: {init_low: [1.0, 0.0]}\n",
        "'task_params.init_low': must not exceed init_high elementwise",
    ),
    "swept": (
        "sweep: {task_params.action_limit: [0.5, 10.0]}\n",
        "'sweep.task_params.action_limit': value 10.0: must lie in (0, 1.5708]",
    ),
    "swept group": (
        "sweep:\n  width:\n"
        "    task_params.init_low: [[-0.5, 0.0], [-1.0, 0.0]]\n"
        "    task_params.init_high: [[0.5, 0.0], [-2.0, 0.0]]\n",
        "'sweep.task_params.init_low': value [-1.0, 0.0]: must not exceed",
    ),
    "user task naming no field": (
        "task: tests.tasks.test_domains:FussyPlate\n",
        "'task_params': the plate refuses every parameter",
    ),
}


class FussyPlate(Plate):
    """A user's task whose ``validate_params`` names no field."""

    def validate_params(self, params):
        raise ValueError("the plate refuses every parameter")


@pytest.mark.parametrize("case", sorted(RUNNER_REFUSALS))
def test_runner_refuses_task_params_outside_their_domain(tmp_path, capsys, case):
    extra, needle = RUNNER_REFUSALS[case]
    config = tmp_path / "bad.yaml"
    config.write_text(TINY + extra)
    out = tmp_path / "out"
    status = cli.main(["run", str(config), "--out", str(out), "--cache-dir", "none"])
    stderr = capsys.readouterr().err
    assert status == 2
    assert stderr.startswith(f"r3jax: error: {config}: key {needle}")
    assert stderr.count("\n") == 1
    assert not out.exists()


def test_a_user_task_without_validate_params_is_not_checked():
    # The finite plate declares no domains: a negative half-length runs.
    raw = {
        "kind": "iterated",
        "task": "experiments.finite_plate:FinitePlate",
        "task_params": {"half_length": -1.0},
    }
    config = from_mapping(raw)
    task, _ = make_task(config)
    (point,) = make_points(lookup(config.kind), config, task)
    assert float(point.task_params.half_length) == -1.0


# The public API: checked when concrete, before anything is traced.


@pytest.mark.parametrize(
    ("folds", "message"),
    [
        (2.5, "K must be an integer, got 2.5"),
        (True, "K must be an integer, got True"),
        (10, "K = 10 folds exceed the E = 5 episodes"),
    ],
)
def test_stratified_folds_need_an_integer_k_in_2_to_e(folds, message):
    with pytest.raises(ValueError, match=message):
        stratified_folds(jax.random.key(0), jnp.zeros(5, jnp.int32), folds)
    # K and E are static: also under jit.
    with pytest.raises(ValueError, match=message):
        jax.jit(stratified_folds, static_argnums=2)(
            jax.random.key(0), jnp.zeros(5, jnp.int32), folds
        )


def test_iwcv_scores_need_k_at_most_e():
    p = random_problem(seed=3, num_episodes=4)
    args = [p[name] for name in ("phi", "actions", "returns_fit", "returns_eval")]
    args += [p["log_p_behaviour"], p["log_w"], np.zeros(4, np.int32), [0.0, 1.0]]
    with pytest.raises(ValueError, match="K = 5 folds exceed the E = 4"):
        iwcv_scores(*args, K=5, normalizer="pooled")


COUNTS = ("iterations", "episodes", "steps", "eval_episodes")


@pytest.mark.parametrize("field", COUNTS + ("age_decay_grid_size", "folds", "iwcv"))
def test_r3_config_refuses_a_bool_or_float_as_a_count(field):
    value = 1 if field == "iwcv" else True  # iwcv is the one bool
    with pytest.raises(ValueError, match=f"^{field} must"):
        R3Config(task=PLATE, **{field: value})
    if field == "folds":
        with pytest.raises(ValueError, match="folds must be an integer"):
            R3Config(task=PLATE, episodes=4, folds=2.0)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"nu": 1.5}, r"nu must lie in \[0, 1\], got 1.5"),
        ({"nu_grid": (0.0, 0.5, 2.0)}, r"nu_grid must lie in \[0, 1\]"),
        ({"age_decay_grid": (0.0, 1.0)}, r"age_decay_grid must lie in \(0, 1\]"),
        ({"gamma": 1.5}, "gamma must lie in"),
        ({"init_sigma": 0.0}, "init_sigma must be positive"),
        ({"init_k": (0.2, 0.1)}, r"init_k\[0\] must not exceed init_k\[1\]"),
        ({"init_k": (0.0, 0.1, 0.2)}, r"init_k must be a pair \(low, high\)"),
    ],
)
def test_hyperparams_outside_their_domain_are_refused(values, message):
    with pytest.raises(ValueError, match=message):
        hyperparams(PLATE, **values)
    if "age_decay_grid" in values:  # R^3's own field, which PG lacks
        with pytest.raises(TypeError, match="age_decay_grid"):
            pg.pg_hyperparams(PLATE, **values)
    else:
        with pytest.raises(ValueError, match=message):
            pg.pg_hyperparams(PLATE, **values)


def test_learning_rate_must_be_positive():
    with pytest.raises(ValueError, match="learning_rate must be positive"):
        pg.pg_hyperparams(PLATE, learning_rate=0.0)


def test_loops_check_concrete_hyperparams_before_tracing():
    config = R3Config(task=PLATE, iterations=2, episodes=5, steps=3, eval_episodes=4)
    bad = hyperparams(PLATE)._replace(nu=jnp.asarray(1.5))
    with pytest.raises(ValueError, match="nu must lie in"):
        make_train(config)(jax.random.key(0), bad)
    bad_pg = pg.pg_hyperparams(PLATE)._replace(nu_grid=jnp.asarray([0.0, 2.0]))
    for loop in (pg.make_pg(config), pgpe.make_pgpe(config)):
        with pytest.raises(ValueError, match="nu_grid must lie in"):
            loop.init(jax.random.key(0), bad_pg)


def test_traced_hyperparams_pass_so_that_sweeps_compile():
    # A nu grid under vmap is a tracer: checked where it was built, not here.
    grids = jnp.asarray([[0.0, 0.5], [0.0, 2.0]])
    hp = hyperparams(PLATE)

    def nu_grid_of(grid):
        return check_hyperparams(hp._replace(nu_grid=grid)).nu_grid

    np.testing.assert_array_equal(jax.vmap(nu_grid_of)(grids), grids)
