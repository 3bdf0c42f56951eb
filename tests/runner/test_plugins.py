"""Kinds and learner families named by import path: what is refused, and how.

Every broken plugin is one line on stderr naming its path and what is wrong,
exit status 2, and no run directory, before anything compiles; the working
plugins of ``docs/extending.md`` run in ``tests/test_docs.py``.
"""

import textwrap

import pytest

from r3jax.learn import family
from r3jax.runner import cli
from r3jax.runner.config import ConfigError, from_mapping

#: A family that works: NIW's improver under a name of its own.
GOOD = """
from r3jax.learn import r3
from r3jax.learn.family import Family, Key, Scenario, loop_hyperparams

def hyperparams(config, task, params, scenario):
    return r3.hyperparams(task, **loop_hyperparams(config, params, scenario))

FAMILY = Family(
    name="copy",
    scenarios=(Scenario("Copy", 0.0),),
    keys=(Key("copy_scale", float, 1.0, "unused", traced=True),),
    improver=lambda config, static: r3.r3_improver(static),
    hyperparams=hyperparams,
)
"""

BROKEN = {
    "not a family": ("FAMILY = 3\n", "is not an r3jax.learn.family.Family"),
    "raises at import": ("raise RuntimeError('boom')\n", "RuntimeError: boom"),
    "no such name": ("X = 1\n", "has no attribute 'FAMILY'"),
    "hyperparams raise": (
        GOOD.replace(
            "    return r3.", "    raise ValueError('bad hp')\n    return r3."
        ),
        "hyperparams raised ValueError: bad hp",
    ),
    "improver fails to trace": (
        GOOD.replace(
            "improver=lambda config, static: r3.r3_improver(static)",
            "improver=lambda config, static: r3.r3_improver(static)._replace("
            "improve=lambda *args: 1 / 0)",
        ),
        "improver (traced) raised ZeroDivisionError",
    ),
    "repeated names": (
        GOOD.replace('(Scenario("Copy", 0.0),)', '(Scenario("A"), Scenario("A"))'),
        "scenario names must be distinct",
    ),
    "a shared key redeclared": (
        GOOD.replace('Key("copy_scale"', 'Key("gamma"'),
        "with names of their own",
    ),
}


def _run(tmp_path, module: str, config: str, monkeypatch):
    (tmp_path / "plugin.py").write_text(textwrap.dedent(module))
    (tmp_path / "c.yaml").write_text(config)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(__import__("sys").modules, "plugin", raising=False)
    return cli.main(["run", "c.yaml", "--cache-dir", "none"])


ITERATED = (
    "kind: iterated\ntrials: 2\nepisodes: [5]\nsteps: 5\niterations: 2\n"
    "eval_episodes: 4\nscenarios: [NIW, 'plugin:FAMILY']\n"
)


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_broken_family_is_one_line_and_no_run(tmp_path, monkeypatch, capsys, case):
    module, message = BROKEN[case]
    assert _run(tmp_path, module, ITERATED, monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "plugin:FAMILY" in err, err
    assert "key 'scenarios'" in err
    assert not (tmp_path / "runs").exists()


def test_a_family_s_keys_are_keys_of_the_config_with_their_types(tmp_path, monkeypatch):
    (tmp_path / "plugin.py").write_text(GOOD)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(__import__("sys").modules, "plugin", raising=False)
    raw = {"kind": "iterated", "scenarios": ["plugin:FAMILY"]}
    config = from_mapping({**raw, "copy_scale": 2})
    assert config.copy_scale == 2.0
    with pytest.raises(ConfigError, match="must be a number") as error:
        from_mapping({**raw, "copy_scale": "big"})
    assert error.value.key == "copy_scale"
    with pytest.raises(ConfigError, match="unknown key"):
        from_mapping({"kind": "iterated", "copy_scale": 2.0})  # not without it
    assert from_mapping({**raw, "sweep": {"copy_scale": [1.0, 2.0]}}).sweep


def test_unknown_scenarios_list_the_known_names():
    with pytest.raises(ConfigError, match="unknown scenario 'R4'") as error:
        from_mapping({"kind": "iterated", "scenarios": ["R3", "R4"]})
    assert all(name in str(error.value) for name in family.known_names())
    assert "package.module:NAME" in str(error.value)


KIND_BROKEN = {
    "lacks members": ("class Half:\n    CONFIG = None\n", "lacks METADATA"),
    "raises when made": (
        "class Bad:\n    def __init__(self):\n        raise OSError('no')\n",
        "its constructor raised OSError: no",
    ),
    "not importable": ("import no_such_module_anywhere\n", "cannot import"),
}


@pytest.mark.parametrize("case", sorted(KIND_BROKEN))
def test_a_broken_kind_is_one_line_and_no_run(tmp_path, monkeypatch, capsys, case):
    module, message = KIND_BROKEN[case]
    name = {"lacks members": "Half", "raises when made": "Bad"}.get(case, "X")
    config = f"kind: plugin:{name}\n"
    assert _run(tmp_path, module, config, monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "key 'kind'" in err, err
    assert not (tmp_path / "runs").exists()


def test_an_unknown_kind_lists_the_built_in_ones():
    with pytest.raises(ConfigError, match="one_step, iterated") as error:
        from_mapping({"kind": "three_step"})
    assert error.value.key == "kind"
