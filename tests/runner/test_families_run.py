"""Every learner family through ``r3jax run``: one program each, the
scenarios back in the config's order, and a learning-rate sweep that runs
only the learners that read it."""

import json
import math

import numpy as np
import pytest

from tests.runner.test_sweep_run import _run

ALL = """\
experiment: families
kind: iterated
trials: 2
episodes: [5]
steps: 5
iterations: 2
eval_episodes: 4
nu_grid: [0.0, 0.5, 1.0]
feature_maps: [linear, linear+bias]
optimizer: {name: sgd, learning_rate: 0.05}
"""
SCENARIOS = ["PGPE", "NIW", "R3-basis", "AIW-PG", "R3", "IW-PGPE", "PG", "AIW-PGPE"]
SWEEP = "sweep:\n  optimizer.learning_rate: [0.02, 0.2]\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("families")
    cache = str(tmp / "cache")
    mixed = ALL + f"scenarios: [{', '.join(SCENARIOS)}]\n" + SWEEP
    # The same sweep: R^3's family compiles to the same program as in the
    # mixed run (one distinct point), so XLA's cache serves it.
    alone = ALL + "scenarios: [NIW, R3]\n" + SWEEP
    return (
        _run(mixed, tmp, "mixed", cache=cache),
        _run(alone, tmp, "alone", cache=cache),
    )


def test_every_scenario_keeps_its_place_and_the_point_axis(runs):
    (summary, arrays, _), _ = runs
    assert summary["scenarios"] == SCENARIOS
    returns = arrays["M5/expected_return"]
    assert returns.shape == (2, len(SCENARIOS), 2, 2, 1)  # [P, S, T, L, A]
    assert np.isfinite(returns).all()


def test_families_do_not_disturb_each_other(runs):
    """R^3's scenarios run alone or beside every other family: the same numbers
    (its program is the same, under the same trial keys)."""
    (_, mixed, _), (_, alone, _) = runs
    for s, name in enumerate(["NIW", "R3"]):
        where = SCENARIOS.index(name)
        for point in range(2):
            for key in ("M5/expected_return", "M5/nu"):
                np.testing.assert_array_equal(
                    mixed[key][point, where], alone[key][point, s]
                )


def test_the_learning_rate_moves_only_the_gradient_learners(runs):
    (summary, arrays, _), _ = runs
    returns = arrays["M5/expected_return"]
    best = summary["best_point_by_scenario"]["5"]
    for s, name in enumerate(SCENARIOS):
        same = np.array_equal(returns[0, s], returns[1, s])
        gradient = "PG" in name
        # The first iteration's J is theta_1's, before any step: equal.
        np.testing.assert_array_equal(returns[0, s, :, 0], returns[1, s, :, 0])
        assert same != gradient, name
        assert best[name]["varies"] == gradient
        finals = [curve[-1] for curve in summary["return"]["5"][name]]
        assert best[name]["point"] == int(np.argmax(finals))


def test_fields_a_family_lacks_are_missing_values(runs):
    (_, arrays, _), _ = runs
    pg, r3, basis = (SCENARIOS.index(n) for n in ("PG", "R3", "R3-basis"))
    pgpe = SCENARIOS.index("PGPE")
    assert np.isnan(arrays["M5/rho"][:, pg]).all()
    assert np.isfinite(arrays["M5/rho"][:, r3]).all()
    assert (arrays["M5/basis"][:, r3] == -1).all()
    assert set(np.unique(arrays["M5/basis"][:, basis])) <= {0, 1}
    assert np.isfinite(arrays["M5/tau"][:, pgpe]).all()
    assert np.isnan(arrays["M5/tau"][:, r3]).all()
    assert np.isfinite(arrays["M5/grad_norm"][:, pg]).all()
    # R3-basis's gains span both maps (2 + 3 columns); the others' are padded.
    assert arrays["M5/final_k"].shape[-1] == 5
    assert np.isnan(arrays["M5/final_k"][:, r3, ..., 2:]).all()


def test_the_summary_is_strict_json_and_reports_choices(runs):
    (summary, _, out), _ = runs

    def refuse(constant):
        raise ValueError(f"{constant} in summary.json")

    json.loads((out / "summary.json").read_text(), parse_constant=refuse)
    chosen = summary["basis_chosen"]["5"]["R3-basis"]
    for point in range(2):
        shares = [chosen[name][point] for name in ("linear", "linear+bias")]
        assert all(math.isclose(sum(t), 1.0) for t in zip(*shares, strict=True))
    assert set(summary["nu_chosen_by_scenario"]["5"]) == {
        "R3-basis",
        "AIW-PG",
        "R3",
        "AIW-PGPE",
    }
    assert (out / "families_best_M5.png").exists()
