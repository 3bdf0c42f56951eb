"""Sweeps and user tasks through ``r3jax run``: one program, points compared
under common random numbers, and every output gains a point axis."""

import csv
import json

import numpy as np
import pytest

from r3jax.runner import cli
from r3jax.runner.kind import lookup
from r3jax.runner.summary import per_point_summaries
from tests.conftest import assert_run_arrays_finite
from tests.runner.test_cli import PNG_MAGIC, REPO

ITERATED = """\
experiment: tiny
kind: iterated
trials: 2
episodes: [5]
steps: 5
iterations: 2
eval_episodes: 4
nu_grid: [0.0, 0.5, 1.0]
scenarios: [NIW, R3, RWR]
"""
SWEEP = """\
sweep:
  init_sigma: [0.2, 0.3]
  task_params.init_high: [[0.5, 0.0], [1.0, 0.0]]
"""


def _run(config_text, tmp_path, name, *extra, cache=None):
    config = tmp_path / f"{name}.yaml"
    config.write_text(config_text)
    out = tmp_path / name
    status = cli.main(
        ["run", str(config), "--out", str(out), "--quiet", "--cache-dir", cache]
        + list(extra)
    )
    assert status == 0
    with np.load(out / "arrays.npz") as stored:
        arrays = {key: stored[key] for key in stored.files}
    return json.loads((out / "summary.json").read_text()), arrays, out


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    cache = str(tmp / "cache")
    return (
        _run(ITERATED + SWEEP, tmp, "swept", cache=cache),
        _run(ITERATED, tmp, "unswept", cache=cache),
    )


def test_a_sweep_adds_a_leading_point_axis(swept):
    (summary, arrays, out), _ = swept
    assert summary["points"] == [
        {"init_sigma": s, "task_params.init_high": h}
        for s in (0.2, 0.3)
        for h in ([0.5, 0.0], [1.0, 0.0])
    ]
    assert arrays["M5/expected_return"].shape == (4, 3, 2, 2, 1)  # [P, S, T, L, A]
    curves = summary["return"]["5"]["R3"]
    assert len(curves) == 4 and all(len(c) == 2 for c in curves)
    assert summary["M"] == [5] and summary["scenarios"] == ["NIW", "R3", "RWR"]
    # The points differ: the initial sigma and P_1 change the returns.
    assert not np.allclose(
        arrays["M5/expected_return"][0], arrays["M5/expected_return"][3]
    )
    for name in ("tiny_M5.png", "tiny_heat_final_r3_minus_niw_M5.png"):
        assert (out / name).read_bytes().startswith(PNG_MAGIC)
    # Un-stacking leaves the run's own fields whole (the table reads them so).
    for point in per_point_summaries(lookup(summary["kind"]), summary):
        assert point["code_digest"] == summary["code_digest"]
        assert point["non_finite"] == summary["non_finite"] == []


def test_the_point_equal_to_the_unswept_config_reproduces_it(swept):
    (_, arrays, _), (_, unswept, _) = swept
    for key, value in unswept.items():
        np.testing.assert_allclose(
            arrays[key][0], value, rtol=1e-5, atol=1e-6, err_msg=key
        )


def test_curves_csv_is_long_format(swept):
    (summary, arrays, out), _ = swept
    with open(out / "curves.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 4 * 3 * 2 * 2  # points x scenarios x trials x iterations
    first = rows[0]
    assert first["point"] == "0" and first["init_sigma"] == "0.2"
    assert first["task_params.init_high"] == "0.5 0.0"
    assert first["scenario"] == "NIW" and first["M"] == "5"
    last = rows[-1]
    value = arrays["M5/expected_return"][3, 2, 1, 1, 0]
    np.testing.assert_allclose(float(last["expected_return_0"]), value, rtol=1e-6)


def test_rwr_fits_the_newest_dataset_only(swept):
    _, (summary, arrays, _) = swept
    # RWR never weighs old data, so every nu gives its fit: it reports nu = 0.
    # The unflattened weights of NIW count every buffered episode (5, then
    # 10); RWR's count D^L's 5 only.
    np.testing.assert_array_equal(arrays["M5/nu"][2], 0.0)
    np.testing.assert_allclose(arrays["M5/ess"][0, :, :, 0], [[5, 10]] * 2, rtol=1e-5)
    np.testing.assert_allclose(arrays["M5/ess"][2], 5.0, rtol=1e-5)
    assert set(summary["return"]["5"]) == {"NIW", "R3", "RWR"}


def test_one_step_zip_sweep(tmp_path):
    text = (
        "kind: one_step\nexperiment: tiny4\ntrials: 2\nepisodes: [5]\nsteps: 5\n"
        "eval_episodes: 4\nnu_grid: [0.0, 0.5, 1.0]\nsweep_mode: zip\n"
        "sweep: {perturbation: [0.2, 1.0], target_sigma: [0.2, 0.3]}\n"
    )
    summary, arrays, out = _run(text, tmp_path, "tiny4", cache="none")
    assert arrays["M5/true_return"].shape == (2, 2, 3)  # [P, T, G]
    assert len(summary["true_return"]["5"]) == 2
    assert len(summary["best_nu_true"]["5"]) == 2
    assert (out / "tiny4_true_return.png").read_bytes().startswith(PNG_MAGIC)
    assert not (out / "tiny4_heat_best_nu_M5.png").exists()  # zip: no heat map


def test_a_user_task_by_import_path_runs_through_the_runner(tmp_path):
    """The README's example task, shipped as configs/finite_plate.yaml."""
    config = (REPO / "configs" / "finite_plate.yaml").read_text()
    summary, arrays, _ = _run(
        config,
        tmp_path,
        "finite",
        "--set",
        "trials=2",
        "--set",
        "iterations=2",
        "--set",
        "eval_episodes=6",
        cache="none",
    )
    assert summary["task"] == "experiments.finite_plate:FinitePlate"
    assert set(summary["return"]["5"]) == {"NIW", "IW", "R3", "RWR"}
    assert np.all(arrays["M5/eval_steps"] <= 20)
    assert_run_arrays_finite(arrays, [False, False, True, False])  # NIW IW R3 RWR


def test_rwr_best_and_r3_age_run_beside_r3_with_best_n_swept(tmp_path):
    text = (
        "experiment: variants\nkind: iterated\ntrials: 2\nepisodes: [5]\nsteps: 5\n"
        "iterations: 3\neval_episodes: 4\nnu_grid: [0.0, 0.5, 1.0]\n"
        "scenarios: [R3, RWR-best, R3-age]\nage_decay_grid: [0.5, 1.0]\n"
        "sweep: {best_n: [2, 15]}\n"
    )
    summary, arrays, out = _run(text, tmp_path, "variants", cache="none")
    assert arrays["M5/iwcv_age"].shape == (2, 3, 2, 3, 1, 3, 2)  # [P,S,T,L,A,G,R]
    rho, nu, ess = arrays["M5/rho"], arrays["M5/nu"], arrays["M5/ess"]
    np.testing.assert_array_equal(rho[:, :2], 1.0)  # R3 and RWR-best
    assert set(np.unique(rho[:, 2])) <= {0.5, 1.0}
    np.testing.assert_array_equal(nu[:, 1], 0.0)
    # RWR-best fits its n best of the 5, 10, 15 buffered episodes (all if n = 15).
    np.testing.assert_allclose(ess[0, 1, :, :, 0], 2.0, rtol=1e-5)
    np.testing.assert_allclose(ess[1, 1, :, :, 0], [[5, 10, 15]] * 2, rtol=1e-5)
    # best_n reaches RWR-best alone: the other scenarios are the same at both points.
    for name in ("expected_return", "nu", "rho", "iwcv_age"):
        np.testing.assert_array_equal(
            arrays[f"M5/{name}"][0, [0, 2]], arrays[f"M5/{name}"][1, [0, 2]]
        )
    assert len(summary["rho_chosen_by_scenario"]["5"]["R3-age"]) == 2
    assert set(summary["rho_chosen_by_scenario"]["5"]) == {"R3", "R3-age"}
    with open(out / "curves.csv") as handle:
        row = next(csv.DictReader(handle))
    assert row["scenario"] == "R3" and row["rho_0"] == "1.0"
    assert (out / "variants_M5.png").read_bytes().startswith(PNG_MAGIC)
