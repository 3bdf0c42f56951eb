"""Experiment configs: YAML files loaded into frozen, typed dataclasses.

Every key a config file may hold is a field below, with the type it must have
and a default. Unknown keys, wrong types and out-of-range values raise
:class:`ConfigError`, whose message names the file and the key. The keys that
the paper leaves open (``docs/design.md``, D9) are documented at their fields.

A config names its experiment *kind* and its *task* separately:

* ``kind: one_step | iterated | package.module:NAME`` (:mod:`r3jax.runner.kind`):
  the kind owns its config class, a subclass of :class:`BaseConfig` with the
  keys of its own, and their validation;
* ``task: plate | wam | package.module:Name`` (:mod:`r3jax.tasks`), with
  ``task_params:`` overriding the task's parameters by field name.

This module holds what every kind shares: the base keys, the coercion of
YAML values to the fields' types, and loading with ``key=value`` overrides.

``experiment`` is a free name: the run directory's default name, the plots'
titles and ``summary.json["experiment"]``. A ``sweep:`` block varies traced
keys inside one compiled program (:mod:`r3jax.runner.sweep`).
"""

import dataclasses
import math
import reprlib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from r3jax.core.iwcv import NORMALIZERS
from r3jax.core.returns import RETURN_TRANSFORMS
from r3jax.runner import safe_yaml


class ConfigError(ValueError):
    """A bad config: the message names the file and the offending key."""

    def __init__(self, source: str, key: str | None, message: str):
        self.source, self.key, self.message = source, key, message
        # repr: a key read from YAML may hold a newline, or not be a string.
        where = f"{source}: key {key!r}" if key is not None else source
        super().__init__(f"{where}: {message}")


_SHOWN = reprlib.Repr()  # keyword arguments need Python 3.12
_SHOWN.maxlist = _SHOWN.maxdict = 8
_SHOWN.maxstring = _SHOWN.maxother = _SHOWN.maxlong = 60


def shown(value: Any) -> str:
    """``repr(value)``, abbreviated for error messages (a config's list of
    10,000 items would otherwise make a line of 50 KB)."""
    return _SHOWN.repr(value)


TENTH_GRID = tuple(round(0.1 * i, 1) for i in range(11))
SWEEP_MODES = ("grid", "zip")


@dataclass(frozen=True)
class BaseConfig:
    """Keys shared by every experiment kind.

    Attributes:
      kind: ``one_step``, ``iterated`` or ``package.module:NAME``, a user's
        kind (:mod:`r3jax.runner.kind`; required).
      experiment: a free name for the run (default: the config file's name).
      task: ``plate`` (Sec. 3.3), ``wam`` (Sec. 4) or ``package.module:Name``,
        any object (or class, instantiated without arguments) that follows
        the task protocol of :mod:`r3jax.tasks.base`; see :mod:`r3jax.tasks`.
      task_params: overrides of the task's parameters, by field name (for the
        plate: ``init_low``/``init_high`` bound the initial state ``(x, xdot)``).
      seed: root of every random number of the run; the same config and seed
        reproduce identical arrays. In [0, 2**32): ``jax.random.key`` keeps
        32 bits, so any other seed would repeat one of these.
      trials: independent repetitions (the paper uses 20, or 10 for Fig. 9).
      episodes: the values of ``M`` to run, each once; each is one compiled
        cell.
      steps: ``N``, steps per episode.
      gamma: discount factor.
      folds: ``K`` of the K-fold IWCV; must divide every ``M``.
      nu_grid: IWCV candidates for ``nu``, each in [0, 1], in increasing
        order without repeats.
      normalizer: IWCV normaliser ``stable`` (the paper's), ``ordinary`` or
        ``pooled``. ``stable`` degenerates with one validation episode per
        fold (``docs/design.md``, D2), so the shipped configs use ``pooled``.
      eval_episodes: Monte Carlo episodes per estimate of the true expected
        return ``J(theta)`` (common random numbers across candidates).
      return_transform: how the EM learners (R^3's family, R3-basis, the
        one-step fit) weight an episode by its return: ``paper``, Eq. (9)'s
        ``-1 / (1e-5 + R)``, needs costs (every return above ``-2e-5`` gets
        the same weight; the run warns when any does); ``exp``, RWR's
        ``exp(beta (R - max R))`` with ``beta = 2 / std(R)`` over each
        update's fitted episodes, takes rewards of any sign and ignores a
        constant added to them (``docs/design.md``, D4 and D23).
      sigma_floor: lower bound on every learned ``sigma``.
      sweep: traced keys to vary, each mapped to a list of values: any key of
        the kind's traced keys (``r3jax presets``' configs list theirs), or
        ``task_params.<name>``. All points of a cell run in one program.
      sweep_mode: ``grid`` (every combination, the default) or ``zip``
        (the lists side by side; equal lengths).
      max_sweep_points: refuse sweeps of more points than this.
      devices: shard the trial axis over this many devices, at most one per
        trial; ``auto`` (the default) uses every accelerator, or one CPU
        device per core (at most one per trial) on a CPU-only machine (see
        :mod:`r3jax.runner.parallel`).
    """

    kind: str
    experiment: str = "experiment"
    task: str = "plate"
    task_params: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    trials: int = 20
    episodes: tuple[int, ...] = (5, 20)
    steps: int = 20
    gamma: float = 0.95
    folds: int = 5
    nu_grid: tuple[float, ...] = TENTH_GRID
    normalizer: str = "pooled"
    eval_episodes: int = 300
    return_transform: str = "paper"
    sigma_floor: float = 1e-3
    sweep: dict[str, Any] = field(default_factory=dict)
    sweep_mode: str = "grid"
    max_sweep_points: int = 10_000
    devices: int | str = "auto"


def coerce(value: Any, hint: Any, path: str) -> Any:
    """``value`` coerced to the type ``hint`` (``int``, ``float``, ``bool``,
    ``str``, ``tuple[X, ...]``, ``dict``, ``Any`` or a union of them), or
    ``TypeError`` saying what it must be."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(hint):
            try:
                return coerce(value, option, path)
            except TypeError:
                pass
        names = " or ".join(_type_name(o) for o in typing.get_args(hint))
        raise TypeError(f"must be {names}, got {shown(value)}")
    if origin is tuple:
        item = typing.get_args(hint)[0]
        if isinstance(value, int | float) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, list | tuple):
            raise TypeError(f"must be a list of {_type_name(item)}, got {shown(value)}")
        return tuple(coerce(v, item, path) for v in value)
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise TypeError(f"must be a mapping, got {shown(value)}")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise TypeError(f"must be true or false, got {shown(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"must be an integer, got {shown(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f"must be a number, got {shown(value)}")
        return _finite_float(value)
    if hint is str:
        if not isinstance(value, str):
            raise TypeError(f"must be a string, got {shown(value)}")
        return value
    raise TypeError(f"unsupported type {hint}")


INT32_MAX = 2**31 - 1

#: Every number a run computes with is float32 (JAX's default): a config float
#: must be finite there too.
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _finite_float(value: int | float) -> float:
    """``float(value)`` if it is finite and within float32's range, else
    ``TypeError`` (``.nan``, ``.inf`` and ``1e40`` are not numbers a run can use)."""
    try:
        number = float(value)
    except OverflowError:  # an integer beyond float64
        number = math.inf
    if not math.isfinite(number) or abs(number) > FLOAT32_MAX:
        raise TypeError(f"must be a finite number (float32), got {shown(value)}")
    return number


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", str(hint))


def positive(config, key: str, fail) -> None:
    """``fail`` unless ``config.key`` is positive, and still nonzero in float32,
    where runs compute."""
    value = getattr(config, key)
    if not np.float32(value) > 0:
        fail(key, f"must be positive (and nonzero in float32), got {value}")


def _check_counts(config: BaseConfig, fail) -> None:
    """The seed, the sizes and every integer: counts index int32 arrays."""
    if not 0 <= config.seed < 2**32:
        fail("seed", f"must lie in [0, 2**32), got {config.seed}")
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        items = value if isinstance(value, tuple) else (value,)
        if f.name != "seed" and any(type(v) is int and v > INT32_MAX for v in items):
            fail(f.name, f"must be at most {INT32_MAX}, got {value}")
    for key in ("trials", "steps", "eval_episodes"):
        if getattr(config, key) < 1:
            fail(key, f"must be a positive integer, got {getattr(config, key)}")
    if not config.episodes or any(m < 1 for m in config.episodes):
        fail("episodes", f"must be positive integers, got {list(config.episodes)}")
    if len(set(config.episodes)) != len(config.episodes):
        fail("episodes", f"values repeat: {list(config.episodes)}")
    if config.folds < 2:
        fail("folds", f"K must be at least 2, got {config.folds}")
    for m in config.episodes:
        if m % config.folds:
            fail("episodes", f"M = {m} is not divisible by K = {config.folds} folds")


def _check_estimators(config: BaseConfig, fail) -> None:
    """The IWCV grid and normaliser, the returns' transform, ``gamma`` and
    the floor on ``sigma``."""
    if not config.nu_grid or any(not 0.0 <= nu <= 1.0 for nu in config.nu_grid):
        fail("nu_grid", f"every nu must lie in [0, 1], got {list(config.nu_grid)}")
    if list(config.nu_grid) != sorted(set(config.nu_grid)):
        fail("nu_grid", f"must increase, without repeats, got {list(config.nu_grid)}")
    if config.normalizer not in NORMALIZERS:
        fail(
            "normalizer",
            f"must be one of {', '.join(NORMALIZERS)}, got {config.normalizer!r}",
        )
    if config.return_transform not in RETURN_TRANSFORMS:
        fail(
            "return_transform",
            f"must be one of {', '.join(RETURN_TRANSFORMS)}, got "
            f"{shown(config.return_transform)}",
        )
    if not 0.0 < config.gamma <= 1.0:
        fail("gamma", f"must lie in (0, 1], got {config.gamma}")
    positive(config, "sigma_floor", fail)


def _check_run(config: BaseConfig, fail) -> None:
    """The devices, the experiment's name, the task's and the sweep's form."""
    devices = config.devices
    if (isinstance(devices, str) and devices != "auto") or (
        isinstance(devices, int) and devices < 1
    ):
        fail("devices", f"must be 'auto' or a positive integer, got {devices!r}")
    if isinstance(devices, int) and devices > config.trials:
        fail(
            "devices",
            f"{devices} devices for {config.trials} trials: at most one "
            "device per trial (the others would only compute padding)",
        )
    experiment = config.experiment  # runs/<experiment>/ and every PNG's name
    if (
        experiment in ("", ".", "..")
        or "/" in experiment
        or "\\" in experiment
        or not experiment.isprintable()  # NUL and every other control character
    ):
        fail(
            "experiment",
            "must be a name of one path component (not empty, '.' or '..'; no "
            f"'/', '\\' or control characters), got {shown(experiment)}",
        )
    if not config.task:
        fail("task", "must name a task: plate, wam or package.module:Name")
    if config.sweep_mode not in SWEEP_MODES:
        fail("sweep_mode", f"must be grid or zip, got {config.sweep_mode!r}")
    if config.max_sweep_points < 1:
        fail("max_sweep_points", f"must be positive, got {config.max_sweep_points}")


def validate(kind, config: BaseConfig, source: str) -> None:
    """Check ``config``'s values: the shared keys here, then the kind's own
    (``kind.validate``). Raises :class:`ConfigError` naming the first bad key."""

    def fail(key, message):
        raise ConfigError(source, key, message)

    _check_counts(config, fail)
    _check_estimators(config, fail)
    _check_run(config, fail)
    kind.validate(config, fail, config_dir(source))


def config_dir(source: str) -> Path:
    """The folder of the config file ``source``, where a task or feature map
    named ``package.module:Name`` is looked for after the working directory
    (``"<config>"``, a config that is no file, gives the working directory)."""
    return Path(source).parent


def kind_of(raw: dict, source: str):
    """The kind (:mod:`r3jax.runner.kind`) a raw mapping's ``kind`` names."""
    from r3jax.runner import kind as kinds

    name = raw.get("kind")
    if name is None:
        known = ", ".join(kinds.BUILTIN)
        raise ConfigError(source, "kind", f"is required: one of {known}")
    try:
        return kinds.lookup(name, config_dir(source))
    except ValueError as error:  # ContractError too: one line naming the path
        raise ConfigError(source, "kind", str(error)) from None


def from_mapping(raw: Any, source: str = "<config>") -> BaseConfig:
    """Build and validate a config from a parsed YAML mapping."""
    if not isinstance(raw, dict):
        raise ConfigError(source, None, "the file must hold a YAML mapping of keys")
    kind = kind_of(raw, source)
    cls = kind.config_class(raw, source)
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    values = {"experiment": Path(source).stem or "experiment"}
    for key, value in raw.items():
        if key not in known:
            raise ConfigError(source, key, f"unknown key for kind {raw['kind']}")
        if key == "task" and isinstance(value, dict):
            raise ConfigError(
                source,
                key,
                "names the task (plate, wam or package.module:Name); parameter "
                "overrides go under task_params",
            )
        try:
            values[key] = coerce(value, hints[key], key)
        except TypeError as error:
            raise ConfigError(source, key, str(error)) from None
    config = cls(**values)
    validate(kind, config, source)
    return config


def mapping_keys(cls: type) -> tuple[str, ...]:
    """The keys of ``cls`` whose values are mappings (``task_params``,
    ``sweep``, ``optimizer``, ...), which dotted ``--set`` keys reach into."""
    hints = typing.get_type_hints(cls)
    return tuple(
        f.name
        for f in dataclasses.fields(cls)
        if hints[f.name] is dict or typing.get_origin(hints[f.name]) is dict
    )


def load(path: str | Path, overrides: tuple[str, ...] = ()) -> BaseConfig:
    """Read a YAML config file and apply ``key=value`` overrides (``--set``).

    An override's value is parsed as YAML (``trials=4``, ``episodes=[5]``);
    dotted keys reach into the ``task_params`` and ``sweep`` mappings
    (``task_params.init_high=[1, 0]``, ``sweep.init_sigma=[0.1, 0.2]``).
    """
    source = str(path)
    try:
        text = safe_yaml.read_text(path)
    except OSError as error:
        message = f"cannot read the file ({error.strerror})"
        raise ConfigError(source, None, message) from None
    except safe_yaml.TextFileError as error:
        raise ConfigError(source, None, str(error)) from None
    try:
        raw = safe_yaml.load(text)
    except safe_yaml.YAMLRefused as error:
        raise ConfigError(source, error.key, error.message) from None
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(source, None, f"malformed YAML{where}") from None
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise ConfigError(source, None, "the file must hold a YAML mapping of keys")
    return from_mapping(with_overrides(raw, overrides, source), source)


def with_overrides(raw: dict, overrides: tuple[str, ...], source: str) -> dict:
    """A copy of the raw mapping ``raw`` with ``key=value`` overrides
    (``--set``) applied, as :func:`load` applies them (``raw`` is left as
    it is)."""
    raw = dict(raw)
    for item in overrides:
        key, sep, text_value = item.partition("=")
        if not sep or not key:
            raise ConfigError(source, None, f"--set {item!r}: expected key=value")
        try:
            value = safe_yaml.load(text_value)
        except safe_yaml.YAMLRefused as error:
            raise ConfigError(source, key, f"--set value: {error.message}") from None
        except yaml.YAMLError:
            raise ConfigError(
                source, key, f"--set value {text_value!r} is not valid YAML"
            ) from None
        head, sep_sub, sub = key.partition(".")
        if head == "kind":
            raw[head] = value
            continue
        cls = kind_of(raw, source).config_class(raw, source)
        if head not in {f.name for f in dataclasses.fields(cls)}:
            raise ConfigError(source, key, "--set names no key of this config")
        if sep_sub:
            mappings = mapping_keys(cls)
            if head not in mappings:
                raise ConfigError(
                    source,
                    key,
                    f"--set: only {', '.join(mappings)} have sub-keys",
                )
            if not sub:
                raise ConfigError(source, key, f"--set: no key after '{head}.'")
            mapping = raw.get(head) or {}
            if not isinstance(mapping, dict):
                message = f"must be a mapping, got {shown(mapping)}"
                raise ConfigError(source, head, message)
            raw[head] = {**mapping, sub: value}
        else:
            raw[head] = value
    return raw


def to_mapping(config: BaseConfig) -> dict[str, Any]:
    """The resolved config as plain YAML-able data (every key, defaults too)."""

    def plain(value):
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return {f.name: plain(getattr(config, f.name)) for f in dataclasses.fields(config)}
