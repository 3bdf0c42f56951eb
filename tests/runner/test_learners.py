"""The learner families of ``kind: iterated``: grouping, dedup, merging."""

import numpy as np
import pytest

from r3jax.learn import family
from r3jax.learn.r3 import hyperparams
from r3jax.runner.cells import make_task
from r3jax.runner.config import load
from r3jax.runner.kinds.iterated import IteratedConfig, csv_rows, merge_scenarios
from r3jax.runner.kinds.iterated.program import distinct_points, grouped


def test_every_scenario_has_one_family():
    for name in family.known_names() + ("nu=0.3",):
        found = [f for f in family.builtin() if f.scenario(name) is not None]
        assert len(found) == 1, name
    assert family.scenario_of("PGPE-2") is None
    assert family.scenario_of("nu=x") is None


def test_families_keep_the_config_order_within_and_across():
    config = IteratedConfig(
        kind="iterated",
        scenarios=("PGPE", "R3", "PG", "NIW", "AIW-PGPE", "nu=0.5"),
    )
    assert [
        (f.name, tuple(s.name for s in chosen)) for f, chosen in grouped(config)
    ] == [
        ("pgpe", ("PGPE", "AIW-PGPE")),
        ("r3", ("R3", "NIW", "nu=0.5")),
        ("pg", ("PG",)),
    ]


def test_init_k_is_one_pair_in_the_config_and_in_python(tmp_path):
    path = tmp_path / "init_k.yaml"
    path.write_text(
        "kind: iterated\ninit_k: [-0.2, 0.3]\nscenarios: [R3, R3-basis, PG, "
        "PGPE]\nfeature_maps: [linear, quadratic]\n"
    )
    config = load(path)
    task, _ = make_task(config)
    b = task.obs_dim  # the first (linear) map's columns
    for member, chosen in grouped(config):
        hp = member.hyperparams(config, task, task.default_params(), chosen[0])
        for bound, value in zip(hp.init_k, config.init_k, strict=True):
            # A scalar bound for most; R3-basis's are 0 beyond the first map.
            bound = np.atleast_1d(np.asarray(bound, np.float64))
            np.testing.assert_allclose(bound[:b], value, rtol=1e-6)
            assert not bound[b:].any()
    hp = hyperparams(task, init_k=(-0.2, 0.3))
    np.testing.assert_allclose(hp.init_k, [-0.2, 0.3], rtol=1e-6)
    with pytest.raises(TypeError, match="init_k_low"):
        hyperparams(task, init_k_low=-0.2)


def test_distinct_points_runs_each_setting_once():
    a = {"x": np.array([1.0, 2.0]), "n": np.int32(3)}
    b = {"x": np.array([1.0, 2.5]), "n": np.int32(3)}
    unique, inverse = distinct_points([a, b, dict(a), b])
    assert len(unique) == 2 and inverse.tolist() == [0, 1, 0, 1]
    # The same values in another dtype are another setting.
    c = {"x": np.array([1.0, 2.0], np.float32), "n": np.int32(3)}
    assert len(distinct_points([a, c])[0]) == 2


def test_merge_fills_missing_fields_and_pads_shorter_axes():
    parts = {
        "R3": {"k": np.ones((3, 2)), "rho": np.ones(3), "basis": None},
        "R3-basis": {"k": np.full((3, 4), 2.0), "basis": np.zeros(3, np.int32)},
        "PGPE": {"k": np.full((3, 2), 3.0), "done": np.ones(3, bool)},
    }
    parts = {s: {k: v for k, v in a.items() if v is not None} for s, a in parts.items()}
    out = merge_scenarios(("PGPE", "R3", "R3-basis"), parts, axis=0)
    assert out["k"].shape == (3, 3, 4)
    np.testing.assert_array_equal(out["k"][0, :, :2], 3.0)
    assert np.isnan(out["k"][0, :, 2:]).all() and np.isnan(out["k"][1, :, 2:]).all()
    np.testing.assert_array_equal(out["k"][2], 2.0)
    assert np.isnan(out["rho"][[0, 2]]).all() and (out["rho"][1] == 1).all()
    assert out["basis"].dtype.kind == "i" and (out["basis"][:2] == -1).all()
    assert out["done"].dtype == bool and not out["done"][1:].any()


def test_merge_of_one_family_is_the_stack_itself():
    rng = np.random.default_rng(0)
    whole = rng.normal(size=(2, 3, 5)).astype(np.float32)  # [P, S, ...]
    parts = {name: {"j": whole[:, s]} for s, name in enumerate("ABC")}
    out = merge_scenarios(tuple("ABC"), parts, axis=1)
    assert out["j"].dtype == np.float32
    np.testing.assert_array_equal(out["j"], whole)


def test_csv_rows_keep_only_the_fields_the_run_reports():
    config = IteratedConfig(kind="iterated", scenarios=("R3-basis",))
    shape = (1, 2, 3, 1)  # [S, T, L, A]
    fields = ("expected_return", "sample_return", "nu", "sigma", "ess", "em_ess")
    arrays = {name: np.zeros(shape) for name in fields}
    arrays["basis"] = np.ones(shape, np.int32)
    for name in ("expected_return_se", "eval_steps", "eval_completed"):
        arrays[name] = np.zeros(shape[:3])
    columns, rows = csv_rows(config, arrays, 5)
    assert "rho_0" not in columns and "basis_0" in columns
    assert len(rows) == 6 and all(len(row) == len(columns) for row in rows)
