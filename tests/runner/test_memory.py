"""The memory estimate that refuses cells too big to fit, before compiling."""

from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import pytest

from r3jax.runner import memory
from r3jax.runner.cells import make_points, make_task
from r3jax.runner.config import ConfigError, load
from r3jax.runner.kind import lookup
from r3jax.runner.memory import check_memory

CONFIGS = sorted((Path(__file__).parents[2] / "configs").glob("*.yaml"))


@pytest.mark.parametrize(
    ("text", "size"),
    [("8G", 8 * 2**30), ("512M", 512 * 2**20), ("1.5k", 1536), ("100", 100)],
)
def test_sizes_parse(text, size):
    assert memory.parse_size(text) == size


@pytest.mark.parametrize("text", ["", "lots", "-1G", "0", "1X"])
def test_bad_sizes_are_refused(text):
    with pytest.raises(ValueError):
        memory.parse_size(text)


@pytest.mark.parametrize(
    "path", [p for p in CONFIGS if p.stem != "fig9"], ids=lambda p: p.name
)
def test_shipped_configs_fit_easily(path):
    config = load(path)
    task, _ = make_task(config)
    points = len(make_points(lookup(config.kind), config, task))
    for m in config.episodes:
        assert (
            sum(
                memory.cell_bytes(lookup(config.kind), config, task, points, m).values()
            )
            < 2**30
        )


def test_the_estimate_scales_with_trials_and_points(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("kind: iterated\n")
    config = load(path)
    task, _ = make_task(config)
    one = sum(memory.cell_bytes(lookup(config.kind), config, task, 1, 5).values())
    assert sum(
        memory.cell_bytes(lookup(config.kind), config, task, 4, 5).values()
    ) == pytest.approx(4 * one)
    bigger = load(path, ("trials=40",))
    assert sum(
        memory.cell_bytes(lookup(bigger.kind), bigger, task, 1, 5).values()
    ) == pytest.approx(2 * one)


@pytest.mark.parametrize("kind", ["iterated", "one_step"])
def test_folds_far_beyond_a_small_run_are_refused_naming_folds(tmp_path, kind):
    # K = M = 2 10^5: R^3's held-out fits hold [G, K, K] per trial (1.76 TB
    # at G = 11), whatever the other sizes.
    path = tmp_path / "c.yaml"
    iterations = "iterations: 1\n" if kind == "iterated" else ""
    path.write_text(
        f"kind: {kind}\ntrials: 2\nepisodes: [200000]\nfolds: 200000\nsteps: 3\n"
        f"eval_episodes: 4\n{iterations}"
    )
    config = load(path)
    task, _ = make_task(config)
    parts = memory.cell_bytes(lookup(config.kind), config, task, 1, 200000)
    assert max(parts, key=parts.get) == "folds" and parts["folds"] > 2 * 1.76e12
    with pytest.raises(ConfigError, match="reduce folds") as error:
        check_memory(lookup(config.kind), config, task, 1, str(path), "64G")
    assert error.value.key == "folds"


class WideStateParams(NamedTuple):
    init_low: jax.Array
    init_high: jax.Array


class WideState(NamedTuple):
    obs: jax.Array  # [1, WideTask.obs_dim]
    reward: jax.Array  # [1]


class WideTask:
    """A plate whose observation carries five more (decaying) numbers: with
    ``d = 7``, R3-basis's ``rbf`` alone makes ``3^7 = 2187`` features."""

    num_subsystems, obs_dim = 1, 7

    def default_params(self):
        return WideStateParams(jnp.full(2, -0.5), jnp.full(2, 0.5))

    def reset(self, key, params):
        s = jax.random.uniform(
            key, (2,), minval=params.init_low, maxval=params.init_high
        )
        return WideState(jnp.concatenate([s, jnp.zeros(5)])[None], jnp.zeros(1))

    def step(self, state, action, params):
        x, xdot = state.obs[0, 0], state.obs[0, 1]
        xdot = xdot - 0.05 * 9.8 * jnp.sin(jnp.clip(action[0], -0.7, 0.7))
        s = jnp.stack([x + 0.05 * xdot, xdot])
        obs = jnp.concatenate([s, 0.5 * state.obs[0, 2:]])[None]
        return WideState(obs, -(s[:1] ** 2))


WIDE = (
    "kind: iterated\ntask: tests.runner.test_memory:WideTask\ntrials: 2\n"
    "episodes: [5]\nsteps: 5\niterations: 2\neval_episodes: 4\n"
    "nu_grid: [0.0, 0.5, 1.0]\n"
)


def test_r3_basis_counts_the_width_of_its_feature_maps(tmp_path):
    """XLA assigns this cell about 16 GB (a Gram matrix of B = 2237 features
    per episode, map and fold): it is refused, naming feature_maps, before
    anything compiles; without R3-basis the same cell passes."""
    path = tmp_path / "wide.yaml"
    path.write_text(WIDE)
    basis = load(path, ("scenarios=[R3-basis]",))
    task, _ = make_task(basis)
    parts = memory.cell_bytes(lookup(basis.kind), basis, task, 1, 5)
    assert max(parts, key=parts.get) == "feature_maps"
    assert sum(parts.values()) > 8 * 2**30
    with pytest.raises(ConfigError, match="through feature_maps") as error:
        check_memory(lookup(basis.kind), basis, task, 1, str(path), "8G")
    assert error.value.key == "feature_maps"
    only_r3 = load(path, ("scenarios=[R3]",))
    check_memory(lookup(only_r3.kind), only_r3, task, 1, str(path), "8G")
    small = load(path, ("scenarios=[R3-basis]", "feature_maps=[linear]"))
    assert (
        memory.cell_bytes(lookup(small.kind), small, task, 1, 5)["feature_maps"] < 2**20
    )
