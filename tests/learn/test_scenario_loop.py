"""make_scenario_loop: every scenario at once, the improver side by side or in
turn, against make_loop run one scenario at a time."""

import jax
import numpy as np
import pytest

from r3jax.learn.loop import make_scenario_loop
from r3jax.learn.r3 import R3Config, hyperparams, make_r3, r3_improver
from r3jax.runner.cells import stack
from r3jax.tasks.plate import Plate

TASK = Plate()
CONFIG = R3Config(task=TASK, iterations=3, episodes=5, steps=8, eval_episodes=6)
GRID = (0.0, 0.3, 0.6, 1.0)
#: NIW, R^3 and IW: the scenario that chooses nu sits between two that fix it.
SCENARIOS = [
    hyperparams(TASK, nu=0.0, nu_grid=GRID),
    hyperparams(TASK, select_nu=True, nu_grid=GRID),
    hyperparams(TASK, nu=1.0, nu_grid=GRID),
]
CHOOSES = np.array([False, True, False])
KEYS = jax.random.split(jax.random.key(3), 2)


@pytest.fixture(scope="module")
def runs():
    """Metrics ``[S, T, L, ...]`` side by side and in turn, with the optimised
    HLO of each program, and the scenarios' metrics run one at a time."""
    improver, hp = r3_improver(CONFIG), stack(SCENARIOS)
    out, text = {}, {}
    for in_turn in (False, True):
        loop = make_scenario_loop(CONFIG, improver, improve_in_turn=in_turn)
        compiled = jax.jit(loop.train).lower(KEYS, hp).compile()
        out[in_turn], text[in_turn] = compiled(KEYS, hp)[1], compiled.as_text()
    train = jax.jit(jax.vmap(make_r3(CONFIG).train, (0, None)))
    alone = [train(KEYS, scenario)[1] for scenario in SCENARIOS]
    return out, alone, text


@pytest.mark.parametrize("in_turn", [False, True])
def test_each_scenario_is_the_loop_run_alone(runs, in_turn):
    together, alone, _ = runs
    for s, single in enumerate(alone):
        for a, b in zip(
            jax.tree.leaves(together[in_turn]), jax.tree.leaves(single), strict=True
        ):
            np.testing.assert_allclose(a[s], b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("in_turn", [False, True])
def test_only_the_scenario_that_chooses_nu_has_iwcv_scores(runs, in_turn):
    info = runs[0][in_turn].info
    assert info.iwcv.shape == (3, 2, CONFIG.iterations, 1, len(GRID))
    assert np.all(np.isnan(info.iwcv[~CHOOSES]))
    assert np.all(np.isfinite(info.iwcv[CHOOSES]))
    np.testing.assert_array_equal(info.nu[0], 0.0)
    np.testing.assert_array_equal(info.nu[2], 1.0)
    assert np.any(info.nu[1] > 0)  # R^3 chose: the comparison is not vacuous


def test_in_turn_the_iwcv_branch_is_a_real_conditional(runs):
    # In turn, hp is not batched, so lax.cond stays a branch that the scenarios
    # fixing nu skip; side by side, it is a select and every scenario pays.
    text = runs[2]
    assert " conditional(" in text[True]
    assert " conditional(" not in text[False]
