"""The package's import graph: no cycle, and no stage module imports another (what stages share lives below)."""

from __future__ import annotations

import ast
from pathlib import Path


import langsurf

ROOT = Path(langsurf.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """{module: langsurf modules it imports}, read from the source (every import statement, wherever it is;
    `from pkg import name` counts as importing pkg.name when that is a module, else pkg)."""
    modules = {_module_name(p): p for p in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                edges.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                for a in node.names:
                    edges.add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base)
        graph[name] = {e for e in edges if e in modules and e != name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_no_stage_imports_another_stage() -> None:
    graph = import_graph()
    sideways = sorted(
        (m, dep) for m, deps in graph.items() if m.startswith("langsurf.stages.")
        for dep in deps if dep.startswith("langsurf.stages.")
    )
    assert sideways == []


def test_no_import_cycle() -> None:
    assert find_cycle(import_graph()) is None


def test_the_walker_sees_a_cycle_and_the_imports() -> None:
    graph = import_graph()
    assert "langsurf.scene_folder" in graph["langsurf.stages.render"]
    assert "langsurf.training.loop" in graph["langsurf.stages.train"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
