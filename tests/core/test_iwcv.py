"""iwcv_scores and stratified_folds against the NumPy transcription of Sec. 3.2."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from r3jax.core.iwcv import (
    blocked_fold_order,
    blocked_stratified_folds,
    held_out_score,
    iwcv_scores,
    iwcv_scores_from_stats,
    stratified_folds,
)
from r3jax.core.stats import episode_stats, trajectory_log_likelihood
from tests import reference
from tests.conftest import poison_ended_steps, random_problem, terminated_steps

GRID = np.linspace(0.0, 1.0, 6)


def _folds(num_episodes, num_folds, seed=0):
    return stratified_folds(
        jax.random.key(seed), jnp.arange(num_episodes) // 5, num_folds
    )


@pytest.mark.parametrize("normalizer", ["stable", "ordinary", "pooled"])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("terminated", [False, True])
def test_matches_reference(x64, normalizer, masked, terminated):
    p = random_problem(seed=11 + masked, num_episodes=15)
    folds = np.asarray(_folds(15, 5))
    mask = np.arange(15) < 10 if masked else None
    step_mask = terminated_steps(15, 6, seed=3) if terminated else None

    def args(p):
        return (
            p["phi"],
            p["actions"],
            p["returns_fit"],
            p["returns_eval"],
            p["log_p_behaviour"],
            p["log_w"],
            folds,
            GRID,
        )

    expected = reference.iwcv_scores(*args(p), 5, normalizer, mask, step_mask)
    if terminated:
        p = poison_ended_steps(p, step_mask)
    scores = iwcv_scores(*args(p), 5, normalizer, mask, step_mask=step_mask)
    assert scores.shape == (len(GRID),)
    np.testing.assert_allclose(scores, expected, rtol=1e-8)


def test_stable_with_one_validation_episode_per_fold_is_flat(x64):
    # M = K = 5 and a single dataset: each fold validates one episode, and the
    # self-normalised score is that episode's own return for every nu.
    p = random_problem(seed=12, num_episodes=5)
    folds = _folds(5, 5)
    args = (p["phi"], p["actions"], p["returns_fit"], p["returns_eval"])
    rest = (p["log_p_behaviour"], p["log_w"], folds, GRID, 5)
    stable = iwcv_scores(*args, *rest, "stable")
    np.testing.assert_allclose(stable, np.mean(p["returns_eval"]), rtol=1e-12)
    ordinary = iwcv_scores(*args, *rest, "ordinary")
    assert np.ptp(ordinary) > 1e-3


def test_float32_agrees_with_float64():
    p = random_problem(seed=13, num_episodes=10)
    folds = _folds(10, 5)
    cast = {name: jnp.asarray(v, jnp.float32) for name, v in p.items()}
    scores = iwcv_scores(
        cast["phi"],
        cast["actions"],
        cast["returns_fit"],
        cast["returns_eval"],
        cast["log_p_behaviour"],
        cast["log_w"],
        folds,
        GRID,
        5,
        "pooled",
    )
    assert scores.dtype == jnp.float32
    expected = reference.iwcv_scores(
        p["phi"],
        p["actions"],
        p["returns_fit"],
        p["returns_eval"],
        p["log_p_behaviour"],
        p["log_w"],
        np.asarray(folds),
        GRID,
        5,
        "pooled",
    )
    np.testing.assert_allclose(scores, expected, rtol=1e-3)


def test_on_policy_weights_are_one(x64):
    p = random_problem(seed=14)
    stats = episode_stats(jnp.asarray(p["phi"]), jnp.asarray(p["actions"]))
    k, sigma = jnp.array([0.2, -0.1]), jnp.asarray(0.4)
    log_p = trajectory_log_likelihood(stats, k, sigma)
    log_w = trajectory_log_likelihood(stats, k, sigma) - log_p
    np.testing.assert_array_equal(log_w, 0.0)
    expected = [
        reference.log_p_trajectory(p["phi"][e], p["actions"][e], k, 0.4)
        for e in range(10)
    ]
    np.testing.assert_allclose(log_p, expected, rtol=1e-10)


def test_terminated_likelihoods_match_reference_and_stay_finite(x64):
    # Episode 0 ends after its first step: a one-step trajectory whose weight
    # is one density ratio, finite even under a far-away target policy.
    p = random_problem(seed=16)
    step_mask = terminated_steps(10, 6, seed=5)
    poisoned = poison_ended_steps(p, step_mask)
    stats = episode_stats(poisoned["phi"], poisoned["actions"], step_mask)
    np.testing.assert_array_equal(stats.steps, step_mask.sum(axis=1))
    behaviour, target = (jnp.array([0.2, -0.1]), 0.4), (jnp.array([5.0, 3.0]), 0.05)
    log_p = trajectory_log_likelihood(stats, *behaviour)
    expected = [
        reference.log_p_trajectory(p["phi"][e], p["actions"][e], *behaviour, alive)
        for e, alive in enumerate(step_mask)
    ]
    np.testing.assert_allclose(log_p, expected, rtol=1e-10)
    log_w = trajectory_log_likelihood(stats, *target) - log_p
    assert np.all(np.isfinite(log_w))
    one_step = reference.log_p_trajectory(
        p["phi"][0, :1], p["actions"][0, :1], *target
    ) - reference.log_p_trajectory(p["phi"][0, :1], p["actions"][0, :1], *behaviour)
    np.testing.assert_allclose(log_w[0], one_step, rtol=1e-10)
    # On-policy weights are 1 for terminated episodes too.
    np.testing.assert_array_equal(
        trajectory_log_likelihood(stats, *behaviour) - log_p, 0.0
    )


def test_folds_are_stratified():
    dataset_ids = jnp.repeat(jnp.arange(4), 10)  # L = 4 datasets of M = 10
    for seed in range(3):
        folds = np.asarray(stratified_folds(jax.random.key(seed), dataset_ids, 5))
        for dataset in range(4):
            counts = np.bincount(folds[np.asarray(dataset_ids) == dataset], minlength=5)
            np.testing.assert_array_equal(counts, 2)
    a = stratified_folds(jax.random.key(0), dataset_ids, 5)
    b = stratified_folds(jax.random.key(1), dataset_ids, 5)
    assert not np.array_equal(a, b), "folds must depend on the key"
    # Jittable, with the same result.
    jitted = jax.jit(stratified_folds, static_argnums=2)(
        jax.random.key(0), dataset_ids, 5
    )
    np.testing.assert_array_equal(jitted, a)


@pytest.mark.parametrize("datasets,m,k", [(30, 5, 5), (30, 20, 5), (3, 4, 2)])
def test_blocked_folds_equal_stratified_folds_of_the_layout(datasets, m, k):
    """The loop's layout, ``dataset_ids = arange(L M) // M``: the same ids."""
    dataset_ids = jnp.arange(datasets * m) // m
    for seed in range(20):
        key = jax.random.key(seed)
        np.testing.assert_array_equal(
            blocked_stratified_folds(key, datasets, m, k),
            stratified_folds(key, dataset_ids, k),
        )


def test_blocked_fold_order_lists_each_fold():
    datasets, m, k = 6, 10, 5
    key = jax.random.key(4)
    folds = np.asarray(blocked_stratified_folds(key, datasets, m, k))
    order = np.asarray(blocked_fold_order(key, datasets, m, k))
    assert order.shape == (k, datasets * m // k)
    np.testing.assert_array_equal(np.sort(order.ravel()), np.arange(datasets * m))
    for fold in range(k):
        np.testing.assert_array_equal(folds[order[fold]], fold)


@pytest.mark.parametrize(
    ("normalizer", "per_episode_nu"),
    [("pooled", True), ("stable", True), ("ordinary", True), ("stable", False)],
)
def test_fold_major_scores_match_reference(x64, normalizer, per_episode_nu):
    # The loop's path: the folds of the buffer's layout, read row by row
    # (fold_order), among randomly masked episodes.
    datasets, m, k = 6, 10, 5
    key = jax.random.key(4)
    folds = np.asarray(blocked_stratified_folds(key, datasets, m, k))
    order = blocked_fold_order(key, datasets, m, k)
    p = random_problem(seed=5, num_episodes=datasets * m)
    mask = np.random.default_rng(1).random(datasets * m) < 0.6
    ages = datasets - 1 - np.arange(datasets * m) // m
    grid = (
        np.array([[nu0 * rho**age for age in ages] for nu0, rho in GRID_2D])
        if per_episode_nu
        else GRID
    )
    names = ("returns_fit", "returns_eval", "log_p_behaviour", "log_w")
    expected = reference.iwcv_scores(
        p["phi"],
        p["actions"],
        *(p[n] for n in names),
        folds,
        grid,
        k,
        normalizer,
        mask,
    )

    def scores(mask, fold_order):
        return iwcv_scores_from_stats(
            episode_stats(jnp.asarray(p["phi"]), jnp.asarray(p["actions"])),
            *(jnp.asarray(p[n]) for n in names),
            jnp.asarray(folds),
            jnp.asarray(grid),
            num_folds=k,
            normalizer=normalizer,
            mask=jnp.asarray(mask),
            fold_order=fold_order,
        )

    np.testing.assert_allclose(scores(mask, order), expected, rtol=1e-8)
    # A fold with nothing left is not averaged in (the reference cannot say:
    # it would divide by zero), as on the masked path.
    emptied = mask & (folds != 3)
    np.testing.assert_allclose(
        scores(emptied, order), scores(emptied, None), rtol=1e-10
    )


def test_folds_reject_bad_layouts():
    with pytest.raises(ValueError, match="not divisible"):
        stratified_folds(jax.random.key(0), jnp.zeros(7, int), 5)
    with pytest.raises(ValueError, match="K >= 2"):
        stratified_folds(jax.random.key(0), jnp.zeros(6, int), 1)
    with pytest.raises(ValueError, match="K must be an integer"):
        stratified_folds(jax.random.key(0), jnp.zeros(6, int), 2.0)


@pytest.mark.parametrize("normalizer", ["stable", "ordinary", "pooled"])
def test_held_out_score_of_the_held_out_fits_matches_reference(x64, normalizer):
    # Any learner's score from its own held-out policies: here AIW's, fitted
    # by the reference without each fold, among masked-out episodes.
    p = random_problem(seed=18, num_episodes=15)
    folds = np.asarray(_folds(15, 5))
    mask = np.arange(15) % 7 != 3
    nu = 0.6
    fits = [
        reference.aiw_fit(
            p["phi"],
            p["actions"],
            p["returns_fit"],
            p["log_w"],
            nu,
            mask & (folds != f),
        )
        for f in range(5)
    ]
    log_w = [
        reference.log_p_trajectory(p["phi"][e], p["actions"][e], *fits[folds[e]])
        - p["log_p_behaviour"][e]
        for e in range(15)
    ]
    score = held_out_score(
        jnp.asarray(log_w), p["returns_eval"], jnp.asarray(folds), 5, normalizer, mask
    )
    names = ("returns_fit", "returns_eval", "log_p_behaviour", "log_w")
    expected = reference.iwcv_scores(
        p["phi"], p["actions"], *(p[n] for n in names), folds, [nu], 5, normalizer, mask
    )
    np.testing.assert_allclose(score, expected[0], rtol=1e-8)


def test_held_out_score_rejects_bad_folds_and_normalizers():
    log_w, returns, folds = jnp.zeros(10), jnp.ones(10), _folds(10, 5)
    with pytest.raises(ValueError, match="normalizer must be one of"):
        held_out_score(log_w, returns, folds, 5, "bogus")
    with pytest.raises(ValueError, match="num_folds = 11 folds exceed"):
        held_out_score(log_w, returns, folds, 11)


def test_iwcv_rejects_unknown_normalizer():
    p = random_problem(seed=15)
    with pytest.raises(ValueError, match="normalizer"):
        iwcv_scores(
            p["phi"],
            p["actions"],
            p["returns_fit"],
            p["returns_eval"],
            p["log_p_behaviour"],
            p["log_w"],
            _folds(10, 5),
            GRID,
            5,
            "bogus",
        )


def test_select_nu_breaks_rounding_ties_toward_small_nu():
    from r3jax.core.iwcv import select_nu

    grid = jnp.linspace(0.0, 1.0, 5)
    flat = jnp.array([-0.0882179, -0.08821791, -0.0882179, -0.08821789, -0.0882179])
    assert float(select_nu(flat, grid)) == 0.0
    peaked = jnp.array([-3.0, -2.0, -1.0, -2.0, -3.0])
    assert float(select_nu(peaked, grid)) == 0.5


def _problem_args(seed=16, num_episodes=10):
    p = random_problem(seed=seed, num_episodes=num_episodes)
    return dict(
        phi=p["phi"],
        actions=p["actions"],
        returns_fit=p["returns_fit"],
        returns_eval=p["returns_eval"],
        log_p_behaviour=p["log_p_behaviour"],
        log_w_current=p["log_w"],
        fold_ids=np.asarray(_folds(num_episodes, 5)),
        nu_grid=GRID,
    )


def _with(args, name, index, value):
    changed = dict(args)
    changed[name] = np.array(args[name], dtype=np.result_type(args[name], value))
    changed[name][index] = value
    return changed


BAD_IWCV_ARGS = {
    "fold id K": (lambda a: _with(a, "fold_ids", 3, 5), "fold_ids"),
    "fold id negative": (lambda a: _with(a, "fold_ids", 0, -1), "fold_ids"),
    "fold ids float": (
        lambda a: {**a, "fold_ids": a["fold_ids"] + 0.5},
        "fold_ids must be integers",
    ),
    "NaN returns_fit": (lambda a: _with(a, "returns_fit", 2, np.nan), "returns_fit"),
    "inf returns_eval": (lambda a: _with(a, "returns_eval", 2, np.inf), "returns_eval"),
    "NaN log_p_behaviour": (
        lambda a: _with(a, "log_p_behaviour", 0, np.nan),
        "log_p_behaviour",
    ),
    "-inf log_w_current": (
        lambda a: _with(a, "log_w_current", 1, -np.inf),
        "log_w_current",
    ),
    "inf phi": (lambda a: _with(a, "phi", (0, 0, 0), np.inf), "phi"),
    "NaN nu": (lambda a: _with(a, "nu_grid", 2, np.nan), "nu_grid"),
    "nu above 1": (lambda a: _with(a, "nu_grid", 2, 1.5), "nu_grid"),
    "short returns": (
        lambda a: {**a, "returns_eval": a["returns_eval"][:-1]},
        "returns_eval must have shape",
    ),
    "grid not 1-D": (lambda a: {**a, "nu_grid": GRID[None]}, "nu_grid must have"),
}


@pytest.mark.parametrize("case", sorted(BAD_IWCV_ARGS))
def test_iwcv_rejects_bad_concrete_input_naming_the_argument(case):
    change, message = BAD_IWCV_ARGS[case]
    with pytest.raises(ValueError, match=message):
        iwcv_scores(**change(_problem_args()), K=5, normalizer="pooled")


@pytest.mark.parametrize("folds", [1, 0])
def test_iwcv_rejects_fewer_than_two_folds(folds):
    args = {**_problem_args(), "fold_ids": np.zeros(10, np.int32)}
    with pytest.raises(ValueError, match="K must be at least 2"):
        iwcv_scores(**args, K=folds)


def test_fold_ids_of_masked_out_episodes_are_ignored():
    args, mask = _problem_args(), np.arange(10) != 4
    reference_scores = iwcv_scores(**args, K=5, normalizer="pooled", mask=mask)
    marked = _with(args, "fold_ids", 4, -1)  # a sentinel where nothing is used
    scores = iwcv_scores(**marked, K=5, normalizer="pooled", mask=mask)
    np.testing.assert_array_equal(scores, reference_scores)


@pytest.fixture(scope="module")
def jitted_iwcv():
    return jax.jit(iwcv_scores, static_argnames=("K", "normalizer"))


@pytest.mark.parametrize(
    "case", ["fold id K", "NaN returns_fit", "inf phi", "-inf log_w_current"]
)
def test_under_jit_bad_input_gives_nan_scores_not_finite_ones(jitted_iwcv, case):
    change, _ = BAD_IWCV_ARGS[case]
    scores = jitted_iwcv(**change(_problem_args()), K=5, normalizer="pooled")
    assert scores.shape == GRID.shape and np.all(np.isnan(scores))


def test_under_jit_a_nan_nu_scores_nan_and_is_never_chosen(jitted_iwcv):
    from r3jax.core.iwcv import select_nu

    args = _problem_args()
    good = jitted_iwcv(**args, K=5, normalizer="pooled")
    bad = jitted_iwcv(**_with(args, "nu_grid", 2, np.nan), K=5, normalizer="pooled")
    assert np.isnan(bad[2])
    np.testing.assert_array_equal(np.delete(bad, 2), np.delete(good, 2))
    chosen = select_nu(bad, _with(args, "nu_grid", 2, np.nan)["nu_grid"])
    assert np.isfinite(chosen)


def test_under_jit_shapes_and_dtypes_are_still_checked(jitted_iwcv):
    args = _problem_args()
    with pytest.raises(ValueError, match="fold_ids must be integers"):
        jitted_iwcv(**{**args, "fold_ids": args["fold_ids"] * 1.0}, K=5)
    with pytest.raises(ValueError, match="log_w_current must have shape"):
        jitted_iwcv(**{**args, "log_w_current": args["log_w_current"][:3]}, K=5)


@pytest.mark.parametrize("jit", [False, True])
def test_select_nu_never_picks_a_non_finite_score(jit):
    from r3jax.core.iwcv import select_nu

    select = jax.jit(select_nu) if jit else select_nu
    grid = jnp.array([0.0, 0.5, 1.0])
    assert float(select(jnp.array([jnp.nan, -1.0, -2.0]), grid)) == 0.5
    assert float(select(jnp.array([-3.0, jnp.inf, -2.0]), grid)) == 1.0
    nan_nu = jnp.array([0.0, jnp.nan, 1.0])
    assert float(select(jnp.array([-3.0, 0.0, -2.0]), nan_nu)) == 1.0
    # Nothing finite: every candidate ties, and the least flattening wins.
    unsorted = jnp.array([0.5, 0.25, 1.0])
    assert float(select(jnp.full(3, jnp.nan), unsorted)) == 0.25
    assert np.isnan(select(jnp.full(3, jnp.nan), jnp.full(3, jnp.nan)))


@pytest.mark.parametrize("jit", [False, True])
def test_select_nu_ties_go_to_the_smallest_nu_in_any_grid_order(jit):
    from r3jax.core.iwcv import select_nu

    select = jax.jit(select_nu) if jit else select_nu
    flat = jnp.array([-0.0882179, -0.08821791, -0.0882179, -0.08821789, -0.0882179])
    descending = jnp.linspace(1.0, 0.0, 5)
    assert float(select(flat, descending)) == 0.0
    shuffled = jnp.array([0.5, 1.0, 0.0, 0.25, 0.75])
    assert float(select(jnp.array([-1.0, -2.0, -1.0, -1.0, -3.0]), shuffled)) == 0.0
    with pytest.raises(ValueError, match="nu_grid must have shape"):
        select(flat, descending[:4])


def test_per_episode_nu_grid_matches_reference(x64):
    # A [G, E] grid: every candidate gives each episode its own nu (R^3-age);
    # constant rows are the [G] grid exactly.
    p = random_problem(seed=17, num_episodes=15)
    folds = np.asarray(_folds(15, 5))
    ages = 2 - np.arange(15) // 5  # three datasets, the last the newest
    grid = np.array([[nu0 * rho**age for age in ages] for nu0, rho in GRID_2D])
    args = (p["phi"], p["actions"], p["returns_fit"], p["returns_eval"])
    rest = (p["log_p_behaviour"], p["log_w"], folds)
    expected = reference.iwcv_scores(*args, *rest, grid, 5, "pooled")
    scores = iwcv_scores(*args, *rest, grid, 5, "pooled")
    assert scores.shape == (len(GRID_2D),)
    np.testing.assert_allclose(scores, expected, rtol=1e-8)
    constant = np.repeat(GRID[:, None], 15, axis=1)
    np.testing.assert_array_equal(
        iwcv_scores(*args, *rest, constant, 5, "pooled"),
        iwcv_scores(*args, *rest, GRID, 5, "pooled"),
    )


GRID_2D = [(0.0, 0.5), (0.5, 0.5), (0.5, 1.0), (1.0, 0.25), (1.0, 1.0)]


def test_select_nu_and_rho_breaks_ties_toward_small_nu_then_large_rho():
    from r3jax.core.iwcv import select_nu, select_nu_and_rho

    nu_grid, rho_grid = jnp.array([0.0, 0.5, 1.0]), jnp.array([0.5, 1.0, 0.75])
    # nu0 = 0 is NIW whatever rho is: a three-way tie that must report rho = 1.
    scores = jnp.array([[-1.0, -1.0, -1.0], [-2.0, -3.0, -2.5], [-4.0, -4.0, -4.0]])
    nu0, rho, column = select_nu_and_rho(scores, nu_grid, rho_grid)
    assert (float(nu0), float(rho), int(column)) == (0.0, 1.0, 1)
    scores = jnp.array([[-3.0, -3.0, -3.0], [-2.0, -1.0, -1.0], [-2.0, -1.0, -4.0]])
    nu0, rho, column = select_nu_and_rho(scores, nu_grid, rho_grid)
    assert (float(nu0), float(rho), int(column)) == (0.5, 1.0, 1)
    peaked = jnp.array([[-3.0, -3.0, -3.0], [-2.0, -2.0, -0.5], [-2.0, -1.0, -4.0]])
    nu0, rho, column = select_nu_and_rho(peaked, nu_grid, rho_grid)
    assert (float(nu0), float(rho), int(column)) == (0.5, 0.75, 2)
    # One column of rho = 1 is select_nu.
    curve = jnp.array([-0.0882179, -0.08821791, -0.0882179, -0.08821789, -0.0882179])
    grid = jnp.linspace(0.0, 1.0, 5)
    nu0, rho, _ = select_nu_and_rho(curve[:, None], grid, jnp.ones(1))
    assert float(nu0) == float(select_nu(curve, grid)) and float(rho) == 1.0


def test_select_nu_and_rho_never_picks_a_non_finite_score():
    from r3jax.core.iwcv import select_nu_and_rho

    nu, rho = jnp.array([0.0, 0.5, 1.0]), jnp.array([0.5, 1.0])
    scores = jnp.array([[-2.0, -2.0], [jnp.nan, -1.0], [jnp.inf, -3.0]])
    nu0, rho0, column = select_nu_and_rho(scores, nu, rho)
    assert (float(nu0), float(rho0), int(column)) == (0.5, 1.0, 1)
    nu0, rho0, _ = select_nu_and_rho(jnp.full((3, 2), jnp.nan), nu, rho)
    assert (float(nu0), float(rho0)) == (0.0, 1.0)  # all tie: least flattening
