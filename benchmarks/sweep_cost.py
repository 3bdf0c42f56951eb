"""What a sweep costs: 16 points in one program against one point, and NumPy.

``python benchmarks/sweep_cost.py`` times, whole process as a user would
(one fresh process each, empty compilation caches), on this machine in one
run:

* ``r3jax run configs/fig6.yaml`` (the unswept Fig. 6: 20 trials, M in
  {5, 20}, NIW/IW/R3, 30 iterations);
* ``r3jax run configs/fig6_sweep.yaml`` (the same over 4 x 4 points of
  ``init_sigma`` x P_1's half-width: 16 times the work);
* ``python benchmarks/numpy_sweep.py configs/fig6_sweep.yaml`` (the NumPy
  baseline over the same 16 points).

The last line printed is one JSON object with the seconds and the ratios
``sweep_over_unswept`` (the target is at most 3) and
``numpy_over_r3jax_sweep``.
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def wall(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, cwd=ROOT, check=True, capture_output=True)
    return time.perf_counter() - start


def r3jax_run(config: str, scratch: Path) -> float:
    name = Path(config).stem
    return wall(
        [
            sys.executable,
            "-m",
            "r3jax",
            "run",
            config,
            "--out",
            str(scratch / name),
            "--cache-dir",
            str(scratch / f"cache-{name}"),
            "--quiet",
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--skip-numpy", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        unswept = r3jax_run("configs/fig6.yaml", scratch)
        swept = r3jax_run("configs/fig6_sweep.yaml", scratch)
        numpy = None
        if not args.skip_numpy:
            numpy = wall(
                [sys.executable, "benchmarks/numpy_sweep.py", "configs/fig6_sweep.yaml"]
            )
    result = {
        "r3jax_fig6_cold_s": round(unswept, 2),
        "r3jax_fig6_sweep16_cold_s": round(swept, 2),
        "sweep_over_unswept": round(swept / unswept, 2),
    }
    if numpy is not None:
        result["numpy_fig6_sweep16_s"] = round(numpy, 2)
        result["numpy_over_r3jax_sweep"] = round(numpy / swept, 2)
    print(f"{'fig6 (1 point), cold':<34} {unswept:8.1f} s")
    print(f"{'fig6_sweep (16 points), cold':<34} {swept:8.1f} s")
    if numpy is not None:
        print(f"{'NumPy baseline, 16 points':<34} {numpy:8.1f} s")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
