"""The house plan, checked: sensopt's packages form layers and every import goes down.

``LAYERS`` lists the layers from the top (the command line) to the bottom (the foundation).
A module belongs to the first layer that names its package (or itself). An import of
sensopt's own code, at the top of a file or inside a function, must go to the module's own
package or to a lower layer; packages that share a layer never import each other; no
import circle exists anywhere. Inside functions, sensopt's own modules are imported only by
the command line's start-up, the API's verbs and package ``__init__`` files, and by at most
``MAX_LATE`` other statements (each one for an optional or heavy dependency's sake). No
module is longer than ``MAX_LINES`` lines. docs/layout.md draws the same plan.
"""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: where each top-level package's files are (solvers/ installs as sensopt.solvers)
PACKAGES = {"sensopt": ROOT / "sensopt", "sensopt.solvers": ROOT / "solvers"}

#: top to bottom; packages on one line share a layer and never import each other
LAYERS = (
    ("sensopt.__main__",),
    ("sensopt.cli",),
    ("sensopt.api",),
    ("sensopt.report",),
    ("sensopt.sensitivity", "sensopt.export"),
    ("sensopt.closedloop",),
    ("sensopt.study",),
    ("sensopt.certification",),
    ("sensopt.criterion",),
    ("sensopt.bounds", "sensopt.sim"),
    ("sensopt.family",),
    ("sensopt.network", "sensopt.captures"),
    ("sensopt.results",),
    ("sensopt.solvers",),
    ("sensopt.vehicle",),
    ("sensopt.core", "sensopt._entry"),
)
#: the package's own __init__ (lazy exports by name, never imported by the layers)
TOP = "sensopt"
MAX_LATE = 20
MAX_LINES = 700
#: where function-level imports of sensopt's own modules are the rule, not the exception
LATE_ALLOWED = ("sensopt.cli", "sensopt.api", "sensopt.__main__")


def _modules() -> dict:
    """module name -> (path, is a package __init__)."""
    out = {}
    for pkg, folder in PACKAGES.items():
        for f in sorted(folder.rglob("*.py")):
            parts = list(f.relative_to(folder).with_suffix("").parts)
            init = parts[-1] == "__init__"
            if init:
                parts = parts[:-1]
            out[".".join([pkg, *parts])] = (f, init)
    return out


MODULES = _modules()


def _target(module: str, init: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if init else module.split(".")[:-1]
    base = base[: len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _own(name: str) -> str | None:
    """The sensopt module an import names (the longest known prefix), or None."""
    if name.startswith("solvers"):
        name = "sensopt." + name
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports():
    """(importer, imported, inside a function, line) for every import of sensopt's own code."""
    edges = []
    for module, (path, init) in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        late = set()
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                late.update(id(n) for n in ast.walk(fn))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                base = _target(module, init, node)
                # ``from pkg import mod`` imports the module; ``from mod import name``, the module
                targets = {_own(f"{base}.{a.name}") if f"{base}.{a.name}" in MODULES else _own(base)
                           for a in node.names}
            elif isinstance(node, ast.Import):
                targets = {_own(a.name) for a in node.names}
            else:
                continue
            for t in targets:
                if t and t != module:
                    edges.append((module, t, id(node) in late, node.lineno))
    return edges


EDGES = _imports()


def layer_of(module: str) -> int | None:
    best, where = -1, None
    for i, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".")) and len(n) > best:
                best, where = len(n), i
    return where


def package_of(module: str) -> str:
    for names in LAYERS:
        for n in names:
            if module == n or module.startswith(n + "."):
                return n
    return module


def test_every_module_has_a_layer():
    lost = [m for m in MODULES if m != TOP and layer_of(m) is None]
    assert not lost, f"modules in no layer (add their package to LAYERS): {lost}"


def test_imports_only_go_down():
    bad = []
    for a, b, late, line in EDGES:
        if a == TOP or b == TOP:
            continue
        la, lb = layer_of(a), layer_of(b)
        if package_of(a) == package_of(b):
            continue
        if la is None or lb is None or lb <= la:
            where = "sideways" if la == lb else "up"
            bad.append(f"{a}:{line} imports {b} ({where}{', in a function' if late else ''})")
    assert not bad, f"{len(bad)} imports that do not go down:\n" + "\n".join(sorted(bad))


def test_no_import_circle():
    graph = defaultdict(set)
    for a, b, _, _ in EDGES:
        graph[a].add(b)
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components, iteratively
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        while work:
            node, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        circles.append(sorted(comp))

    for v in sorted(MODULES):
        if v not in index:
            visit(v)
    assert not circles, f"import circles: {circles}"


def test_own_modules_are_imported_at_the_top():
    late = sorted(f"{a}:{line} imports {b}" for a, b, is_late, line in EDGES
                  if is_late and not MODULES[a][1] and not a.startswith(LATE_ALLOWED))
    assert len(late) <= MAX_LATE, (f"{len(late)} function-level imports of sensopt's own modules outside "
                                   f"cli/, api.py and __init__.py (at most {MAX_LATE}):\n" + "\n".join(late))


def test_no_module_is_longer_than_the_limit():
    long = {m: n for m, (p, _) in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"
