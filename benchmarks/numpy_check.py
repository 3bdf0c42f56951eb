"""Agreement of the NumPy baseline with r3jax on the whole Fig. 6 sweep, in float64.

``python benchmarks/numpy_check.py [--set KEY=VALUE ...]`` runs every cell of
``configs/fig6.yaml`` twice in float64: through the runner's own
cell program (``kind.run_cell``) under ``jax.enable_x64(True)``, and through
``benchmarks/numpy_r3.py`` on the same random inputs (replayed in float64).
It reports the fraction of equal nu choices over every trial, iteration and
scenario; at a disagreement, whether each side's choice scored within
r3jax's tie tolerance (``64 eps |max|``) on the other side; and the largest
difference of ``J(theta_L)`` over the iterations whose earlier nu choices
agree. ``tests/test_numpy_baseline.py`` keeps a small case of this true on
every change; this is the full-size check behind benchmarks/README.md's claim.
Prints a line per cell and, as the last line, one JSON object.
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import r3jax  # noqa: E402
from benchmarks import numpy_r3, runner_cell  # noqa: E402
from r3jax.runner.config import load  # noqa: E402
from r3jax.runner.parallel import trial_mesh  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "fig6.yaml"
J_TOLERANCE = 1e-6


def compare(config, r3jax_out, numpy_out) -> dict:
    """nu choices and returns of the two float64 programs for one cell."""
    nu_a, nu_b = r3jax_out["nu"][..., 0], numpy_out["nu"][..., 0]  # [S, T, L]
    equal = nu_a == nu_b
    # J(theta_l) depends on the choices of iterations < l only.
    agreed_before = np.concatenate(
        [np.ones_like(equal[..., :1]), np.cumprod(equal, axis=-1)[..., :-1]], axis=-1
    ).astype(bool)
    j_a = r3jax_out["expected_return"][..., 0]
    j_b = numpy_out["expected_return"][..., 0]
    j_diff = np.abs(j_a - j_b)[agreed_before]
    # Scenarios that fix nu compute no IWCV curve: NaN on both sides.
    scored = np.isfinite(r3jax_out["iwcv"])
    same_scored = np.array_equal(scored, np.isfinite(numpy_out["iwcv"]))
    iwcv_rel = np.where(
        scored,
        np.abs(r3jax_out["iwcv"] - numpy_out["iwcv"])
        / np.maximum(np.abs(r3jax_out["iwcv"]), 1e-300),
        0.0,
    )[..., 0, :][agreed_before]
    disagreements = []
    eps = np.finfo(np.float64).eps
    grid = np.asarray(config.nu_grid)
    for s, t, it in zip(*np.nonzero(~equal & agreed_before), strict=True):
        row = {"scenario": config.scenarios[s], "trial": int(t), "iteration": int(it)}
        curves = {"r3jax": r3jax_out["iwcv"], "numpy": numpy_out["iwcv"]}
        for side, scores in curves.items():
            curve = scores[s, t, it, 0]
            other = nu_b if side == "r3jax" else nu_a
            choice = int(np.flatnonzero(grid == other[s, t, it])[0])
            gap = (curve.max() - curve[choice]) / (eps * abs(curve.max()))
            row[f"gap_on_{side}_eps"] = float(gap)
        # The two curves differ by rounding; a choice the other side makes is
        # a tie here if it lies within the tolerance plus that difference.
        a, b = curves["r3jax"][s, t, it, 0], curves["numpy"][s, t, it, 0]
        rounding = np.max(np.abs(a - b)) / (eps * np.max(np.abs(a)))
        row["curve_diff_eps"] = float(rounding)
        row["within_tie_tolerance"] = bool(
            min(row["gap_on_r3jax_eps"], row["gap_on_numpy_eps"])
            <= numpy_r3.TIE_EPS + 2 * rounding
        )
        disagreements.append(row)
    r3 = [i for i, name in enumerate(config.scenarios) if name == "R3"]
    return {
        "nu_equal_fraction": float(equal.mean()),
        "nu_equal_fraction_r3": float(equal[r3].mean()) if r3 else None,
        "sequences_identical": bool(equal.all()),
        "j_max_abs_diff": float(j_diff.max()),
        "j_compared": int(j_diff.size),
        "iwcv_max_rel_diff": float(iwcv_rel.max()),
        "iwcv_scored_alike": same_scored,
        "first_disagreements": disagreements[:10],
        "disagreements": len(disagreements),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    r3jax.configure_cpu()
    config = load(CONFIG, tuple(args.set))
    cells = {}
    with jax.enable_x64(True):
        parts = runner_cell.setup(config, str(CONFIG))
        mesh = trial_mesh("auto")
        for m in config.episodes:
            ours = runner_cell.run_cell(
                config, parts.kind, parts.task, parts.points, m, mesh, str(CONFIG)
            )
            inputs = numpy_r3.prepare_inputs(config, m)
            problem = numpy_r3.Problem.from_config(config, m, parts.task_params)
            theirs = numpy_r3.run_cell(problem, inputs)
            cells[f"M{m}"] = compare(config, ours.arrays, theirs)
    passed = all(
        c["j_max_abs_diff"] < J_TOLERANCE
        and c["iwcv_scored_alike"]
        and all(d["within_tie_tolerance"] for d in c["first_disagreements"])
        for c in cells.values()
    )
    for name, cell in cells.items():
        print(
            f"{name}: nu equal {cell['nu_equal_fraction']:.4f}, max |dJ| "
            f"{cell['j_max_abs_diff']:.2e}, IWCV curves within "
            f"{cell['iwcv_max_rel_diff']:.1e} (rel.), "
            f"{cell['disagreements']} disagreement(s)"
        )
    print(f"tolerance {J_TOLERANCE:.0e} -> {'PASS' if passed else 'FAIL'}")
    print(json.dumps({"cells": cells, "j_tolerance": J_TOLERANCE, "passed": passed}))


if __name__ == "__main__":
    main()
