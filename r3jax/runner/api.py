"""The runner from Python: :func:`run`, :func:`load` and :func:`trial_keys`.

``r3jax.run(config)`` is ``r3jax run CONFIG``: the command parses its
command line and calls :func:`run`, so that a run from Python and one from
the shell are the same code, with the same checks, run directory and arrays
(bitwise, under the same XLA settings: :func:`run` applies
:func:`r3jax.configure_cpu`, as the command does, which takes effect only
before the process's first JAX computation). ``r3jax.load(run_dir)`` reads a
finished run back as the same :class:`RunResult`.

:func:`trial_keys` gives the keys the runner gives a cell's trials, so that
:func:`r3jax.make_train` with the scenario's hyper-parameters reproduces a
runner scenario from Python (``docs/extending.md`` maps each scenario name
to them).

Nothing here imports the runner until it is called: ``import r3jax`` stays
as light as it was.
"""

import contextlib
import csv
import dataclasses
import functools
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from r3jax.runner.keys import trial_keys
from r3jax.runner.stages import DICT_SOURCE, load_config

__all__ = ["DICT_SOURCE", "RunResult", "load", "load_config", "run", "trial_keys"]

#: The files of a run directory that :func:`load` reads.
SUMMARY_NAME, ARRAYS_NAME, CURVES_NAME = "summary.json", "arrays.npz", "curves.csv"


@dataclasses.dataclass(frozen=True, eq=False)
class RunResult:
    """A finished run directory, read back (:func:`run`, :func:`load`).

    Attributes:
      directory: the run directory.
      summary: the dict of ``summary.json`` (strict JSON: a number that is
        not finite is ``None``).

    ``arrays`` and ``curves`` are read from the directory on first use.
    """

    directory: Path
    summary: dict[str, Any]

    @functools.cached_property
    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``arrays.npz``, keys ``"M<m>/<name>"`` (e.g.
        ``"M5/expected_return"``, ``[S, T, L, A]`` for an iterated run)."""
        from r3jax.runner.store import RunDirectoryError

        path = self.directory / ARRAYS_NAME
        try:
            with np.load(path, allow_pickle=False) as stored:
                return {key: stored[key] for key in stored.files}
        except (OSError, ValueError) as error:
            raise RunDirectoryError(f"{path}: cannot be read ({error})") from None

    @functools.cached_property
    def curves(self) -> Any:
        """The rows of ``curves.csv``: a pandas ``DataFrame`` when pandas is
        installed, else a list of dicts (numbers as ``int`` or ``float``,
        ``True``/``False`` as booleans, anything else a string); no rows
        when the run wrote no ``curves.csv``."""
        path = self.directory / CURVES_NAME
        try:
            import pandas
        except ImportError:
            pandas = None
        if not path.exists():
            return pandas.DataFrame() if pandas else []
        if pandas is not None:
            return pandas.read_csv(path)
        with path.open(newline="", encoding="utf-8") as handle:
            return [
                {name: _csv_value(text) for name, text in row.items()}
                for row in csv.DictReader(handle)
            ]


def _csv_value(text: str) -> Any:
    """A ``curves.csv`` field as the value it was written from."""
    if text in ("True", "False"):
        return text == "True"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def load(run_dir: str | os.PathLike) -> RunResult:
    """The finished run in ``run_dir``, as :func:`run` returns it.

    Raises:
      RunDirectoryError: naming the directory when it holds no
        ``summary.json`` (no run, or one that has not finished: the file is
        written last), or the file when it cannot be read as JSON.
    """
    from r3jax.runner.store import RunDirectoryError

    directory = Path(run_dir)
    path = directory / SUMMARY_NAME
    if not path.is_file():
        raise RunDirectoryError(
            f"{directory}: no {SUMMARY_NAME}, so no finished run (the file is "
            "written last)"
        )
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise RunDirectoryError(f"{path}: cannot be read ({error})") from None
    if not isinstance(summary, dict):
        raise RunDirectoryError(f"{path}: does not hold a JSON object")
    # Absolute: the arrays and curves are read later, maybe from elsewhere.
    return RunResult(directory.absolute(), summary)


def run(
    config: str | os.PathLike | Mapping,
    *,
    out: str | os.PathLike | None = None,
    overrides: Iterable[str] = (),
    cache_dir: str | os.PathLike | None = None,
    devices: int | str | None = None,
    force: bool = False,
    quiet: bool = False,
    max_memory: str | None = None,
    tensorboard: str | os.PathLike | None = None,
    multi_host: Mapping[str, Any] | None = None,
    drawing_process: bool = False,
) -> RunResult | None:
    """Run an experiment into its run directory, as ``r3jax run`` does.

    Prints what the command prints (progress lines unless ``quiet``, the
    final table, and any ``r3jax: warning: ...`` on stderr) and returns the
    finished run, as :func:`load` reads it.

    Args:
      config: a YAML file (a path: an ``os.PathLike``, or a string that names
        a file, has a ``/`` or ends in ``.yaml`` or ``.yml``), the name of a
        preset (``"smoke"``, ``"fig6"``: :mod:`r3jax.runner.presets`), or a
        mapping of config keys, checked as a file's are (errors name it
        ``<dict>``; ``experiment`` defaults to ``"experiment"``).
      out: the run directory (``--out``); ``None``: ``runs/<experiment>``.
      overrides: ``key=value`` strings (``--set``), applied in order.
      cache_dir: JAX's compilation cache and r3jax's programs
        (``--cache-dir``); ``None``: ``R3JAX_CACHE_DIR``, else
        ``~/.cache/r3jax/jax``; ``"none"`` switches both off.
      devices: ``"auto"`` or a number of devices to shard the trials over
        (``--devices``; ``None``: the config's ``devices``).
      force: recompute every cell (``--force``).
      quiet: print only the final table (``--quiet``).
      max_memory: refuse a cell estimated above half of this size
        (``--max-memory``, e.g. ``"8G"``).
      tensorboard: also write the learning curves of ``metrics.jsonl`` into
        this directory as TensorBoard scalars (``--tensorboard``; needs
        ``r3jax[tensorboard]``; :mod:`r3jax.runner.metrics`).
      multi_host: the keyword arguments of
        :func:`r3jax.runner.parallel.distributed_settings` (``coordinator``,
        ``num_processes``, ``process_id``, ``auto``, ``timeout``), whose
        variables apply when they are not given; a coordinator that is not
        reached in time ends the process with status 2, as in the command.
      drawing_process: draw the PNGs in a process of their own, as the
        command does (default: here, with this process's matplotlib).

    Returns:
      The run (:class:`RunResult`); ``None`` in the processes of a
      multi-host run that do not write it (all but process 0).

    Raises:
      ConfigError: for a bad config, override or option (the message names
        the file, or ``<dict>``, and the key).
      RunDirectoryError: for a run directory or cache directory that cannot
        be used as asked.
      LaunchError: for bad multi-host settings or ``XLA_FLAGS``.
      TypeError: for a ``config`` that is no path, name or mapping, or
        ``overrides`` given as one string.
    """
    from r3jax.runner.stages import run_experiment

    # The run directory's lock is held until the run ends, however it ends.
    with contextlib.ExitStack() as resources:
        directory = run_experiment(
            config,
            out=out,
            overrides=overrides,
            cache_dir=cache_dir,
            devices=devices,
            force=force,
            quiet=quiet,
            max_memory=max_memory,
            tensorboard=tensorboard,
            multi_host=multi_host,
            drawing_process=drawing_process,
            resources=resources,
        )
    return None if directory is None else load(directory)
