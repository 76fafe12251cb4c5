"""The architecture: one-way layers and no import cycles, read from every module's imports.

Every ``import`` and ``from ... import`` of the project's packages counts, at the top of a file
or inside a function: a lazy import does not make an upward dependency go away. The table is
the one of docs/design.md.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS: dict[str, int] = {
    "dynamics": 0,
    "controllers": 1,
    "sim": 2,
    "learned": 3,
    "planner": 4,
    "hydranext": 5,
    "bench": 5,
}
"""Each package's layer: it may import packages of a lower layer, and its own."""

APPLICATION = ("hydranext", "bench")
"""The top layer: the application and the benchmarks may import each other."""


def module_name(path: Path) -> str:
    """Return the dotted module name of a source file under ROOT."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    """Return every module of the project's packages, by name."""
    return {module_name(p): p for pkg in LAYERS for p in sorted((ROOT / pkg).rglob("*.py"))}


def imported_modules(name: str, path: Path, known: set[str]) -> list[tuple[str, int]]:
    """Return the project modules that ``name`` imports, with the line of each import.

    ``from package import name`` counts as importing ``package.name`` when that is a module,
    and ``package`` (its ``__init__``) otherwise.
    """
    is_package = path.name == "__init__.py"
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            targets = [
                f"{module}.{alias.name}" if f"{module}.{alias.name}" in known else module
                for alias in node.names
            ]
        else:
            continue
        for target in targets:
            while target and target not in known:  # ``import a.b.c`` of a non-module c
                target = target.rpartition(".")[0]
            if target and target.split(".")[0] in LAYERS:
                found.append((target, node.lineno))
    return found


def import_graph() -> dict[str, list[tuple[str, int]]]:
    """Return, for every project module, the project modules it imports."""
    modules = project_modules()
    known = set(modules)
    return {name: imported_modules(name, path, known) for name, path in modules.items()}


def allowed(importer: str, imported: str) -> bool:
    """Return whether a module of ``importer``'s package may import ``imported``."""
    a, b = importer.split(".")[0], imported.split(".")[0]
    if a == b or (a in APPLICATION and b in APPLICATION):
        return True
    return LAYERS[b] < LAYERS[a]


def cycles(graph: dict[str, list[tuple[str, int]]]) -> list[list[str]]:
    """Return the strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target, _ in graph.get(node, []):
            if target == node:
                continue
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_every_package_is_in_the_table():
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert packages == set(LAYERS)


def test_no_import_goes_up_a_layer(graph):
    upward = [
        f"{name} (line {line}) imports {target}"
        for name, targets in graph.items()
        for target, line in targets
        if not allowed(name, target)
    ]
    assert upward == []


def test_no_import_cycle(graph):
    assert cycles(graph) == []


def test_the_checks_see_what_they_check(tmp_path):
    """The reader finds imports inside functions, relative imports and cycles."""
    source = "import sim.runner\nfrom . import faults\n\ndef f():\n    from planner import guard\n"
    path = tmp_path / "probe.py"
    path.write_text(source)
    known = {"sim.runner", "sim.faults", "planner", "planner.guard", "sim.probe"}
    found = imported_modules("sim.probe", path, known)
    assert [t for t, _ in found] == ["sim.runner", "sim.faults", "planner.guard"]
    assert not allowed("sim._probe_", "planner.guard") and allowed("planner.guard", "sim.runner")
    assert cycles({"a": [("b", 1)], "b": [("c", 1)], "c": [("a", 1)], "d": [("a", 1)]}) == [
        ["a", "b", "c"]
    ]
