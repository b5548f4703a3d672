"""The package's shape: no import cycles among ekstretch's modules, and every subpackage says
what it is for (a docstring) and what is public (``__all__``).

The import graph is read statically with :mod:`ast` (nothing is imported): the imports that
run when a module is imported — at module level, in module-level ``if``/``try``/``with``
blocks and in class bodies — and not those inside functions (a function-level lazy import is
allowed: it runs after every module is loaded) nor those under ``if TYPE_CHECKING:``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "ekstretch"

# subpackages whose __init__ their owners are still rewriting: remove a name once its
# __init__ has a docstring and __all__ (the test below fails to say so)
PENDING_INIT: set[str] = set()


def _modules(src: Path = SRC) -> dict[str, tuple[Path, bool]]:
    """Dotted module name → (file, is a package's __init__)."""
    out = {}
    for path in sorted((src / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(src).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        out[".".join(parts)] = (path, is_pkg)
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_time_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """The import statements that run when the module is imported."""
    found: list[ast.Import | ast.ImportFrom] = []
    stack: list[ast.stmt] = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.append(node)
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                stack.extend(node.body)
            stack.extend(node.orelse)
        elif isinstance(node, ast.Try):
            stack.extend(node.body + node.orelse + node.finalbody)
            for handler in node.handlers:
                stack.extend(handler.body)
        elif isinstance(node, ast.With | ast.ClassDef):
            stack.extend(node.body)
    return found


def import_graph(src: Path = SRC) -> dict[str, set[str]]:
    """Module → the ekstretch modules it imports at import time (``from a.b import c`` counts
    as an import of ``a.b.c`` when that is a module, else of ``a.b``)."""
    mods = _modules(src)
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, (path, is_pkg) in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        package = mod if is_pkg else mod.rpartition(".")[0]
        for node in _import_time_imports(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.append(sub if sub in mods else base)
            for target in targets:
                while target and target not in mods:
                    target = target.rpartition(".")[0]
                if target and target != mod:
                    graph[mod].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def _describe(cycle: list[str], graph: dict[str, set[str]]) -> str:
    members = set(cycle)
    return "; ".join(f"{m} → {', '.join(sorted(graph[m] & members))}" for m in cycle)


def test_cycle_finder_finds_a_planted_cycle_and_ignores_lazy_and_type_only_imports(tmp_path):
    pkg = tmp_path / PACKAGE
    (pkg / "a").mkdir(parents=True)
    (pkg / "__init__.py").write_text('"""x."""\n')
    (pkg / "a" / "__init__.py").write_text('"""a."""\n')
    (pkg / "a" / "one.py").write_text("from ekstretch.a import two\n")
    (pkg / "a" / "two.py").write_text("from . import three\n")
    (pkg / "a" / "three.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ekstretch.a import one\n"
        "def f():\n    from ekstretch.a import one\n")
    g = import_graph(tmp_path)
    assert g["ekstretch.a.one"] == {"ekstretch.a.two"}
    assert g["ekstretch.a.two"] == {"ekstretch.a.three"}
    assert g["ekstretch.a.three"] == set()
    assert cycles(g) == []
    (pkg / "a" / "three.py").write_text("try:\n    import ekstretch.a.one as one\nexcept "
                                        "ImportError:\n    one = None\n")
    g = import_graph(tmp_path)
    assert cycles(g) == [["ekstretch.a.one", "ekstretch.a.three", "ekstretch.a.two"]]


def test_no_import_cycles():
    graph = import_graph()
    assert len(graph) > 50 and sum(map(len, graph.values())) > 100  # the graph was read
    found = cycles(graph)
    assert not found, "import cycles (module → modules it imports in the cycle): " + " | ".join(
        _describe(c, graph) for c in found)


def _subpackages() -> list[str]:
    return sorted(p.parent.name for p in (SRC / PACKAGE).glob("*/__init__.py"))


@pytest.mark.parametrize("name", _subpackages())
def test_subpackage_init_has_docstring_and_all(name):
    path = SRC / PACKAGE / name / "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"))
    doc = ast.get_docstring(tree) or ""
    all_nodes = [n for n in tree.body if isinstance(n, ast.Assign)
                 and any(isinstance(t, ast.Name) and t.id == "__all__" for t in n.targets)]
    ok = bool(all_nodes) and len(doc) > len(f"{name} subpackage.")
    if name in PENDING_INIT:
        assert not ok, f"{name}/__init__.py now has a docstring and __all__: remove it from " \
                       "PENDING_INIT"
        return
    assert len(doc) > len(f"{name} subpackage."), f"{path}: say what the subpackage is for"
    assert all_nodes, f"{path}: declare what is public in __all__"
    names = ast.literal_eval(all_nodes[0].value)
    assert isinstance(names, list | tuple) and all(isinstance(n, str) for n in names)
    assert len(set(names)) == len(names), f"{path}: __all__ has duplicates"
    defined = {n.id for node in ast.walk(tree) if isinstance(node, ast.Assign | ast.AnnAssign)
               for n in (node.targets if isinstance(node, ast.Assign) else [node.target])
               if isinstance(n, ast.Name)}
    defined |= {a.asname or a.name for node in ast.walk(tree)
                if isinstance(node, ast.ImportFrom) for a in node.names}
    defined |= {n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)}
    for n in names:
        is_module = (path.parent / f"{n}.py").exists() or (path.parent / n / "__init__.py").exists()
        assert n in defined or is_module, f"{path}: __all__ names {n!r}, which is neither " \
                                          "defined there nor a submodule"
