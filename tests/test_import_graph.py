"""The architecture as the imports say it: one-way between stages, no circles, `mvsa/` standalone.

Every ``import`` in ``mvsa/`` and ``mvsa_splat/`` is read from the source (also those inside
functions, which a runtime check would miss), resolved to a project module, and checked:
- ``mvsa`` imports nothing of ``mvsa_splat`` or nerfstudio;
- no module imports, directly or through others, a module that imports it back;
- a stage of ``mvsa_splat`` imports only its own stage and those below it
  (captures < precompute, raster < splat < meshing < cli/demo).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mvsa", "mvsa_splat")
STAGE_RANK = {
    "mvsa_splat.captures": 0,
    "mvsa_splat.precompute": 1,
    "mvsa_splat.raster": 1,
    "mvsa_splat.splat": 2,
    "mvsa_splat.meshing": 3,
}
TOP_LEVEL_RANK = 4  # mvsa_splat/cli.py, demo.py, __main__.py


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def imported_names(path: Path, name: str) -> set[str]:
    """Absolute dotted names of everything ``path`` imports (relative imports resolved)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return found


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for imported in imported_names(path, name):
            while imported and imported not in modules:  # `pkg.module.attr` -> `pkg.module`
                imported = imported.rpartition(".")[0]
            if imported and imported != name:
                targets.add(imported)
        graph[name] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in graph.get(node, ()):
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


def stage_rank(module: str) -> int | None:
    if not module.startswith("mvsa_splat"):
        return None
    for prefix, rank in STAGE_RANK.items():
        if module == prefix or module.startswith(prefix + "."):
            return rank
    return TOP_LEVEL_RANK if module != "mvsa_splat" else None


def test_the_cycle_finder_finds_a_planted_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_relative_imports_are_resolved(tmp_path):
    package = tmp_path / "pkg" / "sub"
    package.mkdir(parents=True)
    source = package / "mod.py"
    source.write_text("from ..other import thing\nfrom . import sibling\ndef f():\n    import lazy.module\n")
    assert imported_names(source, "pkg.sub.mod") == {
        "pkg.other", "pkg.other.thing", "pkg.sub", "pkg.sub.sibling", "lazy.module",
    }


def test_no_import_circles():
    graph = import_graph()
    assert len(graph) > 40  # the walk found the project
    assert cycles(graph) == []


def test_mvsa_is_standalone():
    modules = project_modules()
    for name, path in modules.items():
        if name.split(".")[0] != "mvsa":
            continue
        roots = {imported.split(".")[0] for imported in imported_names(path, name)}
        assert not roots & {"mvsa_splat", "nerfstudio", "gsplat", "open3d"}, f"{path} imports {sorted(roots)}"


@pytest.mark.parametrize("stage", sorted(STAGE_RANK))
def test_stages_import_only_downwards(stage):
    graph = import_graph()
    upward = [
        f"{source} -> {target}"
        for source, targets in graph.items()
        if stage_rank(source) is not None and (source == stage or source.startswith(stage + "."))
        for target in targets
        if (rank := stage_rank(target)) is not None and rank > STAGE_RANK[stage]
    ]
    assert upward == []
