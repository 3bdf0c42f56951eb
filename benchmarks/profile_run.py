"""Where the run phase of a Fig. 6 cell goes, component by component.

``python benchmarks/profile_run.py [--set KEY=VALUE ...] [--rounds R]
[--cells 5 20]`` (default ``--set trials=200``) builds each cell as the
runner does (R^3's family: NIW, IW, R3 under one ``vmap`` over scenarios,
trials sharded over the runner's devices) and times, besides the whole
``train`` program, each component of one iteration as its own jitted
sub-program on the same shapes, batched the same way (what depends on the
trial key alone, e.g. the episodes' starts and the fold draw, is computed
once per trial, the rest once per scenario and trial):

* ``starts``: the ``M`` collected episodes' initial states and noise (the
  evaluation's come from fixed keys: the loop draws them once per run);
* ``rollout_collect``, ``rollout_eval``, ``rollout_all``: ``rollout_batch``
  over the ``M`` recorded episodes, the ``E`` evaluation episodes (their
  returns accumulated on the fly), and both as the one batch ``update`` runs;
* ``summaries``: ``summarise_dataset`` of ``D^L`` (statistics, returns,
  ``R'``, ``log P``);
* ``append``: the batch written into the buffer (its input donated, as the
  scan's carry is updated in place);
* ``improve``: the whole improver, and its parts ``folds`` (the stratified
  fold draw and each fold's slots), ``prepare`` (``log w`` and
  ``best_episodes``' selection),
  ``iwcv`` (the curve over the ``nu`` grid) and ``refit`` (the fit and the
  ESS at the chosen ``nu``);
* ``update``: one whole iteration (``Loop.update``).

Each figure is the median over ``R`` rounds (default 5) in which every
sub-program runs once, in an order that flips every round, so that a change of
the machine's load hits them alike; per-iteration seconds are multiplied by
the iterations. Beside each: XLA's ``cost_analysis`` (flops,
transcendentals, bytes) and the floor of the matching ``floor.py``
components (lean and as computed), at this machine's peaks measured in the
same process. Prints a table per cell and, as its last line, one JSON object.
"""

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import r3jax  # noqa: E402

r3jax.configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import floor  # noqa: E402
from benchmarks.runner_cell import r3_static  # noqa: E402
from benchmarks.timing import ROOT, median  # noqa: E402
from r3jax.core.iwcv import select_nu_and_rho  # noqa: E402
from r3jax.core.stats import trajectory_log_likelihood  # noqa: E402
from r3jax.learn import base, r3, subsystem  # noqa: E402
from r3jax.learn.buffer import append  # noqa: E402
from r3jax.learn.loop import make_loop, summarise_dataset  # noqa: E402
from r3jax.learn.rollout import episode_start, rollout_batch  # noqa: E402
from r3jax.runner import cells, parallel  # noqa: E402
from r3jax.runner.config import load  # noqa: E402
from r3jax.runner.kind import lookup  # noqa: E402
from r3jax.runner.kinds.iterated.program import (  # noqa: E402
    family_loop,
    grouped,
    scenario_hyperparams,
)

CONFIG = ROOT / "configs" / "fig6.yaml"

#: The floor.py components each sub-program computes.
FLOOR_PARTS = {
    "starts": ("collect_draws",),
    "rollout_collect": ("collect",),
    "rollout_eval": ("eval",),
    "rollout_all": ("collect", "eval"),
    "summaries": (),
    "append": (),
    "folds": ("folds",),
    "prepare": ("log_w",),
    "iwcv": ("iwcv",),
    "refit": ("fit",),
    "improve": ("folds", "log_w", "iwcv", "fit"),
    "update": ("collect_draws", "collect", "eval", "folds", "log_w", "iwcv", "fit"),
}


def over_cell(f, spec: str):
    """``f`` batched as the runner batches ``train``: trials inside, scenarios
    outside. ``spec`` has a letter per argument: ``t`` for ``[T, ...]``
    (trial-only: shared by the scenarios), ``s`` for ``[S, ...]`` (the
    hyper-parameters: shared by the trials), ``b`` for ``[S, T, ...]``."""
    inner = tuple(None if c == "s" else 0 for c in spec)
    outer = tuple(None if c == "t" else 0 for c in spec)
    return jax.vmap(jax.vmap(f, inner), outer)


def components(config, task, m: int, state, hp):
    """``{name: (function, args, donate)}``: the sub-programs of one iteration,
    at ``state`` (``[S, T, ...]``, the runner's chunked layout) halfway through
    a run."""
    static = r3_static(config, task, m)
    n, e, features = static.steps, static.eval_episodes, static.features
    # The same for every scenario (common random numbers): trial-only.
    key, eval_key = state.key[0], state.eval_key[0]
    policy, buffer, slot = state.policy, state.buffer, int(state.iteration[0, 0])

    def split_keys(key):
        _, key_collect, key_improve = jax.random.split(key, 3)
        return key_collect, key_improve

    key_collect, key_improve = jax.jit(jax.vmap(split_keys))(key)

    def starts(key, hp, count=m):
        keys = jax.random.split(key, count)
        return jax.vmap(episode_start, (0, None, None, None, None))(
            keys, task, hp.task_params, n, hp.init_sigma.dtype
        )

    def rollouts(first, noise, policy, hp, recorded=m):
        return rollout_batch(
            first, noise, task, hp.task_params, policy, features, recorded, hp.gamma
        )

    batched_starts = over_cell(starts, "ts")
    collect_first = jax.jit(batched_starts)(key_collect, hp)
    eval_first = jax.jit(over_cell(partial(starts, count=e), "ts"))(eval_key, hp)
    both_first = jax.tree.map(
        lambda a, b: jnp.concatenate([a, b], axis=2), collect_first, eval_first
    )
    rollout = over_cell(rollouts, "bbbs")
    collected, _ = jax.jit(rollout)(*both_first, policy, hp)
    rollout_eval = over_cell(partial(rollouts, recorded=0), "bbbs")

    def summaries(collected, policy, hp):
        batch = summarise_dataset(collected, policy, features, hp.gamma)
        return batch._replace(dataset_id=jnp.full(m, slot, jnp.int32))

    summarise = over_cell(summaries, "bbs")
    batch = jax.jit(summarise)(collected, policy, hp)

    def append_part(buffer, batch):
        return append(buffer, batch, slot * m)

    improver = r3.r3_improver(static)

    def improve(key_improve, buffer, policy, hp):
        return improver.improve(key_improve, buffer, policy, (), hp)[0]

    def folds(key_improve, buffer):
        return subsystem.buffer_folds(key_improve, buffer, static)

    trial_buffer = jax.tree.map(lambda x: x[0], buffer)
    fold_ids, fold_order = jax.jit(jax.vmap(folds))(key_improve, trial_buffer)

    def prepare(buffer, policy, hp):
        use = jnp.where(hp.reuse, buffer.mask, r3.newest_dataset(buffer))

        def one(k, sigma, stats, em_weights, log_p):
            log_w = trajectory_log_likelihood(stats, k, sigma) - log_p
            return log_w, r3.best_episodes(em_weights, use, hp.best_n)

        subs = base.per_subsystem(
            (buffer.stats, buffer.em_weights, buffer.log_p_behaviour)
        )
        return jax.vmap(one)(policy.k, policy.sigma, *subs)

    log_w, use = jax.jit(over_cell(prepare, "bbs"))(buffer, policy, hp)
    per_sub = jax.vmap(jax.vmap(base.per_subsystem))(
        (buffer.stats, buffer.returns, buffer.em_weights, buffer.log_p_behaviour)
    )
    # R^3-age's exponents depend on the mask and the ids alone: trial-only.
    ages = jax.vmap(r3.dataset_ages)(jax.tree.map(lambda x: x[0], buffer))

    def iwcv(fold_ids, fold_order, ages, stats, returns, em, log_p, log_w, use, hp):
        def one(stats, returns, em, log_p, log_w, use):
            data = r3.SubsystemData(
                stats, returns, em, log_p, log_w, use, fold_ids, ages, fold_order
            )
            candidates = r3.dataset_flattening(
                hp.nu_grid[:, None, None], hp.age_decay_grid[None, :, None], ages
            )
            g, r, c = candidates.shape
            scores = r3.iwcv_curve(
                static, data, candidates.reshape(g * r, c), hp.sigma_floor
            ).reshape(g, r)
            return select_nu_and_rho(scores, hp.nu_grid, hp.age_decay_grid)[0], scores

        return jax.vmap(one)(stats, returns, em, log_p, log_w, use)

    def refit(fold_ids, ages, stats, returns, em, log_p, log_w, use, nu0, hp):
        def one(stats, returns, em, log_p, log_w, use, nu0):
            data = r3.SubsystemData(
                stats, returns, em, log_p, log_w, use, fold_ids, ages
            )
            nu = r3.dataset_flattening(nu0, hp.age_decay, ages)
            return r3.refit(data, nu, hp.sigma_floor)

        return jax.vmap(one)(stats, returns, em, log_p, log_w, use, nu0)

    sub_args = (*per_sub, log_w, use)
    nu0 = jnp.zeros(use.shape[:-1], log_w.dtype)
    loop = r3.make_r3(static)
    return {
        "starts": (batched_starts, (key_collect, hp), ()),
        "rollout_collect": (rollout, (*collect_first, policy, hp), ()),
        "rollout_eval": (rollout_eval, (*eval_first, policy, hp), ()),
        "rollout_all": (rollout, (*both_first, policy, hp), ()),
        "summaries": (summarise, (collected, policy, hp), ()),
        "append": (over_cell(append_part, "bb"), (buffer, batch), (0,)),
        "folds": (jax.vmap(folds), (key_improve, trial_buffer), ()),
        "prepare": (over_cell(prepare, "bbs"), (buffer, policy, hp), ()),
        "iwcv": (
            over_cell(iwcv, "tttbbbbbbs"),
            (fold_ids, fold_order, ages, *sub_args, hp),
            (),
        ),
        "refit": (
            over_cell(refit, "ttbbbbbbbs"),
            (fold_ids, ages, *sub_args, nu0, hp),
            (),
        ),
        "improve": (over_cell(improve, "tbbs"), (key_improve, buffer, policy, hp), ()),
        "update": (over_cell(loop.update, "bs"), (state, hp), ()),
    }


def profile_cell(config, task, m: int, mesh, rounds: int, peaks: dict) -> dict:
    family, chosen = grouped(config)[0]
    static = family.static_config(config, task, m)
    loop = make_loop(static, family.improver(config, static))
    points = cells.make_points(lookup(config.kind), config, task, str(CONFIG))
    hp = parallel.place(
        scenario_hyperparams(
            points[0].config, task, points[0].task_params, family, chosen
        ),
        mesh,
        None,
    )
    keys = cells.sharded_trial_keys(config, m, mesh)
    by_trial = parallel.trial_sharding(mesh, axis=1)
    # The whole run as the runner builds it (R^3's improver in turn, so that
    # NIW and IW skip IWCV); the components below run every scenario side by
    # side, IWCV included.
    select_nu = np.asarray(hp.select_nu)
    train = cells.with_key_data(family_loop(config, static, family, select_nu).train)
    init = jax.jit(
        cells.with_key_data(jax.vmap(jax.vmap(loop.init, (0, None)), (None, 0))),
        out_shardings=by_trial,
    )
    half = config.iterations // 2
    run_half = jax.jit(
        jax.vmap(jax.vmap(lambda s, h: loop.run(s, h, half), (0, None)), (0, 0)),
        out_shardings=by_trial,
    )
    state, _ = run_half(init(keys, hp), hp)
    programs = components(config, task, m, state, hp)
    # A call that does nothing: the dispatch cost every sub-program pays once
    # per call and the iterations of one program do not.
    nothing = jax.device_put(jnp.zeros(state.iteration.shape), by_trial)
    programs = {
        "train": (train, (keys, hp), ()),
        **programs,
        "dispatch": (lambda x: x + 1, (nothing,), ()),
    }
    compiled, cost = {}, {}
    for name, (function, args, donate) in programs.items():
        lowered = jax.jit(function, donate_argnums=donate).lower(*args)
        compiled[name] = lowered.compile()
        analysis = compiled[name].cost_analysis()
        analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
        text = compiled[name].as_text()
        cost[name] = {
            key: float(analysis.get(key, float("nan")))
            for key in ("flops", "transcendentals", "bytes accessed")
        }
        cost[name]["fusions"] = text.count(" fusion(")
        cost[name]["sorts"] = text.count(" sort(")
        cost[name]["f64"] = text.count("f64[")

    def call(name):
        function, args, donate = programs[name]
        if donate:  # a fresh copy to donate
            args = (jax.tree.map(jnp.copy, args[0]), *args[1:])
            jax.block_until_ready(args)
        start = time.perf_counter()
        jax.block_until_ready(compiled[name](*args))
        return time.perf_counter() - start

    for name in programs:
        call(name)
    times = {name: [] for name in programs}
    order = list(programs)
    for round_ in range(rounds):
        for name in order if round_ % 2 == 0 else order[::-1]:
            times[name].append(call(name))
    iterations = config.iterations
    floors_lean = floor.cell_counts(config, m, lean=True)
    floors_full = floor.cell_counts(config, m, lean=False)
    out = {}
    dispatch = median(times["dispatch"])
    for name in programs:
        once = name in ("train", "dispatch")
        net = max(median(times[name]) - (0 if once else dispatch), 0.0)
        per_run = net * (1 if once else iterations)
        parts = FLOOR_PARTS.get(name, () if name == "dispatch" else tuple(floors_lean))

        def floor_of(counts, parts=parts):
            picked = {part: counts[part] for part in parts}
            if not picked:
                return 0.0
            return floor.floor_seconds(floor.total_counts(picked), peaks)["total"]

        out[name] = {
            "seconds_per_run": per_run,
            "rounds_s": times[name],
            "floor_lean_s": floor_of(floors_lean),
            "floor_as_computed_s": floor_of(floors_full),
            **cost[name],
        }
    return out


def print_cell(name: str, cell: dict, iterations: int) -> None:
    train = cell["train"]["seconds_per_run"]
    print(f"{name}: train {train:.3f} s per run ({iterations} iterations)")
    header = (
        f"  {'component':16s}{'s/run':>8s}{'share':>7s}{'floor':>8s}{'x floor':>8s}"
        f"{'GFLOP':>8s}{'Gtrans':>8s}{'GB':>7s}{'fus':>5s}{'sort':>5s}"
    )
    print(header)
    for part, row in cell.items():
        s = row["seconds_per_run"]
        lean = row["floor_lean_s"]
        scale = 1 if part == "train" else iterations
        print(
            f"  {part:16s}{s:8.3f}{s / train:7.0%}{lean:8.3f}"
            f"{(s / lean if lean else float('nan')):8.1f}"
            f"{row['flops'] * scale / 1e9:8.2f}"
            f"{row['transcendentals'] * scale / 1e9:8.3f}"
            f"{row['bytes accessed'] * scale / 1e9:7.2f}"
            f"{row['fusions']:5d}{row['sorts']:5d}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", action="append", default=None, metavar="KEY=VALUE")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--cells", type=int, nargs="+", default=None)
    args = parser.parse_args()
    sets = tuple(args.set) if args.set is not None else ("trials=200",)
    config = load(CONFIG, sets)
    parallel.request_devices(config.devices, 1, config.trials)
    task, _ = cells.make_task(config, str(CONFIG))
    mesh = parallel.trial_mesh(config.devices)
    peaks = floor.measure_peaks()
    result = {"sets": list(sets), "devices": int(mesh.devices.size), "cells": {}}
    for m in args.cells or config.episodes:
        cell = profile_cell(config, task, m, mesh, args.rounds, peaks)
        result["cells"][f"M{m}"] = cell
        print_cell(f"M{m}", cell, config.iterations)
    result["peaks"] = peaks
    print(json.dumps(result))


if __name__ == "__main__":
    main()
