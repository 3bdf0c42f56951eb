"""Where a Fig. 6 cell's run goes, kernel by kernel: a per-thunk profile.

``python benchmarks/profile_thunks.py [--set KEY=VALUE ...] [--cells 5 20]
[--top N]`` (default ``--set trials=200``) compiles each cell's program as
the runner builds it (``profile_cells.runner_program``), calls it once to warm
up, once timed and once under ``jax.profiler.trace``, and sums the trace's
events by name (``profile_cells.profiled``):
XLA's CPU runtime records every thunk it executes (a fusion, a ``while``
loop, a copy, a ``dot``), so each row is one kernel of the optimised program,
its milliseconds summed over its executions and both devices' threads, with
the source operation XLA's metadata names for it. A ``while`` row includes the
kernels inside it. :mod:`profile_run` times whole components as programs of
their own; this shows what inside the one program costs, e.g. a draw that
runs at every iteration, or a copy nobody wrote.

Prints, per cell, the wall time of an untraced call and the ``N`` (default
30) heaviest events of a traced one.
"""

import argparse
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import r3jax  # noqa: E402

r3jax.configure_cpu()

import jax  # noqa: E402

from benchmarks.profile_cells import (  # noqa: E402
    CONFIG,
    profiled,
    runner_program,
    runner_setup,
)
from r3jax.runner.config import load  # noqa: E402

# An instruction of the optimised HLO and the op_name of its metadata.
INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = .*?op_name=\"([^\"]+)\"")


def source_ops(hlo_text: str) -> dict[str, str]:
    """``{instruction: op_name}`` of every instruction with metadata."""
    return dict(
        match.groups()
        for line in hlo_text.splitlines()
        if (match := INSTRUCTION.match(line))
    )


def thunk_milliseconds(compiled, args):
    """The seconds of an untraced call, and a traced call's milliseconds by
    event name (``Counter``)."""

    def call():
        jax.block_until_ready(compiled(*args))

    call()  # warm: first-touch, thread pools
    start = time.perf_counter()
    call()
    seconds = time.perf_counter() - start
    # "ThunkExecutor..." events are the executor itself, around the thunks.
    _, totals = profiled(call, skip=("$", "ThunkExecutor"))
    return seconds, totals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--cells", type=int, nargs="+", default=None)
    parser.add_argument("--top", type=int, default=30)
    args = parser.parse_args()
    config = load(CONFIG, ("trials=200", *args.set))
    task, points, mesh = runner_setup(config)
    for m in args.cells or config.episodes:
        function, fargs, out_shardings = runner_program(config, task, points, m, mesh)
        compiled = jax.jit(function, out_shardings=out_shardings).lower(*fargs)
        compiled = compiled.compile()
        ops = source_ops(compiled.as_text())
        seconds, totals = thunk_milliseconds(compiled, fargs)
        print(f"M{m}: one call {seconds:.3f} s; events of a traced call:")
        for name, ms in totals.most_common(args.top):
            print(f"  {ms:9.1f} ms  {name[:36]:36s}  {ops.get(name, '')[-90:]}")


if __name__ == "__main__":
    main()
