"""``kind: iterated``'s config: the loop's keys and those its learners declare.

The config class is made from declarations (:class:`r3jax.learn.family.Key`):
the loop's keys (:data:`LOOP_KEYS`) and every key of the built-in learner
families (:data:`r3jax.learn.family.BUILTIN`), so that each family owns the
keys it reads, their types, defaults, domains and meaning. A config naming a
user's family (``scenarios: [R3, mypkg.mylearner:FAMILY]``) gets a subclass
with that family's keys too.
"""

import dataclasses

from r3jax._importing import ContractError
from r3jax.core.domains import POSITIVE, check_field, check_range
from r3jax.learn import family as families
from r3jax.learn.family import Family, Key, Scenario
from r3jax.runner.config import BaseConfig, ConfigError, config_dir, positive

#: The keys of the loop itself, which every learner shares.
LOOP_KEYS = (
    Key("iterations", int, 30, "iterations per run (not stated in the paper)."),
    Key(
        "scenarios",
        tuple[str, ...],
        families.DEFAULT_SCENARIOS,
        "the learners to run, each under every trial's keys: a scenario of a "
        "built-in family (docs/runner.md lists them), nu=<value> for a fixed "
        "flattening, or package.module:NAME, every scenario of a user's "
        "family (r3jax.learn.family).",
    ),
    Key(
        "init_k",
        tuple[float, ...],
        (0.0, 0.1),
        "the initial gains are k ~ U[init_k[0], init_k[1]] elementwise (the "
        "paper's Sec. 4 draws U[0, 0.1]; Sec. 3.3 does not say, and we use the "
        "same range for the plate).",
        traced=True,
    ),
    Key(
        "init_sigma",
        float,
        0.2,
        "initial sigma (0.2 in Sec. 4); for PGPE, the initial exploration tau "
        "of every gain.",
        domain=POSITIVE,
        traced=True,
    ),
    Key(
        "chunk",
        int,
        0,
        "iterations per compiled call; progress is reported between calls. 0 "
        "runs the whole run in one call.",
    ),
)
#: Keys of the base config a sweep may vary (they enter every program as arrays).
BASE_TRACED = ("gamma", "sigma_floor")


def _field(key: Key):
    default = key.default
    if isinstance(default, dict):
        return dataclasses.field(default_factory=lambda: dict(default))
    return dataclasses.field(default=default)


def _make_class(name: str, keys: tuple[Key, ...], base: type) -> type:
    """A frozen dataclass deriving from ``base`` with a field per key, its
    docstring listing each key's meaning."""
    doc = "\n".join(f"      {key.name}: {key.doc}" for key in keys)
    cls = dataclasses.make_dataclass(
        name,
        [(key.name, key.hint, _field(key)) for key in keys],
        bases=(base,),
        frozen=True,
        namespace={
            "__doc__": "``kind: iterated``: whole learning runs in several "
            f"scenarios.\n\n    Attributes:\n{doc}\n    ",
            "__module__": __name__,
        },
    )
    return cls


def declared_keys(members: tuple[Family, ...]) -> tuple[Key, ...]:
    """The loop's keys and ``members``' (each once; a key two families share,
    such as the gradient learners' ``optimizer``, must be one declaration)."""
    keys: dict[str, Key] = {key.name: key for key in LOOP_KEYS}
    base = {f.name for f in dataclasses.fields(BaseConfig)}
    for member in members:
        for key in member.keys:
            if not isinstance(key, Key) or key.name in base:
                raise ContractError(
                    f"family {member.name!r}: its keys must be "
                    "r3jax.learn.family.Key values with names of their own (not "
                    f"a shared key: {', '.join(sorted(base))}), got {key!r}"
                )
            if key.name in keys and keys[key.name] != key:
                raise ContractError(
                    f"family {member.name!r}: key {key.name!r} is declared "
                    "differently by another family"
                )
            keys[key.name] = key
    return tuple(keys.values())


IteratedConfig = _make_class(
    "IteratedConfig", declared_keys(families.builtin()), BaseConfig
)
CONFIG = IteratedConfig


def user_families(scenarios, directory) -> tuple[Family, ...]:
    """The user families a ``scenarios`` list names by import path, each
    checked to declare keys of its own (:func:`declared_keys`).

    Raises:
      ContractError: naming the path of a family that cannot be loaded or
        declares a key badly.
    """
    out = []
    for name in scenarios:
        if isinstance(name, str) and families.is_path(name):
            member = families.load(name, directory)
            try:
                declared_keys((member,))
            except ContractError as error:
                raise ContractError(f"{name}: {error}") from None
            out.append(member)
    return tuple(out)


def config_class(raw: dict, source: str) -> type:
    """:data:`IteratedConfig`, or a subclass with the keys of the user families
    that ``raw``'s scenarios name."""
    scenarios = raw.get("scenarios", ())
    try:
        users = user_families(
            scenarios if isinstance(scenarios, list | tuple) else (), config_dir(source)
        )
        keys = declared_keys((*families.builtin(), *users))
    except ValueError as error:  # ContractError too
        raise ConfigError(source, "scenarios", str(error)) from None
    known = {f.name for f in dataclasses.fields(IteratedConfig)}
    extra = tuple(key for key in keys if key.name not in known)
    if not extra:
        return IteratedConfig
    return _make_class("IteratedConfig", extra, IteratedConfig)


def config_families(config) -> tuple[Family, ...]:
    """Every family whose keys ``config`` holds: the built-in ones, then the
    user families its scenarios name."""
    return (*families.builtin(), *user_families(config.scenarios, None))


def scenarios(config) -> list[tuple[Family, Scenario]]:
    """The scenarios a config runs, in its order, with their families: a user
    family's path stands for all its scenarios.

    Raises:
      ValueError: for a name no family knows.
    """
    out = []
    for name in config.scenarios:
        if families.is_path(name):
            member = families.load(name)
            out += [(member, scenario) for scenario in member.scenarios]
            continue
        found = families.scenario_of(name)
        if found is None:
            raise ValueError(
                f"unknown scenario {name!r}: use {', '.join(families.known_names())}, "
                "nu=<value>, or package.module:NAME of a learner family"
            )
        out.append(found)
    return out


def families_present(config) -> list[Family]:
    """The families of the config's scenarios, each once, in order of first
    appearance."""
    return list({id(member): member for member, _ in scenarios(config)}.values())


def scenario_names(config) -> list[str]:
    """The names of the config's scenarios, user families' expanded."""
    return [scenario.name for _, scenario in scenarios(config)]


def traced_keys(config) -> tuple[str, ...]:
    """What a sweep may vary in one program: the loop's traced keys, the base
    config's, and every family's (a mapping's entries as ``key.entry``)."""
    keys = declared_keys(config_families(config))
    loop = [key.name for key in LOOP_KEYS if key.traced]
    declared = [key.name for key in keys if key.traced and key not in LOOP_KEYS]
    entries = [f"{key.name}.{entry}" for key in keys for entry in key.traced_entries]
    return (*loop, *BASE_TRACED, *declared, *entries)


def _check_domains(config, keys: tuple[Key, ...], fail) -> None:
    for key in keys:
        if key.domain is None:
            continue
        try:
            check_field(key.name, getattr(config, key.name), key.domain)
        except ValueError as error:
            fail(key.name, str(error).removeprefix(key.name).lstrip())


def validate(config, fail, directory) -> None:
    """The loop's keys, the scenarios, and every family's keys (by domain,
    then by the family's own ``validate``)."""
    if config.iterations < 1:
        fail("iterations", f"must be a positive integer, got {config.iterations}")
    if config.chunk < 0:
        fail("chunk", f"must be 0 or a positive integer, got {config.chunk}")
    try:
        check_range("init_k", config.init_k)
    except ValueError:
        fail(
            "init_k",
            f"must be [low, high] with low <= high, got {list(config.init_k)}",
        )
    positive(config, "init_sigma", fail)
    if not config.scenarios:
        fail("scenarios", "must name at least one scenario")
    try:
        names = scenario_names(config)
    except ValueError as error:  # ContractError too
        fail("scenarios", str(error))
    if len(set(names)) != len(names):
        fail("scenarios", f"names repeat: {names}")
    members = config_families(config)
    keys = declared_keys(members)
    _check_domains(config, keys, fail)
    for member in members:
        member.validate(config, fail, directory)


def family_of(config, name: str) -> Family:
    """The family of the config's scenario called ``name``."""
    for member, scenario in scenarios(config):
        if scenario.name == name:
            return member
    raise ValueError(f"unknown scenario {name!r}")
