"""The Fig. 6 sweep timed two ways: r3jax's compiled program against plain NumPy.

``python benchmarks/plate_sweep.py [--trials T] [--iterations L] [--quick]
[--check]`` loads ``configs/fig6.yaml`` (20 trials, M in {5, 20}, NIW/IW/R3,
30 iterations, an 11-point nu grid, K = 5 folds, 300 evaluation episodes)
and measures, in one process unless said otherwise:

* **r3jax compile**, per M cell: the program the runner builds
  (``vmap`` over scenarios of ``vmap`` over trials of ``make_r3(...).train``,
  float32), split into ``jax.jit(...).lower(...)`` (tracing and lowering) and
  ``.compile()`` (XLA). *Cold*: a fresh persistent compilation cache in a
  temporary folder. *Warm*: a second process (this script with
  ``--compile-only``) that lowers and compiles the same programs against that
  now-filled cache.
* **r3jax run**: the compiled program, run at least twice; the best run counts.
* **NumPy run**: ``benchmarks/numpy_r3.py`` (float64, one core) on the same
  random inputs, replayed from r3jax's key chain beforehand (untimed); best
  of ``--numpy-repeats`` runs. Its random numbers are precomputed, while
  r3jax draws its own inside the timed program.
* **Process wall time** of ``r3jax run configs/fig6.yaml --out <tmp>
  --cache-dir <tmp cache>`` in a subprocess: cold (empty cache), then warm
  (same cache, ``--force``).
* **Arithmetic floor** of the r3jax run phase: floating-point operations,
  transcendentals (exp, log, sin) and random draws counted analytically from
  the shapes (:func:`op_counts`), converted to seconds with this machine's
  measured float32 peaks (a 2048^2 matmul's FLOP/s; exp, log, sin and
  ``jax.random.normal``/``uniform`` throughput on cache-resident arrays) and
  added up. Two counts: the work r3jax's program does (its buffer has the
  fixed capacity ``L M`` and masked slots are computed too; IWCV runs in every
  scenario), and the work R^3 needs (live episodes only, IWCV only where nu
  is chosen). The run phase is reported as a multiple of each.
* ``--check``: the agreement check in float64 on both sides (r3jax under
  ``jax.enable_x64(True)``, inputs replayed in the same mode): the fraction of
  equal nu choices over every trial, iteration and scenario; at a
  disagreement, whether each side's choice scored within r3jax's tie
  tolerance (``64 eps |max|``) on the other side; and the largest difference
  of ``J(theta_L)`` over the iterations whose earlier nu choices agree.

Prints a table and, as the last line, one JSON object with every figure.
"""

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import numpy_r3

import r3jax
from r3jax.learn.r3 import make_r3
from r3jax.runner.cli import enable_compilation_cache
from r3jax.runner.config import load
from r3jax.runner.experiments import (
    make_task,
    sharded_trial_keys,
    trial_keys,
    with_key_data,
)
from r3jax.runner.kinds.iterated import r3_config, scenario_hyperparams
from r3jax.runner.parallel import place, trial_mesh

# The CPU settings of ``r3jax run``, before JAX starts its backend (importing
# r3jax sets none of them).
r3jax.configure_cpu()

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "fig6.yaml"
J_TOLERANCE = 1e-6


def overrides(args) -> tuple[str, ...]:
    """``--set`` style overrides of the config from the command line."""
    out = []
    if args.quick:
        out += ["trials=2", "iterations=3", "eval_episodes=20"]
    if args.trials is not None:
        out.append(f"trials={args.trials}")
    if args.iterations is not None:
        out.append(f"iterations={args.iterations}")
    return tuple(out)


def cell_program(config, episodes: int):
    """The runner's program for one cell and its arguments ``(keys, hp)``.

    Built, like ``r3jax.runner.kinds.iterated.run_cell`` on one device,
    in the current x64 mode.
    """
    task, task_params = make_task(config)
    r3 = make_r3(r3_config(config, task, episodes))
    program = jax.vmap(jax.vmap(r3.train, (0, None)), (None, 0))
    hp = scenario_hyperparams(config, task, task_params)
    if len(jax.devices()) == 1:
        return program, (trial_keys(config, episodes), hp)
    # --devices N: the trial axis sharded over N CPU devices, as the runner
    # does with ``devices: N`` (the trial count must divide evenly here).
    mesh = trial_mesh("auto")
    if config.trials % mesh.devices.size:
        raise SystemExit(f"--devices must divide the {config.trials} trials")
    keys = sharded_trial_keys(config, episodes, mesh)
    return with_key_data(program), (keys, place(hp, mesh, None))


def compile_cell(config, episodes: int):
    """``(compiled, args, lower_seconds, compile_seconds)`` of one cell."""
    program, args = cell_program(config, episodes)
    start = time.perf_counter()
    lowered = jax.jit(program).lower(*args)
    lowered_at = time.perf_counter()
    compiled = lowered.compile()
    done = time.perf_counter()
    return compiled, args, lowered_at - start, done - lowered_at


def best_run(compiled, args, repeats: int):
    """Best wall time of ``repeats`` calls, the CPU time of that call (all
    threads of this process), every wall time, and the metrics of the last."""
    times, cpu, out = [], [], None
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    best = int(np.argmin(times))
    metrics = {k: np.asarray(v) for k, v in out[1].arrays().items()}
    return times[best], cpu[best], times, metrics


# --------------------------------------------------------------------------
# Arithmetic floor


KINDS = ("flops", "exp", "log", "sin", "normal", "uniform", "sort")
#: Components whose inputs derive from the trial key alone: under the vmap over
#: scenarios they are computed once per trial, not once per scenario.
PER_TRIAL = ("collect_draws", "folds", "eval_draws")


def op_counts(
    m: int,
    n: int,
    iterations: int,
    grid: int,
    folds: int,
    eval_episodes: int,
    b: int = 2,
    lean: bool = False,
    eval_draws_hoisted: bool = False,
) -> dict[str, dict[str, float]]:
    """Work of one run (one trial, one scenario), by component, from the shapes.

    ``lean=False`` follows r3jax's compiled program: one subsystem, every
    buffer operation over the fixed capacity ``C = L_max M`` (masked slots
    included). The evaluation draws (fixed key: the same numbers at every
    iteration) count once per iteration, or once per run when XLA hoisted
    them out of the iteration loop (``eval_draws_hoisted``, read from the
    optimised HLO by :func:`detect_hoisted_eval_draws`). ``lean=True`` counts only
    the ``L M`` episodes collected so far, and the evaluation draws once.
    :func:`xla_cost_check` compares the IWCV part with XLA's cost analysis.

    An elementwise select, compare, add or multiply counts as one flop, a
    ``[p, q] @ [q, r]`` product as ``2 p q r``. Kinds: ``flops``, ``exp``,
    ``log``, ``sin`` (sqrt and pow are folded into ``exp``), ``normal`` and
    ``uniform`` draws, and ``sort`` comparisons (fold shuffling; not in the
    floor). Components: ``collect`` and ``collect_draws`` (D^L), ``log_w``,
    ``folds`` (stratified fold ids), ``iwcv`` (scores and ``select_nu``),
    ``fit`` (the update and the ESS), ``eval`` and ``eval_draws`` (J).
    """
    k, s = folds, b * b + b + 2  # statistics per episode
    step = 2 * b + 21  # policy mean and noise, clip, dynamics, reward
    quad = 3 * b * b + 2 * b + 3  # a residual sum from the statistics
    names = (
        "collect",
        "collect_draws",
        "log_w",
        "folds",
        "iwcv",
        "fit",
        "eval",
        "eval_draws",
    )
    out = {name: dict.fromkeys(KINDS, 0.0) for name in names}

    def add(component, **work):
        for kind, value in work.items():
            out[component][kind] += value

    for it in range(iterations):
        if it == 0 or not (lean or eval_draws_hoisted):
            add("eval_draws", normal=eval_episodes * n, uniform=2 * eval_episodes)
        c = (it + 1) * m if lean else iterations * m
        # D^L: M recorded episodes, statistics, returns, Eq. (9), log P.
        add("collect_draws", normal=m * n, uniform=2 * m)
        stats = 2 * n * b * b + 2 * n * b + 4 * n + quad + 9
        add("collect", flops=m * (n * step + stats), sin=m * n, log=m + 1, exp=n)
        # log w of every slot toward theta_L.
        add("log_w", flops=c * (quad + 7), log=1)
        # Stratified folds: a lexsort and a searchsorted over the slots.
        add("folds", uniform=c, sort=2 * c * math.log2(c), flops=3 * c)
        # IWCV per nu: log c_d, per-fold weighted sums, K held-out ridge
        # solves, validation log-likelihoods under the own fold's fit, the
        # pooled score.
        per_nu = (
            5 * c
            + 4 * c * k
            + 2 * k * c * s
            + 2 * k * k * s
            + 3 * k * k
            + k * (b**3 + 6 * b * b + 6 * b + 12)
            + 2 * c * k * (b + 1)
            + c * (quad + 8)
            + 8 * c
        )
        add(
            "iwcv",
            flops=grid * per_nu + 2 * grid,
            log=grid * c + c,
            exp=grid * (2 * c + k * k + k),
        )
        # theta_{L+1} on the whole buffer, and the ESS.
        add("fit", flops=c * (2 * s + 17) + b**3 + 6 * b * b, exp=2 * c + 1, log=c)
        # J(theta_L): E evaluation episodes, return accumulated on the fly.
        add("eval", flops=eval_episodes * n * (step + 3), sin=eval_episodes * n)
    return out


def cell_counts(
    config, m: int, lean: bool, eval_draws_hoisted: bool = False
) -> dict[str, dict[str, float]]:
    """Work of one cell (every trial and scenario), by component and kind.

    As computed (``lean=False``): every scenario runs every component except
    the random draws, which depend on the trial key only (``vmap`` leaves
    them unbatched over scenarios). Lean: besides, only the scenarios that
    choose ``nu`` need IWCV.
    """
    parts = op_counts(
        m,
        config.steps,
        config.iterations,
        len(config.nu_grid),
        config.folds,
        config.eval_episodes,
        lean=lean,
        eval_draws_hoisted=eval_draws_hoisted,
    )
    scenarios = len(config.scenarios)
    choosing = sum(name == "R3" for name in config.scenarios)
    weight = {c: 1 if c in PER_TRIAL else scenarios for c in parts}
    if lean:
        weight.update(iwcv=choosing, folds=min(choosing, 1))
    return {
        c: {kind: config.trials * weight[c] * v for kind, v in work.items()}
        for c, work in parts.items()
    }


def total_counts(components: dict[str, dict[str, float]]) -> dict[str, float]:
    return {kind: sum(work[kind] for work in components.values()) for kind in KINDS}


def detect_hoisted_eval_draws(compiled, config) -> bool:
    """Whether XLA moved the evaluation noise out of the iteration loop.

    Looks for the noise array ``[T, E, N, A]`` among the values a ``while``
    loop of the optimised HLO carries (a loop-invariant operand).
    """
    shape = f"[{config.trials},{config.eval_episodes},{config.steps},1]"
    return any(
        " while(" in line and (f"f32{shape}" in line or f"f64{shape}" in line)
        for line in compiled.as_text().splitlines()
    )


def xla_cost_check(config, m: int) -> dict[str, float]:
    """The analytic IWCV count of one iteration against XLA's cost analysis.

    Compiles ``r3jax.core.iwcv.iwcv_scores_from_stats`` alone at the buffer's
    full capacity (float32) and reads ``flops`` and ``transcendentals`` from
    ``compiled.cost_analysis()``; the analytic figures are :func:`op_counts`'
    ``iwcv`` component divided by the iterations, without the fold shuffle.
    """
    from r3jax.core.iwcv import iwcv_scores_from_stats
    from r3jax.core.stats import EpisodeStats

    c, b, g = config.iterations * m, 2, len(config.nu_grid)
    ones = lambda *shape: jnp.ones(shape, jnp.float32)  # noqa: E731
    stats = EpisodeStats(ones(c, b, b), ones(c, b), ones(c), ones(c))
    args = (
        stats,
        ones(c),
        ones(c),
        ones(c),
        ones(c),
        jnp.zeros(c, jnp.int32),
        jnp.linspace(0.0, 1.0, g),
        jnp.ones(c, bool),
    )

    def scores(stats, fit, ret, log_p, log_w, folds, grid, mask):
        return iwcv_scores_from_stats(
            stats,
            fit,
            ret,
            log_p,
            log_w,
            folds,
            grid,
            num_folds=config.folds,
            normalizer=config.normalizer,
            mask=mask,
        )

    cost = jax.jit(scores).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    work = op_counts(
        m, config.steps, config.iterations, g, config.folds, config.eval_episodes
    )["iwcv"]
    per_iteration = {kind: value / config.iterations for kind, value in work.items()}
    return {
        "analytic_flops": per_iteration["flops"],
        "xla_flops": float(cost.get("flops", float("nan"))),
        "analytic_transcendentals": per_iteration["exp"] + per_iteration["log"],
        "xla_transcendentals": float(cost.get("transcendentals", float("nan"))),
    }


def measure_peaks() -> dict[str, float]:
    """float32 throughput of this machine, through JAX: flop/s and ops/s."""

    def best_of(function, args, repeats=5):
        compiled = jax.jit(function).lower(*args).compile()
        jax.block_until_ready(compiled(*args))
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times.append(time.perf_counter() - start)
        return min(times)

    size = 2048
    a = jnp.ones((size, size), jnp.float32) / size
    peaks = {"matmul_flops": 2 * size**3 / best_of(lambda x: x @ x, (a,))}
    # Elementwise maps over cache-resident arrays; the best size counts.
    sizes = (1 << 16, 1 << 18, 1 << 20)
    unary = {
        "exp": lambda v: jnp.exp(-v),
        "log": lambda v: jnp.log(v + 1.0),
        "sin": lambda v: jnp.sin(v + 1.0),
    }
    for name, op in unary.items():
        rates = []
        for length in sizes:
            x = jnp.linspace(0.1, 0.9, length, dtype=jnp.float32)
            rates.append(length / best_of(op, (x,)))
        peaks[f"{name}_per_s"] = max(rates)
    key = jax.random.key(0)
    for name, draw in (("normal", jax.random.normal), ("uniform", jax.random.uniform)):
        rates = []
        for length in sizes:
            sample = lambda k, n=length, draw=draw: draw(k, (n,), jnp.float32)  # noqa: E731
            rates.append(length / best_of(sample, (key,)))
        peaks[f"{name}_per_s"] = max(rates)
    return peaks


def floor_seconds(counts: dict[str, float], peaks: dict[str, float]) -> dict:
    """Seconds each kind of work needs at the measured peaks, and their sum."""
    parts = {
        "flops": counts["flops"] / peaks["matmul_flops"],
        "exp": counts["exp"] / peaks["exp_per_s"],
        "log": counts["log"] / peaks["log_per_s"],
        "sin": counts["sin"] / peaks["sin_per_s"],
        "normal": counts["normal"] / peaks["normal_per_s"],
        "uniform": counts["uniform"] / peaks["uniform_per_s"],
    }
    return {"parts": parts, "total": sum(parts.values())}


# --------------------------------------------------------------------------
# Agreement check


def compare(config, r3jax_out, numpy_out) -> dict:
    """nu choices and returns of the two float64 programs for one cell."""
    nu_a, nu_b = r3jax_out["nu"][..., 0], numpy_out["nu"][..., 0]  # [S, T, L]
    equal = nu_a == nu_b
    # J(theta_l) depends on the choices of iterations < l only.
    agreed_before = np.concatenate(
        [np.ones_like(equal[..., :1]), np.cumprod(equal, axis=-1)[..., :-1]], axis=-1
    ).astype(bool)
    j_a = r3jax_out["expected_return"][..., 0]
    j_b = numpy_out["expected_return"][..., 0]
    j_diff = np.abs(j_a - j_b)[agreed_before]
    iwcv_rel = (
        np.abs(r3jax_out["iwcv"] - numpy_out["iwcv"])
        / np.maximum(np.abs(r3jax_out["iwcv"]), 1e-300)
    )[..., 0, :][agreed_before]
    disagreements = []
    eps = np.finfo(np.float64).eps
    grid = np.asarray(config.nu_grid)
    for s, t, it in zip(*np.nonzero(~equal & agreed_before), strict=True):
        row = {"scenario": config.scenarios[s], "trial": int(t), "iteration": int(it)}
        curves = {"r3jax": r3jax_out["iwcv"], "numpy": numpy_out["iwcv"]}
        for side, scores in curves.items():
            curve = scores[s, t, it, 0]
            other = nu_b if side == "r3jax" else nu_a
            choice = int(np.flatnonzero(grid == other[s, t, it])[0])
            gap = (curve.max() - curve[choice]) / (eps * abs(curve.max()))
            row[f"gap_on_{side}_eps"] = float(gap)
        # The two curves differ by rounding; a choice the other side makes is
        # a tie here if it lies within the tolerance plus that difference.
        a, b = curves["r3jax"][s, t, it, 0], curves["numpy"][s, t, it, 0]
        rounding = np.max(np.abs(a - b)) / (eps * np.max(np.abs(a)))
        row["curve_diff_eps"] = float(rounding)
        row["within_tie_tolerance"] = bool(
            min(row["gap_on_r3jax_eps"], row["gap_on_numpy_eps"])
            <= numpy_r3.TIE_EPS + 2 * rounding
        )
        disagreements.append(row)
    r3 = [i for i, name in enumerate(config.scenarios) if name == "R3"]
    return {
        "nu_equal_fraction": float(equal.mean()),
        "nu_equal_fraction_r3": float(equal[r3].mean()) if r3 else None,
        "sequences_identical": bool(equal.all()),
        "j_max_abs_diff": float(j_diff.max()),
        "j_compared": int(j_diff.size),
        "iwcv_max_rel_diff": float(iwcv_rel.max()),
        "first_disagreements": disagreements[:10],
        "disagreements": len(disagreements),
    }


# --------------------------------------------------------------------------
# Subprocess measurements


def warm_compile(args, cache_dir: Path) -> dict:
    """Lower and compile every cell in a fresh process against ``cache_dir``."""
    command = [
        sys.executable,
        __file__,
        "--compile-only",
        "--cache-dir",
        str(cache_dir),
    ]
    command += ["--quick"] if args.quick else []
    for flag in ("trials", "iterations"):
        if getattr(args, flag) is not None:
            command += [f"--{flag}", str(getattr(args, flag))]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode:
        return {"error": done.stderr[-2000:]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def cli_wall(config_path: Path, out: Path, cache: Path, sets, force: bool) -> dict:
    """Wall time of ``r3jax run`` in a subprocess (imports and plots included)."""
    exe = shutil.which("r3jax")
    command = [exe] if exe else [sys.executable, "-m", "r3jax"]
    command += [
        "run",
        str(config_path),
        "--out",
        str(out),
        "--cache-dir",
        str(cache),
        "--quiet",
    ]
    for item in sets:
        command += ["--set", item]
    command += ["--force"] if force else []
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    result = {"seconds": wall, "returncode": done.returncode}
    if done.returncode:
        result["stderr"] = done.stderr[-2000:]
    return result


# --------------------------------------------------------------------------


def compile_only(args) -> None:
    enable_compilation_cache(args.cache_dir)
    config = load(CONFIG, overrides(args))
    cells = {}
    for m in config.episodes:
        _, _, lower_s, compile_s = compile_cell(config, m)
        cells[f"M{m}"] = {"lower_s": lower_s, "compile_s": compile_s}
    print(json.dumps(cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int)
    parser.add_argument("--iterations", type=int)
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke version: 2 trials, 3 iterations, 20 eval episodes",
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="agreement check: r3jax in float64 against NumPy",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=2,
        help="runs of each compiled program (the best counts)",
    )
    parser.add_argument("--numpy-repeats", type=int, default=2)
    parser.add_argument(
        "--no-cli", action="store_true", help="skip the r3jax run process wall times"
    )
    parser.add_argument(
        "--devices",
        type=int,
        default=1,
        help="shard r3jax's trial axis over this many CPU devices",
    )
    parser.add_argument("--compile-only", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--cache-dir", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.devices > 1:
        # Before JAX's backend starts.
        jax.config.update("jax_num_cpu_devices", args.devices)
    if args.compile_only:
        compile_only(args)
        return

    started = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="r3jax-sweep-"))
    cache = tmp / "cache"
    enable_compilation_cache(str(cache))
    sets = overrides(args)
    config = load(CONFIG, sets)
    cells = [f"M{m}" for m in config.episodes]
    result: dict = {
        "config": {
            "trials": config.trials,
            "episodes": list(config.episodes),
            "iterations": config.iterations,
            "scenarios": list(config.scenarios),
            "nu_grid_size": len(config.nu_grid),
            "folds": config.folds,
            "eval_episodes": config.eval_episodes,
            "normalizer": config.normalizer,
        },
        "machine": {
            "cpus": os.cpu_count(),
            "jax": jax.__version__,
            "devices": len(jax.devices()),
        },
        "cells": {},
    }

    # (a) r3jax, float32 as the runner runs it.
    for m, name in zip(config.episodes, cells, strict=True):
        compiled, call_args, lower_s, compile_s = compile_cell(config, m)
        run_s, cpu_s, runs, _ = best_run(compiled, call_args, max(args.repeats, 2))
        result["cells"][name] = {
            "lower_cold_s": lower_s,
            "compile_cold_s": compile_s,
            "run_s": run_s,
            "run_cpu_s": cpu_s,
            "runs_s": runs,
            "eval_draws_hoisted": detect_hoisted_eval_draws(compiled, config),
        }
        del compiled
    warm = warm_compile(args, cache)
    result["warm_compile_error"] = warm.get("error")
    for name in cells:
        result["cells"][name]["lower_warm_s"] = warm.get(name, {}).get("lower_s")
        result["cells"][name]["compile_warm_s"] = warm.get(name, {}).get("compile_s")

    # (b) NumPy on r3jax's random inputs, replayed in float64.
    numpy_out, r3jax64_out = {}, {}
    for m, name in zip(config.episodes, cells, strict=True):
        with jax.enable_x64(True):
            inputs = numpy_r3.prepare_inputs(config, m)
            _, task_params = make_task(config)
        problem = numpy_r3.Problem.from_config(config, m, task_params)
        times = []
        for _ in range(max(args.numpy_repeats, 1)):
            start = time.perf_counter()
            numpy_out[name] = numpy_r3.run_cell(problem, inputs)
            times.append(time.perf_counter() - start)
        result["cells"][name]["numpy_run_s"] = min(times)
        result["cells"][name]["numpy_runs_s"] = times
        if args.check:
            with jax.enable_x64(True):
                compiled, call_args, _, compile64_s = compile_cell(config, m)
                run64_s, _, _, r3jax64_out[name] = best_run(compiled, call_args, 1)
            result["cells"][name]["r3jax_x64_compile_s"] = compile64_s
            result["cells"][name]["r3jax_x64_run_s"] = run64_s
            result["cells"][name]["check"] = compare(
                config, r3jax64_out[name], numpy_out[name]
            )

    # Arithmetic floor of the float32 run phase.
    peaks = measure_peaks()
    result["peaks"] = peaks
    for m, name in zip(config.episodes, cells, strict=True):
        cell = result["cells"][name]
        for suffix, lean in (("", False), ("_lean", True)):
            components = cell_counts(config, m, lean, cell["eval_draws_hoisted"])
            counts = total_counts(components)
            floor = floor_seconds(counts, peaks)
            cell[f"counts{suffix}"] = counts
            cell[f"floor{suffix}_s"] = floor["total"]
            cell[f"floor{suffix}_parts_s"] = floor["parts"]
            cell[f"floor{suffix}_components_s"] = {
                c: floor_seconds(work, peaks)["total"] for c, work in components.items()
            }
            cell[f"run_over_floor{suffix}"] = cell["run_s"] / floor["total"]
        cell["numpy_over_r3jax"] = cell["numpy_run_s"] / cell["run_s"]
        cell["xla_cost_check_iwcv"] = xla_cost_check(config, m)

    # Whole-sweep process wall times of the command line.
    if not args.no_cli:
        cli_cache = tmp / "cli-cache"
        out = tmp / "run"
        result["cli_cold"] = cli_wall(CONFIG, out, cli_cache, sets, force=False)
        result["cli_warm"] = cli_wall(CONFIG, out, cli_cache, sets, force=True)

    totals = {
        key: sum(result["cells"][name][key] for name in cells)
        for key in (
            "run_s",
            "numpy_run_s",
            "compile_cold_s",
            "lower_cold_s",
            "floor_s",
            "floor_lean_s",
        )
    }
    if all(result["cells"][name]["compile_warm_s"] is not None for name in cells):
        for key in ("compile_warm_s", "lower_warm_s"):
            totals[key] = sum(result["cells"][name][key] for name in cells)
    totals["numpy_over_r3jax"] = totals["numpy_run_s"] / totals["run_s"]
    totals["run_over_floor"] = totals["run_s"] / totals["floor_s"]
    totals["run_over_floor_lean"] = totals["run_s"] / totals["floor_lean_s"]
    result["totals"] = totals
    if args.check:
        checks = [result["cells"][name]["check"] for name in cells]
        result["check"] = {
            "nu_equal_fraction": float(
                np.mean([c["nu_equal_fraction"] for c in checks])
            ),
            "j_max_abs_diff": max(c["j_max_abs_diff"] for c in checks),
            "j_tolerance": J_TOLERANCE,
            "passed": all(c["j_max_abs_diff"] < J_TOLERANCE for c in checks)
            and all(
                d["within_tie_tolerance"]
                for c in checks
                for d in c["first_disagreements"]
            ),
        }
    result["script_seconds"] = time.perf_counter() - started
    shutil.rmtree(tmp, ignore_errors=True)
    print_table(result, cells)
    print(json.dumps(result, default=float))


def print_table(result: dict, cells: list[str]) -> None:
    def fmt(value, unit="s"):
        return "-" if value is None else f"{value:8.4f} {unit}"

    rows = [
        ("r3jax trace+lower, this process", "lower_cold_s"),
        ("r3jax XLA compile, cold cache", "compile_cold_s"),
        ("r3jax trace+lower, 2nd process", "lower_warm_s"),
        ("r3jax XLA compile, warm cache", "compile_warm_s"),
        ("r3jax run (float32, best)", "run_s"),
        ("NumPy run (float64, best)", "numpy_run_s"),
        ("floor of the work r3jax does", "floor_s"),
        ("floor of the work R^3 needs", "floor_lean_s"),
    ]
    print(f"{'':34s}" + "".join(f"{name:>12s}" for name in cells + ["total"]))
    for label, key in rows:
        values = [result["cells"][name].get(key) for name in cells]
        values.append(result["totals"].get(key))
        print(f"{label:34s}" + "".join(f"{fmt(v):>12s}" for v in values))
    for label, key in (
        ("NumPy / r3jax run", "numpy_over_r3jax"),
        ("r3jax run / floor (as computed)", "run_over_floor"),
        ("r3jax run / floor (needed work)", "run_over_floor_lean"),
    ):
        values = [result["cells"][name][key] for name in cells]
        values.append(result["totals"][key])
        print(f"{label:34s}" + "".join(f"{v:11.1f}x" for v in values))
    values = [
        result["cells"][name]["run_cpu_s"] / result["cells"][name]["run_s"]
        for name in cells
    ]
    print(
        f"{'r3jax run: CPU time / wall time':34s}"
        + "".join(f"{v:11.2f}x" for v in values)
    )
    if "r3jax_x64_run_s" in result["cells"][cells[0]]:
        values = [result["cells"][name]["r3jax_x64_run_s"] for name in cells]
        print(
            f"{'r3jax run (float64, one run)':34s}"
            + "".join(f"{fmt(v):>12s}" for v in values)
        )
    for name in ("cli_cold", "cli_warm"):
        if name in result:
            entry = result[name]
            note = "" if entry["returncode"] == 0 else f" (exit {entry['returncode']})"
            print(
                f"r3jax run process wall, {name[4:]:5s}     {entry['seconds']:8.2f} s"
                + note
            )
    peaks = result["peaks"]
    print(
        f"peaks: matmul {peaks['matmul_flops'] / 1e9:.1f} GFLOP/s; exp "
        f"{peaks['exp_per_s'] / 1e9:.2f}, log {peaks['log_per_s'] / 1e9:.2f}, sin "
        f"{peaks['sin_per_s'] / 1e9:.2f} G/s; normal {peaks['normal_per_s'] / 1e6:.0f},"
        f" uniform {peaks['uniform_per_s'] / 1e6:.0f} M/s"
    )
    if "check" in result:
        check = result["check"]
        print(
            f"check (float64): nu equal {check['nu_equal_fraction']:.4f}, max |dJ| "
            f"{check['j_max_abs_diff']:.2e} (tolerance {check['j_tolerance']:.0e}) "
            f"-> {'PASS' if check['passed'] else 'FAIL'}"
        )
        for name in cells:
            for row in result["cells"][name]["check"]["first_disagreements"]:
                print(f"  {name} disagreement: {row}")


if __name__ == "__main__":
    main()
