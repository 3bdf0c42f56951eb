"""``kind: iterated``'s summary, table, CSV and plots.

Each function takes one point's arrays (no point axis), ``[S, T, L, ...]``
(:mod:`r3jax.runner.kinds.iterated.program`). What a learner family reports
beyond the loop's fields, and how its scenarios are drawn, it declares
itself (:class:`r3jax.learn.family.Reported`, :class:`~r3jax.learn.family.
Scenario`'s ``style``); nothing here names a family or a scenario.
"""

import sys
from typing import Any

import numpy as np

from r3jax.runner import plots
from r3jax.runner.cells import cell_name
from r3jax.runner.kinds.iterated.config import families_present, scenarios
from r3jax.runner.summary import Watched, mean_and_se
from r3jax.tasks.base import subsystem_names

#: The loop's fields with a value per subsystem, in ``curves.csv``'s order.
LOOP_CSV = ("expected_return", "sample_return", "sigma")
#: The loop's fields with one value per iteration.
LOOP_SCALARS = ("expected_return_se", "eval_steps", "eval_completed")


def labels(config) -> dict[str, list]:
    """The names of the scenario axis's indices."""
    return {"scenario": [scenario.name for _, scenario in scenarios(config)]}


def _reports(config):
    """``(family, scenario index, scenario, reported)`` of every field each
    scenario's family reports."""
    for s, (member, scenario) in enumerate(scenarios(config)):
        for reported in member.reports:
            yield member, s, scenario, reported


def _comparisons(config) -> dict:
    """The headline differences of the families present, by summary key."""
    out = {}
    for member in families_present(config):
        for comparison in member.comparisons:
            out.setdefault(comparison.key, comparison)
    return out


def summarise_point(config, cells: dict[str, dict], task) -> dict:
    """The summary of one sweep point: every scenario's curves, per ``M``, the
    curves of what its family reports (:class:`r3jax.learn.family.Reported`)
    and its families' headline differences
    (:class:`~r3jax.learn.family.Comparison`)."""
    subsystems = subsystem_names(task)
    names = labels(config)["scenario"]
    reported = dict.fromkeys(r.summary for *_, r in _reports(config) if r.summary)
    keys = ["return", "return_se", "eval_steps", "eval_completed", "sigma"]
    keys += list(reported)
    keys += [f"return_{name}" for name in subsystems] if len(subsystems) > 1 else []
    comparisons = _comparisons(config)
    out: dict[str, Any] = {key: {} for key in keys}
    for key in comparisons:
        out[key], out[f"{key}_se"] = {}, {}
    for m in config.episodes:
        arrays = cells[cell_name(m)]
        returns = arrays["expected_return"]  # [S, T, L, A]
        total = returns.sum(axis=-1)
        per_m = {key: {} for key in keys}
        for s, scenario in enumerate(names):
            per_m["return"][scenario], per_m["return_se"][scenario] = mean_and_se(
                total[s]
            )
            for key in ("eval_steps", "eval_completed"):
                per_m[key][scenario] = mean_and_se(arrays[key][s])[0]
            per_m["sigma"][scenario] = mean_and_se(arrays["sigma"][s].mean(axis=-1))[0]
            if len(subsystems) > 1:
                for a, name in enumerate(subsystems):
                    curve = mean_and_se(returns[s, ..., a])[0]
                    per_m[f"return_{name}"][scenario] = curve
        for _, s, scenario, report in _reports(config):
            if report.summary is None:
                continue
            if report.selecting_only and scenario.fixed_nu(config) is not None:
                continue
            values = arrays[report.name][s]  # [T, L, A]
            if report.categories is None:  # [L] mean over trials and subsystems
                curve = values.mean(axis=(0, 2)).tolist()
            else:  # [L] share of trials and subsystems choosing each
                curve = {
                    name: (values == i).mean(axis=(0, 2)).tolist()
                    for i, name in enumerate(getattr(config, report.categories))
                }
            per_m[report.summary][scenario.name] = curve
        for key in keys:
            out[key][str(m)] = per_m[key]
        # The headlines of a sweep: final J differences, paired over trials.
        for key, comparison in comparisons.items():
            if comparison.scenario in names and comparison.baseline in names:
                a, b = (
                    names.index(comparison.scenario),
                    names.index(comparison.baseline),
                )
                mean, se = mean_and_se(total[a, :, -1] - total[b, :, -1])
            else:
                mean, se = float("nan"), float("nan")
            out[key][str(m)], out[f"{key}_se"][str(m)] = mean, se
    # Aliases of one scenario's curve (R3's nu as nu_chosen: Fig. 6's layout).
    for reported in {
        r.headline: r for *_, r in _reports(config) if r.headline
    }.values():
        key, scenario = reported.headline
        out[key] = {
            m: curves.get(scenario, []) for m, curves in out[reported.summary].items()
        }
    return out


def metric_rows(
    config, arrays_point: dict, m: int, point: int, scenarios=None, first=1
) -> list[dict]:
    """The rows of ``metrics.jsonl`` (:mod:`r3jax.runner.metrics`) of one
    point's arrays ``[S, T, L, ...]`` of cell ``m``: one per scenario (of
    ``scenarios``, default the config's) and iteration (numbered from
    ``first``), with the mean ``J`` over trials and its s.e., and the means
    over trials and subsystems of ``nu``, ``sigma`` and ``ess`` (``None``
    where the arrays lack the field)."""
    scenarios = labels(config)["scenario"] if scenarios is None else scenarios
    total = arrays_point["expected_return"].sum(axis=-1)  # [S, T, L]
    columns = dict(zip(("J", "J_se"), mean_and_se(total, axis=1), strict=True))
    for name in ("nu", "sigma", "ess"):
        values = arrays_point.get(name)  # [S, T, L, A]
        with np.errstate(invalid="ignore", over="ignore"):
            columns[name] = (
                None if values is None else values.mean(axis=(1, 3), dtype=np.float64)
            )
    rows = []
    for s, scenario in enumerate(scenarios):
        for i in range(total.shape[-1]):
            row = {"M": m, "point": point, "scenario": scenario}
            row["iteration"] = first + i
            for name, value in columns.items():
                row[name] = None if value is None else float(value[s][i])
            rows.append(row)
    return rows


METADATA = ("M", "iterations", "scenarios", "normalizer")
SWEEP_KEYS = ("best_point_by_scenario",)
#: The axes of ``clamped`` (the EM learners report it; NaN for the others).
CLAMPED_AXES = ("scenario", "trial", "iteration", "subsystem")


def watched(config, task, arrays_point: dict) -> list[Watched]:
    """The returns and the policy of one point's cell, for ``summary.json``'s
    ``non_finite``: ``J`` and ``D^L``'s mean return, ``theta_L``'s gains and
    ``sigma`` at each iteration, and ``theta_{L+1}`` after the last update
    (iteration ``L + 1``), those of them the cell holds. The gain columns a
    scenario's family does not have (NaN in ``arrays.npz``,
    :func:`~r3jax.runner.kinds.iterated.program.merge_scenarios`) are left
    out."""
    runs = ("scenario", "trial", "iteration", "subsystem")
    final = ("scenario", "trial", "subsystem")
    specs = {  # name: (axes, what, iteration of an array without that axis)
        "expected_return": (runs, "return", None),
        "sample_return": (runs, "return", None),
        "k": ((*runs, "feature"), "policy", None),
        "sigma": (runs, "policy", None),
        "final_k": ((*final, "feature"), "policy", config.iterations + 1),
        "final_sigma": (final, "policy", config.iterations + 1),
    }
    # Each family's static config once (R3-basis's traces its feature maps).
    widths = {
        id(member): member.static_config(config, task, config.episodes[0]).num_features
        for member in families_present(config)
    }
    width = np.asarray([widths[id(member)] for member, _ in scenarios(config)])
    out = []
    for name, (axes, what, iteration) in specs.items():
        values = arrays_point.get(name)
        if values is None:
            continue
        if axes[-1] == "feature":  # [S, ..., B]: each scenario's own columns
            own = np.arange(values.shape[-1])[None, :] < width[:, None]
            shape = (len(width),) + (1,) * (values.ndim - 2) + (values.shape[-1],)
            values = np.where(own.reshape(shape), values, 0.0)
        out.append(Watched(values, axes, what, iteration))
    return out


def sweep_summary(config, summaries: list[dict]) -> dict:
    """Each scenario's best sweep point per ``M``: the highest final mean
    ``J`` (ties: the earlier point), with that ``J`` and its s.e.

    This is how a learning-rate sweep picks each method's rate. The final
    ``J`` that picks the point also reports it, so it is optimistic by the
    selection (more so the more points and the noisier the curves).
    """
    best: dict[str, dict] = {}
    for m in config.episodes:
        per_m = best.setdefault(str(m), {})
        for scenario in labels(config)["scenario"]:
            curves = [s["return"][str(m)][scenario] for s in summaries]
            finals = np.asarray([curve[-1] for curve in curves], float)
            # A point whose J is not finite (a run that diverged) is never best.
            index = int(np.argmax(np.where(np.isfinite(finals), finals, -np.inf)))
            per_m[scenario] = {
                "point": index,
                "final": float(finals[index]),
                "final_se": summaries[index]["return_se"][str(m)][scenario][-1],
                # False for a scenario that reads none of the swept keys.
                "varies": not all(
                    np.array_equal(curve, curves[0], equal_nan=True) for curve in curves
                ),
            }
    return {"best_point_by_scenario": best}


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


def csv_rows(config, arrays_point: dict, m: int) -> tuple[list[str], list]:
    """Long-format rows of one point and cell: one per scenario, trial and
    iteration, with per-subsystem columns ``<name>_<a>`` of the fields the
    run's learner families report (NaN, or -1 for ``basis``, where a
    scenario's family has no such field)."""
    returns = arrays_point["expected_return"]  # [S, T, L, A]
    num_s, num_t, num_l, num_a = returns.shape
    reported = [r.name for *_, r in _reports(config) if r.csv]
    per_sub = tuple(
        name for name in dict.fromkeys((*LOOP_CSV, *reported)) if name in arrays_point
    )
    scalar = LOOP_SCALARS
    columns = ["scenario", "trial", "iteration", "expected_return_total"]
    columns += [f"{name}_{a}" for name in per_sub for a in range(num_a)]
    columns += list(scalar)
    # Column by column (a 200-trial run has ~10^5 rows): scenario-major, then
    # trial, then iteration, as plain Python values.
    rows = num_s * num_t * num_l
    values = [
        [name for name in labels(config)["scenario"] for _ in range(num_t * num_l)],
        np.tile(np.repeat(np.arange(num_t), num_l), num_s).tolist(),
        np.tile(np.arange(1, num_l + 1), num_s * num_t).tolist(),
        returns.sum(axis=-1).reshape(rows).tolist(),
    ]
    for name in per_sub:
        per_row = arrays_point[name].reshape(rows, num_a)
        values += [per_row[:, a].tolist() for a in range(num_a)]
    values += [arrays_point[name].reshape(rows).tolist() for name in scalar]
    return columns, list(zip(*values, strict=True))


def styles(config) -> dict[str, dict]:
    """Each scenario's curve style, as its family declares it."""
    return {scenario.name: scenario.plot_style() for _, scenario in scenarios(config)}


def panels(config, summary_point: dict, trials: int) -> list[plots.Panel]:
    """One learning-curve panel per ``M``."""
    band = plots.band_label(trials)
    style = styles(config)
    out = []
    for m, curves in summary_point["return"].items():
        lines = [
            plots.Curve(
                np.arange(1, len(curve) + 1),
                curve,
                summary_point["return_se"][m][scenario],
                style[scenario],
            )
            for scenario, curve in curves.items()
        ]
        out.append(
            plots.Panel(
                f"M{m}", f"M = {m}", "iteration", "expected return", band, lines
            )
        )
    return out


def sweep_panels(config, summary: dict, trials: int) -> list[plots.Panel]:
    """One panel per ``M`` with every scenario at its best sweep point
    (:func:`sweep_summary`), the point named in its legend entry where the
    scenario's curve depends on it."""
    from r3jax.runner.summary import per_point_summaries
    from r3jax.runner.sweep import point_label

    # This module holds the kind's METADATA and SWEEP_KEYS, what it reads.
    summaries = per_point_summaries(sys.modules[__name__], summary)
    styled = styles(config)
    band = plots.band_label(trials) + "; each at its best point"
    out = []
    for m, best in summary["best_point_by_scenario"].items():
        lines = []
        for scenario, choice in best.items():
            point = summaries[choice["point"]]
            curve = point["return"][m][scenario]
            style = dict(styled[scenario])
            if choice["varies"]:
                label = point_label(summary["points"][choice["point"]])
                style["label"] += f" [{label}]"
            lines.append(
                plots.Curve(
                    np.arange(1, len(curve) + 1),
                    curve,
                    point["return_se"][m][scenario],
                    style,
                )
            )
        title = f"M = {m}, best point of each scenario"
        out.append(
            plots.Panel(
                f"best_M{m}", title, "iteration", "expected return", band, lines
            )
        )
    return out


def heat_maps(config, summaries: list[dict]) -> list[tuple[str, str, list, list]]:
    """``(suffix, title, mean [P], se [P])`` of each headline difference."""
    return [
        (
            f"{comparison.figure}_M{m}",
            f"{comparison.title}, M = {m}",
            [s[key][str(m)] for s in summaries],
            [s[f"{key}_se"][str(m)] for s in summaries],
        )
        for key, comparison in _comparisons(config).items()
        for m in config.episodes
    ]
