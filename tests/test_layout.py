"""The house's layout: imports that only run one way, and rooms of a size to read.

Every ``import`` of an r3jax module by another, at the top of a file or
inside a function, is an arrow. Modules are grouped in *rooms*: a package's
folder (``r3jax/runner``, ``r3jax/learn/families``, ...), and each module at
the top of the package on its own (``r3jax._xla``), with ``r3jax``'s own
``__init__``, the public face, a room of its own. Neither the modules nor
the rooms may form a circle: the arrows between rooms all run one way, down
from the runner to the learners, the tasks and the core. A plugin that the
runner finds by import path (a kind, a learner family) is named by a string,
not imported, so the runner's core does not depend on it.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).parents[1] / "r3jax"
#: The most lines a file may have.
MAX_LINES = 450


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def _imported(name: str, path: Path) -> set[str]:
    """The r3jax modules that ``name``'s file imports, anywhere in it."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # ``from a import b`` imports the module a.b when there is one.
            targets = [
                f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base
                for alias in node.names
            ]
        else:
            continue
        for target in targets:
            while target and target not in MODULES:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


GRAPH = {name: _imported(name, path) for name, path in MODULES.items()}


def _room(name: str) -> str:
    path = MODULES[name]
    if path.parent == PACKAGE:  # r3jax itself, and each top-level module
        return name
    return ".".join(path.parent.relative_to(PACKAGE.parent).parts)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in graph.get(node, ()):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return out


def test_the_graph_sees_the_imports():
    assert "r3jax.runner.config" in GRAPH["r3jax.runner.sweep"]
    assert "r3jax.learn.family" in GRAPH["r3jax.learn.families.r3"]
    assert "r3jax.runner.kind" in GRAPH["r3jax.runner.config"]  # inside a function


def test_no_module_imports_in_a_circle():
    assert _cycles(GRAPH) == []


def test_no_arrow_between_rooms_runs_back_up():
    rooms: dict[str, set[str]] = {}
    for name, targets in GRAPH.items():
        room = rooms.setdefault(_room(name), set())
        room.update(_room(target) for target in targets if _room(target) != _room(name))
    assert _cycles(rooms) == []


def test_the_runner_core_imports_no_kind_and_no_learner_family():
    core = [name for name in GRAPH if _room(name) == "r3jax.runner"]
    for name in core:
        plugins = {
            target
            for target in GRAPH[name]
            if target.startswith(("r3jax.runner.kinds", "r3jax.learn.families"))
        }
        assert not plugins, name


@pytest.mark.parametrize("name", sorted(MODULES), ids=str)
def test_no_file_is_longer_than_a_room_should_be(name):
    lines = MODULES[name].read_text().count("\n")
    assert lines <= MAX_LINES, f"{MODULES[name]}: {lines} lines"
