"""Where a cold start of the Fig. 6 sweep goes, cell by cell.

``python benchmarks/profile_cells.py [--set KEY=VALUE ...] [--rounds R]
[--counts-only]``
takes each cell's program from the runner itself (the function and
arguments ``r3jax.runner.kinds.iterated.run_cell`` hands to
``r3jax.runner.programs.compiled``, on the devices ``r3jax run`` would use) and
measures, with no compilation cache:

* **stages**: ``jax.jit(f).trace(*args)`` (Python tracing), ``.lower()``
  (to StableHLO) and ``.compile()`` (XLA), each timed once;
* **XLA by pass**: the compile run under ``jax.profiler.trace``; its
  perfetto trace gives the time of each HLO pass and of LLVM's code
  generation (inclusive times, summed by name; code generation runs on
  several threads, so its phases may add up to more than the wall time);
* **tracing by function**: ``cProfile`` of the tracing, cumulative seconds of
  r3jax's functions (inflated by the profiler's overhead; compare shares);
* **op counts**: StableHLO ops by name and by the r3jax component whose
  source line emitted them (:data:`COMPONENTS`; constants aside);
  optimised-HLO instructions by opcode, fusions, ``while`` loops, and
  instructions inside fused computations;
* ``compiled.cost_analysis()``: flops, transcendentals, bytes accessed;
* **side by side**: both cells' compiles one after the other against both at
  once in two threads (as the runner does on a CPU), alternated ``R`` rounds
  (default 2); medians.

``--counts-only`` keeps the stages' seconds, the op counts and the cost
analysis alone (one compile per cell; ``plate_sweep.py`` reads them so).

Prints a summary and, as its last line, one JSON object with every figure.
"""

import argparse
import collections
import cProfile
import glob
import gzip
import json
import pstats
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import r3jax  # noqa: E402

r3jax.configure_cpu()

import jax  # noqa: E402

from benchmarks import runner_cell  # noqa: E402
from benchmarks.timing import ROOT, alternate, median  # noqa: E402
from r3jax.runner import parallel, programs  # noqa: E402
from r3jax.runner.config import load  # noqa: E402
from r3jax.runner.kind import lookup  # noqa: E402

CONFIG = ROOT / "configs" / "fig6.yaml"
#: r3jax source files, grouped into the components of one iteration.
COMPONENTS = {
    "rollout": ("learn/rollout.py", "tasks/plate.py", "core/policy.py"),
    "summaries": ("core/stats.py", "core/returns.py", "learn/buffer.py"),
    "iwcv": ("core/iwcv.py", "core/folds.py", "core/selection.py"),
    "fit": ("core/aiw.py",),
    "loop": ("learn/loop.py", "learn/iteration.py"),
    "improver": ("learn/r3.py", "learn/subsystem.py", "learn/base.py"),
}


class _Captured(Exception):
    def __init__(self, function, args, out_shardings):
        self.function, self.args, self.out_shardings = function, args, out_shardings


def runner_program(config, task, points, m, mesh):
    """``(function, args, out_shardings)`` of cell ``m``'s first program, as
    the runner lowers it: the kind's ``run_cell`` is called with
    ``programs.compiled`` intercepted. (``ab_cells.py`` calls it, and
    :func:`runner_setup`, in each tree it compares: keep their signatures.)"""
    kind = lookup(config.kind)

    def intercept(function, args, identity, out_shardings=None):
        raise _Captured(function, args, out_shardings)

    original = programs.compiled
    programs.compiled = intercept
    try:
        runner_cell.run_cell(config, kind, task, points, m, mesh, str(CONFIG))
    except _Captured as captured:
        return captured.function, captured.args, captured.out_shardings
    finally:
        programs.compiled = original
    raise RuntimeError(f"M{m}: run_cell lowered no program")


def component(source_file: str) -> str:
    for name, suffixes in COMPONENTS.items():
        if source_file.endswith(suffixes):
            return name
    return "r3jax other" if "/r3jax/" in source_file else "outside r3jax"


def _source_files(text: str) -> dict[str, str]:
    """``{"#locN": source file}`` of a StableHLO module printed with debug info:
    each location resolved to its innermost frame's file."""
    table = dict(re.findall(r"^(#loc\d+) = loc\((.*)\)$", text, re.M))
    resolved: dict[str, str] = {}

    def resolve(ref: str, depth: int = 0) -> str:
        if ref in resolved or depth > 200:
            return resolved.get(ref, "?")
        body = table.get(ref, "")
        if body.startswith('"') and '"(' not in body:
            out = body.split('"')[1]  # a file location "path":line:col
        else:
            inner = re.search(r"#loc\d+", body)  # name(#loc) or callsite(#a at #b)
            out = resolve(inner[0], depth + 1) if inner else "?"
        resolved[ref] = out
        return out

    return {ref: resolve(ref) for ref in table}


def hlo_counts(lowered, compiled) -> dict:
    """Op counts of the StableHLO (by name and by r3jax component) and of the
    optimised HLO (by opcode) of one program, and XLA's cost analysis."""
    text = lowered.as_text(debug_info=True)
    files = _source_files(text)
    stablehlo, by_component = collections.Counter(), collections.Counter()
    for name, ref in re.findall(r'= "?(stablehlo\.[a-z_]+).*loc\((#loc\d+)\)', text):
        stablehlo[name] += 1
        if name != "stablehlo.constant":
            by_component[component(files.get(ref, "?"))] += 1
    opcodes = collections.Counter()
    fused = 0
    in_fused = False
    for line in compiled.as_text().splitlines():
        header = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{$", line)
        if header:
            in_fused = "fused" in header[2]
            continue
        match = re.match(r"^\s+(ROOT )?%?[\w.\-]+ = .*? ([a-z][a-z\-]*)\(", line)
        if match:
            opcodes[match[2]] += 1
            fused += in_fused
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    return {
        "stablehlo_ops": sum(stablehlo.values()),
        "stablehlo_top": dict(stablehlo.most_common(12)),
        "stablehlo_by_component": dict(by_component.most_common()),
        "hlo_instructions": sum(opcodes.values()),
        "hlo_fusions": opcodes["fusion"],
        "hlo_while": opcodes["while"],
        "hlo_in_fused_computations": fused,
        "hlo_top": dict(opcodes.most_common(12)),
        "cost": {
            key: float(cost[key])
            for key in ("flops", "transcendentals", "bytes accessed")
            if key in cost
        },
    }


def fresh(traced) -> jax.stages.Lowered:
    """``traced`` lowered anew, so that its compile is not served from memory."""
    jax.clear_caches()
    return traced.lower()


def runner_setup(config) -> tuple:
    """``(task, points, mesh)`` of ``config``, on the devices ``r3jax run``
    would use (in one process), for :func:`runner_program`."""
    parallel.request_devices(config.devices, 1, config.trials)
    parts = runner_cell.setup(config, str(CONFIG))
    return parts.task, parts.points, parallel.trial_mesh(config.devices)


def profiled(call, skip: tuple[str, ...] = ("$",)) -> tuple[float, collections.Counter]:
    """``call()`` under ``jax.profiler.trace``: the wall seconds of the traced
    block, and the milliseconds of the perfetto trace's events summed by name
    (events whose name starts with one of ``skip`` left out; ``$...`` are
    Python frames)."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            call()
        seconds = time.perf_counter() - start
        (path,) = glob.glob(f"{tmp}/**/perfetto_trace.json.gz", recursive=True)
        events = json.load(gzip.open(path))["traceEvents"]
    totals = collections.Counter()
    for event in events:
        name = event.get("name", "")
        if "dur" in event and not name.startswith(skip):
            totals[name] += event["dur"] / 1e3
    return seconds, totals


def xla_passes(traced) -> tuple[float, dict]:
    """Compile ``traced`` under the profiler: wall seconds and ms by event."""
    seconds, totals = profiled(fresh(traced).compile)
    return seconds, {name: round(ms, 1) for name, ms in totals.most_common(30)}


def traced_by_function(function, args, out_shardings) -> dict:
    """Cumulative seconds of r3jax's functions while tracing (cProfile)."""
    jax.clear_caches()
    profile = cProfile.Profile()
    profile.enable()
    jax.jit(function, out_shardings=out_shardings).trace(*args)
    profile.disable()
    stats = pstats.Stats(profile).stats
    out = {}
    for (file, _, name), (_, _, _, cumulative, _) in stats.items():
        if "/r3jax/" in file and not name.startswith("<"):
            key = f"{file.split('/r3jax/')[-1]}:{name}"
            out[key] = max(out.get(key, 0.0), cumulative)
    top = sorted(out.items(), key=lambda item: -item[1])[:20]
    return {name: round(seconds, 3) for name, seconds in top}


def profile_cell(function, args, out_shardings, counts_only: bool = False) -> dict:
    """One cell's stages timed and its ops counted; unless ``counts_only``,
    also XLA by pass and tracing by function (two more compiles' worth)."""
    jitted = jax.jit(function, out_shardings=out_shardings)
    start = time.perf_counter()
    traced = jitted.trace(*args)
    traced_at = time.perf_counter()
    lowered = traced.lower()
    lowered_at = time.perf_counter()
    compiled = lowered.compile()
    done = time.perf_counter()
    result = {
        "trace_s": traced_at - start,
        "lower_s": lowered_at - traced_at,
        "compile_s": done - lowered_at,
        **hlo_counts(lowered, compiled),
    }
    if not counts_only:
        result["compile_profiled_s"], result["xla_ms_by_event"] = xla_passes(traced)
        result["trace_by_function_s"] = traced_by_function(
            function, args, out_shardings
        )
    return result, traced


def side_by_side(traced: dict, rounds: int) -> dict:
    """Both cells' XLA compiles one after the other, and both at once."""

    def one_by_one() -> float:
        lowered = [fresh(program) for program in traced.values()]
        start = time.perf_counter()
        for program in lowered:
            program.compile()
        return time.perf_counter() - start

    def together() -> float:
        lowered = [fresh(program) for program in traced.values()]
        threads = [threading.Thread(target=p.compile) for p in lowered]
        start = time.perf_counter()
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        return time.perf_counter() - start

    times = alternate({"one_by_one": one_by_one, "together": together}, rounds)
    return {
        "rounds_s": times,
        "one_by_one_s": median(times["one_by_one"]),
        "together_s": median(times["together"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument(
        "--counts-only",
        action="store_true",
        help="only the stages' seconds and the op counts: no profiled compile, "
        "no cProfile of the tracing, no side-by-side compiles",
    )
    args = parser.parse_args()
    config = load(CONFIG, tuple(args.set))
    task, points, mesh = runner_setup(config)
    result = {"devices": int(mesh.devices.size), "cells": {}}
    traced = {}
    for m in config.episodes:
        program = runner_program(config, task, points, m, mesh)
        result["cells"][f"M{m}"], traced[f"M{m}"] = profile_cell(
            *program, counts_only=args.counts_only
        )
    if not args.counts_only:
        result["side_by_side"] = side_by_side(traced, args.rounds)
    for name, cell in result["cells"].items():
        print(
            f"{name}: trace {cell['trace_s']:.2f} s, lower {cell['lower_s']:.2f} s, "
            f"XLA {cell['compile_s']:.2f} s; StableHLO ops {cell['stablehlo_ops']}, "
            f"HLO instructions {cell['hlo_instructions']} ({cell['hlo_fusions']} "
            f"fusions, {cell['hlo_while']} while)"
        )
        print(f"  StableHLO by component: {cell['stablehlo_by_component']}")
        if "xla_ms_by_event" in cell:
            print(f"  XLA ms: {dict(list(cell['xla_ms_by_event'].items())[:12])}")
    if "side_by_side" in result:
        both = result["side_by_side"]
        print(
            f"XLA compiles of all cells: one by one {both['one_by_one_s']:.2f} s, "
            f"side by side {both['together_s']:.2f} s"
        )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
