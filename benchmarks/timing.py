"""Timing helpers the benchmarks share: whole processes, calls, A/B pairs.

The machine a benchmark runs on may be shared, so a single wall time says
little: :func:`alternate` interleaves the variants round by round (A, B, A,
B, ...) so that a change of load hits each alike, and the scripts report
medians and ratios of such rounds.
"""

import compileall
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]


class Process(NamedTuple):
    seconds: float  # wall time, start to exit, imports and all
    returncode: int
    stdout: str
    stderr: str


def run_process(
    command: list[str], check: bool = True, cwd: Path = ROOT, env: dict | None = None
) -> Process:
    """Run ``command`` in ``cwd`` (the repository root), with ``env`` (this
    process's environment); its wall time and output."""
    start = time.perf_counter()
    done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if check and done.returncode:
        raise RuntimeError(
            f"{' '.join(command)} exited with {done.returncode}:\n{done.stderr[-3000:]}"
        )
    return Process(seconds, done.returncode, done.stdout, done.stderr)


def byte_compile(root: Path, *packages: str) -> None:
    """Byte-compile ``packages`` (folders under ``root``), as an installed
    package is. Where the environment sets ``PYTHONDONTWRITEBYTECODE`` (this
    project's machines do), a source tree without ``__pycache__`` would
    otherwise compile some 40 of r3jax's modules in every process it starts
    (0.14 s, measured with ``cProfile``)."""
    for package in packages:
        compileall.compile_dir(Path(root) / package, quiet=1)


def python(*args: str) -> list[str]:
    """A command line running this interpreter."""
    return [sys.executable, *args]


def call_times(call: Callable[[], object], repeats: int) -> list[float]:
    """Wall times of ``repeats`` calls of ``call`` (which must block until its
    result is ready, e.g. ``jax.block_until_ready``)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return times


def alternate(variants: dict[str, Callable[[], float]], rounds: int) -> dict:
    """Each variant once per round, in turn; ``{name: [seconds per round]}``.

    A variant returns the seconds it measured itself (a process wall time, a
    compile time, ...). The order within a round flips every round, so that
    neither variant always runs first.
    """
    names = list(variants)
    out = {name: [] for name in names}
    for round_ in range(rounds):
        for name in names if round_ % 2 == 0 else names[::-1]:
            out[name].append(variants[name]())
    return out


def median(values: list[float]) -> float:
    return statistics.median(values)
