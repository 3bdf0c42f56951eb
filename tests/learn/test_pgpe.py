"""PGPE, IW-PGPE and AIW-PGPE: one update against the float64 reference (SGD
and Adam), the IWCV choice of nu, the baseline, the exploration, degenerate
buffers, the machinery (vmap, keys) and learning on the plate."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from r3jax.core.iwcv import stratified_folds
from r3jax.core.policy import GaussianPolicy
from r3jax.learn.gradient import squared_norms, variance_optimal_baseline
from r3jax.learn.pg import pg_hyperparams
from r3jax.learn.pgpe import explore, gain_log_density, make_pgpe, pgpe_improver
from r3jax.learn.r3 import R3Config
from r3jax.runner.cells import stack
from r3jax.tasks.plate import Plate
from tests import reference
from tests.conftest import fixed_gains_buffer

TASK = Plate()
NU_GRID = (0.0, 0.5, 1.0)
FLOOR = 1e-3
LR = 0.01
STEP = R3Config(task=TASK, iterations=4, episodes=5, folds=5, normalizer="pooled")
IMPROVERS = {"sgd": pgpe_improver(STEP, optax.sgd), "adam": pgpe_improver(STEP)}
#: The whole loop on the plate, 10 iterations of M = 5: the learning runs and
#: the loop's tests share its one compiled program.
LEARN = R3Config(
    task=TASK, iterations=10, episodes=5, eval_episodes=100, normalizer="pooled"
)
LOOP = make_pgpe(LEARN)
LOOP_SCENARIOS = {
    "PGPE": pg_hyperparams(TASK, learning_rate=0.05, reuse=False),
    "IW-PGPE": pg_hyperparams(TASK, learning_rate=0.05, nu=1.0),
    "AIW-PGPE": pg_hyperparams(TASK, learning_rate=0.05, select_nu=True),
}


def hp(**kwargs):
    return pg_hyperparams(
        TASK,
        **{"nu_grid": NU_GRID, "sigma_floor": FLOOR, "learning_rate": LR, **kwargs},
    )


def rms(tau):
    return np.sqrt(np.mean(np.asarray(tau) ** 2, axis=-1))


def start(improver, eta, tau, hparams):
    """The loop's policy and a fresh learner state for the hyper-policy
    ``(eta, tau)``; ``init`` sets every ``tau`` to ``sigma``, so it is set
    after."""
    policy = GaussianPolicy(eta, jnp.asarray(rms(tau)))
    return policy, improver.init(policy, hparams)._replace(tau=tau)


@pytest.fixture(scope="module")
def steps():
    """The jitted ``improve`` of each optimiser (retraced once for float64)."""
    return {name: jax.jit(improver.improve) for name, improver in IMPROVERS.items()}


@pytest.fixture(scope="module")
def train_batch():
    """The whole loop, vmapped over trials and the three scenarios: the one
    loop program this file compiles."""
    return jax.jit(jax.vmap(jax.vmap(LOOP.train, (0, None)), (None, 0)))


@pytest.fixture(scope="module")
def plate_runs(train_batch):
    """``(keys [T], (final state, metrics) [S, T, ...])``: the three scenarios,
    8 trials (seed 42)."""
    keys = jax.random.split(jax.random.key(42), 8)
    return keys, train_batch(keys, stack(list(LOOP_SCENARIOS.values())))


def _raw(buffer, eta, tau):
    """The float64 NumPy view of a fixed buffer and the current hyper-policy."""
    return dict(
        eta=np.asarray(eta[0]),
        tau=np.asarray(tau[0]),
        returns=np.asarray(buffer.returns[:, 0]),
        log_p=np.asarray(buffer.log_p_behaviour[:, 0]),
        mask=np.asarray(buffer.mask),
    )


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
@pytest.mark.parametrize(
    ("nu", "reuse"), [(0.0, False), (0.5, True), (1.0, True)], ids=["PGPE", "nu", "IW"]
)
def test_one_step_matches_reference(x64, steps, optimizer, nu, reuse):
    """PGPE (D^L alone) and (A)IW-PGPE at a fixed nu: the flattened,
    self-normalised weights, the variance-optimal baseline and one optimiser
    step in (eta, log tau), against the per-episode float64 loop."""
    buffer, gains, eta, tau = fixed_gains_buffer(seed=31)
    hparams = hp(nu=nu, reuse=reuse)
    policy, state = start(IMPROVERS[optimizer], eta, tau, hparams)
    new, state, info = steps[optimizer](
        jax.random.key(0), buffer, policy, state, hparams
    )
    r = _raw(buffer, eta, tau)
    mask = r["mask"] & (reuse | (np.asarray(buffer.dataset_id) == 2))
    gradient = reference.pgpe_gradient(
        gains, r["returns"], r["log_p"], nu, r["eta"], r["tau"], mask
    )
    eta_ref, tau_ref = reference.pgpe_step(
        r["eta"], r["tau"], gradient, LR, FLOOR, optimizer
    )
    np.testing.assert_allclose(new.k[0], eta_ref, rtol=1e-6)
    np.testing.assert_allclose(state.tau[0], tau_ref, rtol=1e-6)
    np.testing.assert_allclose(info.tau[0], tau_ref, rtol=1e-6)
    np.testing.assert_allclose(new.sigma[0], rms(tau_ref), rtol=1e-6)
    norm = np.sqrt(np.sum(gradient[0] ** 2) + np.sum(gradient[1] ** 2))
    np.testing.assert_allclose(info.grad_norm[0], norm, rtol=1e-6)
    assert float(info.nu[0]) == nu


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_aiw_pgpe_iwcv_curve_and_choice_match_reference(x64, steps, optimizer):
    buffer, gains, eta, tau = fixed_gains_buffer(seed=32)
    key = jax.random.key(3)
    hparams = hp(select_nu=True)
    policy, state = start(IMPROVERS[optimizer], eta, tau, hparams)
    new, state, info = steps[optimizer](key, buffer, policy, state, hparams)
    r = _raw(buffer, eta, tau)
    folds = np.asarray(stratified_folds(key, buffer.dataset_id, 5))
    scores = reference.pgpe_iwcv_scores(
        gains, r["returns"], r["log_p"], folds, NU_GRID, r["eta"], r["tau"], 5,
        LR, FLOOR, r["mask"], optimizer,
    )  # fmt: skip
    np.testing.assert_allclose(info.iwcv[0], scores, rtol=1e-6)
    nu, _ = reference.select_nu_and_rho(scores[:, None], NU_GRID, (1.0,))
    assert float(info.nu[0]) == nu
    gradient = reference.pgpe_gradient(
        gains, r["returns"], r["log_p"], nu, r["eta"], r["tau"], r["mask"]
    )
    eta_ref, tau_ref = reference.pgpe_step(
        r["eta"], r["tau"], gradient, LR, FLOOR, optimizer
    )
    np.testing.assert_allclose(new.k[0], eta_ref, rtol=1e-6)
    np.testing.assert_allclose(state.tau[0], tau_ref, rtol=1e-6)


def test_the_baseline_minimises_the_weighted_variance(x64):
    """``b`` is the stationary point of ``sum_d c_d^2 (R_d - b)^2 |s_d|^2``,
    the trace of the importance-weighted estimator's variance, whatever the
    scale of ``c``."""
    rng = np.random.default_rng(5)
    c = rng.uniform(size=12)
    returns = -rng.uniform(0.5, 2.0, size=12)
    scores = {"eta": rng.normal(size=(12, 3)), "log_tau": rng.normal(size=(12, 3))}
    sq = np.asarray(squared_norms(scores))
    b = float(variance_optimal_baseline(jnp.asarray(c), returns, scores))
    slope = np.sum(c**2 * (returns - b) * sq)  # half the derivative in b
    np.testing.assert_allclose(slope, 0.0, atol=1e-12)
    assert returns.min() < b < returns.max()
    scaled = float(variance_optimal_baseline(jnp.asarray(40.0 * c), returns, scores))
    np.testing.assert_allclose(scaled, b, rtol=1e-12)


def test_a_common_weight_scale_changes_nothing(steps):
    """Shifting every behaviour log density by a constant scales every weight
    alike: self-normalised, the step and the IWCV curve stay."""
    buffer, _, eta, tau = fixed_gains_buffer(seed=33)
    hparams = hp(select_nu=True)
    policy, state = start(IMPROVERS["adam"], eta, tau, hparams)
    shifted = buffer._replace(log_p_behaviour=buffer.log_p_behaviour - 7.0)
    key = jax.random.key(1)
    a = steps["adam"](key, buffer, policy, state, hparams)
    b = steps["adam"](key, shifted, policy, state, hparams)
    np.testing.assert_allclose(a[0].k, b[0].k, rtol=1e-5)
    np.testing.assert_allclose(a[1].tau, b[1].tau, rtol=1e-5)
    np.testing.assert_allclose(a[2].iwcv, b[2].iwcv, rtol=1e-5)


def test_explore_draws_from_the_hyper_policy():
    """Draws have mean eta and std tau (20000 draws: within 5 standard errors
    and 5%); the episode acts deterministically; ``log_q`` is the NumPy
    density of the draw, and an on-policy weight is exactly 1."""
    eta = jnp.array([[0.5, -1.0, 0.0], [2.0, 0.1, -0.3]])
    tau = jnp.array([[0.2, 1.0, 0.05], [0.5, 0.3, 2.0]])
    policy = GaussianPolicy(eta, jnp.asarray(rms(tau)))
    state = IMPROVERS["sgd"].init(policy, hp())._replace(tau=tau)
    num_draws = 20000
    keys = jax.random.split(jax.random.key(8), num_draws)
    drawn, log_q = jax.jit(jax.vmap(explore, (0, None, None, None)))(
        keys, policy, state, hp()
    )
    theta = np.asarray(drawn.k)  # [D, A, b]
    assert theta.shape == (num_draws, 2, 3) and log_q.shape == (num_draws, 2)
    np.testing.assert_array_equal(drawn.sigma, 0.0)
    standard_error = np.asarray(tau) / np.sqrt(num_draws)
    assert np.all(np.abs(theta.mean(axis=0) - eta) < 5 * standard_error)
    np.testing.assert_allclose(theta.std(axis=0), tau, rtol=0.05)
    for d in range(5):
        for a in range(2):
            expected = reference.log_gain_density(theta[d, a], eta[a], tau[a])
            np.testing.assert_allclose(log_q[d, a], expected, rtol=1e-5)
    np.testing.assert_array_equal(gain_log_density(drawn.k[:5], eta, tau), log_q[:5])


DEGENERATE = (
    "weights underflow",
    "weights zero",
    "equal returns",
    "one episode",
    "tau at its floor",
)


@pytest.mark.parametrize("case", DEGENERATE)
def test_degenerate_buffers_give_finite_policies(steps, case):
    buffer, _, eta, tau = fixed_gains_buffer(seed=34)
    if case == "weights underflow":  # log w near -1e30: exp under-flows
        buffer = buffer._replace(log_p_behaviour=jnp.full_like(buffer.returns, 1e30))
    elif case == "weights zero":  # log w = -inf: no episode carries weight
        buffer = buffer._replace(log_p_behaviour=jnp.full_like(buffer.returns, jnp.inf))
    elif case == "equal returns":  # b = R: no advantage anywhere
        buffer = buffer._replace(returns=jnp.full_like(buffer.returns, -1.0))
    elif case == "one episode":  # its own baseline: no advantage either
        buffer = buffer._replace(mask=jnp.arange(20) == 0)
    else:  # drawn with tau at the floor, scores of order 1 / FLOOR
        buffer, _, eta, _ = fixed_gains_buffer(seed=34, tau=FLOOR)
        tau = jnp.full_like(eta, FLOOR)
    hparams = hp(select_nu=True)
    policy, state = start(IMPROVERS["adam"], eta, tau, hparams)
    new, state, info = steps["adam"](jax.random.key(0), buffer, policy, state, hparams)
    for leaf in jax.tree.leaves((new, state, info)):
        assert np.all(np.isfinite(leaf)), case
    assert np.all(np.asarray(state.tau) >= FLOOR * (1 - 1e-6))
    if case in ("equal returns", "one episode"):
        np.testing.assert_allclose(info.grad_norm, 0.0, atol=1e-6)
        np.testing.assert_allclose(new.k, policy.k, atol=1e-6)


def test_vmap_matches_a_python_loop(steps):
    """AIW-PGPE's update vmapped over trials (buffers, keys, hyper-policies)
    equals a Python loop of the single update. (The loop vmaps the three
    scenarios together in ``train_batch``.)"""
    hparams = hp(select_nu=True)
    trials = [fixed_gains_buffer(seed=40 + t) for t in range(3)]
    starts = [start(IMPROVERS["adam"], eta, tau, hparams) for _, _, eta, tau in trials]
    keys = jax.random.split(jax.random.key(9), 3)
    buffers = jax.tree.map(lambda *x: jnp.stack(x), *[b for b, _, _, _ in trials])
    policies, states = jax.tree.map(lambda *x: jnp.stack(x), *starts)
    batched = jax.jit(jax.vmap(IMPROVERS["adam"].improve, (0, 0, 0, 0, None)))(
        keys, buffers, policies, states, hparams
    )
    for t, (buffer, _, _, _) in enumerate(trials):
        single = steps["adam"](keys[t], buffer, *starts[t], hparams)
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            np.testing.assert_allclose(a[t], b, rtol=1e-5, atol=1e-6)


def test_same_key_same_result(train_batch, plate_runs):
    keys, first = plate_runs
    hparams = stack(list(LOOP_SCENARIOS.values()))
    again = train_batch(keys, hparams)
    same = (first[0].policy, first[0].learner, first[1])
    for x, y in zip(
        jax.tree.leaves(same),
        jax.tree.leaves((again[0].policy, again[0].learner, again[1])),
        strict=True,
    ):
        np.testing.assert_array_equal(x, y)
    other = train_batch(jax.random.split(jax.random.key(7), 8), hparams)
    assert not np.array_equal(first[1].expected_return, other[1].expected_return)
    # The optimiser's state is part of the learner state, carried across
    # iterations.
    np.testing.assert_array_equal(first[0].learner.opt_state.count, LEARN.iterations)


def test_the_loop_records_each_draw_and_its_density(plate_runs):
    """The buffer holds every episode's gains and ``log p(theta; rho_l)`` of the
    hyper-policy that drew it; ``Metrics.sigma`` is the rms of that ``tau``,
    ``hp.init_sigma`` at the start."""
    state, metrics = plate_runs[1]
    s, t = 2, 0  # AIW-PGPE, first trial
    init_sigma = float(LOOP_SCENARIOS["AIW-PGPE"].init_sigma)
    tau = np.concatenate(
        [
            np.full((1, 1, 2), init_sigma),
            np.asarray(metrics.info.tau[s, t, :-1]),
        ]
    )  # [L, A, b]: tau_L, the one each dataset D^L was drawn with
    np.testing.assert_allclose(metrics.sigma[s, t], rms(tau), rtol=1e-6)
    np.testing.assert_allclose(metrics.sigma[s, t, 0], init_sigma)
    buffer = state.buffer
    for slot in range(0, LEARN.capacity, 7):
        dataset = int(buffer.dataset_id[s, t, slot])
        expected = reference.log_gain_density(
            np.asarray(buffer.gains[s, t, slot, 0]),
            np.asarray(metrics.k[s, t, dataset, 0]),
            tau[dataset, 0],
        )
        np.testing.assert_allclose(
            buffer.log_p_behaviour[s, t, slot, 0], expected, rtol=1e-5
        )


def test_pgpe_learns_on_the_plate(plate_runs):
    """Ten iterations (M = 5, 8 trials, seed 42, Adam, lr 0.05) must gain over
    the initial hyper-policy by 0.25 on average.

    Measured: mean gains 0.50 (PGPE), 0.68 (IW-PGPE), 0.71 (AIW-PGPE); over
    seeds 7 and 1 they are 0.80 to 0.94; every scenario's median is above
    0.55. The margin is half the smallest of these. With the gradient's sign
    flipped the mean gains are -5 to -15; with the returns replaced by noise,
    -1.7 to -3.4.
    """
    returns = np.asarray(plate_runs[1][1].expected_return[..., 0])  # [S, T, L]
    gains = returns[..., -3:].mean(axis=-1) - returns[..., 0]
    for name, gain in zip(LOOP_SCENARIOS, gains, strict=True):
        assert gain.mean() > 0.25, f"{name}: mean gain {gain.mean():.3f}"
