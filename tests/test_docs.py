"""``docs/extending.md`` stays true: every Python block runs, and prints what
the document says it prints.

A block's printed output is the first ``text`` block after it (before the
next Python block). Words, integers and shapes must match exactly; a number
with a decimal point must be finite, and in :data:`EXACT_SECTIONS` equal to
the printed one to its last digit (one unit of it, for the rounding of
another processor), since those numbers are the runner's, which the text
quotes. The blocks compile one learner each, and share one cache
directory, so that R³'s family example loads the runner example's
``make_train`` program instead of compiling it again.
"""

import math
import re
from pathlib import Path

import pytest

REPO = Path(__file__).parents[1]
DOC = REPO / "docs" / "extending.md"
TASK_FILE = REPO / "experiments" / "finite_plate.py"
#: Sections whose printed numbers are checked, not only their layout.
EXACT_SECTIONS = ("The runner from Python",)
#: A number with a decimal point (or an exponent), or a word that no finite
#: number prints as.
FLOAT = re.compile(r"-?\d+\.\d+(?:e[+-]?\d+)?|-?\d+e[+-]?\d+|\bnan\b|-?\binf\b")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```\n", re.S | re.M)


def _blocks() -> list[tuple[str, str, str | None]]:
    """``(section, code, printed or None)`` for each Python block, in order."""
    text = DOC.read_text(encoding="utf-8")
    fences = list(FENCE.finditer(text))
    headings = [  # not a comment line of a code block
        (m.start(), m.group(1))
        for m in re.finditer(r"^#+ (.*)$", text, re.M)
        if not any(f.start() < m.start() < f.end() for f in fences)
    ]
    blocks = []
    for fence in fences:
        language, body = fence.groups()
        if language == "python":
            section = max(h for h in headings if h[0] < fence.start())[1]
            blocks.append([section, body, None])
        elif language == "text" and blocks and blocks[-1][2] is None:
            blocks[-1][2] = body
    return [tuple(block) for block in blocks]


BLOCKS = _blocks()


def _matches(printed: str, expected: str, exact: bool) -> None:
    """Assert that ``printed`` has ``expected``'s words and layout, finite
    numbers, and with ``exact`` its numbers to their last printed digit."""
    assert FLOAT.split(printed) == FLOAT.split(expected), printed
    for got, want in zip(FLOAT.findall(printed), FLOAT.findall(expected), strict=True):
        assert math.isfinite(float(got)), printed
        if exact:
            decimals = len(want.partition(".")[2])
            assert abs(float(got) - float(want)) <= 1.01 * 10**-decimals, (got, want)


def test_every_example_has_a_block_and_the_output_it_prints():
    sections = [section for section, _, _ in BLOCKS]
    for family in ("R³'s family", "R3-basis", "PG and AIW-PG", "PGPE, IW-PGPE"):
        assert sum(section.startswith(family) for section in sections) == 1, family
    printed = [section for section, _, output in BLOCKS if output is not None]
    assert set(EXACT_SECTIONS) <= set(printed)
    assert len(printed) == 5


def test_the_example_task_is_the_shipped_file():
    (block,) = [code for section, code, _ in BLOCKS if section == "Writing a task"]
    assert block.strip() in TASK_FILE.read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """One persistent compilation cache for every block of the module."""
    return tmp_path_factory.mktemp("docs") / "cache"


@pytest.mark.parametrize(
    ("section", "code", "expected"),
    BLOCKS,
    ids=[re.sub(r"\W+", "-", section).strip("-") for section, _, _ in BLOCKS],
)
def test_the_block_runs_and_prints_what_the_text_says(
    section, code, expected, tmp_path, cache_dir, monkeypatch, capsys
):
    # A run writes runs/<experiment>/ where it is started, and its cache.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("R3JAX_CACHE_DIR", str(cache_dir))
    exec(compile(code, f"{DOC.name}: {section}", "exec"), {"__name__": "example"})
    printed = capsys.readouterr().out
    if expected is None:
        assert not re.search(r"\bnan\b|\binf\b", printed), printed
    else:
        _matches(printed, expected, section in EXACT_SECTIONS)


def _plugin_examples() -> dict[str, tuple[str, str]]:
    """``{file name: (module, config)}`` of the example plugins: a Python block
    whose first line names its file (``# mylearner.py``), and the first YAML
    block after it."""
    fences = list(FENCE.finditer(DOC.read_text(encoding="utf-8")))
    out = {}
    for i, fence in enumerate(fences):
        language, body = fence.groups()
        first = body.splitlines()[0]
        if language == "python" and re.fullmatch(r"# \w+\.py", first):
            config = next(f.group(2) for f in fences[i + 1 :] if f.group(1) == "yaml")
            out[first[2:]] = (body, config)
    return out


PLUGINS = _plugin_examples()


def test_the_document_has_a_learner_family_and_a_kind():
    assert set(PLUGINS) == {"mylearner.py", "mykind.py"}
    learner = PLUGINS["mylearner.py"][0].strip().splitlines()
    assert 10 <= len(learner) <= 40  # a complete family, short enough to read


@pytest.mark.parametrize("name", sorted(PLUGINS))
def test_the_example_plugin_runs_through_r3jax_run(
    name, tmp_path, cache_dir, monkeypatch, capsys
):
    """Written outside the package, named by import path, run by the command
    line: the run directory holds every scenario's (or the kind's) finite
    results."""
    import json

    from r3jax.runner import cli

    module, config = PLUGINS[name]
    (tmp_path / name).write_text(module)
    (tmp_path / "plugin.yaml").write_text(config)
    monkeypatch.chdir(tmp_path)
    argv = ["run", "plugin.yaml", "--quiet", "--cache-dir", str(cache_dir)]
    assert cli.main(argv) == 0
    summary = json.loads((tmp_path / "runs" / "plugin" / "summary.json").read_text())
    assert summary["non_finite"] == []
    if name == "mylearner.py":
        assert set(summary["return"]["5"]) == {"Tempered"}
        assert all(math.isfinite(j) for j in summary["return"]["5"]["Tempered"])
    else:
        assert len(summary["J"]) == 2 and all(math.isfinite(j) for j in summary["J"])
    assert "Tempered" in capsys.readouterr().out or name == "mykind.py"
