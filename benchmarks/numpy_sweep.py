"""The NumPy baseline (``benchmarks/numpy_r3.py``) over every point of a sweep.

``python benchmarks/numpy_sweep.py configs/fig6_sweep.yaml`` runs, for every
sweep point and every ``M`` of an iterated plate config, the float64 NumPy
program that computes what r3jax's cell computes, one point after another as
a NumPy user would. The random inputs are r3jax's own draws
(:func:`numpy_r3.prepare_inputs`, JAX, untimed inside the loop but part of
the whole process). Prints one JSON line: the NumPy seconds and the points.
"""

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import numpy_r3, runner_cell  # noqa: E402
from r3jax.runner.config import load  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("config")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--score-fixed",
        action="store_true",
        help="compute IWCV scores for the scenarios that fix nu too (r3jax does "
        "not: they report NaN)",
    )
    args = parser.parse_args()
    config = load(args.config, tuple(args.set))
    points = runner_cell.setup(config, args.config).points
    numpy_seconds = 0.0
    for point in points:
        for m in config.episodes:
            problem = numpy_r3.Problem.from_config(point.config, m, point.task_params)
            inputs = numpy_r3.prepare_inputs(point.config, m)
            start = time.perf_counter()
            numpy_r3.run_cell(problem, inputs, args.score_fixed)
            numpy_seconds += time.perf_counter() - start
    print(json.dumps({"points": len(points), "numpy_seconds": numpy_seconds}))


if __name__ == "__main__":
    main()
