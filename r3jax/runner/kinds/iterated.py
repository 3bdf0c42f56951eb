"""``kind: iterated``: whole learning runs in several scenarios (Figs. 6 and 9).

Every scenario of a trial shares the trial's key, so it starts from the same
initial policy and sees the same initial states and noise; so does every
sweep point. The scenarios are :data:`r3jax.runner.config.FIXED_SCENARIOS`
or ``nu=<value>``: all are the R^3 improver (:mod:`r3jax.learn.r3`) with
different traced hyper-parameters, so they vmap together in one program
(RWR-best is the improver's ``best_n``, R3-age its ``age_grid``).

Per cell the arrays are ``[P, S, T, L, ...]`` (sweep points, scenarios,
trials, iterations; no ``P`` axis without a sweep): the loop's
:class:`r3jax.learn.loop.Metrics`, flattened (``expected_return: [..., A]``,
``nu``, ``rho``, ``iwcv``, ``iwcv_age``, ``k``, ``sigma``, ``eval_steps``,
...), and
``final_k``, ``final_sigma`` (``[P, S, T, A, ...]``), the policy after the
last update.
"""

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from r3jax.learn.r3 import Hyperparams, R3Config, hyperparams, make_r3
from r3jax.runner import plots
from r3jax.runner.config import IteratedConfig, scenario_nu
from r3jax.runner.experiments import (
    CellResult,
    cell_name,
    identity,
    over_points,
    sharded_trial_keys,
    stack,
    timed_call,
    with_key_data,
)
from r3jax.runner.parallel import place, to_host, trial_sharding
from r3jax.runner.summary import mean_and_se
from r3jax.tasks.base import subsystem_names

CONFIG = IteratedConfig


def check(config: IteratedConfig, task, source: str) -> None:
    """Any task fits the iterated protocol."""


def age_grid_size(config: IteratedConfig) -> int:
    """``R``: R3-age's decays, or 1 (R^3's ``rho = 1``) when it does not run."""
    return len(config.age_decay_grid) if "R3-age" in config.scenarios else 1


def scenario_hyperparams(config: IteratedConfig, task, task_params) -> Hyperparams:
    """The scenarios' :class:`Hyperparams`, stacked along a leading axis.

    Every scenario's ``age_grid`` has :func:`age_grid_size` entries: R3-age's
    are ``age_decay_grid``, the others' all 1, so that R3 stays R3.
    """
    ones = (1.0,) * age_grid_size(config)
    stacked = []
    for name in config.scenarios:
        nu = scenario_nu(name, config)
        stacked.append(
            hyperparams(
                task,
                nu=0.0 if nu is None else nu,
                select_nu=nu is None,
                nu_grid=config.nu_grid,
                age_grid=config.age_decay_grid if name == "R3-age" else ones,
                gamma=config.gamma,
                sigma_floor=config.sigma_floor,
                init_k_low=config.init_k[0],
                init_k_high=config.init_k[1],
                init_sigma=config.init_sigma,
                task_params=task_params,
                reuse=name != "RWR",
                best_n=config.best_n if name == "RWR-best" else 0,
            )
        )
    return stack(stacked)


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
        age_grid_size=age_grid_size(config),
    )


def run_cell(config, task, points, episodes, report, mesh) -> CellResult:
    swept = bool(config.sweep)
    r3 = make_r3(r3_config(config, task, episodes))
    per_point = [scenario_hyperparams(p.config, task, p.task_params) for p in points]
    hp = place(stack(per_point) if swept else per_point[0], mesh, None)
    keys = sharded_trial_keys(config, episodes, mesh)
    trial_axis = 2 if swept else 1

    def batched(f, scenario_axes):
        """``f`` over trials (inner; hp shared), scenarios, and sweep points."""
        per_scenario = jax.vmap(jax.vmap(f, (0, None)), scenario_axes)
        return over_points(per_scenario, swept, scenario_axes)

    label = (
        f"{config.experiment} {cell_name(episodes)} ({len(points)} point(s) x "
        f"{len(config.scenarios)} scenarios x {config.trials} trials x "
        f"{config.iterations} iterations)"
    )
    chunk = config.chunk or config.iterations
    if chunk >= config.iterations:
        # Every scenario of a trial gets the same key (common random numbers).
        program = with_key_data(batched(r3.train, (None, 0)))
        (state, metrics), _, compile_s, run_s = timed_call(
            program,
            (keys, hp),
            report,
            label,
            identity(config, task, episodes, "train"),
        )
    else:
        # Every leaf of the state and the metrics is [(P,) S, T, ...]: keep
        # the trial axis sharded between chunks, so each chunk is called with
        # the shardings it was compiled for.
        by_trial = trial_sharding(mesh, axis=trial_axis)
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
                (state, part), compiled[size], c_s, r_s = timed_call(
                    program,
                    (state, hp),
                    report,
                    label,
                    identity(config, task, episodes, f"chunk of {size}"),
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
        metrics = jax.tree.map(
            lambda *parts: jnp.concatenate(parts, axis=trial_axis + 1), *chunks
        )
    # Per-iteration metrics of theta_L, and the learned theta_{L+1} after the
    # last update. Leaves are [(P,) S, T_padded, ...]: drop the padding trials.
    learned = {"final_k": state.policy.k, "final_sigma": state.policy.sigma}
    real = np.arange(config.trials)
    arrays = {
        name: np.take(value, real, axis=trial_axis)
        for name, value in to_host({**metrics.arrays(), **learned}).items()
    }
    return CellResult(arrays, compile_s, run_s)


# --------------------------------------------------------------------------
# Summary, table, CSV and plots. Each takes one point's arrays (no point axis).


def summarise_point(config, cells: dict[str, dict], task) -> dict:
    """The summary of one sweep point: every scenario's curves, per ``M``."""
    subsystems = subsystem_names(task)
    keys = ["return", "return_se", "nu_chosen_by_scenario", "eval_steps"]
    keys += ["rho_chosen_by_scenario"]
    keys += ["eval_completed", "sigma"]
    keys += [f"return_{name}" for name in subsystems] if len(subsystems) > 1 else []
    out: dict[str, Any] = {key: {} for key in keys}
    out["final_minus_niw"], out["final_minus_niw_se"] = {}, {}
    for m in config.episodes:
        arrays = cells[cell_name(m)]
        returns = arrays["expected_return"]  # [S, T, L, A]
        total = returns.sum(axis=-1)
        per_m = {key: {} for key in keys}
        for s, scenario in enumerate(config.scenarios):
            per_m["return"][scenario], per_m["return_se"][scenario] = mean_and_se(
                total[s]
            )
            per_m["eval_steps"][scenario] = mean_and_se(arrays["eval_steps"][s])[0]
            per_m["eval_completed"][scenario] = mean_and_se(
                arrays["eval_completed"][s]
            )[0]
            per_m["sigma"][scenario] = mean_and_se(arrays["sigma"][s].mean(axis=-1))[0]
            if len(subsystems) > 1:
                for a, name in enumerate(subsystems):
                    per_m[f"return_{name}"][scenario] = mean_and_se(returns[s, ..., a])[
                        0
                    ]
            if scenario_nu(scenario, config) is None:
                # [L] mean over trials and subsystems.
                per_m["nu_chosen_by_scenario"][scenario] = (
                    arrays["nu"][s].mean(axis=(0, 2)).tolist()
                )
                per_m["rho_chosen_by_scenario"][scenario] = (
                    arrays["rho"][s].mean(axis=(0, 2)).tolist()
                )
        for key in keys:
            out[key][str(m)] = per_m[key]
        # The headline of a sweep: final R3 - NIW, paired over trials.
        names = list(config.scenarios)
        if "R3" in names and "NIW" in names:
            diff = total[names.index("R3"), :, -1] - total[names.index("NIW"), :, -1]
            mean, se = mean_and_se(diff)
        else:
            mean, se = float("nan"), float("nan")
        out["final_minus_niw"][str(m)] = mean
        out["final_minus_niw_se"][str(m)] = se
    # The Fig. 6 layout of today's scripts: R3's nu curve per M.
    out["nu_chosen"] = {
        m: value.get("R3", []) for m, value in out["nu_chosen_by_scenario"].items()
    }
    return out


METADATA = ("M", "iterations", "scenarios", "normalizer")


def metadata(config) -> dict:
    return {
        "M": list(config.episodes),
        "iterations": config.iterations,
        "scenarios": list(config.scenarios),
        "normalizer": config.normalizer,
    }


TABLE_HEADER = (
    "{point:<{width}} "
    f"{'M':>4} {'scenario':>10} {'J first':>10} {'J last':>10} "
    f"{'J best':>10}"
)


def table_rows(summary_point: dict, label: str) -> list[str]:
    rows = []
    for m, curves in summary_point["return"].items():
        for scenario, curve in curves.items():
            rows.append(
                f"{label} {m:>4} {scenario:>10} {curve[0]:>10.4f} "
                f"{curve[-1]:>10.4f} {max(curve):>10.4f}"
            )
    return rows


def csv_rows(config, arrays_point: dict, m: int) -> tuple[list[str], list[list]]:
    """Long-format rows of one point and cell: one per scenario, trial and
    iteration, with per-subsystem columns ``<name>_<a>``."""
    returns = arrays_point["expected_return"]  # [S, T, L, A]
    num_s, num_t, num_l, num_a = returns.shape
    per_sub = ("expected_return", "sample_return", "nu", "rho", "sigma", "ess")
    per_sub += ("em_ess",)
    scalar = ("expected_return_se", "eval_steps", "eval_completed")
    columns = ["scenario", "trial", "iteration", "expected_return_total"]
    columns += [f"{name}_{a}" for name in per_sub for a in range(num_a)]
    columns += list(scalar)
    rows = []
    for s, scenario in enumerate(config.scenarios):
        for t in range(num_t):
            for it in range(num_l):
                row = [scenario, t, it + 1, returns[s, t, it].sum()]
                for name in per_sub:
                    row += list(arrays_point[name][s, t, it])
                row += [arrays_point[name][s, t, it] for name in scalar]
                rows.append(row)
    return columns, rows


def panels(config, summary_point: dict, trials: int) -> list[plots.Panel]:
    """One learning-curve panel per ``M``."""
    band = plots.band_label(trials)
    out = []
    for m, curves in summary_point["return"].items():
        lines = [
            plots.Curve(
                np.arange(1, len(curve) + 1),
                curve,
                summary_point["return_se"][m][scenario],
                plots.STYLE.get(scenario, dict(marker=".", label=scenario)),
            )
            for scenario, curve in curves.items()
        ]
        out.append(
            plots.Panel(
                f"M{m}", f"M = {m}", "iteration", "expected return", band, lines
            )
        )
    return out


def heat_maps(config, summaries: list[dict]) -> list[tuple[str, str, list, list]]:
    """``(suffix, title, mean [P], se [P])`` of the kind's headline number."""
    return [
        (
            f"final_r3_minus_niw_M{m}",
            f"final J(R3) - J(NIW), M = {m}",
            [s["final_minus_niw"][str(m)] for s in summaries],
            [s["final_minus_niw_se"][str(m)] for s in summaries],
        )
        for m in config.episodes
    ]
