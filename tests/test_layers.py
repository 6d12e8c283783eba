"""The layout is the architecture: no module imports from a layer above its own."""

from __future__ import annotations

import ast
from pathlib import Path

import slipviz

LEVELS = {
    "errors": -2,  # the root error and the warnings every layer raises
    "atomic": -1,  # file-writing primitives every layer uses
    "engine": -1,  # where many tasks run (local processes, Ray): every layer may fan work out
    "recordings": 0,
    "features": 1,
    "model": 2,
    "evaluation": 3,
    "labels": 3,
    "online": 4,
    "viz": 5,
    "demo": 6,
    "cli": 7,
}
ROOT = Path(slipviz.__file__).parent


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "slipviz" else None


def test_no_module_imports_from_a_layer_above():
    bad = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        own = rel.parts[0].removesuffix(".py")
        if own not in LEVELS:
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            elif isinstance(node, ast.ImportFrom) and node.level:
                continue  # relative imports stay inside their package
            for name in names:
                layer = _layer(name)
                if layer in LEVELS and LEVELS[layer] > LEVELS[own]:
                    bad.append(f"{rel}:{node.lineno} imports {name}")
    assert not bad, "\n".join(bad)


def test_every_package_has_a_level():
    packages = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    modules = {p.stem for p in ROOT.glob("*.py") if p.stem not in ("__init__", "__main__")}
    assert packages | modules <= set(LEVELS), (packages | modules) - set(LEVELS)


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _import_graph() -> dict[str, set[str]]:
    """module -> slipviz modules it imports, at any depth (function-level imports count: they run too)."""
    files = {_module_name(p): p for p in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            for target in targets:
                if target in files and target != module and not module.startswith(target + "."):
                    edges.add(target)  # a package's own __init__ is not an edge of its submodules
        graph[module] = edges
    return graph


def test_no_import_circle():
    graph = _import_graph()
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    circles: list[str] = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph[module]):
            if state.get(target) == 1:
                circles.append(" -> ".join(path[path.index(target):] + [target]))
            elif target not in state:
                visit(target, path + [target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert not circles, "import circles:\n" + "\n".join(circles)
