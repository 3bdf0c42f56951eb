"""The paper's Sec. 4 claims, measured on a Fig. 9 run directory.

``python experiments/fig9_claims.py runs/fig9`` prints, from ``arrays.npz``:

* ``J`` (summed over roll and pitch) at the first, third and last iteration
  per scenario, with standard errors over the trials;
* R3 - NIW and R3 - IW, paired over trials (every scenario of a trial shares
  its keys), at the last iteration and over the last five;
* where each curve levels off: the gain over the first three iterations
  against the gain over the rest;
* the Monte Carlo standard error of ``J`` per trial and iteration (from
  ``eval_episodes``), to set beside those differences;
* the time on the tray of the learned policies (the evaluation episodes of
  the last iteration): mean decisions before the ball left, in seconds, and
  the fraction of episodes that keep it on for the whole run;
* the learned sigma.
"""

import argparse
import json
from pathlib import Path

import numpy as np

STEP_SECONDS = 0.01  # the policy's control cycle (Sec. 4)


def mean_se(x, axis=0):
    x = np.asarray(x, np.float64)
    return x.mean(axis), x.std(axis, ddof=1) / np.sqrt(x.shape[axis])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", help="a Fig. 9 run directory (runs/fig9)")
    args = parser.parse_args()
    run = Path(args.run)
    summary = json.loads((run / "summary.json").read_text())
    (m,) = summary["M"]
    scenarios = summary["scenarios"]
    with np.load(run / "arrays.npz") as stored:
        arrays = {key.split("/", 1)[1]: stored[key] for key in stored.files}
    total = arrays["expected_return"].sum(axis=-1)  # [S, T, L]
    num_iterations = total.shape[-1]
    out = {"M": m, "iterations": num_iterations, "trials": total.shape[1]}
    print(f"Fig. 9 run {run}: {total.shape[1]} trials, {num_iterations} iterations")
    print(
        f"{'scenario':>9} {'J(1)':>14} {'J(3)':>14} {'J(last)':>14} "
        f"{'gain 1-3':>9} {'gain 3-end':>10} {'best it':>8}"
    )
    for s, name in enumerate(scenarios):
        (j1, e1), (j3, e3), (jl, el) = (mean_se(total[s, :, i]) for i in (0, 2, -1))
        curve = total[s].mean(axis=0)
        out[name] = {
            "J_first": [j1, e1],
            "J_third": [j3, e3],
            "J_last": [jl, el],
            "best_iteration": int(np.argmax(curve)) + 1,
        }
        print(
            f"{name:>9} {j1:8.1f} ± {e1:3.1f} {j3:8.1f} ± {e3:3.1f} "
            f"{jl:8.1f} ± {el:3.1f} {j3 - j1:9.1f} {jl - j3:10.1f} "
            f"{int(np.argmax(curve)) + 1:8d}"
        )
    r3 = scenarios.index("R3")
    for other in ("NIW", "IW"):
        if other not in scenarios:
            continue
        o = scenarios.index(other)
        last, last_se = mean_se(total[r3, :, -1] - total[o, :, -1])
        five, five_se = mean_se((total[r3, :, -5:] - total[o, :, -5:]).mean(axis=1))
        ahead = float(np.mean(total[r3, :, -5:].mean(1) > total[o, :, -5:].mean(1)))
        out[f"R3_minus_{other}"] = {
            "last": [last, last_se],
            "last_five": [five, five_se],
            "trials_ahead": ahead,
        }
        print(
            f"R3 - {other}: last iteration {last:.1f} ± {last_se:.1f}, "
            f"last five {five:.1f} ± {five_se:.1f} (paired), R3 ahead in "
            f"{ahead:.0%} of trials"
        )
    mc = arrays["expected_return_se"]  # [S, T, L]
    out["mc_se_per_trial"] = float(mc.mean())
    out["mc_se_of_trial_mean"] = float(np.sqrt((mc**2).mean() / mc.shape[1]))
    print(
        f"Monte Carlo s.e. of J: {mc.mean():.1f} per trial and iteration, "
        f"{out['mc_se_of_trial_mean']:.1f} for the mean over trials"
    )
    steps = arrays["eval_steps"][:, :, -1]  # [S, T]
    completed = arrays["eval_completed"][:, :, -1]
    sigma = arrays["final_sigma"]  # [S, T, A]
    for s, name in enumerate(scenarios):
        on, on_se = mean_se(steps[s] * STEP_SECONDS)
        full = float(completed[s].mean())
        first_on = float(arrays["eval_steps"][s, :, 0].mean() * STEP_SECONDS)
        out[name].update(
            time_on_tray_s=[on, on_se],
            time_on_tray_first_s=first_on,
            full_episodes=full,
            final_sigma=sigma[s].mean(axis=0).tolist(),
        )
        print(
            f"{name:>9}: ball on the tray {on:.2f} ± {on_se:.2f} s (from "
            f"{first_on:.2f} s at iteration 1), whole episode in {full:.1%}; "
            f"final sigma roll {sigma[s, :, 0].mean():.3f}, "
            f"pitch {sigma[s, :, 1].mean():.3f}"
        )
    print(json.dumps(out, default=float))


if __name__ == "__main__":
    main()
