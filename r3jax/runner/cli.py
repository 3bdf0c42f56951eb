"""``r3jax run CONFIG [key=value ...] [--out DIR] [--set key=value ...] [--force]``.

``CONFIG`` is a YAML file, or the name of a shipped preset (``r3jax run
fig6``; ``r3jax presets`` lists them, :mod:`r3jax.runner.presets`).

Exit status: 0 on success, 2 for a bad config or command line (one line on
stderr, naming the file and key), 130 after Ctrl-C (finished cells are kept and
the next run resumes from them), 1 for anything else.
"""

import argparse
import gc
import os
import sys

from r3jax.runner import presets, provenance
from r3jax.runner.config import ConfigError
from r3jax.runner.parallel import LaunchError
from r3jax.runner.stages import DEFAULT_CACHE_DIR, print_error
from r3jax.runner.store import RunDirectoryError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # exit status 2 with a one-line message
        self.exit(2, f"r3jax: error: {message}\n")


#: ``--help`` text: plain words (the module docstring is reST).
DESCRIPTION = (
    "Reward-weighted Regression with sample Reuse (Hachiya, Peters and "
    "Sugiyama 2009): run the paper's experiments from YAML configs."
)
EXIT_STATUS = (
    "exit status: 0 on success; 2 for a bad config or command line (one line "
    "on stderr naming the file and key, and no run directory created); 130 "
    "after Ctrl-C (finished cells are kept, and the next run resumes from "
    "them); 1 for anything else."
)


def _non_empty(text: str) -> str:
    if not text:
        raise argparse.ArgumentTypeError("must not be empty")
    return text


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="r3jax", description=DESCRIPTION, epilog=EXIT_STATUS)
    parser.add_argument(
        "--version", action="version", version=f"%(prog)s {provenance.version()}"
    )
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser(
        "run",
        help="run the experiment a YAML config (or a preset) describes",
        description="Run the experiment a YAML config describes into a run "
        "directory (see docs/runner.md).",
        epilog=EXIT_STATUS,
    )
    run.add_argument(
        "config",
        help="a YAML config file, or the name of a preset (r3jax presets lists "
        "them); a path when it names a file, has a '/' or ends in .yaml or .yml",
    )
    run.add_argument(
        "overrides",
        nargs="*",
        metavar="KEY=VALUE",
        help="override a config key, as --set does (applied before the --set "
        "ones): r3jax run fig6 trials=4 episodes=[5]",
    )
    run.add_argument(
        "--out",
        type=_non_empty,
        metavar="DIR",
        help="run directory (default: runs/<config name>)",
    )
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key (YAML value); repeatable",
    )
    run.add_argument(
        "--force",
        action="store_true",
        help="recompute every cell, discarding the directory's results",
    )
    run.add_argument(
        "--cache-dir",
        type=_non_empty,
        # An empty variable counts as unset; an empty option is refused.
        default=os.environ.get("R3JAX_CACHE_DIR") or None,
        metavar="DIR",
        help=f"JAX compilation cache (default {DEFAULT_CACHE_DIR}; "
        "'none' disables; env R3JAX_CACHE_DIR)",
    )
    run.add_argument(
        "--devices",
        type=_non_empty,
        metavar="auto|N",
        help="shard trials over 'auto' or N devices, N at most the number of "
        "trials (overrides the config's devices key); on a CPU-only machine "
        "r3jax creates N CPU devices, whatever the number of cores",
    )
    run.add_argument("--quiet", action="store_true", help="print only the final table")
    run.add_argument(
        "--tensorboard",
        type=_non_empty,
        metavar="DIR",
        help="also write the learning curves of metrics.jsonl to DIR as "
        "TensorBoard scalars (needs: pip install 'r3jax[tensorboard]')",
    )
    run.add_argument(
        "--max-memory",
        metavar="SIZE",
        help="refuse a cell whose estimated memory exceeds half of SIZE "
        "(e.g. 8G; default: the memory available now)",
    )
    group = run.add_argument_group(
        "multi-host", "call jax.distributed.initialize (see docs/scaling.md)"
    )
    group.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="coordinator address (env JAX_COORDINATOR_ADDRESS)",
    )
    group.add_argument(
        "--num-processes", type=int, help="number of processes (env JAX_NUM_PROCESSES)"
    )
    group.add_argument(
        "--process-id", type=int, help="this process's id (env JAX_PROCESS_ID)"
    )
    group.add_argument(
        "--distributed",
        action="store_true",
        help="initialise with JAX's cluster auto-detection",
    )
    group.add_argument(
        "--coordinator-timeout",
        metavar="SECONDS",
        help="how long the processes may take to connect before the run gives "
        "up with exit status 2 (default 300; env R3JAX_COORDINATOR_TIMEOUT)",
    )
    commands.add_parser(
        "presets",
        help="list the shipped configs, which 'r3jax run NAME' runs by name",
        description="List the configs shipped with r3jax, with a line on each: "
        "'r3jax run NAME' runs one from any directory.",
    )
    return parser


#: How a config key is overridden on the command line.
OVERRIDE_HINT = "set a config key with key=value after the config, or --set key=value"


def _is_override(argument: str) -> bool:
    """Whether a command-line argument is a ``key=value`` config override."""
    key, equals, _ = argument.partition("=")
    return bool(equals and key) and not key.startswith("-")


def _unrecognized(arguments: list[str], argv: list[str]) -> str:
    """The error for ``arguments`` of the command line ``argv`` that ``r3jax
    run`` does not know, suggesting the override an unknown ``--key value``
    or ``--key=value`` option was meant to be (``--eval-episodes 4`` becomes
    ``eval_episodes=4``)."""
    arguments = sorted(arguments, key=argv.index)  # as given
    message = f"unrecognized arguments: {' '.join(arguments)}"
    for argument in arguments:
        if argument.startswith("--") and len(argument) > 2:
            name, equals, value = argument[2:].partition("=")
            if not equals:
                # argparse took the value for a positional argument, or left it.
                following = argv[argv.index(argument) + 1 :][:1]
                given = following and not following[0].startswith("-")
                value = following[0] if given else "VALUE"
            example = f"{name.replace('-', '_')}={value}"
            return f"{message}; {OVERRIDE_HINT}, e.g. {example}"
    return f"{message}; {OVERRIDE_HINT}"


def parse(argv: list[str] | None) -> argparse.Namespace:
    """The command line ``argv`` parsed; exits with status 2 and one line
    for a bad one.

    ``run``'s ``key=value`` arguments may come anywhere after the config,
    between options too; they are gathered, in order, into ``args.set``
    ahead of the ``--set`` ones. Any other argument it does not know is an
    error that suggests the override it may have meant.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _parser()
    args, unknown = parser.parse_known_args(argv)
    if args.command == "run":
        # In the order given: argparse gives every positional argument after
        # the config to args.overrides until an option comes, the rest later.
        given = [*args.overrides, *unknown]
        unknown = [argument for argument in given if not _is_override(argument)]
        overrides = [argument for argument in given if _is_override(argument)]
        args.set = [*overrides, *args.set]
        if unknown:
            parser.error(_unrecognized(unknown, argv))
    elif unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    return args


def run(args, drawing_process: bool = False) -> int:
    """Run the parsed ``r3jax run`` command line: :func:`r3jax.run` with
    its options (:mod:`r3jax.runner.api`)."""
    from r3jax.runner import api

    api.run(
        args.config,
        out=args.out,
        overrides=args.set,
        cache_dir=args.cache_dir,
        devices=args.devices,
        force=args.force,
        quiet=args.quiet,
        max_memory=args.max_memory,
        tensorboard=args.tensorboard,
        multi_host=dict(
            coordinator=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
            auto=args.distributed,
            timeout=args.coordinator_timeout,
        ),
        drawing_process=drawing_process,
    )
    return 0


def main(argv: list[str] | None = None, drawing_process: bool = False) -> int:
    """Run the command line ``argv``; returns the exit status.

    ``drawing_process``: draw the PNGs in a process of their own
    (:class:`r3jax.runner.plots.DrawingProcess`), as the command does; by
    default they are drawn here, with this process's matplotlib settings.
    """
    args = parse(argv)
    if args.command == "presets":
        print(presets.listing())
        return 0
    try:
        return run(args, drawing_process)
    except (ConfigError, RunDirectoryError, LaunchError) as error:
        print_error(error)
        return 2
    except KeyboardInterrupt:
        print(
            "r3jax: interrupted; finished cells are kept, rerun to resume",
            file=sys.stderr,
            flush=True,
        )
        return 130


def command(argv: list[str] | None = None) -> int:
    """The ``r3jax`` command and ``python -m r3jax``: :func:`main` with a
    drawing process, and the cyclic garbage collector kept off what lives
    until the process ends. It must be the last thing its process does.

    The collector's full passes walk every tracked object, and JAX's modules
    hold millions. ``gc.freeze()`` moves every object alive now out of its
    reach: first the modules imported so far (JAX's among them), which the
    process keeps to its end anyway, so that the collections during a run
    walk only what the run made; then, once :func:`main` has returned, with
    every result written and closed and the run directory's lock released,
    everything, so that Python's shutdown skips its final full pass (what
    that saves is in benchmarks/README.md). Frozen
    objects are never collected, garbage among them included, so a process
    that goes on after this would keep them: Python code calls :func:`main`,
    which leaves the collector alone.
    """
    gc.freeze()
    status = main(argv, drawing_process=True)
    gc.freeze()
    return status


if __name__ == "__main__":
    sys.exit(command())
