"""The layout is the architecture: no module imports from a layer above its own."""

from __future__ import annotations

import ast
from pathlib import Path

import slipviz

LEVELS = {
    "errors": -2,  # the root error and the warnings every layer raises
    "atomic": -1,  # file-writing primitives every layer uses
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
