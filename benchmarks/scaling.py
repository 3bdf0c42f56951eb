"""How the run time of r3jax's plate R^3 program scales with the sweep's sizes.

``python benchmarks/scaling.py [--eval-episodes E] [--repeats R] [--quick]``
times the Fig. 6 program of one cell (``vmap`` over the NIW/IW/R3 scenarios
of ``vmap`` over trials of ``make_r3(...).train``, float32, R^3's family as
``kind: iterated`` builds it, on one device) while one size varies and the
others stay at the Fig. 6 defaults (20 trials, 30 iterations, an 11-point nu
grid, M = 5, K = 5, N = 20):

* trials T in {1, 4, 16, 64, 256};
* iterations L in {5, 10, 20, 40} (the buffer capacity ``L M`` grows too);
* nu-grid size G in {2, 6, 11, 21} (``linspace(0, 1, G)``);
* episodes per iteration M in {5, 10, 20, 40}.

Every point is compiled once (``jax.jit(...).lower(...).compile()``), run
once to warm up, then run ``--repeats`` more times; the best of those is its
run time. The evaluation of ``J(theta_L)`` uses ``--eval-episodes`` episodes
(default 300, as configured; the script takes about three minutes on two
cores), reported with the results. Writes ``benchmarks/scaling_trials.png``,
``scaling_iterations.png``, ``scaling_nu_grid.png`` and ``scaling_M.png``
(log-log, with the least-squares slope of log time on log size in the legend),
prints a table and, as the last line, one JSON object.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import r3jax  # noqa: E402

# The CPU settings of ``r3jax run``, before JAX starts its backend (importing
# r3jax sets none of them).
r3jax.configure_cpu()

import jax  # noqa: E402
import matplotlib  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.runner_cell import r3_hyperparams, r3_static  # noqa: E402
from r3jax.learn.r3 import make_r3  # noqa: E402
from r3jax.runner.cells import make_task, trial_keys  # noqa: E402
from r3jax.runner.config import load  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
CONFIG = HERE.parent / "configs" / "fig6.yaml"
DEFAULTS = {"trials": 20, "iterations": 30, "nu_grid": 11, "M": 5}
SWEEPS = {
    "trials": (1, 4, 16, 64, 256),
    "iterations": (5, 10, 20, 40),
    "nu_grid": (2, 6, 11, 21),
    "M": (5, 10, 20, 40),
}
QUICK_SWEEPS = {
    "trials": (1, 4),
    "iterations": (2, 4),
    "nu_grid": (2, 3),
    "M": (5, 10),
}


def time_point(point: dict, eval_episodes: int, repeats: int) -> dict:
    """Compile and time the program at ``point`` (trials, iterations, nu_grid, M)."""
    grid = np.linspace(0.0, 1.0, point["nu_grid"]).round(6).tolist()
    config = load(
        CONFIG,
        (
            f"trials={point['trials']}",
            f"iterations={point['iterations']}",
            f"nu_grid={grid}",
            f"episodes=[{point['M']}]",
            f"eval_episodes={eval_episodes}",
        ),
    )
    task, task_params = make_task(config)
    r3 = make_r3(r3_static(config, task, point["M"]))
    program = jax.vmap(jax.vmap(r3.train, (0, None)), (None, 0))
    args = (trial_keys(config, point["M"]), r3_hyperparams(config, task, task_params))
    start = time.perf_counter()
    compiled = jax.jit(program).lower(*args).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    return {"compile_s": compile_s, "run_s": min(runs), "runs_s": runs}


def slope(xs, ys) -> float:
    """Least-squares slope of ``log y`` on ``log x``."""
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


def plot(name, xs, ys, fitted: float, eval_episodes: int, defaults, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.loglog(xs, ys, "o-", label=f"r3jax run (slope {fitted:.2f})")
    coef = np.polyfit(np.log(xs), np.log(ys), 1)
    grid = np.geomspace(min(xs), max(xs), 50)
    ax.loglog(
        grid,
        np.exp(np.polyval(coef, np.log(grid))),
        "--",
        color="grey",
        label="log-log least-squares fit",
    )
    ax.set_xlabel(
        {
            "trials": "trials T",
            "iterations": "iterations L",
            "nu_grid": "nu-grid size G",
            "M": "episodes per iteration M",
        }[name]
    )
    ax.set_ylabel("run time [s] (compiled, warm)")
    ax.set_xticks(xs)
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    others = ", ".join(f"{k} = {v}" for k, v in defaults.items() if k != name)
    ax.set_title(
        f"plate R^3, 3 scenarios; {others};\nE = {eval_episodes} eval episodes",
        fontsize=8,
    )
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = out / f"scaling_{name}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--eval-episodes", type=int, default=300)
    parser.add_argument(
        "--repeats",
        type=int,
        default=2,
        help="timed runs per point after the warm-up run",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="tiny smoke version (PNGs go to a temporary folder)",
    )
    parser.add_argument(
        "--out-dir", type=Path, help="where the PNGs go (default: benchmarks/)"
    )
    args = parser.parse_args()
    out = args.out_dir or (
        Path(tempfile.mkdtemp(prefix="r3jax-scaling-")) if args.quick else HERE
    )
    out.mkdir(parents=True, exist_ok=True)
    sweeps = QUICK_SWEEPS if args.quick else SWEEPS
    defaults = dict(DEFAULTS, iterations=3) if args.quick else DEFAULTS
    started = time.perf_counter()
    measured: dict[tuple, dict] = {}
    result = {
        "eval_episodes": args.eval_episodes,
        "defaults": defaults,
        "machine": {"cpus": os.cpu_count(), "jax": jax.__version__},
        "sweeps": {},
    }
    print(f"{'sweep':>10s} {'value':>6s} {'compile [s]':>12s} {'run [s]':>10s}")
    for name, values in sweeps.items():
        rows = []
        for value in values:
            point = dict(defaults, **{name: value})
            key = tuple(sorted(point.items()))
            if key not in measured:
                measured[key] = time_point(point, args.eval_episodes, args.repeats)
            row = dict(value=value, **measured[key])
            rows.append(row)
            print(
                f"{name:>10s} {value:6d} {row['compile_s']:12.2f} {row['run_s']:10.4f}",
                flush=True,
            )
        xs = [row["value"] for row in rows]
        ys = [row["run_s"] for row in rows]
        fitted = slope(xs, ys)
        png = plot(name, xs, ys, fitted, args.eval_episodes, defaults, out)
        result["sweeps"][name] = {
            "points": rows,
            "slope": fitted,
            "slope_last3": slope(xs[-3:], ys[-3:]),
            "png": str(png),
        }
        print(
            f"{name:>10s} slope {fitted:.2f} (last three points "
            f"{result['sweeps'][name]['slope_last3']:.2f}) -> {png.name}"
        )
    result["script_seconds"] = time.perf_counter() - started
    print(json.dumps(result))


if __name__ == "__main__":
    main()
