"""``kind: iterated``'s cell programs: one per learner family present.

Every scenario of a trial shares the trial's key, so it starts from the same
initial policy and sees the same initial states and noise; so does every
sweep point. A cell runs one program per family
(:mod:`r3jax.learn.family`), each vmapped over its scenarios, and a family
runs once per distinct setting of what it reads (a learning-rate sweep runs
R^3 once).

Per cell the arrays are ``[P, S, T, L, ...]`` (sweep points, scenarios,
trials, iterations; no ``P`` axis without a sweep): the loop's
:class:`r3jax.learn.loop.Metrics`, flattened (``expected_return: [..., A]``,
``k``, ``sigma``, ``eval_steps``, ...) with each family's ``info`` fields
(NaN where a scenario's family has no such field, :func:`merge_scenarios`),
and ``final_k``, ``final_sigma`` (``[P, S, T, A, ...]``), the policy after
the last update.

Progress: after each compiled chunk (``chunk: n``; unchunked, after the
whole run) a family reports the mean ``J`` of each of its scenarios at the
chunk's last iteration (with a sweep, each scenario's best point) and the
time its chunks still need, at the run time per iteration of its chunks so
far (compile time excluded); and hands the chunk's rows
(:func:`r3jax.runner.kinds.iterated.report.metric_rows`) to
``metrics.jsonl`` (:mod:`r3jax.runner.metrics`).
"""

from typing import Any, NamedTuple

import jax
import numpy as np

from r3jax.learn.family import Family
from r3jax.learn.loop import make_scenario_loop
from r3jax.runner import metrics
from r3jax.runner.cells import (
    Cell,
    CellResult,
    cell_name,
    over_points,
    sharded_trial_keys,
    shared_across_points,
    stack,
    with_key_data,
)
from r3jax.runner.kinds.iterated.config import scenarios
from r3jax.runner.kinds.iterated.report import metric_rows
from r3jax.runner.parallel import place, to_host, trial_sharding


def grouped(config) -> list[tuple[Family, tuple]]:
    """The families present and each one's scenarios, in order of first
    appearance (scenarios keep the config's order within a family)."""
    groups: dict[int, tuple[Family, list]] = {}
    for member, scenario in scenarios(config):
        groups.setdefault(id(member), (member, []))[1].append(scenario)
    return [(member, tuple(names)) for member, names in groups.values()]


def scenario_hyperparams(config, task, task_params, member: Family, chosen) -> Any:
    """The hyper-parameters of one family's scenarios ``chosen``, stacked
    along a leading axis."""
    return stack([member.hyperparams(config, task, task_params, s) for s in chosen])


def family_loop(config, static, member: Family, select_nu):
    """One family's program over its scenarios; ``select_nu [S]`` says which
    choose ``nu`` by IWCV.

    When some do and some fix it (R^3 beside NIW and IW), the improver runs
    scenario by scenario, so that only those that choose compute IWCV
    (:func:`r3jax.learn.loop.make_scenario_loop`); the others' ``iwcv``
    metrics are NaN. Otherwise every scenario computes the same work, and
    they run side by side.
    """
    select = np.asarray(select_nu, bool)
    return make_scenario_loop(
        static,
        member.improver(config, static),
        improve_in_turn=bool(select.any() and not select.all()),
    )


def distinct_points(per_point: list) -> tuple[list, np.ndarray]:
    """The distinct pytrees of ``per_point`` and, for each point, its index
    among them: a family runs once per setting it reads (a learning-rate sweep
    leaves R^3's hyper-parameters alone, so R^3 runs once, not once per rate)."""
    seen: dict[tuple, int] = {}
    unique, inverse = [], []
    for tree in per_point:
        leaves = [np.asarray(leaf) for leaf in jax.tree.leaves(tree)]
        key = tuple((leaf.shape, leaf.dtype.str, leaf.tobytes()) for leaf in leaves)
        if key not in seen:
            seen[key] = len(unique)
            unique.append(tree)
        inverse.append(seen[key])
    return unique, np.asarray(inverse)


def run_cell(config, task, cell: Cell) -> CellResult:
    """One cell: a program per learner family, under the same trial keys."""
    points, episodes = cell.points, cell.episodes
    swept = bool(config.sweep)
    scenario_axis = 1 if swept else 0
    keys = sharded_trial_keys(config, episodes, cell.mesh)
    present = grouped(config)
    parts, compile_s, run_s = {}, 0.0, 0.0
    for member, chosen in present:
        names = tuple(scenario.name for scenario in chosen)
        per_point = [
            scenario_hyperparams(p.config, task, p.task_params, member, chosen)
            for p in points
        ]
        unique, inverse = distinct_points(per_point)
        # Which scenarios choose nu by IWCV (at any point of a sweep).
        # (A family whose hyper-parameters have no select_nu fixes it.)
        select_nu = np.any(
            [
                np.asarray(getattr(t, "select_nu", np.zeros(len(chosen), bool)))
                for t in unique
            ],
            axis=0,
        )
        hp, hp_axes = shared_across_points(stack(unique)) if swept else (unique[0], 0)
        hp = place(hp, cell.mesh, None)
        name = f"{config.experiment} {cell_name(episodes)}" + (
            f" {member.name}" if len(present) > 1 else ""
        )
        label = (
            f"{name} ({len(unique)} point(s) x {len(names)} scenarios x "
            f"{config.trials} trials x {config.iterations} iterations)"
        )
        static = member.static_config(config, task, episodes)
        program = _Program(
            family_loop(config, static, member, select_nu),
            hp,
            hp_axes,
            len(unique),
            keys,
            label,
            cell.identity(config, f"train {member.name}"),
            name,
            episodes,
            names,
            inverse,
        )
        arrays, c_s, r_s = _run_family(config, program, swept, cell)
        if swept:
            arrays = {key: value[inverse] for key, value in arrays.items()}
        for s, scenario in enumerate(names):
            parts[scenario] = {
                key: np.take(value, s, axis=scenario_axis)
                for key, value in arrays.items()
            }
        compile_s, run_s = compile_s + c_s, run_s + r_s
    order = [scenario.name for _, scenario in scenarios(config)]
    return CellResult(merge_scenarios(order, parts, scenario_axis), compile_s, run_s)


def merge_scenarios(scenarios, parts: dict, axis: int) -> dict[str, np.ndarray]:
    """Stack each scenario's arrays along ``axis``, in the config's order.

    Families report different fields (PGPE's ``tau``, R^3-age's ``rho``) and
    R3-basis more features: a scenario lacking a field gets NaN (-1 for
    integers, False for booleans), and shorter axes are padded the same way,
    so every array keeps one scenario axis.
    """
    fields = dict.fromkeys(key for arrays in parts.values() for key in arrays)
    out = {}
    for key in fields:
        per_scenario = [parts[name].get(key) for name in scenarios]
        present = [a for a in per_scenario if a is not None]
        shape = np.max([a.shape for a in present], axis=0)
        dtype = np.result_type(*present)
        if dtype.kind == "b":
            fill = False
        elif dtype.kind in "iu":
            fill = -1
        else:
            fill, dtype = np.nan, np.result_type(dtype, np.float32)
        padded = []
        for a in per_scenario:
            full = np.full(shape, fill, dtype)
            if a is not None:
                full[tuple(slice(0, n) for n in a.shape)] = a
            padded.append(full)
        out[key] = np.stack(padded, axis=axis)
    return out


class _Program(NamedTuple):
    """One family's program in a cell, before it is compiled."""

    loop: Any  # r3jax.learn.loop.ScenarioLoop
    hp: Any  # [(P,) S, ...] hyper-parameters
    hp_axes: Any  # their point axes: 0, or None for those a sweep shares
    num_points: int  # P, the distinct points the family runs
    keys: jax.Array  # [T_padded, ...] raw trial key data, sharded
    label: str  # for progress reports
    identity: dict  # names the compiled program in the cache
    name: str  # the cell (and family) in progress lines
    episodes: int  # M
    scenarios: tuple[str, ...]  # the family's, in the config's order
    inverse: np.ndarray  # [P] each sweep point's index among the distinct points


def _run_family(config, program: _Program, swept, cell: Cell):
    """Run one family's program on every point, scenario and trial: its arrays
    ``[(P,) S, T, ...]`` and the compile and run seconds."""
    loop, hp, keys, label = program.loop, program.hp, program.keys, program.label
    hp_axes = program.hp_axes
    trial_axis = 2 if swept else 1

    def batched(f, axes):
        """``f`` of a :class:`ScenarioLoop` over the sweep points too."""
        return over_points(f, swept, axes, program.num_points)

    real = np.arange(config.trials)

    def on_host(tree) -> dict[str, np.ndarray]:
        """Leaves ``[(P,) S, T_padded, ...]`` on the host, without the
        padding trials."""
        return {
            name: np.take(value, real, axis=trial_axis)
            for name, value in to_host(tree).items()
        }

    chunk = config.chunk or config.iterations
    if chunk >= config.iterations:
        # Every scenario of a trial gets the same key (common random numbers).
        train = with_key_data(batched(loop.train, (None, hp_axes)))
        (state, part), _, compile_s, run_s = cell.timed_call(
            train, (keys, hp), label, program.identity
        )
        chunks = [on_host(part.arrays())]
        _chunk_done(
            config, program, swept, cell.report, chunks[0], config.iterations, run_s
        )
    else:
        # Every leaf of the state and the metrics is [(P,) S, T, ...]: keep
        # the trial axis sharded between chunks, so each chunk is called with
        # the shardings it was compiled for.
        by_trial = trial_sharding(cell.mesh, axis=trial_axis)
        init = jax.jit(
            with_key_data(batched(loop.init, (None, hp_axes))), out_shardings=by_trial
        )
        state, _ = cell.timeline.timed(
            label, "init", lambda: jax.block_until_ready(init(keys, hp))
        )
        compile_s = run_s = 0.0
        chunks, done, compiled = [], 0, {}
        while done < config.iterations:
            size = min(chunk, config.iterations - done)
            if size not in compiled:
                run = batched(lambda s, h, n=size: loop.run(s, h, n), (0, hp_axes))
                (state, part), compiled[size], c_s, r_s = cell.timed_call(
                    run,
                    (state, hp),
                    label,
                    {**program.identity, "chunk": size},
                    out_shardings=by_trial,
                )
                compile_s += c_s
            else:
                (state, part), r_s = cell.timeline.timed(
                    label,
                    "run",
                    lambda f=compiled[size], s=state: jax.block_until_ready(f(s, hp)),
                )
            run_s += r_s
            done += size
            chunks.append(on_host(part.arrays()))
            _chunk_done(config, program, swept, cell.report, chunks[-1], done, run_s)
    # Per-iteration metrics of theta_L, and the learned theta_{L+1} after the
    # last update.
    arrays = {
        name: np.concatenate([part[name] for part in chunks], axis=trial_axis + 1)
        for name in chunks[0]
    }
    arrays.update(
        on_host({"final_k": state.policy.k, "final_sigma": state.policy.sigma})
    )
    return arrays, compile_s, run_s


def _chunk_done(config, program: _Program, swept, report, part, done, run_s):
    """Report a family's chunk that ended at iteration ``done``: its rows to
    the run's stream, and a progress line with each scenario's mean ``J`` and
    the time left at ``run_s / done`` seconds per iteration."""
    size = part["expected_return"].shape[3 if swept else 2]
    rows = []
    for point, distinct in enumerate(program.inverse):
        arrays = (
            {key: value[distinct] for key, value in part.items()} if swept else part
        )
        rows += metric_rows(
            config, arrays, program.episodes, point, program.scenarios, done - size + 1
        )
    metrics.record(report, rows)
    left = run_s / done * (config.iterations - done)
    report(
        metrics.progress_line(
            program.name, rows, done, config.iterations, config.trials, left
        )
    )
