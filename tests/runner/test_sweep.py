"""Sweep points: grid and zip, the bad inputs, and per-point configs."""

import time

import numpy as np
import pytest

from r3jax.runner.cells import over_points, shared_across_points
from r3jax.runner.config import ConfigError, from_mapping, load
from r3jax.runner.kind import lookup
from r3jax.runner.sweep import point_config, sweep_points, sweep_size


def _load(tmp_path, text):
    path = tmp_path / "sweep.yaml"
    path.write_text(text)
    return load(path)


def test_grid_is_cartesian_in_sweep_order(tmp_path):
    config = _load(
        tmp_path,
        "kind: iterated\nsweep:\n  init_sigma: [0.1, 0.2]\n"
        "  task_params.init_high: [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]\n",
    )
    points = sweep_points(lookup(config.kind), config)
    assert len(points) == 6
    assert points[0] == {"init_sigma": 0.1, "task_params.init_high": [1.0, 0.0]}
    assert points[1]["task_params.init_high"] == [2.0, 0.0]
    assert points[3]["init_sigma"] == 0.2
    resolved = point_config(lookup(config.kind), config, points[5])
    assert resolved.init_sigma == 0.2 and resolved.sweep == {}
    assert resolved.task_params == {"init_high": [3.0, 0.0]}


def test_zip_pairs_the_lists(tmp_path):
    config = _load(
        tmp_path,
        "kind: one_step\nsweep_mode: zip\nsweep:\n  perturbation: [0.1, 0.5]\n"
        "  target_sigma: [0.2, 0.3]\n",
    )
    assert sweep_points(lookup(config.kind), config) == (
        {"perturbation": 0.1, "target_sigma": 0.2},
        {"perturbation": 0.5, "target_sigma": 0.3},
    )


def test_no_sweep_is_one_empty_point(tmp_path):
    assert sweep_points(lookup("iterated"), _load(tmp_path, "kind: iterated\n")) == (
        {},
    )


BAD = {
    "names nothing": ("kind: iterated\nsweep: {init_sgima: [0.1]}\n", "not a traced"),
    "changes shapes": ("kind: iterated\nsweep: {steps: [5, 10]}\n", "shapes"),
    "episodes": ("kind: iterated\nsweep: {episodes: [5, 10]}\n", "cell axis"),
    "key of the other kind": (
        "kind: one_step\nsweep: {init_sigma: [0.1]}\n",
        "not a traced",
    ),
    "empty list": ("kind: iterated\nsweep: {init_sigma: []}\n", "at least one"),
    "not a list": ("kind: iterated\nsweep: {init_sigma: 0.1}\n", "list of values"),
    "wrong type": ("kind: iterated\nsweep: {init_sigma: [0.1, fast]}\n", "number"),
    "out of domain": ("kind: iterated\nsweep: {init_sigma: [0.1, -1.0]}\n", "positive"),
    "wrong shape": (
        "kind: iterated\nsweep: {init_k: [[0.0, 0.1, 0.2]]}\n",
        "[low, high]",
    ),
    "unequal zip": (
        "kind: iterated\nsweep_mode: zip\n"
        "sweep: {init_sigma: [0.1], gamma: [0.9, 0.95]}\n",
        "equal length",
    ),
    "best_n outside the capacity": (
        "kind: iterated\niterations: 2\nepisodes: [5]\nscenarios: [RWR-best]\n"
        "sweep: {best_n: [5, 11]}\n",
        "value 11",
    ),
    "best_n not an integer": (
        "kind: iterated\nsweep: {best_n: [5, 7.5]}\n",
        "integer",
    ),
    "age decay grid": (
        "kind: iterated\nsweep: {age_decay_grid: [[0.5, 1.0]]}\n",
        "shapes",
    ),
    "too many points": (
        "kind: iterated\nmax_sweep_points: 3\nsweep: {init_sigma: [0.1, 0.2], "
        "gamma: [0.9, 0.95]}\n",
        "max_sweep_points",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_sweeps_name_file_and_key(tmp_path, case):
    text, message = BAD[case]
    config = _load(tmp_path, text)
    with pytest.raises(ConfigError) as error:
        sweep_points(lookup(config.kind), config, str(tmp_path / "sweep.yaml"))
    assert error.value.key.startswith("sweep")
    assert "sweep.yaml" in str(error.value) and message in str(error.value)


def test_a_group_zips_its_keys_into_one_grid_axis(tmp_path):
    config = _load(
        tmp_path,
        "kind: one_step\nsweep:\n  width:\n"
        "    task_params.init_low: [[-1.0, 0.0], [-2.0, 0.0]]\n"
        "    task_params.init_high: [[1.0, 0.0], [2.0, 0.0]]\n"
        "  perturbation: [0.1, 0.2, 0.5]\n",
    )
    points = sweep_points(lookup(config.kind), config)
    assert len(points) == 6  # 2 widths x 3 perturbations, row-major
    assert points[0] == {
        "task_params.init_low": [-1.0, 0.0],
        "task_params.init_high": [1.0, 0.0],
        "perturbation": 0.1,
    }
    assert points[4]["task_params.init_high"] == [2.0, 0.0]
    assert points[4]["perturbation"] == 0.2
    from r3jax.runner.sweep import axis_labels

    assert axis_labels(lookup(config.kind), config) == [
        ["width", ["[1, 0]", "[2, 0]"]],
        ["perturbation", ["0.1", "0.2", "0.5"]],
    ]


def test_a_group_of_unequal_lists_is_refused(tmp_path):
    config = _load(
        tmp_path,
        "kind: one_step\nsweep:\n  width:\n    task_params.init_low: [[-1.0, 0.0]]\n"
        "    task_params.init_high: [[1.0, 0.0], [2.0, 0.0]]\n",
    )
    with pytest.raises(ConfigError, match="equal length") as error:
        sweep_points(lookup(config.kind), config, "x.yaml")
    assert error.value.key == "sweep.width"


def test_best_n_sweeps_as_an_integer(tmp_path):
    config = _load(
        tmp_path,
        "kind: iterated\nscenarios: [RWR-best]\nsweep: {best_n: [3, 10]}\n",
    )
    assert sweep_points(lookup(config.kind), config) == ({"best_n": 3}, {"best_n": 10})
    assert point_config(lookup(config.kind), config, {"best_n": 10}).best_n == 10


def test_leaves_a_sweep_leaves_alone_are_shared_across_points():
    stacked = {
        "swept": np.array([[0.1, 0.2], [0.3, 0.2]]),  # one entry moves: kept
        "same": np.array([[True, False], [True, False]]),
        "nan": np.array([np.nan, np.nan]),  # NaN != NaN: kept, never wrong
    }
    tree, axes = shared_across_points(stacked)
    assert axes == {"swept": 0, "same": None, "nan": 0}
    np.testing.assert_array_equal(tree["same"], [True, False])
    np.testing.assert_array_equal(tree["swept"], stacked["swept"])
    # vmapped with these axes, every point sees what the stacked tree gave it,
    # even where no leaf keeps the axis (axis_size).
    seen = over_points(lambda t: t, True, (axes,), 2)(tree)
    for key, value in stacked.items():
        np.testing.assert_array_equal(seen[key], value)
    only_shared = {"same": stacked["same"]}
    tree, axes = shared_across_points(only_shared)
    seen = over_points(lambda t: t, True, (axes,), 2)(tree)
    np.testing.assert_array_equal(seen["same"], stacked["same"])


def _never_called(*args, **kwargs):
    raise AssertionError("a sweep point was built or checked")


def test_a_million_points_are_refused_from_the_lengths_alone(monkeypatch):
    """One list of 10^6 values (built in Python: a YAML file cannot hold it),
    whose last value is not a number: the size is refused before any value
    is checked, and before any point is built."""
    from r3jax.runner import sweep

    monkeypatch.setattr(sweep, "point_config", _never_called)
    values = [0.1] * (10**6 - 1) + ["not a number"]
    config = from_mapping({"kind": "iterated", "sweep": {"init_sigma": values}})
    start = time.perf_counter()
    with pytest.raises(ConfigError, match="1000000 points exceed") as error:
        sweep_points(lookup(config.kind), config, "big.yaml")
    assert time.perf_counter() - start < 0.5
    assert error.value.key == "sweep"


@pytest.mark.parametrize(
    ("sweep", "mode", "size"),
    [
        ({}, "grid", 1),
        ({"init_sigma": [0.1, 0.2], "gamma": [0.9, 0.95, 0.99]}, "grid", 6),
        ({"init_sigma": [0.1, 0.2], "gamma": [0.9, 0.95]}, "zip", 2),
        (
            {"g": {"init_sigma": [0.1, 0.2], "gamma": [0.9, 0.95]}, "nu": [0, 1, 0.5]},
            "grid",
            6,
        ),
    ],
)
def test_the_size_is_the_product_or_the_common_length(sweep, mode, size):
    config = from_mapping({"kind": "iterated", "sweep": sweep, "sweep_mode": mode})
    assert (
        sweep_size(lookup(config.kind), config)
        == size
        == len(sweep_points(lookup(config.kind), config))
    )


def test_a_raised_limit_meets_the_memory_check_before_any_point(
    tmp_path, monkeypatch, capsys
):
    """With max_sweep_points raised, 10^6 points (1000 x 1000 values) would
    take minutes to build and check; the memory estimate refuses them first,
    from the sweep's size."""
    from r3jax.runner import cli, sweep

    monkeypatch.setattr(sweep, "point_config", _never_called)
    values = "[" + ", ".join(f"{0.1 + i * 1e-4:.4f}" for i in range(1000)) + "]"
    path = tmp_path / "million.yaml"
    path.write_text(
        "kind: iterated\nmax_sweep_points: 2000000\n"
        f"sweep:\n  init_sigma: {values}\n  sigma_floor: {values}\n"
    )
    out = tmp_path / "out"
    argv = ["run", str(path), "--out", str(out), "--max-memory", "1G"]
    assert cli.main(argv + ["--cache-dir", "none"]) == 2
    stderr = capsys.readouterr().err
    assert stderr.count("\n") == 1 and "would hold about" in stderr
    assert not out.exists()
