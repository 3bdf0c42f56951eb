"""evosax's CMA-ES, SNES and OpenES as learners: each episode acts with a
member evosax asked for, ``tell`` gets the acted gains and the negated
returns in the buffer's order, the state keeps its avals through the scan,
the loop records each draw's density, each strategy learns on the plate, and
the three run through ``r3jax run``."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3jax.core.policy import GaussianPolicy
from r3jax.learn import es
from r3jax.learn.buffer import empty_buffer
from r3jax.learn.r3 import R3Config
from r3jax.runner import cli
from r3jax.runner.config import from_mapping
from r3jax.tasks.plate import Plate

TASK = Plate()
SIGMA = 0.2
#: The whole loop on the plate: 8 iterations of M = 10, 4 trials; every test
#: of a strategy shares its one compiled program.
LEARN = R3Config(task=TASK, iterations=8, episodes=10, eval_episodes=100)
TRIALS = 4
NAMES = tuple(es.STRATEGIES)
IMPROVERS = {name: es.es_improver(LEARN, s) for name, s in es.STRATEGIES.items()}


def hyperparams(name: str):
    shared = dict(init_sigma=SIGMA, reuse=False)
    if name == "OpenES":
        return es.open_es_hyperparams(TASK, learning_rate=0.1, **shared)
    return es.es_hyperparams(TASK, **shared)


def algorithm(name: str):
    return es.STRATEGIES[name].build(LEARN.episodes, LEARN.num_features)


def evosax_state(evosax, fields):
    """The evosax state of one subsystem's learner state."""
    return es.evosax_state_type(evosax)(**fields)


def index(tree, i: int):
    """Every leaf's row ``i`` (a trial of a run, a subsystem of a state)."""
    return jax.tree.map(lambda x: x[i], tree)


@pytest.fixture(scope="module")
def runs():
    """``name -> (final TrainState, Metrics)``, leaves ``[T, ...]`` over the
    trials (seed 42)."""
    keys = jax.random.split(jax.random.key(42), TRIALS)
    out = {}
    for name, strategy in es.STRATEGIES.items():
        loop = es.make_es(LEARN, strategy)
        out[name] = jax.jit(jax.vmap(loop.train, (0, None)))(keys, hyperparams(name))
    return out


@pytest.fixture(scope="module")
def improves():
    return {name: jax.jit(improver.improve) for name, improver in IMPROVERS.items()}


def reference_log_density(theta, mean, covariance):
    """``log N(theta; mean, covariance)`` in float64."""
    theta, mean, covariance = (
        np.asarray(x, np.float64) for x in (theta, mean, covariance)
    )
    deviation = theta - mean
    _, log_det = np.linalg.slogdet(2 * np.pi * covariance)
    return -0.5 * (deviation @ np.linalg.solve(covariance, deviation) + log_det)


def covariance(name: str, asked) -> np.ndarray:
    """``Sigma`` of a state as ``ask`` leaves it, from evosax's own fields."""
    if name == "CMA-ES":
        return float(asked.std) ** 2 * np.asarray(asked.C, np.float64)
    std = np.broadcast_to(np.asarray(asked.std, np.float64), asked.mean.shape)
    return np.diag(std**2)


@pytest.mark.parametrize("name", NAMES)
def test_an_episode_acts_with_a_member_evosax_asked_for(runs, name):
    """``explore`` gives subsystem ``a`` member 0 of ``ask`` under its key, and
    that draw's log density under the strategy's Gaussian (a learned,
    non-isotropic one: the state at the end of a run)."""
    state = index(runs[name][0].learner, 0)  # trial 0: [A, ...]
    policy = GaussianPolicy(state["mean"], jnp.full(1, SIGMA))
    key = jax.random.key(3)
    drawn, log_q = jax.jit(IMPROVERS[name].explore)(key, policy, state, None)
    np.testing.assert_array_equal(drawn.sigma, 0.0)
    evosax = algorithm(name)
    for a, key_a in enumerate(jax.random.split(key, TASK.num_subsystems)):
        fields = index(state, a)
        asking = (key_a, evosax_state(evosax, fields), evosax.default_params)
        population, asked = evosax.ask(*asking)
        np.testing.assert_array_equal(drawn.k[a], population[0])
        expected = reference_log_density(
            population[0], asked.mean, covariance(name, asked)
        )
        np.testing.assert_allclose(log_q[a], expected, rtol=1e-4)


@pytest.mark.parametrize("name", NAMES)
def test_tell_gets_the_acted_gains_and_negated_returns_in_order(runs, improves, name):
    """The update is evosax's ``ask`` then ``tell`` of ``D^L``'s gains, as the
    episodes acted with them, with fitness ``-R(d)`` in the buffer's order
    (evosax minimises); reversing the returns' order changes it."""
    final = index(runs[name][0], 0)
    buffer, policy, state = final.buffer, final.policy, final.learner
    population, fitness = es.told_population(buffer, LEARN.episodes)
    newest = slice(LEARN.capacity - LEARN.episodes, LEARN.capacity)
    np.testing.assert_array_equal(population, np.swapaxes(buffer.gains[newest], 0, 1))
    np.testing.assert_array_equal(fitness, -buffer.returns[newest].T)

    key = jax.random.key(5)
    new_policy, new_state, info = improves[name](key, buffer, policy, state, None)
    evosax = algorithm(name)
    params = evosax.default_params
    _, asked = evosax.ask(key, evosax_state(evosax, index(state, 0)), params)
    told, _ = evosax.tell(key, population[0], fitness[0], asked, params)
    np.testing.assert_allclose(new_state["mean"][0], told.mean, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(new_policy.k, new_state["mean"])
    np.testing.assert_allclose(info.best_return, -new_state["best_fitness"])
    assert info.best_return[0] >= buffer.returns[newest, 0].max()

    reversed_buffer = buffer._replace(
        returns=buffer.returns.at[newest].set(buffer.returns[newest][::-1])
    )
    other = improves[name](key, reversed_buffer, policy, state, None)[1]
    assert not np.allclose(other["mean"], new_state["mean"])


@pytest.mark.parametrize("name", NAMES)
def test_one_update_moves_the_mean_towards_the_best_member(improves, name):
    """Returns ``-|theta - target|^2`` around a start at the origin: the new
    mean is nearer the target (a sign error would move it away)."""
    m, b = LEARN.episodes, LEARN.num_features
    target = jnp.array([1.0, -0.5])[:b]
    policy = GaussianPolicy(jnp.zeros((1, b)), jnp.full(1, 0.5))
    state = IMPROVERS[name].init(policy, hyperparams(name))
    drawn, _ = jax.vmap(IMPROVERS[name].explore, (0, None, None, None))(
        jax.random.split(jax.random.key(0), m), policy, state, None
    )
    gains = drawn.k  # [M, A, b]
    buffer = empty_buffer(LEARN.capacity, m, 1, b, jnp.float32)
    returns = -jnp.sum((gains - target) ** 2, axis=-1)  # [M, A]
    buffer = buffer._replace(
        gains=buffer.gains.at[:m].set(gains),
        returns=buffer.returns.at[:m].set(returns),
        mask=buffer.mask.at[:m].set(True),
    )
    new_policy = improves[name](jax.random.key(1), buffer, policy, state, None)[0]
    assert np.linalg.norm(new_policy.k[0] - target) < np.linalg.norm(target)


@pytest.mark.parametrize("name", NAMES)
def test_the_state_keeps_its_avals_through_an_update(name):
    """What ``lax.scan`` carries: ``improve``'s state has ``init``'s tree,
    shapes and dtypes (weak types included)."""
    improver = IMPROVERS[name]
    hp = hyperparams(name)
    a, b = TASK.num_subsystems, LEARN.num_features
    policy = GaussianPolicy(jnp.zeros((a, b)), jnp.full(a, SIGMA))
    state = jax.eval_shape(improver.init, policy, hp)
    buffer = empty_buffer(LEARN.capacity, LEARN.episodes, a, b, jnp.float32)
    after = jax.eval_shape(
        improver.improve, jax.random.key(0), buffer, policy, state, hp
    )[1]
    assert jax.tree.structure(after) == jax.tree.structure(state)
    for x, y in zip(jax.tree.leaves(after), jax.tree.leaves(state), strict=True):
        assert (x.shape, x.dtype, x.weak_type) == (y.shape, y.dtype, y.weak_type)
    assert jax.tree.leaves(state)[0].shape[0] == a


@pytest.mark.parametrize("name", NAMES)
def test_the_loop_records_each_draw_and_its_density(runs, name):
    """``Buffer.log_p_behaviour`` is each episode's log density under the
    distribution that drew it, ``N(k_L, diag s_L^2)`` (CMA-ES's is that only
    at ``L = 1``, ``C = I``); ``Metrics.sigma`` is the rms of ``s_L``,
    ``init_sigma`` at the start."""
    state, metrics = index(runs[name], 0)
    std = np.concatenate(
        [
            np.full((1, 1, LEARN.num_features), SIGMA),
            np.asarray(metrics.info.search_std[:-1]),
        ]
    )  # [L, A, b]: the s_L each dataset D^L was drawn with
    np.testing.assert_allclose(metrics.sigma, np.sqrt(np.mean(std**2, -1)), rtol=1e-5)
    np.testing.assert_allclose(metrics.sigma[0], SIGMA, rtol=1e-6)
    buffer = state.buffer
    slots = range(LEARN.episodes) if name == "CMA-ES" else range(0, LEARN.capacity, 7)
    for slot in slots:
        dataset = int(buffer.dataset_id[slot])
        expected = reference_log_density(
            buffer.gains[slot, 0], metrics.k[dataset, 0], np.diag(std[dataset, 0] ** 2)
        )
        np.testing.assert_allclose(buffer.log_p_behaviour[slot, 0], expected, rtol=1e-5)
    if name == "OpenES":  # its scale is fixed
        np.testing.assert_allclose(metrics.sigma, SIGMA, rtol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_each_strategy_learns_on_the_plate(runs, name):
    """Eight iterations (M = 10, 4 trials, seed 42, s = 0.2; OpenES's rate
    0.1) must gain over the initial search distribution by 0.25 on average
    (``J`` is the search distribution's: the evaluation episodes explore).

    Measured: mean gains 0.75 (CMA-ES), 0.79 (SNES), 0.48 (OpenES); over
    seeds 7 and 1 they are 0.13 (SNES, one trial losing 0.97) to 0.90. The
    margin is half the smallest at seed 42. With the fitness's sign flipped
    the mean gains are -55 to -73 (CMA-ES, SNES) and -8 to -12 (OpenES).
    """
    returns = np.asarray(runs[name][1].expected_return[..., 0])  # [T, L]
    gains = returns[:, -3:].mean(axis=-1) - returns[:, 0]
    assert gains.mean() > 0.25, f"{name}: mean gain {gains.mean():.3f}"


TINY = """\
kind: iterated
trials: 2
episodes: [{m}]
steps: 5
iterations: 2
folds: 2
eval_episodes: 4
scenarios: [CMA-ES, SNES, OpenES]
sweep:
  es_sigma_init: [0.1, 0.3]
"""


def test_the_strategies_run_through_r3jax_run(tmp_path, capsys):
    """One program per strategy, swept over ``es_sigma_init`` (traced: one
    program of two points each); OpenES refuses an odd ``M`` in one line, and
    only where it runs."""
    config = tmp_path / "es.yaml"
    config.write_text(TINY.format(m=4))
    out = tmp_path / "out"
    arguments = [
        "run",
        str(config),
        "--out",
        str(out),
        "--cache-dir",
        str(tmp_path / "cache"),
    ]
    assert cli.main(arguments) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenarios"] == ["CMA-ES", "SNES", "OpenES"]
    arrays = np.load(out / "arrays.npz")
    assert arrays["M4/expected_return"].shape == (2, 3, 2, 2, 1)  # [P, S, T, L, A]
    assert np.isfinite(arrays["M4/expected_return"]).all()
    first_sigma = arrays["M4/sigma"][..., 0, 0]  # [P, S, T]: each point's scale
    np.testing.assert_allclose(first_sigma[0], 0.1, rtol=1e-6)
    np.testing.assert_allclose(first_sigma[1], 0.3, rtol=1e-6)
    assert arrays["M4/search_std"].shape == (2, 3, 2, 2, 1, LEARN.num_features)
    capsys.readouterr()

    config.write_text(TINY.format(m=5).replace("folds: 2", "folds: 5"))
    assert cli.main([*arguments[:3], str(tmp_path / "odd"), *arguments[4:]]) == 2
    err = capsys.readouterr().err.strip()
    assert "OpenES needs an even population M, got 5" in err and "\n" not in err
    for scenarios in (["NIW"], ["CMA-ES", "SNES"]):
        from_mapping({"kind": "iterated", "episodes": [5], "scenarios": scenarios})
