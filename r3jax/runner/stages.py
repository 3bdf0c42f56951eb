"""The stages of a run, as :func:`r3jax.run` and ``r3jax run`` go through them.

1. :func:`prepare`: before anything is written, the config is loaded, its
   kind looked up (once: every later stage is handed it), the task made and
   checked, the sweep's size, the memory estimate and the sweep's points
   checked, and the devices and caches set up;
2. :func:`open_directory`: the run directory is locked and its finished
   cells found;
3. :func:`run_cells`: the pending cells compile side by side and run one at
   a time (:func:`r3jax.runner.cells.for_each_cell`), each saved as it ends;
4. :func:`write_results`: the summary, the CSV, the learning curves and the
   plots, and the final table.
"""

import os
import sys
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

#: Where JAX's persistent compilation cache lives unless --cache-dir or
#: R3JAX_CACHE_DIR says otherwise; "none" switches the cache off.
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "r3jax" / "jax"

#: How error messages name a config given as a mapping.
DICT_SOURCE = "<dict>"
#: The ``experiment`` of a config given as a mapping without one (a file's
#: default is its name): its run directory is ``runs/experiment``.
DICT_EXPERIMENT = "experiment"


def load_config(config, overrides: Iterable[str] = ()) -> tuple[Any, str]:
    """``(config, source)``: :func:`run`'s ``config`` argument loaded and
    checked, with ``overrides`` applied; ``source`` names it in errors."""
    from r3jax.runner import presets
    from r3jax.runner.config import (
        ConfigError,
        from_mapping,
        shown,
        to_mapping,
        with_overrides,
    )
    from r3jax.runner.config import load as load_file

    overrides = _overrides(overrides)
    if isinstance(config, Mapping):
        raw = with_overrides(
            {"experiment": DICT_EXPERIMENT, **config}, overrides, DICT_SOURCE
        )
        loaded = from_mapping(raw, DICT_SOURCE)
        # The run directory keeps the config as YAML (config.yaml).
        import yaml

        for key, value in to_mapping(loaded).items():
            try:
                yaml.safe_dump(value)
            except yaml.YAMLError:
                raise ConfigError(
                    DICT_SOURCE,
                    key,
                    "must hold only what YAML can (numbers, strings, booleans, "
                    f"lists and mappings of them), got {shown(value)}",
                ) from None
        return loaded, DICT_SOURCE
    if isinstance(config, os.PathLike):
        source = os.fspath(config)
    elif isinstance(config, str):
        source = presets.resolve(config)
    else:
        raise TypeError(
            f"config must be a path, a preset's name or a mapping, got {config!r}"
        )
    return load_file(source, overrides), source


def _overrides(overrides: Iterable[str]) -> tuple[str, ...]:
    """``overrides`` as a tuple, refusing one string (a sequence of its
    characters)."""
    if isinstance(overrides, str | bytes):
        raise TypeError(f"overrides must be key=value strings, got {overrides!r}")
    return tuple(overrides)


def enable_compilation_cache(cache_dir: str | None) -> tuple[str | None, Any]:
    """Turn on JAX's persistent compilation cache: ``(its directory, the run's
    program store)`` (:class:`r3jax.runner.programs.ProgramStore`, in
    ``r3jax-programs`` inside it), or ``(None, a store that is off)`` for
    ``"none"``."""
    import jax

    from r3jax.runner import programs
    from r3jax.runner.store import RunDirectoryError

    if cache_dir and cache_dir.lower() == "none":
        return None, programs.ProgramStore(None)
    path = Path(cache_dir) if cache_dir else DEFAULT_CACHE_DIR
    if "\0" in str(path):  # only Python callers can pass one
        raise RunDirectoryError(f"--cache-dir {str(path)!r}: holds a NUL byte")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        message = f"--cache-dir {path}: cannot create it ({error.strerror or error})"
        raise RunDirectoryError(message) from None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return str(path), programs.ProgramStore(path / "r3jax-programs")


def print_error(error) -> None:
    print(f"r3jax: error: {error}", file=sys.stderr, flush=True)


def exit_at_once(message: str) -> None:
    """Exit with status 2 and ``message``, from any thread, whatever the main
    thread is doing (waiting inside XLA's C++, which no exception reaches)."""
    print_error(message)
    os._exit(2)


def _non_empty(value, option: str) -> str | None:
    """``value`` as a string, refusing an empty one as the command does."""
    from r3jax.runner.store import RunDirectoryError

    if value is None:
        return None
    text = os.fspath(value) if isinstance(value, os.PathLike) else str(value)
    if not text:
        raise RunDirectoryError(f"{option}: must not be empty")
    return text


class Prepared(NamedTuple):
    """A run checked and set up, before its directory is touched."""

    kind: Any  # r3jax.runner.kind.Kind
    config: Any
    source: str  # names the config in errors
    task: Any
    points: list  # r3jax.runner.cells.Point
    mesh: Any
    writer: bool  # whether this process writes the run directory
    processes: int
    report: Any  # report(line): a progress line, unless quiet
    start: float  # time.perf_counter() when the run began


def prepare(
    config, *, overrides, devices, max_memory, tensorboard, multi_host, quiet, start
) -> Prepared:
    """Load and check everything a run needs before its directory is touched:
    the XLA flags and the distributed runtime first (JAX reads them when its
    backend starts), then the config and its kind, the task, the sweep, the
    memory estimate and the devices."""
    from r3jax._xla import configure_cpu
    from r3jax.runner import cells, metrics, parallel
    from r3jax.runner.config import ConfigError
    from r3jax.runner.kind import lookup
    from r3jax.runner.memory import check_memory
    from r3jax.runner.sweep import sweep_size

    parallel.check_xla_flags()  # XLA aborts the process on some mistakes in it
    distributed = parallel.distributed_settings(**(multi_host or {}))
    configure_cpu()
    devices = () if devices is None else (f"devices={devices}",)
    config, source = load_config(config, (*overrides, *devices))
    kind = lookup(config.kind)  # its module was imported to build the config
    num_processes = parallel.initialize_distributed(distributed, exit_at_once)
    parallel.request_devices(config.devices, num_processes, config.trials)
    writer = parallel.is_writer()

    def report(message):
        if writer and not quiet:
            print(f"[{time.perf_counter() - start:6.1f} s] {message}", flush=True)

    task, _ = cells.make_task(config, source)
    kind.check(config, task, source)
    # From the sweep's size alone, before its points are built and checked
    # (minutes for a million).
    size = sweep_size(kind, config, source)
    check_memory(kind, config, task, size, source, max_memory)
    metrics.check_tensorboard(kind, tensorboard, config, source)
    points = cells.make_points(kind, config, task, source)
    try:
        mesh = parallel.trial_mesh(config.devices)
    except ValueError as error:
        raise ConfigError(source, "devices", str(error)) from None
    return Prepared(
        kind,
        config,
        source,
        task,
        points,
        mesh,
        writer,
        parallel.process_count(),
        report,
        start,
    )


def open_directory(run: Prepared, out, force: bool, cache, resources):
    """Lock the run directory (``None`` in a process that does not write it)
    and report where the run goes; returns ``(directory, out, code)``."""
    from r3jax.runner import cells
    from r3jax.runner.config import to_mapping
    from r3jax.runner.store import RunDirectory, check_run_path

    config = run.config
    out = Path(out) if out else Path("runs") / config.experiment
    if run.writer:
        check_run_path(out)
    code = cells.code_identity(run.kind, config, run.task, run.source)
    directory = (
        resources.enter_context(
            RunDirectory(out, to_mapping(config), force=force, code=code)
        )
        if run.writer
        else None
    )
    run.report(
        f"{config.experiment}: run directory {out}, {run.mesh.devices.size} "
        f"device(s) in {run.processes} process(es)"
        + (f", compilation cache {cache}" if cache else "")
    )
    return directory, out, code


def run_cells(run: Prepared, directory, progress, modules, timeline, finished):
    """Run every cell not ``finished`` (by name: ``(arrays, compile_s,
    run_s)``), saving each as it ends; returns ``(cells, timings)`` of all,
    in the config's order."""
    from r3jax.runner import cells as cell_tools
    from r3jax.runner import parallel

    config = run.config
    names = [cell_tools.cell_name(m) for m in config.episodes]
    results, timings = {}, {}
    for name, (arrays, compile_s, run_s) in finished.items():
        results[name] = arrays
        timings[name] = {"compile_seconds": compile_s, "run_seconds": run_s}
        run.report(f"{config.experiment} {name}: already done, skipped")

    def run_one(m):
        name = cell_tools.cell_name(m)
        cell = cell_tools.Cell(m, run.points, progress, run.mesh, timeline, modules)
        arrays, compile_s, run_s = run.kind.run_cell(config, run.task, cell)
        if run.writer:
            directory.save_cell(name, arrays, compile_s, run_s)
        run.report(
            f"{config.experiment} {name}: done (compile {compile_s:.1f} s, "
            f"run {run_s:.1f} s)"
        )
        results[name] = arrays
        timings[name] = {"compile_seconds": compile_s, "run_seconds": run_s}

    pending = [m for m in config.episodes if cell_tools.cell_name(m) not in finished]
    workers = parallel.concurrent_cells(run.mesh, len(pending))
    cell_tools.for_each_cell(run_one, pending, workers)
    return {n: results[n] for n in names}, {n: timings[n] for n in names}


def write_results(
    run: Prepared, directory, out, code, cells, timings, timeline, progress, drawer
) -> None:
    """The summary, CSV, learning curves and plots of a finished run, and the
    final table and warnings."""
    from r3jax.runner import plots, summary

    kind, config = run.kind, run.config
    result = summary.summarise(kind, config, run.task, cells, run.points)
    result["trials"] = config.trials
    result["r3jax_version"], result["code_digest"] = code.version, code.digest
    start = run.start
    result["timing"] = {
        "cells": timings,
        "devices": int(run.mesh.devices.size),
        "processes": run.processes,
        "process_seconds": time.perf_counter() - start,
        # [label, compile | run, start, end], seconds since the run began.
        "timeline": [
            [label, phase, begin - start, end - start]
            for label, phase, begin, end in timeline.records
        ],
    }
    progress.finish(cells)
    figures = plots.figures(kind, config, result)
    if drawer is not None:
        drawer.submit(figures)  # drawn there while the arrays are written here
    pngs = directory.finish(
        cells,
        summary.strict_json(result),  # non-finite numbers as null
        lambda path: plots.write(figures, path, drawer),
        summary.curves_csv(kind, config, cells, run.points),
        plots=[name for name, _ in figures],
    )
    run.report(
        f"wrote {out / 'summary.json'}, {out / 'arrays.npz'}, "
        f"{out / 'curves.csv'} and {', '.join(p.name for p in pngs)}"
    )
    print(summary.table(kind, result))
    for line in summary.run_warnings(result):  # the results are kept: exit 0
        print(f"r3jax: warning: {line}", file=sys.stderr, flush=True)


def run_experiment(
    config,
    *,
    out,
    overrides,
    cache_dir,
    devices,
    force,
    quiet,
    max_memory,
    tensorboard,
    multi_host,
    drawing_process,
    resources,
) -> Path | None:
    """:func:`r3jax.run`, holding what must last until the run ends in
    ``resources`` (a ``contextlib.ExitStack``); the run directory, or
    ``None`` where this process does not write it."""
    from r3jax.runner import cells, metrics, parallel, plots, programs

    start = time.perf_counter()
    out = _non_empty(out, "--out")
    devices = _non_empty(devices, "--devices")
    cache_dir = _non_empty(cache_dir, "--cache-dir")
    tensorboard = _non_empty(tensorboard, "--tensorboard")
    # An empty variable counts as unset.
    cache_dir = cache_dir or os.environ.get("R3JAX_CACHE_DIR") or None
    run = prepare(
        config,
        overrides=_overrides(overrides),
        devices=devices,
        max_memory=max_memory,
        tensorboard=tensorboard,
        multi_host=multi_host,
        quiet=quiet,
        start=start,
    )
    # Started first, so that it imports matplotlib while the cells compile.
    drawer = plots.DrawingProcess() if run.writer and drawing_process else None
    if drawer is not None:
        resources.callback(drawer.close)
    cache, store = enable_compilation_cache(cache_dir)
    # The run's programs go to its store, for the length of the run alone.
    resources.enter_context(programs.using(store))
    directory, out, code = open_directory(run, out, force, cache, resources)
    names = [cells.cell_name(m) for m in run.config.episodes]
    done = parallel.agree([run.writer and directory.has_cell(n) for n in names])
    finished = {
        name: directory.load_cell(name) if run.writer else ({}, 0.0, 0.0)
        for name, is_done in zip(names, done, strict=True)
        if is_done
    }
    # Progress lines, and metrics.jsonl and TensorBoard as the chunks finish.
    progress = resources.enter_context(
        metrics.Progress(
            run.report,
            run.kind,
            run.config,
            run.points,
            directory,
            tensorboard,
            {name: arrays for name, (arrays, _, _) in finished.items()},
        )
    )
    modules = cells.code_modules(run.kind, run.config, run.task, run.source)
    timeline = cells.Timeline()
    results, timings = run_cells(run, directory, progress, modules, timeline, finished)
    if not run.writer:
        return None
    write_results(
        run, directory, out, code, results, timings, timeline, progress, drawer
    )
    return out
