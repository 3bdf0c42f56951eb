"""Episodic REPS's family learns on the plate, and runs through ``r3jax run``
with a sweep over its KL bound in one program."""

import csv

import jax
import numpy as np
import pytest

from r3jax.learn.base import LearnerConfig
from r3jax.learn.loop import make_scenario_loop
from r3jax.learn.reps import reps_hyperparams, reps_improver
from r3jax.runner import cli
from r3jax.runner.cells import stack
from r3jax.tasks.plate import Plate
from tests.runner.test_sweep_run import _run

SCENARIOS = ("REPS", "IW-REPS", "AIW-REPS")
SETTINGS = (dict(reuse=False), dict(nu=1.0), dict(select_nu=True))
EPSILON = 0.5


@pytest.fixture(scope="module")
def learned():
    """``Metrics [S, T, L, ...]`` of the three scenarios, 4 trials of 8
    iterations of 5 episodes, as one program."""
    task = Plate()
    config = LearnerConfig(
        task=task, iterations=8, episodes=5, steps=20, eval_episodes=50
    )
    loop = make_scenario_loop(config, reps_improver(config))
    hp = stack([reps_hyperparams(task, epsilon=EPSILON, **s) for s in SETTINGS])
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    return jax.jit(loop.train)(keys, hp)[1]


def test_every_scenario_improves_on_the_initial_policy(learned):
    total = np.asarray(learned.expected_return).sum(-1).mean(axis=1)  # [S, L]
    for s, name in enumerate(SCENARIOS):
        assert total[s, -2:].mean() > total[s, 0] + 0.1, (name, total[s])


def test_the_weights_meet_the_bound_and_iwcv_chooses(learned):
    info = learned.info
    assert np.all(np.asarray(info.eta) > 0)
    kl = np.asarray(info.kl)
    assert np.all(kl <= EPSILON * (1 + 1e-5)), kl.max()
    # Without reuse the M = 5 weights always can meet it: it binds.
    np.testing.assert_allclose(kl[0], EPSILON, rtol=1e-5)
    nu = np.asarray(info.nu)
    assert np.all(nu[0] == 0) and np.all(nu[1] == 1)
    assert len(np.unique(nu[2])) > 1  # AIW-REPS's choice moves
    iwcv = np.asarray(info.iwcv)
    assert np.all(np.isnan(iwcv[:2])) and np.all(np.isfinite(iwcv[2]))


CONFIG = """\
experiment: reps
kind: iterated
trials: 2
episodes: [5]
steps: 10
iterations: 3
eval_episodes: 10
scenarios: [REPS, IW-REPS, AIW-REPS]
sweep:
  reps_epsilon: [0.2, 0.5]
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reps")
    return _run(CONFIG, tmp, "reps", cache=str(tmp / "cache"))


def test_the_family_runs_through_r3jax_run_with_a_sweep_over_epsilon(run):
    summary, arrays, out = run
    assert summary["scenarios"] == list(SCENARIOS)
    assert summary["points"] == [{"reps_epsilon": 0.2}, {"reps_epsilon": 0.5}]
    returns = arrays["M5/expected_return"]
    assert returns.shape == (2, 3, 2, 3, 1)  # [P, S, T, L, A]
    assert np.isfinite(returns).all() and summary["non_finite"] == []
    kl = arrays["M5/kl"]  # [P, S, T, L, A]
    for point, epsilon in enumerate((0.2, 0.5)):
        assert np.all(kl[point] <= epsilon * (1 + 1e-5))
        np.testing.assert_allclose(kl[point, 0], epsilon, rtol=1e-5)
    assert np.all(arrays["M5/eta"] > 0)
    assert set(summary["eta_by_scenario"]["5"]) == set(SCENARIOS)
    assert set(summary["kl_by_scenario"]["5"]) == set(SCENARIOS)
    assert set(summary["nu_chosen_by_scenario"]["5"]) == {"AIW-REPS"}
    with open(out / "curves.csv", newline="") as f:
        header = next(csv.reader(f))
    assert {"eta_0", "kl_0", "ess_0", "em_ess_0", "nu_0"} <= set(header)


def test_a_bound_that_is_not_positive_is_refused_in_one_line(tmp_path, capsys):
    config = tmp_path / "zero.yaml"
    config.write_text(CONFIG.split("sweep:")[0] + "reps_epsilon: 0.0\n")
    status = cli.main(["run", str(config), "--out", str(tmp_path / "out")])
    stderr = capsys.readouterr().err
    assert status == 2
    assert stderr.count("\n") == 1 and "reps_epsilon" in stderr, stderr
    assert "must be positive" in stderr
