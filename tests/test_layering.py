"""The package's layers import only downwards, and no import cycle exists.

nn <- data <- models <- datasets <- training <- cli: each layer imports only
itself and the layers before it. Every ``import`` statement counts, the lazy
ones inside functions included (a lazy import hides a cycle, it does not
remove it). The imports are read with :mod:`ast`, nothing is executed.
"""

import ast
import os
import os.path as osp
from typing import Dict, List, Optional, Sequence, Set, Tuple

PACKAGE_DIR = osp.join(osp.dirname(osp.dirname(osp.abspath(__file__))), "pyg_gorela")

#: Lowest first. A module belongs to the layer of its longest listed prefix.
LAYERS: Tuple[Tuple[str, Tuple[str, ...]], ...] = (
    # The package root runs on every import of a submodule: it may only pull
    # in the bottom layer.
    ("nn", ("pyg_gorela", "pyg_gorela.geometry", "pyg_gorela.nn", "pyg_gorela.performance")),
    ("data", ("pyg_gorela.data", "pyg_gorela.sim", "pyg_gorela.transforms")),
    (
        "models",
        ("pyg_gorela.models", "pyg_gorela.losses", "pyg_gorela.metrics", "pyg_gorela.testing", "pyg_gorela.viz"),
    ),
    ("datasets", ("pyg_gorela.datasets",)),
    ("training", ("pyg_gorela.training",)),
    ("cli", ("pyg_gorela.cli",)),
)

Edge = Tuple[str, str, int]  # (importing module, imported module, line)


def find_modules(package_dir: str) -> Dict[str, str]:
    r"""Dotted module name -> file, for every ``.py`` file under ``package_dir``."""
    root = osp.dirname(package_dir)
    modules = {}
    for folder, _, files in os.walk(package_dir):
        for name in files:
            if name.endswith(".py"):
                path = osp.join(folder, name)
                parts = osp.relpath(path, root)[:-3].split(os.sep)
                if parts[-1] == "__init__":
                    parts = parts[:-1]
                modules[".".join(parts)] = path
    return modules


def import_edges(modules: Dict[str, str]) -> List[Edge]:
    r"""Every import of one of ``modules`` by another, lazy ones included. ``from p import name`` is an
    import of ``p.name`` where that is a module, else of ``p``."""
    top = min(modules, key=len)
    edges = []
    for module, path in modules.items():
        is_package = path.endswith("__init__.py")
        with open(path) as f:
            tree = ast.parse(f.read(), path)
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the importing module's package
                    package = module.split(".")
                    package = package[: len(package) - node.level + (1 if is_package else 0)]
                    base = ".".join(package + ([base] if base else []))
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.append(sub if sub in modules else base)
            for target in targets:
                if target == top or target.startswith(top + "."):
                    # `import a.b.c` names a module; keep its longest known prefix
                    while target not in modules:
                        target = target.rpartition(".")[0]
                    if target != module:
                        edges.append((module, target, node.lineno))
    return edges


def layer_of(module: str, layers: Sequence[Tuple[str, Tuple[str, ...]]] = LAYERS) -> Optional[int]:
    best, best_len = None, -1
    for index, (_, prefixes) in enumerate(layers):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    return best


def upward_imports(edges: Sequence[Edge], layers=LAYERS) -> List[str]:
    names = [name for name, _ in layers]
    return [
        f"{src} ({names[layer_of(src, layers)]}) imports {dst} ({names[layer_of(dst, layers)]}), line {line}"
        for src, dst, line in edges
        if layer_of(dst, layers) > layer_of(src, layers)
    ]


def find_cycle(edges: Sequence[Edge]) -> Optional[List[str]]:
    r"""One import cycle as ``[a, b, ..., a]``, or None."""
    graph: Dict[str, Set[str]] = {}
    for src, dst, _ in edges:
        graph.setdefault(src, set()).add(dst)
    state: Dict[str, int] = {}  # 1: on the current path, 2: done
    path: List[str] = []

    def visit(node: str) -> Optional[List[str]]:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            cycle = visit(start)
            if cycle:
                return cycle
    return None


MODULES = find_modules(PACKAGE_DIR)
EDGES = import_edges(MODULES)


def test_every_module_has_a_layer():
    unplaced = sorted(m for m in MODULES if layer_of(m) is None)
    assert unplaced == [], f"add these modules to LAYERS in {__file__}: {unplaced}"


def test_imports_go_down_only():
    assert upward_imports(EDGES) == []


def test_no_import_cycle():
    assert find_cycle(EDGES) is None


def test_the_checks_see_lazy_upward_imports_and_cycles(tmp_path):
    package = tmp_path / "pkg"
    (package / "low").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "low" / "__init__.py").write_text("from pkg.low.a import f\n")
    (package / "low" / "a.py").write_text("def f():\n    from pkg import high\n    return high\n")
    (package / "high.py").write_text("from .low import a\nimport pkg.low.a\n")
    modules = find_modules(str(package))
    assert sorted(modules) == ["pkg", "pkg.high", "pkg.low", "pkg.low.a"]
    edges = import_edges(modules)
    assert sorted(edges) == [
        ("pkg.high", "pkg.low.a", 1),
        ("pkg.high", "pkg.low.a", 2),
        ("pkg.low", "pkg.low.a", 1),
        ("pkg.low.a", "pkg.high", 2),
    ]
    layers = (("low", ("pkg", "pkg.low")), ("high", ("pkg.high",)))
    assert upward_imports(edges, layers) == ["pkg.low.a (low) imports pkg.high (high), line 2"]
    assert find_cycle(edges) == ["pkg.high", "pkg.low.a", "pkg.high"]
