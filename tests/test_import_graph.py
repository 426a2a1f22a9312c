"""The package's import graph has no cycle, function-level imports included.

Every module of ``o2g_warp`` (with ``kernels``, ``export`` and ``stages``, installed under
its namespace by the ``package-dir`` mapping of ``pyproject.toml``) is parsed with ``ast``;
each ``import`` and ``from ... import`` anywhere in it (module level or inside a function,
relative ones resolved; ``if TYPE_CHECKING:`` blocks left out, they never run) becomes an
edge to the library module it names. A strongly connected component of more than one module,
or a module importing itself, is a cycle.
"""

from __future__ import annotations

import ast
import tomllib
from collections.abc import Iterable, Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def package_roots(pyproject: Path) -> dict[str, Path]:
    """Top-level package name -> folder, from ``[tool.setuptools] package-dir``."""
    tool = tomllib.loads(pyproject.read_text(encoding="utf-8"))["tool"]["setuptools"]
    return {name: pyproject.parent / folder for name, folder in tool["package-dir"].items()}


def module_files(roots: dict[str, Path]) -> dict[str, Path]:
    """Module name -> file of every ``.py`` file under the package folders."""
    out: dict[str, Path] = {}
    for name, folder in roots.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([name, *parts])] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement that can run, at any depth."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def imported_modules(module: str, path: Path, known: Iterable[str]) -> set[str]:
    """The library modules that ``module`` (source file ``path``) imports.

    ``from pkg import name`` counts as importing ``pkg.name`` when that is a module, else
    ``pkg``; modules outside ``known`` are ignored.
    """
    known = set(known)
    is_pkg = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: set[str] = set()
    for node in _imports(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                name = alias.name
                while name and name not in known:
                    name = name.rpartition(".")[0]
                if name:
                    out.add(name)
            continue
        if node.level:
            base = module.split(".")
            base = base if is_pkg else base[:-1]
            base = base[:len(base) - (node.level - 1)]
            target = ".".join([*base, *([node.module] if node.module else [])])
        else:
            target = node.module or ""
        for alias in node.names:
            sub = f"{target}.{alias.name}"
            if sub in known:
                out.add(sub)
            elif target in known:
                out.add(target)
    return out


def import_graph(roots: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> library modules it imports."""
    files = module_files(roots)
    return {m: imported_modules(m, p, files) for m, p in files.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph``: each strongly connected component of more than one
    module (sorted), and each module that imports itself (Tarjan's algorithm, iterative).
    """
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    top = stack.pop()
                    on_stack.discard(top)
                    comp.append(top)
                    if top == node:
                        break
                if len(comp) > 1 or node in graph.get(node, ()):
                    found.append(sorted(comp))
    return sorted(found)


def test_package_has_no_import_cycle() -> None:
    graph = import_graph(package_roots(REPO / "pyproject.toml"))
    assert "o2g_warp.geometry.pipeline" in graph and "o2g_warp.kernels.zsdf" in graph
    assert "o2g_warp.stages.run" in graph and "o2g_warp.export.usd" in graph
    # function-level imports count: the CLI imports the stage modules inside a function
    assert "o2g_warp.stage_common" in graph["o2g_warp.cli"]
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_kernels_import_nothing_of_the_library_but_kernels() -> None:
    graph = import_graph(package_roots(REPO / "pyproject.toml"))
    for module, deps in graph.items():
        if module.startswith("o2g_warp.kernels."):
            assert all(d.startswith("o2g_warp.kernels") for d in deps), (module, deps)


def test_library_does_not_import_the_oracles() -> None:
    graph = import_graph(package_roots(REPO / "pyproject.toml"))
    for module, deps in graph.items():
        if not module.startswith("o2g_warp.reference"):
            assert not any(d.startswith("o2g_warp.reference") for d in deps), (module, deps)


def test_cycle_finder_sees_a_cycle_through_a_function_level_import(tmp_path: Path) -> None:
    pkg = tmp_path / "src"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from .. import c\n    return c\n")
    (pkg / "c.py").write_text("import os\n\n\ndef g():\n    import pkg.a\n")
    (pkg / "d.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                              "    from pkg import a\nfrom pkg import d\n")
    (pkg / "e.py").write_text("from pkg import c\n")
    (tmp_path / "pyproject.toml").write_text('[tool.setuptools]\npackage-dir = {"pkg" = "src"}\n')
    graph = import_graph(package_roots(tmp_path / "pyproject.toml"))
    assert graph["pkg.sub.b"] == {"pkg.c"}
    assert graph["pkg.d"] == {"pkg.d"}
    assert cycles(graph) == [["pkg.a", "pkg.c", "pkg.sub.b"], ["pkg.d"]]
    assert cycles({"x": {"y"}, "y": set()}) == []
