"""``kind: one_step``'s summary, table, CSV and plots.

Each function takes one point's arrays (no point axis), ``[T, G]``
(:mod:`r3jax.runner.kinds.one_step`).
"""

from typing import Any

import numpy as np

from r3jax.core.iwcv import NORMALIZERS
from r3jax.runner import plots
from r3jax.runner.cells import cell_name
from r3jax.runner.summary import Watched, mean_and_se

#: Estimators of the Fig. 5 summary, in order, and their curves' styles.
ESTIMATORS = ("NIW", "IW", "AIW+IWCV")
STYLE = {
    "NIW": dict(color="tab:blue", marker="o", label=r"$\nu=0$ (NIW)"),
    "IW": dict(color="tab:red", marker="s", label=r"$\nu=1$ (IW)"),
    "AIW+IWCV": dict(color="tab:green", marker="^", label=r"AIW+IWCV"),
}


def estimator_returns(config, arrays) -> dict[str, np.ndarray]:
    """Per-trial ``J`` of NIW, IW and AIW+IWCV from one cell's point: ``[T]``."""
    grid = np.asarray(config.nu_grid)
    true_return = arrays["true_return"]  # [T, G]
    chosen = np.argmin(np.abs(arrays["nu_iwcv"][:, None] - grid[None, :]), axis=1)
    out = {}
    for name, nu in {"NIW": 0.0, "IW": 1.0}.items():
        index = np.flatnonzero(np.isclose(grid, nu))
        out[name] = (
            true_return[:, index[0]] if index.size else np.full(len(chosen), np.nan)
        )
    out["AIW+IWCV"] = true_return[np.arange(len(chosen)), chosen]
    return out


def summarise_point(config, cells: dict[str, dict], task) -> dict:
    """The summary of one sweep point: the Fig. 4 and the Fig. 5 fields."""
    out: dict[str, Any] = {}
    for key, source in [
        ("true_return", "true_return"),
        ("iwcv", f"iwcv_{config.normalizer}"),
    ]:
        out[key], out[f"{key}_se"] = {}, {}
        for m in config.episodes:
            mean, se = mean_and_se(cells[cell_name(m)][source])
            out[key][str(m)], out[f"{key}_se"][str(m)] = mean, se
    out["iwcv_by_normalizer"] = {
        normalizer: {
            str(m): mean_and_se(cells[cell_name(m)][f"iwcv_{normalizer}"])[0]
            for m in config.episodes
        }
        for normalizer in NORMALIZERS
    }
    out["best_nu_true"] = {
        str(m): config.nu_grid[int(np.argmax(out["true_return"][str(m)]))]
        for m in config.episodes
    }
    per_m = [estimator_returns(config, cells[cell_name(m)]) for m in config.episodes]
    out["return"], out["return_se"] = {}, {}
    for name in ESTIMATORS:
        stats = [mean_and_se(returns[name]) for returns in per_m]
        out["return"][name] = [mean for mean, _ in stats]
        out["return_se"][name] = [se for _, se in stats]
    out["nu_chosen"] = [
        float(np.mean(cells[cell_name(m)]["nu_iwcv"])) for m in config.episodes
    ]
    # The headline of a sweep: best nu by true J, and J(best) - J(IW), paired.
    out["best_minus_iw"], out["best_minus_iw_se"] = {}, {}
    for m in config.episodes:
        true_return = cells[cell_name(m)]["true_return"]  # [T, G]
        best = int(np.argmax(true_return.mean(axis=0)))
        diff = (
            true_return[:, best] - estimator_returns(config, cells[cell_name(m)])["IW"]
        )
        mean, se = mean_and_se(diff)
        out["best_minus_iw"][str(m)], out["best_minus_iw_se"][str(m)] = mean, se
    return out


METADATA = ("nu", "M", "normalizer")
SWEEP_KEYS = ()
#: The axes of ``clamped``: one share per trial's dataset.
CLAMPED_AXES = ("trial",)


def watched(config, task, arrays_point: dict) -> list[Watched]:
    """The returns of one point's cell, for ``summary.json``'s
    ``non_finite``: the true ``J`` of every ``nu``'s fit (the fits themselves
    are not kept), if the cell holds it."""
    values = arrays_point.get("true_return")
    return [] if values is None else [Watched(values, ("trial", "nu"), "return")]


def sweep_summary(config, summaries: list[dict]) -> dict:
    """Nothing across points: each point's headline is its own."""
    return {}


def sweep_panels(config, summary: dict, trials: int) -> list:
    """No plot across points but the heat maps."""
    return []


def metadata(config) -> dict:
    return {
        "nu": list(config.nu_grid),
        "M": list(config.episodes),
        "normalizer": config.normalizer,
    }


def table_rows(summary_point: dict, label: str) -> list[str]:
    rows = []
    for m in summary_point["true_return"]:
        curve = summary_point["true_return"][m]
        rows.append(
            f"{label} {m:>4} {summary_point['best_nu_true'][m]:>8.1f} "
            f"{curve[0]:>9.4f} {curve[-1]:>9.4f} {max(curve):>9.4f}"
        )
    return rows


TABLE_HEADER = (
    "{point:<{width}} "
    f"{'M':>4} {'best nu':>8} {'J(NIW)':>9} {'J(IW)':>9} {'max J':>9}"
)


def csv_rows(config, arrays_point: dict, m: int) -> tuple[list[str], list[list]]:
    """Long-format rows of one point and cell: one per trial and ``nu``."""
    columns = ["trial", "nu", "true_return"] + [f"iwcv_{n}" for n in NORMALIZERS]
    columns.append("nu_iwcv")
    rows = []
    for t in range(arrays_point["true_return"].shape[0]):
        for g, nu in enumerate(config.nu_grid):
            row = [arrays_point["true_return"][t, g]]
            row += [arrays_point[f"iwcv_{n}"][t, g] for n in NORMALIZERS]
            row.append(arrays_point["nu_iwcv"][t])
            rows.append([t, nu, *(value.item() for value in row)])
    return columns, rows


def panels(config, summary_point: dict, trials: int) -> list[plots.Panel]:
    """The one-step panels of one point: Fig. 4(a), Fig. 4(b), Fig. 5."""
    band = plots.band_label(trials)
    out = []
    for key, suffix, title in [
        (
            "true_return",
            "true_return",
            r"true expected return $J(\hat\theta_{L+1}(\nu))$",
        ),
        ("iwcv", "iwcv", f"IWCV estimate ({config.normalizer} normaliser)"),
    ]:
        curves = [
            plots.Curve(
                config.nu_grid,
                summary_point[key][str(m)],
                summary_point[f"{key}_se"][str(m)],
                dict(color=f"C{i}", marker="o", label=f"M = {m}"),
            )
            for i, m in enumerate(config.episodes)
        ]
        out.append(
            plots.Panel(
                suffix,
                title,
                r"flattening parameter $\nu$",
                "expected return",
                band,
                curves,
            )
        )
    curves = [
        plots.Curve(
            config.episodes,
            summary_point["return"][name],
            summary_point["return_se"][name],
            STYLE[name],
        )
        for name in ESTIMATORS
    ]
    out.append(
        plots.Panel(
            "by_M",
            "one-step expected return",
            "number of episodes M",
            "expected return",
            band,
            curves,
        )
    )
    return out


def heat_maps(config, summaries: list[dict]) -> list[tuple[str, str, list, list]]:
    """``(suffix, title, mean [P], se [P])`` of the kind's headline numbers."""
    out = []
    for m in config.episodes:
        best = [s["best_nu_true"][str(m)] for s in summaries]
        out.append((f"best_nu_M{m}", rf"best $\nu$ (true J), M = {m}", best, None))
        diff = [s["best_minus_iw"][str(m)] for s in summaries]
        se = [s["best_minus_iw_se"][str(m)] for s in summaries]
        out.append((f"best_minus_iw_M{m}", f"J(best) - J(IW), M = {m}", diff, se))
    return out
