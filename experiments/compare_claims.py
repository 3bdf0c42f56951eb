"""A head-to-head table of the scenarios of an iterated run.

``python experiments/compare_claims.py runs/compare_plate`` prints, per
``M``, for every scenario: the final ``J`` (summed over subsystems) with its
standard error over trials, its paired difference from R3, the episodes it
took to reach a threshold, and the mean ``nu`` chosen where it chooses one.

The threshold is the same for every scenario of an ``M``: the first
iteration's mean ``J`` plus half of the largest final gain over it in the
table. "Episodes to reach it" is ``M`` times the first iteration whose mean
``J`` reaches it (``-`` when the curve never does): the sample-efficiency
number. Every scenario of a trial shares its keys, so differences are paired.
"""

import argparse
import json
from pathlib import Path

import numpy as np

FRACTION = 0.5


def mean_se(x):
    x = np.asarray(x, np.float64)
    return x.mean(), x.std(ddof=1) / np.sqrt(len(x))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", help="an iterated run directory")
    args = parser.parse_args()
    run = Path(args.run)
    summary = json.loads((run / "summary.json").read_text())
    scenarios = summary["scenarios"]
    out = {}
    with np.load(run / "arrays.npz") as stored:
        for m in summary["M"]:
            total = stored[f"M{m}/expected_return"].sum(axis=-1)  # [S, T, L]
            nu = stored[f"M{m}/nu"]  # [S, T, L, A]
            curves = total.mean(axis=1)  # [S, L]
            start = curves[:, 0].mean()
            threshold = start + FRACTION * (curves[:, -1].max() - start)
            r3 = scenarios.index("R3") if "R3" in scenarios else None
            print(
                f"M = {m}: threshold J = {threshold:.4f} (first iteration "
                f"{start:.4f}, {FRACTION:.0%} of the best final gain)"
            )
            print(
                f"{'scenario':>9} {'final J':>17} {'R3 - it':>17} "
                f"{'episodes':>9} {'mean nu':>8}"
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
                chosen = float(nu[s].mean())
                rows[name] = {
                    "final": [final, final_se],
                    "R3_minus": None if diff is None else [diff, diff_se],
                    "episodes_to_threshold": episodes,
                    "mean_nu": chosen,
                }
                print(
                    f"{name:>9} {final:8.4f} ± {final_se:.4f} {versus:>17} "
                    f"{'-' if episodes is None else episodes:>9} {chosen:8.2f}"
                )
            out[str(m)] = {"threshold": threshold, "scenarios": rows}
    print(json.dumps(out, default=float))


if __name__ == "__main__":
    main()
