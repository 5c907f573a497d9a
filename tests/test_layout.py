"""The architecture as the imports show it (docs/design.md, "Code layout"): the engine knows no
faces, the domain libraries know no stages, stages do not serve each other as libraries, and no
module imports itself back through others."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.paths import ROOT

PACKAGES = ("pipeline", "stages", "visemesh", "studio")
# what each package may import of the others: pipeline is the engine; visemesh the domain
# libraries, which raise the engine's errors; stages and studio use both.
MAY_IMPORT = {
    "pipeline": set(),
    "visemesh": {"pipeline"},
    "stages": {"pipeline", "visemesh"},
    "studio": {"pipeline", "visemesh", "stages"},
}
LONGEST_MODULE_LINES = 600


def modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def imports_of(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project's modules `name` imports, at any depth of its code."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
        else:
            continue
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports_of(name, path, known) for name, path in known.items()}


def forbidden(graph: dict[str, set[str]]) -> list[str]:
    return sorted(
        f"{a} imports {b}"
        for a, targets in graph.items()
        for b in targets
        if b.split(".")[0] != a.split(".")[0] and b.split(".")[0] not in MAY_IMPORT[a.split(".")[0]]
    )


def cycles_in(graph: dict[str, set[str]]) -> list[str]:
    """Each import cycle found by a depth-first walk, as 'a -> b -> a'. The packages'
    __init__ files re-export their modules: a cycle through one is not a cycle of ideas, so
    they are left out of the walk."""
    edges = {
        a: {b for b in targets if b in graph and b not in PACKAGES}
        for a, targets in graph.items()
        if a not in PACKAGES
    }
    state: dict[str, int] = {}
    cycles: list[str] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(path[path.index(nxt) :] + [nxt]))
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for start in sorted(edges):
        if start not in state:
            visit(start, [start])
    return cycles


def test_each_package_imports_only_what_it_may(graph):
    assert not forbidden(graph)


def test_no_stage_imports_another_stage(graph):
    shared = {"stages", "stages.session_schema", "stages.mappings", "stages.commands"}
    wrong = sorted(
        f"{a} imports {b}"
        for a, targets in graph.items()
        for b in targets
        if a.startswith("stages.")
        and b.startswith("stages.")
        and a not in shared
        and b not in shared
    )
    assert not wrong


def test_no_import_cycles(graph):
    assert not cycles_in(graph)


def test_modules_hold_one_idea_each_by_their_length():
    long = sorted(
        f"{path.relative_to(ROOT)}: {n} lines"
        for path in modules().values()
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > LONGEST_MODULE_LINES
    )
    assert not long


def test_the_checks_find_a_forbidden_import_and_a_cycle(tmp_path):
    """On a made-up tree: a library importing a stage, and two stages importing each other."""
    (tmp_path / "a.py").write_text("from visemesh import b\n")
    (tmp_path / "b.py").write_text("import stages.c\n")
    (tmp_path / "c.py").write_text("from . import d\n")
    (tmp_path / "d.py").write_text("def f():\n    from stages.c import g\n")
    known = {
        "visemesh.a": tmp_path / "a.py",
        "visemesh.b": tmp_path / "b.py",
        "stages.c": tmp_path / "c.py",
        "stages.d": tmp_path / "d.py",
    }
    graph = {name: imports_of(name, path, known) for name, path in known.items()}
    assert graph == {
        "visemesh.a": {"visemesh.b"},
        "visemesh.b": {"stages.c"},
        "stages.c": {"stages.d"},
        "stages.d": {"stages.c"},
    }
    assert forbidden(graph) == ["visemesh.b imports stages.c"]
    assert cycles_in(graph) == ["stages.c -> stages.d -> stages.c"]
