"""The shape of langsurf/splat: no import cycle, backends below their dispatcher, one module building the kernels.

Imports are read from the source (top-level and inside functions alike), so a lazy import that closes a cycle
counts as one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import langsurf.splat

SPLAT = Path(langsurf.splat.__file__).parent


def _splat_imports() -> dict[str, set[str]]:
    """Module name (e.g. "_cpu") -> the langsurf.splat modules it imports."""
    modules = {p.stem for p in SPLAT.glob("*.py") if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for name in modules:
        found: set[str] = set()
        for node in ast.walk(ast.parse((SPLAT / f"{name}.py").read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "langsurf.splat":
                found |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("langsurf.splat."):
                found.add(node.module.split(".")[2])
            elif isinstance(node, ast.Import):
                found |= {a.name.split(".")[2] for a in node.names if a.name.startswith("langsurf.splat.")}
        graph[name] = found & modules
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a path [a, b, ..., a], or None."""
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> list[str] | None:
        if node in path:
            return path[path.index(node) :] + [node]
        if node in done:
            return None
        for nxt in sorted(graph[node]):
            if found := visit(nxt, path + [node]):
                return found
        done.add(node)
        return None

    for start in sorted(graph):
        if found := visit(start, []):
            return found
    return None


def test_cycle_finder_finds_a_cycle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_no_import_cycle_in_splat() -> None:
    graph = _splat_imports()
    assert {"rasterize", "_cpu", "_torch_impl", "_gsplat", "contract", "kernels"} <= set(graph)
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_backends_and_losses_do_not_import_the_dispatcher_or_each_others_builds() -> None:
    graph = _splat_imports()
    for backend in ("_cpu", "_torch_impl", "_gsplat"):
        assert "rasterize" not in graph[backend], backend
    assert "_cpu" not in graph["losses"] and "kernels" in graph["losses"]


def test_one_module_builds_the_cpp_kernels() -> None:
    package = Path(langsurf.__file__).parent
    builders = sorted(str(p.relative_to(package)) for p in package.rglob("*.py") if "cpp_extension" in p.read_text())
    assert builders == ["splat/kernels.py"]


def test_rasterize_still_exports_the_render_types() -> None:
    from langsurf.splat import contract, rasterize

    assert rasterize.RenderCamera is contract.RenderCamera and rasterize.RenderOutput is contract.RenderOutput


def test_the_kernels_read_the_constants_they_are_given() -> None:
    import re

    from langsurf.splat.constants import KERNEL_CONSTANTS

    for source, constants in KERNEL_CONSTANTS.items():
        text = (SPLAT / "csrc" / source).read_text()
        for name in constants:  # each one checked by the #error guard and read as a constexpr
            assert re.search(rf"!defined\(LANGSURF_{name}\)", text) and re.search(rf"= LANGSURF_{name};", text), (source, name)
