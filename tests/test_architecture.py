"""The package's shape: its imports form no cycle (data flows one way down the pipeline) and no
module imports another module's private name. Every import counts, at module level or inside
a function, since a lazy import is still a dependency."""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO

PACKAGE = REPO / "lyapverify"


def module_files(root: Path = PACKAGE) -> dict[str, Path]:
    """``{"lyapverify.bounds.graph": path, ...}`` (a package is its ``__init__.py``)."""
    out = {}
    for p in root.rglob("*.py"):
        parts = list(p.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imported(mod: str, node: ast.AST, mods: dict[str, Path]) -> list[tuple[str, str | None]]:
    """``[(module, name or None)]`` that ``node`` (an import in ``mod``) refers to, inside
    the package; a ``from pkg import sub`` names the submodule."""
    if isinstance(node, ast.Import):
        pairs = [(a.name, None) for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            pkg = mod.split(".")
            if mods[mod].name != "__init__.py":
                pkg = pkg[:-1]
            pkg = pkg[: len(pkg) - (node.level - 1)]
            base = ".".join([*pkg, base] if base else pkg)
        pairs = [
            (f"{base}.{a.name}", None) if f"{base}.{a.name}" in mods else (base, a.name)
            for a in node.names
        ]
    out = []
    for target, name in pairs:
        while target and target not in mods:
            target = target.rpartition(".")[0]
        if target:
            out.append((target, name))
    return out


def import_graph(mods: dict[str, Path]) -> tuple[dict[str, set[str]], list[str]]:
    """The package's import edges and its imports of private names (``a imports b._x``)."""
    edges: dict[str, set[str]] = {m: set() for m in mods}
    private = []
    for mod, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for target, name in _imported(mod, node, mods):
                if target != mod:
                    edges[mod].add(target)
                if name and name.startswith("_") and not name.startswith("__") and target != mod:
                    private.append(f"{mod} imports {target}.{name}")
    return edges, private


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_package_imports_form_no_cycle():
    edges, _ = import_graph(module_files())
    assert cycles(edges) == []


def test_no_module_imports_another_modules_private_name():
    _, private = import_graph(module_files())
    assert private == []


def test_the_checks_find_a_planted_cycle_and_a_private_import(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("def f():\n    from pkg.c import _hidden\n")
    (pkg / "c.py").write_text("from . import a\n_hidden = 1\n")
    edges, private = import_graph(module_files(pkg))
    assert cycles(edges) == [["pkg.a", "pkg.c", "pkg.sub.b"]]
    assert private == ["pkg.sub.b imports pkg.c._hidden"]
