"""The arithmetic floor of an iterated plate cell's run phase (Fig. 6).

The work of one cell is counted analytically from its shapes
(:func:`op_counts`: floating-point operations, transcendentals and random
draws, by component), priced at this machine's measured float32 peaks
(:func:`measure_peaks`: a 2048^2 matmul's FLOP/s; exp, log, sin and
``jax.random.normal``/``uniform`` throughput on cache-resident arrays) and
added up (:func:`floor_seconds`). Two counts:

* *lean*: the work R^3 needs: the ``L M`` episodes collected so far (a
  growing buffer), IWCV only in the scenarios that choose ``nu``, the
  evaluation draws once per run. This is the floor ``plate_sweep.py``
  reports the run phase against; it does not depend on how r3jax computes.
  Each sine of the plate's dynamics is priced at ``jnp.sin``'s throughput.
  r3jax computes it by a polynomial valid on the clipped plate angle
  (``r3jax.tasks.plate.plate_sine``), faster than ``jnp.sin`` (about 12x in
  :func:`measure_peaks`, about 2x inside the rollout's step), so the lean
  floor is also given with the sine priced at that polynomial's measured
  throughput (``lean_plate_sine``): the harder floor, for the same work.
* *as computed*: what r3jax's program does today: every buffer operation over
  the fixed capacity ``L_max M`` (masked slots included), IWCV in every
  scenario.

:func:`xla_cost_check` compares the IWCV count with XLA's own cost analysis.

``python benchmarks/floor.py [--set KEY=VALUE ...]`` prints the floors of
every cell of ``configs/fig6.yaml`` and, as its last line, one JSON object
(``--peaks-only``: the peaks alone).
"""

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import r3jax  # noqa: E402
from benchmarks.timing import ROOT, call_times  # noqa: E402
from r3jax.runner.config import load  # noqa: E402
from r3jax.tasks.plate import plate_sine  # noqa: E402

CONFIG = ROOT / "configs" / "fig6.yaml"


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
) -> dict[str, dict[str, float]]:
    """Work of one run (one trial, one scenario), by component, from the shapes.

    ``lean=False`` follows r3jax's compiled program: one subsystem, every
    buffer operation over the fixed capacity ``C = L_max M`` (masked slots
    included). The evaluation draws (fixed key: the same numbers at every
    iteration) count once per run, as the loop draws them before its scan.
    ``lean=True`` counts only the ``L M`` episodes collected so far.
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
        if it == 0:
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


def cell_counts(config, m: int, lean: bool) -> dict[str, dict[str, float]]:
    """Work of one cell (every trial and scenario), by component and kind.

    Every scenario runs every component except the random draws, which
    depend on the trial key only (``vmap`` leaves them unbatched over
    scenarios), and the folds, which only the scenarios that choose ``nu``
    draw. Lean: besides, only those scenarios need IWCV (as computed, the
    improver's ``lax.map`` over scenarios skips it for the others too, but
    a ``vmap`` over them would not).
    """
    parts = op_counts(
        m,
        config.steps,
        config.iterations,
        len(config.nu_grid),
        config.folds,
        config.eval_episodes,
        lean=lean,
    )
    scenarios = len(config.scenarios)
    choosing = sum(name == "R3" for name in config.scenarios)
    weight = {c: 1 if c in PER_TRIAL else scenarios for c in parts}
    weight.update(folds=min(choosing, 1))
    if lean:
        weight.update(iwcv=choosing)
    return {
        c: {kind: config.trials * weight[c] * v for kind, v in work.items()}
        for c, work in parts.items()
    }


def total_counts(components: dict[str, dict[str, float]]) -> dict[str, float]:
    return {kind: sum(work[kind] for work in components.values()) for kind in KINDS}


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


def measure_peaks(repeats: int = 5) -> dict[str, float]:
    """float32 throughput of this machine through JAX (one device): flop/s and
    ops/s (the best of ``repeats`` calls of each compiled microbenchmark)."""

    def best_of(function, args):
        compiled = jax.jit(function).lower(*args).compile()
        jax.block_until_ready(compiled(*args))
        return min(call_times(lambda: jax.block_until_ready(compiled(*args)), repeats))

    size = 2048
    a = jnp.ones((size, size), jnp.float32) / size
    peaks = {"matmul_flops": 2 * size**3 / best_of(lambda x: x @ x, (a,))}
    # Elementwise maps over cache-resident arrays; the best size counts.
    sizes = (1 << 16, 1 << 18, 1 << 20)
    unary = {
        "exp": lambda v: jnp.exp(-v),
        "log": lambda v: jnp.log(v + 1.0),
        "sin": lambda v: jnp.sin(v + 1.0),
        # The plate's own sine of its clipped angle (|a| <= pi/4).
        "plate_sine": lambda v: plate_sine(v - 0.5, jnp.pi / 4),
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


#: How a floor prices each sine of the plate's dynamics: at ``jnp.sin``'s
#: throughput (the work, however it is computed), or at that of the
#: polynomial r3jax evaluates on the clipped angle (``plate_sine``).
SINE_PEAKS = {"jnp.sin": "sin_per_s", "plate_sine": "plate_sine_per_s"}


def floor_seconds(
    counts: dict[str, float], peaks: dict[str, float], sine: str = "jnp.sin"
) -> dict:
    """Seconds each kind of work needs at the measured peaks, and their sum
    (``sine``: a key of :data:`SINE_PEAKS`)."""
    parts = {
        "flops": counts["flops"] / peaks["matmul_flops"],
        "exp": counts["exp"] / peaks["exp_per_s"],
        "log": counts["log"] / peaks["log_per_s"],
        "sin": counts["sin"] / peaks[SINE_PEAKS[sine]],
        "normal": counts["normal"] / peaks["normal_per_s"],
        "uniform": counts["uniform"] / peaks["uniform_per_s"],
    }
    return {"parts": parts, "total": sum(parts.values())}


def sweep_floor(
    config, peaks: dict[str, float], lean: bool, sine: str = "jnp.sin"
) -> dict:
    """Floor seconds of every cell of ``config``, by cell and in all."""
    cells = {}
    for m in config.episodes:
        counts = total_counts(cell_counts(config, m, lean))
        cells[f"M{m}"] = floor_seconds(counts, peaks, sine)["total"]
    return {"cells": cells, "total": sum(cells.values())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--peaks-only", action="store_true", help="print the peaks' JSON alone"
    )
    args = parser.parse_args()
    r3jax.configure_cpu()
    config = load(CONFIG, tuple(args.set))
    peaks = measure_peaks()
    if args.peaks_only:
        print(json.dumps(peaks))
        return
    result = {
        "peaks": peaks,
        "lean": sweep_floor(config, peaks, lean=True),
        "lean_plate_sine": sweep_floor(config, peaks, lean=True, sine="plate_sine"),
        "as_computed": sweep_floor(config, peaks, lean=False),
        "xla_cost_check_iwcv": {
            f"M{m}": xla_cost_check(config, m) for m in config.episodes
        },
    }
    for name in ("lean", "lean_plate_sine", "as_computed"):
        cells = "  ".join(f"{c} {s:.4f} s" for c, s in result[name]["cells"].items())
        print(f"floor ({name}): {cells}  total {result[name]['total']:.4f} s")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
