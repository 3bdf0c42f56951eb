"""The paper's experiments as compiled programs, one per sweep cell.

A *cell* is one value of ``M`` (the only key that changes static shapes). Each
cell runs all of its trials (and, for the iterated experiments, all of its
scenarios) in one jitted call; nothing loops in Python over trials, scenarios,
iterations, ``nu`` or folds, except that an iterated run may be cut into
compiled chunks of iterations so that progress can be reported between them.

* ``fig4`` / ``fig5`` (Sec. 3.3, one step): the target ``theta_L = (k_L,
  sigma_L)`` is fixed; ``D^{L-1}`` holds ``M`` episodes of ``theta_{L-1} = (k_L
  - beta, sigma_L)``, ``beta ~ U[0, 0.2]^2``; AIW(nu) is fitted from it for
  every ``nu`` on the grid, and each fit's true ``J`` is estimated by Monte Carlo
  under common random numbers, beside its K-fold IWCV estimate (all three
  normalisers). Fig. 5 reads NIW (``nu = 0``), IW (``nu = 1``) and AIW+IWCV
  (``nu`` chosen by IWCV) off the same arrays, for a grid of ``M``.
* ``fig6`` / ``fig9`` (iterated): whole R^3 runs (:mod:`r3jax.learn.r3`) per
  scenario, all scenarios sharing the trial keys, so that every scenario of a
  trial starts from the same initial policy and sees the same initial states
  and noise.
"""

import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from r3jax.core.aiw import fit_from_stats
from r3jax.core.iwcv import (
    NORMALIZERS,
    iwcv_scores_from_stats,
    select_nu,
    stratified_folds,
)
from r3jax.core.policy import GaussianPolicy, linear_features
from r3jax.core.stats import trajectory_log_likelihood
from r3jax.learn.r3 import (
    Hyperparams,
    R3Config,
    hyperparams,
    make_r3,
    record_dataset,
)
from r3jax.learn.rollout import expected_return
from r3jax.runner import programs
from r3jax.runner.config import (
    BaseConfig,
    ConfigError,
    IteratedConfig,
    OneStepConfig,
    scenario_nu,
    shown,
    to_mapping,
)
from r3jax.runner.parallel import padded_trial_keys, place, to_host, trial_sharding

Report = Callable[[str], None]


class CellResult(NamedTuple):
    arrays: dict[str, np.ndarray]
    compile_seconds: float
    run_seconds: float


def cell_name(episodes: int) -> str:
    return f"M{episodes}"


def make_task(config: BaseConfig, source: str = "<config>") -> tuple[Any, Any]:
    """The task and its parameters, with the config's ``task`` overrides.

    Raises:
      ConfigError: for an override that names no parameter, has the wrong
        shape or is not finite (key ``task.<name>``), and for a one-step
        config whose ``target_k`` does not hold one gain per feature.
    """
    if config.task_name == "wam":
        from r3jax.tasks.wam import Wam

        task = Wam()
    else:
        from r3jax.tasks.plate import Plate

        task = Plate()
    params = task.default_params()
    updates = {}
    for name, value in config.task.items():
        key = f"task.{name}"
        if name not in params._fields:
            known = ", ".join(params._fields)
            raise ConfigError(source, key, f"unknown task parameter (known: {known})")
        updates[name] = _task_parameter(value, getattr(params, name), source, key)
    _check_target_gains(config, task, source)
    return task, params._replace(**updates)


def _check_target_gains(config: BaseConfig, task, source: str) -> None:
    """The one-step experiments' ``target_k`` holds one gain per feature
    (``linear_features``: one per observation dimension, 2 for the plate)."""
    if not isinstance(config, OneStepConfig):
        return
    if len(config.target_k) != task.obs_dim:
        raise ConfigError(
            source,
            "target_k",
            f"must hold {task.obs_dim} gains, one per feature of the task, "
            f"got {list(config.target_k)}",
        )


def _task_parameter(value: Any, default: jax.Array, source: str, key: str):
    """``value`` as an array of the default's shape and dtype, or ConfigError:
    it must hold only numbers, finite as given and in that dtype (``1e40`` is
    ``inf`` in float32)."""

    def numeric(x):
        if isinstance(x, list):
            return all(numeric(item) for item in x)
        return isinstance(x, int | float) and not isinstance(x, bool)

    shape = list(default.shape)
    not_finite = f"must be finite numbers in {default.dtype}, got {shown(value)}"
    try:
        if not numeric(value):
            raise ValueError
        exact = np.asarray(value, np.float64)
    except OverflowError:  # an integer beyond float64
        raise ConfigError(source, key, not_finite) from None
    except ValueError:  # not numbers, or a ragged list
        raise ConfigError(source, key, f"must be numeric, got {shown(value)}") from None
    if list(exact.shape) != shape:
        raise ConfigError(source, key, f"must have shape {shape}, got {shown(value)}")
    with np.errstate(over="ignore"):
        array = exact.astype(default.dtype)
    if not (np.all(np.isfinite(exact)) and np.all(np.isfinite(array))):
        raise ConfigError(source, key, not_finite)
    return jnp.asarray(array)


def _identity(config: BaseConfig, episodes: int, role: str) -> dict:
    """What names a cell's program in :mod:`r3jax.runner.programs`."""
    resolved = to_mapping(config)
    resolved.pop("seed")  # the seed only changes the program's inputs
    return {
        "config": resolved,
        "cell": episodes,
        "role": role,
        "task": config.task_name,
    }


def _timed_call(
    function, args, report: Report, label: str, identity: dict, out_shardings=None
):
    """Compile ``function`` for ``args``, run it, and time both phases."""
    report(f"{label}: compiling")
    start = time.perf_counter()
    compiled = programs.lower(function, args, identity, out_shardings).compile()
    compile_seconds = time.perf_counter() - start
    report(f"{label}: compiled in {compile_seconds:.1f} s; running")
    start = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    run_seconds = time.perf_counter() - start
    return out, compiled, compile_seconds, run_seconds


# --------------------------------------------------------------------------
# One-step experiments (Figs. 4 and 5)


def make_one_step_trial(config: OneStepConfig, task, episodes: int):
    """``trial(key, task_params) -> dict`` of one Fig. 4 trial (one subsystem)."""
    if task.num_subsystems != 1:
        raise ValueError("the one-step experiments are defined for one subsystem")
    features = linear_features
    nu_grid = jnp.asarray(config.nu_grid)
    gamma = jnp.asarray(config.gamma)
    target = GaussianPolicy(
        k=jnp.asarray(config.target_k)[None, :],
        sigma=jnp.asarray([config.target_sigma]),
    )

    def trial(key, task_params):
        key_beta, key_dataset, key_folds, key_eval = jax.random.split(key, 4)
        beta = jax.random.uniform(key_beta, target.k.shape, maxval=config.perturbation)
        behaviour = target._replace(k=target.k - beta)
        data = record_dataset(
            key_dataset,
            task,
            task_params,
            behaviour,
            features,
            episodes,
            config.steps,
            gamma,
        )
        # One subsystem: drop the subsystem axis.
        stats = jax.tree.map(lambda x: x[:, 0], data.stats)
        returns, em_weights = data.returns[:, 0], data.em_weights[:, 0]
        log_p_behaviour = data.log_p_behaviour[:, 0]
        log_w = (
            trajectory_log_likelihood(stats, target.k[0], target.sigma[0])
            - log_p_behaviour
        )

        def fit(nu):
            return fit_from_stats(
                stats, em_weights, log_w, nu, None, config.sigma_floor
            )

        k, sigma = jax.vmap(fit)(nu_grid)  # [G, b], [G]

        def true_return(k, sigma):
            policy = GaussianPolicy(k[None], sigma[None])
            return expected_return(
                key_eval,
                task,
                task_params,
                policy,
                features,
                config.eval_episodes,
                config.steps,
                gamma,
            )[0]

        out = {"true_return": jax.vmap(true_return)(k, sigma), "beta": beta[0]}
        folds = stratified_folds(
            key_folds, jnp.zeros(episodes, jnp.int32), config.folds
        )
        for normalizer in NORMALIZERS:
            out[f"iwcv_{normalizer}"] = iwcv_scores_from_stats(
                stats,
                em_weights,
                returns,
                log_p_behaviour,
                log_w,
                folds,
                nu_grid,
                num_folds=config.folds,
                normalizer=normalizer,
                sigma_floor=config.sigma_floor,
            )
        out["nu_iwcv"] = select_nu(out[f"iwcv_{config.normalizer}"], nu_grid)
        return out

    return trial


def run_one_step_cell(config, task, task_params, episodes, report, mesh):
    trial = make_one_step_trial(config, task, episodes)
    program = jax.vmap(trial, (0, None))
    label = f"{config.experiment} {cell_name(episodes)} ({config.trials} trials)"
    args = (sharded_trial_keys(config, episodes, mesh), place(task_params, mesh, None))
    identity = _identity(config, episodes, "one-step")
    out, _, compile_s, run_s = _timed_call(
        with_key_data(program), args, report, label, identity
    )
    arrays = {k: v[: config.trials] for k, v in to_host(out).items()}
    return CellResult(arrays, compile_s, run_s)


# --------------------------------------------------------------------------
# Iterated experiments (Figs. 6 and 9)


def scenario_hyperparams(config: IteratedConfig, task, task_params) -> Hyperparams:
    """The scenarios' :class:`Hyperparams`, stacked along a leading axis."""
    stacked = []
    for name in config.scenarios:
        nu = scenario_nu(name)
        stacked.append(
            hyperparams(
                task,
                nu=0.0 if nu is None else nu,
                select_nu=nu is None,
                nu_grid=config.nu_grid,
                gamma=config.gamma,
                sigma_floor=config.sigma_floor,
                init_k_low=config.init_k[0],
                init_k_high=config.init_k[1],
                init_sigma=config.init_sigma,
                task_params=task_params,
            )
        )
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *stacked)


def r3_config(config: IteratedConfig, task, episodes: int) -> R3Config:
    """The static :class:`R3Config` of one cell of an iterated experiment."""
    return R3Config(
        task=task,
        iterations=config.iterations,
        episodes=episodes,
        steps=config.steps,
        folds=config.folds,
        normalizer=config.normalizer,
        eval_episodes=config.eval_episodes,
        nu_grid_size=len(config.nu_grid),
    )


def run_iterated_cell(config, task, task_params, episodes, report, mesh):
    r3 = make_r3(r3_config(config, task, episodes))
    hp = place(scenario_hyperparams(config, task, task_params), mesh, None)
    keys = sharded_trial_keys(config, episodes, mesh)

    def batched(f, scenario_axes):
        """``f`` over trials (inner; hp shared) and scenarios (outer)."""
        return jax.vmap(jax.vmap(f, (0, None)), scenario_axes)

    label = (
        f"{config.experiment} {cell_name(episodes)} ({len(config.scenarios)} "
        f"scenarios x {config.trials} trials x {config.iterations} iterations)"
    )
    chunk = config.chunk or config.iterations
    if chunk >= config.iterations:
        # Every scenario of a trial gets the same key (common random numbers).
        program = with_key_data(batched(r3.train, (None, 0)))
        (state, metrics), _, compile_s, run_s = _timed_call(
            program, (keys, hp), report, label, _identity(config, episodes, "train")
        )
    else:
        # Every leaf of the state and the metrics is [S, T, ...]: keep the
        # trial axis sharded between chunks, so each chunk is called with the
        # shardings it was compiled for.
        by_trial = trial_sharding(mesh, axis=1)
        init = jax.jit(
            with_key_data(batched(r3.init, (None, 0))), out_shardings=by_trial
        )
        state = init(keys, hp)
        compile_s = run_s = 0.0
        chunks, done, compiled = [], 0, {}
        while done < config.iterations:
            size = min(chunk, config.iterations - done)
            if size not in compiled:
                program = batched(lambda s, h, n=size: r3.run(s, h, n), (0, 0))
                (state, part), compiled[size], c_s, r_s = _timed_call(
                    program,
                    (state, hp),
                    report,
                    label,
                    _identity(config, episodes, f"chunk of {size}"),
                    out_shardings=by_trial,
                )
                compile_s += c_s
            else:
                start = time.perf_counter()
                state, part = jax.block_until_ready(compiled[size](state, hp))
                r_s = time.perf_counter() - start
            run_s += r_s
            done += size
            chunks.append(part)
            report(f"{label}: iteration {done}/{config.iterations} ({run_s:.1f} s)")
        metrics = jax.tree.map(lambda *parts: jnp.concatenate(parts, axis=2), *chunks)
    # Per-iteration metrics of theta_L, and the learned theta_{L+1} after the
    # last update. Leaves are [S, T_padded, ...]: drop the padding trials.
    learned = {"final_k": state.policy.k, "final_sigma": state.policy.sigma}
    arrays = {
        name: value[:, : config.trials]
        for name, value in to_host({**metrics._asdict(), **learned}).items()
    }
    return CellResult(arrays, compile_s, run_s)


def trial_keys(config: BaseConfig, episodes: int) -> jax.Array:
    """``[T]`` keys of a cell: independent of the other cells and of scenarios."""
    return jax.random.split(_cell_key(config, episodes), config.trials)


def _cell_key(config: BaseConfig, episodes: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(config.seed), episodes)


def sharded_trial_keys(config: BaseConfig, episodes: int, mesh) -> jax.Array:
    """The cell's trial keys as raw key data ``[T_padded, ...]``, sharded over
    the mesh (padding trials draw from a key no real trial uses)."""
    pad_key = jax.random.fold_in(_cell_key(config, episodes), 2**31 - 1)
    keys = padded_trial_keys(trial_keys(config, episodes), mesh, pad_key)
    return place(jax.random.key_data(keys), mesh, 0)


def with_key_data(program):
    """``program(keys, *rest)`` as a function of raw key data (shardable)."""
    return lambda key_data, *rest: program(jax.random.wrap_key_data(key_data), *rest)


def run_cell(config, task, task_params, episodes, report, mesh) -> CellResult:
    """Run one cell (one ``M``) on ``mesh``: all trials, one compiled program."""
    iterated = isinstance(config, IteratedConfig)
    runner = run_iterated_cell if iterated else run_one_step_cell
    return runner(config, task, task_params, episodes, report, mesh)
