"""``summary.json`` of a run: trial means and standard errors of every curve.

Returns are the untransformed expected returns ``J(theta)``, as the paper plots
them; for the arm the total is the sum of the roll and pitch subsystems'
returns. A standard error is ``std / sqrt(trials)`` (``ddof = 1``).
"""

from typing import Any

import numpy as np

from r3jax.core.iwcv import NORMALIZERS
from r3jax.runner.config import BaseConfig, scenario_nu
from r3jax.runner.experiments import cell_name

SUBSYSTEMS = {"wam": ("roll", "pitch"), "plate": ("plate",)}


def mean_and_se(values: np.ndarray, axis: int = 0) -> tuple[list, list]:
    """Mean and standard error over ``axis`` (the trials), as lists."""
    values = np.asarray(values, np.float64)
    count = values.shape[axis]
    se = (
        values.std(axis=axis, ddof=1) / np.sqrt(count)
        if count > 1
        else 0 * values.mean(axis)
    )
    return values.mean(axis=axis).tolist(), np.asarray(se).tolist()


def summarise(config: BaseConfig, cells: dict[str, dict[str, np.ndarray]]) -> dict:
    """The summary dictionary of a finished run (one entry per cell in ``cells``)."""
    summary: dict[str, Any] = {"experiment": config.experiment}
    builder = {
        "fig4": _fig4,
        "fig5": _fig5,
        "fig6": _iterated,
        "fig9": _iterated,
    }[config.experiment]
    summary.update(builder(config, cells))
    return summary


def _fig4(config, cells):
    out = {
        "nu": list(config.nu_grid),
        "M": list(config.episodes),
        "normalizer": config.normalizer,
    }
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
    return out


def fig5_returns(config, arrays) -> dict[str, np.ndarray]:
    """Per-trial ``J`` of NIW, IW and AIW+IWCV from one one-step cell: ``[T]``."""
    grid = np.asarray(config.nu_grid)
    true_return = arrays["true_return"]  # [T, G]
    chosen = np.argmin(np.abs(arrays["nu_iwcv"][:, None] - grid[None, :]), axis=1)
    columns = {"NIW": 0.0, "IW": 1.0}
    out = {}
    for name, nu in columns.items():
        index = np.flatnonzero(np.isclose(grid, nu))
        out[name] = (
            true_return[:, index[0]] if index.size else np.full(len(chosen), np.nan)
        )
    out["AIW+IWCV"] = true_return[np.arange(len(chosen)), chosen]
    return out


def _fig5(config, cells):
    out = {
        "M": list(config.episodes),
        "normalizer": config.normalizer,
        "return": {},
        "return_se": {},
        "nu_chosen": [],
    }
    per_m = [fig5_returns(config, cells[cell_name(m)]) for m in config.episodes]
    for name in ("NIW", "IW", "AIW+IWCV"):
        stats = [mean_and_se(returns[name]) for returns in per_m]
        out["return"][name] = [mean for mean, _ in stats]
        out["return_se"][name] = [se for _, se in stats]
    out["nu_chosen"] = [
        float(np.mean(cells[cell_name(m)]["nu_iwcv"])) for m in config.episodes
    ]
    return out


def _iterated(config, cells):
    subsystems = SUBSYSTEMS[config.task_name]
    out: dict[str, Any] = {
        "M": list(config.episodes),
        "iterations": config.iterations,
        "scenarios": list(config.scenarios),
        "normalizer": config.normalizer,
    }
    curves: dict[str, Any] = {"return": {}, "return_se": {}, "nu_chosen": {}}
    if len(subsystems) > 1:
        for name in subsystems:
            curves[f"return_{name}"] = {}
    for m in config.episodes:
        arrays = cells[cell_name(m)]
        returns = arrays["expected_return"]  # [S, T, L, A]
        total = returns.sum(axis=-1)
        per_m = {key: {} for key in curves}
        for s, scenario in enumerate(config.scenarios):
            per_m["return"][scenario], per_m["return_se"][scenario] = mean_and_se(
                total[s]
            )
            if len(subsystems) > 1:
                for a, name in enumerate(subsystems):
                    mean, _ = mean_and_se(returns[s, ..., a])
                    per_m[f"return_{name}"][scenario] = mean
            if scenario_nu(scenario) is None:
                # [L] mean over trials (and over subsystems for the arm).
                per_m["nu_chosen"][scenario] = (
                    arrays["nu"][s].mean(axis=(0, 2)).tolist()
                )
        for key in curves:
            curves[key][str(m)] = per_m[key]
    if config.experiment == "fig9":
        # Fig. 9 has one M: un-nest it, as the summary's documented layout says.
        (only,) = [str(m) for m in config.episodes]
        curves = {key: value[only] for key, value in curves.items()}
    else:
        # The documented Fig. 6 layout: R3's curve per M (empty without R3).
        curves["nu_chosen"] = {
            m: value.get("R3", []) for m, value in curves["nu_chosen"].items()
        }
    out.update(curves)
    return out


def table(summary: dict) -> str:
    """A short plain-text table of the run's headline numbers."""
    lines = []
    experiment = summary["experiment"]
    if experiment == "fig4":
        lines.append(
            f"{'M':>4} {'best nu (true J)':>17} {'J(NIW)':>9} {'J(IW)':>9} {'max J':>9}"
        )
        for m in summary["M"]:
            curve = summary["true_return"][str(m)]
            lines.append(
                f"{m:>4} {summary['best_nu_true'][str(m)]:>17.1f} "
                f"{curve[0]:>9.4f} {curve[-1]:>9.4f} {max(curve):>9.4f}"
            )
    elif experiment == "fig5":
        names = list(summary["return"])
        lines.append(f"{'M':>4} " + " ".join(f"{n:>10}" for n in names) + "  nu(IWCV)")
        for i, m in enumerate(summary["M"]):
            row = " ".join(f"{summary['return'][n][i]:>10.4f}" for n in names)
            lines.append(f"{m:>4} {row}  {summary['nu_chosen'][i]:>8.2f}")
    else:
        blocks = (
            {"": summary["return"]}
            if experiment == "fig9"
            else {f"M={m} ": summary["return"][m] for m in summary["return"]}
        )
        lines.append(
            f"{'':8}{'scenario':>10} {'J first':>10} {'J last':>10} {'J best':>10}"
        )
        for prefix, curves in blocks.items():
            for scenario, curve in curves.items():
                lines.append(
                    f"{prefix:8}{scenario:>10} {curve[0]:>10.4f} "
                    f"{curve[-1]:>10.4f} {max(curve):>10.4f}"
                )
    return "\n".join(lines)
