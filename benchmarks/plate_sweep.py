"""The Fig. 6 sweep, whole process as a user times it: r3jax against NumPy.

``python benchmarks/plate_sweep.py [--trials 20 200] [--rounds R] [--quick]``
times, at each trial count ``T`` (``--set trials=T`` on
``configs/fig6.yaml``: M in {5, 20}, NIW/IW/R3, 30 iterations, an 11-point
nu grid, K = 5, 300 evaluation episodes), one subprocess each:

* **r3jax cold**: ``python -m r3jax run configs/fig6.yaml --out DIR
  --cache-dir CACHE --set trials=T`` with an empty ``CACHE``;
* **r3jax warm**: the same command again, same ``CACHE``, with ``--force``;
* **NumPy**: ``benchmarks/numpy_sweep.py`` (the float64 baseline,
  ``numpy_r3.py``) over the same cells. Its figure is the NumPy compute
  alone (``numpy_seconds``): the baseline replays r3jax's random draws with
  JAX first, which a NumPy user would not do; its process wall time is kept
  too (``numpy_process_s``). Like r3jax, it computes IWCV scores only for the
  scenario that chooses ``nu`` (R3); the baseline that scores NIW and IW too
  (``numpy_sweep.py --score-fixed``, what both computed before r3jax skipped
  that work) is timed beside it (``numpy_score_fixed_s`` and the ratios
  ``numpy_score_fixed_over_r3jax_*``).

The run phase is what the runner reports: each cell's ``run_seconds`` in the
warm run's ``summary.json``, and the wall time during which any cell ran, from
the run's timeline (``summary.json["timing"]["timeline"]``, :func:`run_phase`;
cells compile side by side on a CPU). That wall time,
over the arithmetic floor of the work R^3 needs (``floor.py``, lean: priced
at this machine's peaks on one JAX device), is ``run_over_floor_T``; over the
same floor with each plate sine priced at the throughput of the polynomial
r3jax evaluates (``plate_sine``, instead of ``jnp.sin``'s), it is
``run_over_floor_plate_sine_T``. The
peaks are measured in a process of their own in every round, alternated
with the commands, and the floor takes each peak's best over all rounds and
trial counts: on a shared machine the peaks vary by a third from one
measurement to the next, and the best is the floor that is hardest to meet.

It first byte-compiles r3jax and the benchmarks, as an installed package is
(``timing.byte_compile`` says why).

Every run also measures, after the Fig. 6 sweep:

* **Fig. 5** (``configs/fig5.yaml``, ``kind: one_step``: M in {5, ..., 50},
  20 trials, an 11-point nu grid, 1000 evaluation episodes): ``r3jax run``
  cold and warm as above, against the float64 NumPy baseline
  ``numpy_one_step.py`` (vectorised over trials, nu, folds and episodes; its
  compute alone, after replaying r3jax's draws), alternated:
  ``numpy_over_r3jax_cold_fig5`` (and ``_warm_fig5``), the seconds behind
  them (``r3jax_cold_fig5_s``, ``r3jax_warm_fig5_s``, ``numpy_fig5_s``) and
  every figure under ``fig5``;
* **programs**: how many programs a cold run compiles, the ``"compile"``
  phases of its timeline: ``programs_compiled_fig6`` (from the first trial
  count's cold run; the count is the same at every ``T``, each kept as
  ``trials[T]["programs_compiled"]``) and ``programs_compiled_fig5``;
* **one Fig. 6 program's size**: the cell M = 5 at 20 trials (R^3's family,
  NIW, IW and R3 in one program), as the runner builds it, counted by
  ``profile_cells.py --counts-only`` in a process of its own with no
  compilation cache: ``hlo_instructions_fig6`` (optimised-HLO instructions),
  ``compile_seconds_fig6_program`` (XLA's compile of the lowered program,
  tracing and lowering apart) and, under ``fig6_program``, where the
  instructions are (by opcode, fusions, ``while`` loops, StableHLO ops by
  r3jax component) and XLA's cost analysis.

With ``--rounds R`` each set of commands (and the peaks) runs ``R`` times,
alternated (``timing.alternate``), and every figure is the median.
``--quick`` runs a smoke version: ``iterations=3 eval_episodes=20`` for Fig.
6 (its program too), ``trials=2 eval_episodes=50`` for Fig. 5. Prints a
table and, as the last line, one JSON object: per ``T`` the seconds and
ratios, and ``numpy_over_r3jax_{cold,warm}_T`` and ``run_over_floor_T`` at
the top, beside the keys above.
"""

import argparse
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import floor  # noqa: E402
from benchmarks.timing import (  # noqa: E402
    ROOT,
    alternate,
    byte_compile,
    median,
    python,
    run_process,
)
from r3jax.runner.config import load  # noqa: E402

CONFIG = "configs/fig6.yaml"
QUICK = ("iterations=3", "eval_episodes=20")
FIG5 = "configs/fig5.yaml"
FIG5_QUICK = ("trials=2", "eval_episodes=50")
#: The Fig. 6 program whose size is reported: the cell M = 5 at 20 trials.
PROGRAM_SETS = ("episodes=[5]", "trials=20")
CELL = re.compile(r" (M\d+)\b")


def run_phase(timeline: list) -> dict:
    """How long any cell of a run was running its compiled program.

    ``timeline`` is ``summary.json["timing"]["timeline"]``: ``[label, phase,
    start, end]`` of every compile and run, seconds since the run began. The
    result is the length of the union of the ``"run"`` intervals, and each
    cell's span from its first run's start to its last run's end: ``{"seconds":
    ..., "spans": {name: [start, end]}}``.
    """
    runs = []
    for label, phase, start, end in timeline:
        if phase == "run":
            runs.append((start, end, label))
    spans = {}
    for start, end, label in runs:
        match = CELL.search(label)
        name = match[1] if match else label
        first, last = spans.get(name, (start, end))
        spans[name] = [min(first, start), max(last, end)]
    busy, reach = 0.0, float("-inf")
    for start, stop, _ in sorted(runs):
        busy += max(0.0, stop - max(start, reach))
        reach = max(reach, stop)
    return {"seconds": busy, "spans": spans}


def programs_compiled(timeline: list) -> int:
    """How many programs a run compiled (or, warm, loaded): its ``"compile"``
    phases in ``summary.json["timing"]["timeline"]``."""
    return sum(phase == "compile" for _, phase, _, _ in timeline)


class Sweep:
    """The commands of one config at one set of ``--set``s, in a scratch folder:
    ``r3jax run`` cold and warm, and the NumPy baseline ``numpy_script``
    (which prints ``numpy_seconds`` on its last line)."""

    def __init__(
        self,
        scratch: Path,
        sets: tuple[str, ...],
        config: str = CONFIG,
        numpy_script: str = "benchmarks/numpy_sweep.py",
    ):
        self.scratch, self.sets = scratch, sets
        self.config, self.numpy_script = config, numpy_script
        self.runs = 0

    def r3jax(self, cache: Path, force: bool) -> dict:
        out = self.scratch / "run"
        # A fresh run directory every time: an earlier round's finished cells
        # would otherwise be reused, and a "cold" run would compute nothing.
        shutil.rmtree(out, ignore_errors=True)
        command = python("-m", "r3jax", "run", self.config, "--out", str(out))
        command += ["--cache-dir", str(cache)]
        for item in self.sets:
            command += ["--set", item]
        command += ["--force"] if force else []
        done = run_process(command)
        timing = json.loads((out / "summary.json").read_text())["timing"]
        return {
            "seconds": done.seconds,
            "process_seconds": timing["process_seconds"],
            "devices": timing["devices"],
            "cells": timing["cells"],
            "run_phase": run_phase(timing["timeline"]),
            "programs_compiled": programs_compiled(timing["timeline"]),
        }

    def cold_and_warm(self) -> tuple[dict, dict]:
        self.runs += 1
        cache = self.scratch / f"cache-{self.runs}"
        cold = self.r3jax(cache, force=False)
        warm = self.r3jax(cache, force=True)
        shutil.rmtree(cache, ignore_errors=True)
        return cold, warm

    def numpy(self, score_fixed: bool = False) -> dict:
        command = python(self.numpy_script, self.config)
        for item in self.sets:
            command += ["--set", item]
        command += ["--score-fixed"] if score_fixed else []
        done = run_process(command)
        reported = json.loads(done.stdout.strip().splitlines()[-1])
        return {"seconds": reported["numpy_seconds"], "process_seconds": done.seconds}


def measure_peaks() -> dict:
    """The machine's peaks (``floor.py --peaks-only``), in a process of its
    own, so that this one never starts JAX's backend beside the others."""
    done = run_process(python("benchmarks/floor.py", "--peaks-only"))
    return json.loads(done.stdout.strip().splitlines()[-1])


def best_peaks(samples: list[dict]) -> dict:
    return {name: max(sample[name] for sample in samples) for name in samples[0]}


def sets_for(trials: int, quick: bool) -> tuple[str, ...]:
    return (*QUICK, f"trials={trials}") if quick else (f"trials={trials}",)


def median_of(records: list[dict], *path: str) -> float:
    """The median over ``records`` of the value at ``path`` in each."""
    values = []
    for record in records:
        for key in path:
            record = record[key]
        values.append(record)
    return median(values)


def process_variants(sweep: Sweep, records: dict) -> dict:
    """:func:`timing.alternate`'s variants ``r3jax`` (a cold and a warm
    process) and ``numpy``, each appending what it measured to ``records``."""

    def r3jax_pair() -> float:
        cold, warm = sweep.cold_and_warm()
        records["cold"].append(cold)
        records["warm"].append(warm)
        return cold["seconds"]

    def numpy() -> float:
        records["numpy"].append(sweep.numpy())
        return records["numpy"][-1]["seconds"]

    return {"r3jax": r3jax_pair, "numpy": numpy}


def summarise(records: dict) -> dict:
    """The medians of the measurements in ``records`` (``cold``, ``warm``,
    ``numpy``), per cell too, and NumPy's compute over r3jax's processes."""
    cold, warm = records["cold"], records["warm"]
    result = {
        "r3jax_cold_s": median_of(cold, "seconds"),
        "r3jax_warm_s": median_of(warm, "seconds"),
        "numpy_s": median_of(records["numpy"], "seconds"),
        "numpy_process_s": median_of(records["numpy"], "process_seconds"),
        "run_phase_warm_s": median_of(warm, "run_phase", "seconds"),
        "run_phase_cold_s": median_of(cold, "run_phase", "seconds"),
        # The same programs every time: the last cold run's count.
        "programs_compiled": cold[-1]["programs_compiled"],
        "devices": warm[-1]["devices"],
        "rounds": records,
    }
    for cell in warm[-1]["cells"]:
        for side, rounds in (("cold", cold), ("warm", warm)):
            for phase in ("compile", "run"):
                result[f"{side}_{cell}_{phase}_s"] = median_of(
                    rounds, "cells", cell, f"{phase}_seconds"
                )
    for side in ("cold", "warm"):
        result[f"numpy_over_r3jax_{side}"] = (
            result["numpy_s"] / result[f"r3jax_{side}_s"]
        )
    return result


def measure(trials: int, rounds: int, quick: bool, peak_samples: list) -> dict:
    """Every Fig. 6 figure at ``trials`` but the floor (:func:`with_floor`);
    each round also adds a sample of the peaks to ``peak_samples``."""
    sets = sets_for(trials, quick)
    records = {"cold": [], "warm": [], "numpy": [], "numpy_score_fixed": []}
    with tempfile.TemporaryDirectory(prefix="r3jax-plate-sweep-") as tmp:
        sweep = Sweep(Path(tmp), sets)

        def numpy_score_fixed() -> float:
            records["numpy_score_fixed"].append(sweep.numpy(score_fixed=True))
            return records["numpy_score_fixed"][-1]["seconds"]

        def peaks() -> float:
            peak_samples.append(measure_peaks())
            return 0.0

        variants = process_variants(sweep, records)
        variants.update(numpy_score_fixed=numpy_score_fixed, peaks=peaks)
        alternate(variants, rounds)
    result = summarise(records)
    result["numpy_score_fixed_s"] = median_of(records["numpy_score_fixed"], "seconds")
    for side in ("cold", "warm"):
        result[f"numpy_score_fixed_over_r3jax_{side}"] = (
            result["numpy_score_fixed_s"] / result[f"r3jax_{side}_s"]
        )
    return result


def measure_fig5(rounds: int, quick: bool) -> dict:
    """``configs/fig5.yaml`` (``kind: one_step``) as a user times it: ``r3jax
    run`` cold and warm against the NumPy baseline ``numpy_one_step.py``'s
    compute, alternated ``rounds`` times; :func:`summarise`'s figures."""
    records = {"cold": [], "warm": [], "numpy": []}
    with tempfile.TemporaryDirectory(prefix="r3jax-plate-sweep-fig5-") as tmp:
        sets = FIG5_QUICK if quick else ()
        sweep = Sweep(Path(tmp), sets, FIG5, "benchmarks/numpy_one_step.py")
        alternate(process_variants(sweep, records), rounds)
    return summarise(records)


def measure_program(rounds: int, quick: bool) -> dict:
    """One Fig. 6 program's size and compile seconds: the cell M = 5 at 20
    trials (its one program, R^3's family: NIW, IW, R3), as the runner builds
    it, by ``profile_cells.py --counts-only`` in a process of its own, with no
    compilation cache, ``rounds`` times.

    Returns ``profile_cells.hlo_counts``' figures (optimised-HLO instructions,
    by opcode in ``hlo_top``; StableHLO ops by r3jax component; fusions,
    ``while`` loops, XLA's cost analysis) and the seconds of tracing,
    lowering and XLA's compile (``trace_s``, ``lower_s``, ``compile_s``:
    medians; ``compile_s_samples`` every compile's).
    """
    command = python("benchmarks/profile_cells.py", "--counts-only")
    for item in (*QUICK, *PROGRAM_SETS) if quick else PROGRAM_SETS:
        command += ["--set", item]
    samples = []
    for _ in range(rounds):
        done = run_process(command)
        reported = json.loads(done.stdout.strip().splitlines()[-1])
        samples.append({"devices": reported["devices"], **reported["cells"]["M5"]})
    program = dict(samples[-1])
    for key in ("trace_s", "lower_s", "compile_s"):
        program[key] = median([sample[key] for sample in samples])
    program["compile_s_samples"] = [sample["compile_s"] for sample in samples]
    return program


def with_floor(result: dict, trials: int, quick: bool, peaks: dict) -> dict:
    """``result`` with the floor of its sweep at ``peaks`` and the ratio to it."""
    config = load(CONFIG, sets_for(trials, quick))
    lean = floor.sweep_floor(config, peaks, lean=True)
    result["floor_lean_s"] = lean["total"]
    result["floor_lean_cells_s"] = lean["cells"]
    result["run_over_floor"] = result["run_phase_warm_s"] / lean["total"]
    # The same work with each plate sine priced as r3jax computes it.
    poly = floor.sweep_floor(config, peaks, lean=True, sine="plate_sine")
    result["floor_lean_plate_sine_s"] = poly["total"]
    result["run_over_floor_plate_sine"] = result["run_phase_warm_s"] / poly["total"]
    return result


def print_table(results: dict) -> None:
    rows = (
        ("r3jax run, cold cache (process)", "r3jax_cold_s", "s"),
        ("r3jax run, warm cache (process)", "r3jax_warm_s", "s"),
        ("NumPy baseline (its compute)", "numpy_s", "s"),
        ("NumPy baseline (process)", "numpy_process_s", "s"),
        ("NumPy scoring fixed nu too", "numpy_score_fixed_s", "s"),
        ("r3jax run phase, warm (wall)", "run_phase_warm_s", "s"),
        ("floor of the work R^3 needs", "floor_lean_s", "s"),
        ("NumPy / r3jax, cold", "numpy_over_r3jax_cold", "x"),
        ("NumPy / r3jax, warm", "numpy_over_r3jax_warm", "x"),
        ("NumPy scoring all / r3jax, cold", "numpy_score_fixed_over_r3jax_cold", "x"),
        ("NumPy scoring all / r3jax, warm", "numpy_score_fixed_over_r3jax_warm", "x"),
        ("r3jax run phase / floor", "run_over_floor", "x"),
        ("floor, sine as plate_sine", "floor_lean_plate_sine_s", "s"),
        ("r3jax run phase / that floor", "run_over_floor_plate_sine", "x"),
    )
    print(f"{'':34s}" + "".join(f"{f'T = {t}':>12s}" for t in results))
    for label, key, unit in rows:
        cells = "".join(f"{r[key]:>10.3f} {unit}" for r in results.values())
        print(f"{label:34s}{cells}")


def print_fig5_and_program(fig5: dict, program: dict) -> None:
    print(
        f"Fig. 5: r3jax cold {fig5['r3jax_cold_s']:.3f} s, warm "
        f"{fig5['r3jax_warm_s']:.3f} s, NumPy {fig5['numpy_s']:.3f} s; NumPy / "
        f"r3jax cold {fig5['numpy_over_r3jax_cold']:.3f}x, warm "
        f"{fig5['numpy_over_r3jax_warm']:.3f}x; {fig5['programs_compiled']} programs"
    )
    print(
        f"Fig. 6 program (M = 5, 20 trials): {program['hlo_instructions']} HLO "
        f"instructions ({program['hlo_fusions']} fusions, {program['hlo_while']} "
        f"while), XLA compile {program['compile_s']:.2f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, nargs="+", default=[20, 200])
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"smoke version: {' '.join(QUICK)} (Fig. 5: {' '.join(FIG5_QUICK)})",
    )
    args = parser.parse_args()
    byte_compile(ROOT, "r3jax", "benchmarks")
    peak_samples: list[dict] = []
    results = {
        t: measure(t, args.rounds, args.quick, peak_samples) for t in args.trials
    }
    peaks = best_peaks(peak_samples)
    for t, result in results.items():
        with_floor(result, t, args.quick, peaks)
    fig5 = measure_fig5(args.rounds, args.quick)
    program = measure_program(args.rounds, args.quick)
    print_table(results)
    print_fig5_and_program(fig5, program)
    line = {
        "machine": {"cpus": os.cpu_count()},
        "peaks": peaks,
        "peak_samples": peak_samples,
        "trials": {},
    }
    for t, result in results.items():
        for key in (
            "numpy_over_r3jax_cold",
            "numpy_over_r3jax_warm",
            "numpy_score_fixed_over_r3jax_cold",
            "numpy_score_fixed_over_r3jax_warm",
            "run_over_floor",
            "run_over_floor_plate_sine",
        ):
            line[f"{key}_{t}"] = result[key]
        for key in ("r3jax_cold_s", "r3jax_warm_s", "numpy_s", "numpy_score_fixed_s"):
            line[f"{key[:-2]}_{t}_s"] = result[key]
        line["trials"][str(t)] = result
    line["hlo_instructions_fig6"] = program["hlo_instructions"]
    line["compile_seconds_fig6_program"] = program["compile_s"]
    line["fig6_program"] = program
    # The same programs at every trial count: the first one's.
    line["programs_compiled_fig6"] = results[args.trials[0]]["programs_compiled"]
    line["programs_compiled_fig5"] = fig5["programs_compiled"]
    for side in ("cold", "warm"):
        line[f"numpy_over_r3jax_{side}_fig5"] = fig5[f"numpy_over_r3jax_{side}"]
        line[f"r3jax_{side}_fig5_s"] = fig5[f"r3jax_{side}_s"]
    line["numpy_fig5_s"] = fig5["numpy_s"]
    line["fig5"] = fig5
    print(json.dumps(line))


if __name__ == "__main__":
    main()
