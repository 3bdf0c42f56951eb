"""A head-to-head table of the scenarios of an iterated run.

``python experiments/compare_claims.py runs/compare_plate`` prints, per
``M``, for every scenario: the final ``J`` (summed over subsystems) with its
standard error over trials, its paired difference from R3, the episodes it
took to reach a threshold, the mean ``nu`` chosen where it chooses one, and,
for a swept run, the sweep point it is reported at. The table is also
written, as JSON, to ``<run>/compare.json``, and the curves, every scenario
at its reported point, to ``<run>/compare_M<m>.png``: its vertical axis spans
the curves that stay within the range of the first iteration's returns, and a
scenario that falls below it is marked so in the legend.

A swept run (the shipped comparisons sweep the gradient learners' learning
rate) reports every scenario at its best point, ``summary.json``'s
``best_point_by_scenario``: the highest final mean ``J``. The same final
``J`` picks the point and reports it, so a method with more points to pick
from is flattered by the selection; the learners that do not read the swept
key ran once, and every point of theirs is the same run.

The threshold is the same for every scenario of an ``M``: the first
iteration's mean ``J`` plus half of the largest final gain over it in the
table. "Episodes to reach it" is ``M`` times the first iteration whose mean
``J`` reaches it (``-`` when the curve never does): the sample-efficiency
number. Every scenario of a trial shares its keys, so differences are paired.
"""

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from r3jax.learn.family import scenario_of  # noqa: E402

FRACTION = 0.5


def mean_se(x):
    x = np.asarray(x, np.float64)
    return x.mean(), x.std(ddof=1) / np.sqrt(len(x))


def best_arrays(stored, summary: dict, m: int) -> dict[str, np.ndarray]:
    """One cell's arrays ``[S, T, ...]``, every scenario at its best point."""
    arrays = {key: stored[f"M{m}/{key}"] for key in ("expected_return", "nu")}
    best = summary.get("best_point_by_scenario")
    if best is None:  # unswept: no point axis
        return arrays
    points = [best[str(m)][s]["point"] for s in summary["scenarios"]]
    return {
        key: np.stack([value[p, s] for s, p in enumerate(points)])
        for key, value in arrays.items()
    }


def style_of(name: str) -> dict:
    """A scenario's curve style, as its built-in family declares it (the
    default style for a user family's scenario)."""
    found = scenario_of(name)
    return found[1].plot_style() if found else dict(marker=".", label=name)


def plot(path: Path, summary: dict, m: int, total, threshold: float) -> None:
    """Mean curves with ± 1 s.e. bands, on axes that keep the others legible
    when a scenario diverges."""
    trials = total.shape[1]
    mean = total.mean(axis=1)  # [S, L]
    se = total.std(axis=1, ddof=1) / np.sqrt(trials)
    bottom = np.nanmin(mean[:, 0])
    top = np.nanmax(mean)
    margin = 0.05 * (top - bottom)
    fig, ax = plt.subplots(figsize=(9.6, 4.6))
    x = np.arange(1, mean.shape[1] + 1)
    for s, name in enumerate(summary["scenarios"]):
        style = style_of(name)
        if np.nanmin(mean[s]) < bottom - margin or not np.isfinite(mean[s]).all():
            style["label"] += " (leaves the axes)"
        ax.plot(x, mean[s], markersize=4, **style)
        ax.fill_between(
            x, mean[s] - se[s], mean[s] + se[s], color=style.get("color"), alpha=0.15
        )
    ax.axhline(threshold, color="gray", linewidth=0.8, linestyle=":")
    ax.set_ylim(bottom - margin, top + margin)
    ax.set_xlabel("iteration")
    ax.set_ylabel("expected return")
    ax.grid(alpha=0.3)
    ax.set_title(
        f"{summary['experiment']} ({summary['task']}), M = {m}: each method at "
        "its best point",
        fontsize=9,
    )
    ax.legend(
        fontsize=7,
        title=f"± 1 s.e. over {trials} trials; dotted: threshold",
        title_fontsize=7,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", help="an iterated run directory")
    args = parser.parse_args()
    run = Path(args.run)
    summary = json.loads((run / "summary.json").read_text())
    scenarios = summary["scenarios"]
    best = summary.get("best_point_by_scenario")
    out = {}
    with np.load(run / "arrays.npz") as stored:
        for m in summary["M"]:
            arrays = best_arrays(stored, summary, m)
            total = arrays["expected_return"].sum(axis=-1)  # [S, T, L]
            nu = arrays["nu"]  # [S, T, L, A]
            curves = total.mean(axis=1)  # [S, L]
            start = curves[:, 0].mean()
            threshold = start + FRACTION * (np.nanmax(curves[:, -1]) - start)
            r3 = scenarios.index("R3") if "R3" in scenarios else None
            print(
                f"M = {m}: threshold J = {threshold:.4f} (first iteration "
                f"{start:.4f}, {FRACTION:.0%} of the best final gain)"
            )
            print(
                f"{'scenario':>9} {'final J':>17} {'R3 - it':>17} "
                f"{'episodes':>9} {'mean nu':>8}  point"
            )
            rows = {}
            for s, name in enumerate(scenarios):
                final, final_se = mean_se(total[s, :, -1])
                if r3 is not None and s != r3:
                    diff, diff_se = mean_se(total[r3, :, -1] - total[s, :, -1])
                    versus = f"{diff:+8.4f} ± {diff_se:.4f}"
                else:
                    diff = diff_se = None
                    versus = ""
                reached = np.flatnonzero(curves[s] >= threshold)
                episodes = int((reached[0] + 1) * m) if reached.size else None
                chosen = float(np.nanmean(nu[s]))
                point = None if best is None else best[str(m)][name]["point"]
                varies = best is not None and best[str(m)][name]["varies"]
                values = summary["points"][point] if varies else {}
                rows[name] = {
                    "final": [final, final_se],
                    "R3_minus": None if diff is None else [diff, diff_se],
                    "episodes_to_threshold": episodes,
                    "mean_nu": chosen,
                    "point": point,
                    "point_values": values,
                }
                shown = ", ".join(f"{k}={v}" for k, v in values.items())
                print(
                    f"{name:>9} {final:8.4f} ± {final_se:.4f} {versus:>17} "
                    f"{'-' if episodes is None else episodes:>9} {chosen:8.2f}  "
                    f"{shown}"
                )
            out[str(m)] = {"threshold": threshold, "scenarios": rows}
            plot(run / f"compare_M{m}.png", summary, m, total, threshold)
    (run / "compare.json").write_text(json.dumps(out, indent=1, default=float))
    print(json.dumps(out, default=float))


if __name__ == "__main__":
    main()
