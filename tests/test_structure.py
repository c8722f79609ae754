"""The package's structure (STYLE.md, "The layout we aim for"), read from the
source with ``ast``, nothing imported:

* no import cycle between the package's modules;
* no private name (leading underscore) reached from another subpackage;
* no function or method longer than 120 lines;
* every subpackage ``__init__.py`` only re-exports.

Each test names every violation (file:line), not just the first.
"""

import ast
import pathlib
import sys
from collections import defaultdict

import pytest

import msd_casadi

PACKAGE = pathlib.Path(msd_casadi.__file__).parent
ROOT = PACKAGE.name  # "msd_casadi"
MAX_FUNCTION_LINES = 120


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {
    _module_name(p): p for p in sorted(PACKAGE.rglob("*.py")) if "__pycache__" not in p.parts
}
PACKAGES = {name for name, p in MODULES.items() if p.name == "__init__.py"}
TREES = {name: ast.parse(p.read_text(), filename=str(p)) for name, p in MODULES.items()}


def _where(module: str, node: ast.AST) -> str:
    return f"{MODULES[module].relative_to(PACKAGE.parent)}:{node.lineno}"


def _package_of(module: str) -> str:
    """The package a module's relative imports start from."""
    return module if module in PACKAGES else module.rpartition(".")[0]


def _imports(module: str):
    """Every import of ``module`` (module level and inside functions) as
    ``(node, target_module, imported_names, as_written)``; relative imports
    resolved; ``from pkg import sub`` naming a submodule also gives that
    submodule as a target (``as_written`` False, no names).  Only targets
    inside the package are kept."""
    out = []
    for node in ast.walk(TREES[module]):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == ROOT or alias.name.startswith(ROOT + "."):
                    out.append((node, alias.name, [], True))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _package_of(module).split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not (target == ROOT or target.startswith(ROOT + ".")):
                continue
            names = [a.name for a in node.names]
            out.append((node, target, names, True))
            for name in names:
                if f"{target}.{name}" in MODULES:
                    out.append((node, f"{target}.{name}", [], False))
    return out


def _ancestors(module: str):
    """Packages above a module, outermost first (``a``, ``a.b`` for ``a.b.c``)."""
    parts = module.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts))]


def import_graph():
    """Module -> {imported module: where}.

    An edge is a module whose code runs, or must already have run, for the
    import: the module named, and the packages above it that the importer is
    not itself inside (importing ``msd_casadi.plant._simulate`` from
    ``msd_casadi.analysis._crlb`` runs ``msd_casadi/plant/__init__.py``, but
    ``msd_casadi/__init__.py`` is already being imported: it is the
    importer's own ancestor).  Importing a package is importing its
    ``__init__``, and an ``__init__`` importing its own submodules is an
    ordinary edge: a cycle through it needs a submodule that imports its own
    package back (``from . import name`` or ``from ..pkg import name`` in
    ``pkg/_x.py``), which is the circular import that fails half-initialised.
    """
    graph = defaultdict(dict)
    for module in MODULES:
        own = set(_ancestors(module)) | ({module} if module in PACKAGES else set())
        for node, target, _, _ in _imports(module):
            hit = target if target in MODULES else None
            if hit is None:  # "from pkg import name": pkg's module
                continue
            for dep in [a for a in _ancestors(hit) if a not in own] + [hit]:
                if dep != module:
                    graph[module].setdefault(dep, _where(module, node))
    return graph


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan),
    each as one cycle through all of it, described edge by edge."""
    index, low, stack, on, comps = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, {})):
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
                comps.append(sorted(comp))

    for v in sorted(MODULES):
        if v not in index:
            visit(v)
    described = []
    for comp in comps:
        members = set(comp)
        # the shortest cycle through the component's first module (BFS)
        start = comp[0]
        prev, frontier, found = {start: None}, [start], None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w in sorted(graph.get(v, {})):
                    if w == start:
                        found = v
                        break
                    if w in members and w not in prev:
                        prev[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        path = [found]
        while path[-1] != start:
            path.append(prev[path[-1]])
        path = path[::-1] + [start]
        steps = [f"{a} -> {b} ({graph[a][b]})" for a, b in zip(path, path[1:])]
        described.append(f"{len(comp)} modules {comp}; e.g. " + "; ".join(steps))
    return described


def test_no_import_cycles():
    cycles = _cycles(import_graph())
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def _home(module: str) -> str:
    """The first-level subpackage a module belongs to (the root for top-level modules)."""
    first = ".".join(module.split(".")[:2])
    return first if first != ROOT and first in PACKAGES else ROOT


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_imports():
    """``file:line: what`` for every private module or name reached from
    another subpackage.  The top-level modules (``errors``, ``io``,
    ``_version``...) belong to no subpackage: every part of the package may
    use them, private ones included (``from .._version import __version__``)."""
    found = []
    for module in MODULES:
        home = _home(module)
        for node, target, names, as_written in _imports(module):
            if not as_written or _home(target) in (home, ROOT):
                continue
            # the part of the path below the target's own subpackage
            below = target.split(".")[len(_home(target).split(".")) :]
            bad = [p for p in below if _private(p)]
            bad += [n for n in names if _private(n)]
            if bad:
                found.append(
                    f"{_where(module, node)}: {module} imports {', '.join(bad)} from {target}"
                )
    return sorted(set(found))


def test_no_private_name_imported_from_another_subpackage():
    found = private_imports()
    assert not found, "private names used across subpackages:\n" + "\n".join(found)


def long_functions():
    found = []
    for module, tree in TREES.items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    found.append(f"{_where(module, node)}: {node.name} has {n} lines")
    return sorted(found)


def test_functions_are_at_most_120_lines():
    found = long_functions()
    assert not found, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(found)


def init_problems(package: str):
    """What in a package's ``__init__.py`` is not a re-export."""
    tree = TREES[package]
    problems, bound, exported = [], set(), None
    for k, node in enumerate(tree.body):
        if k == 0 and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            if isinstance(node.value.value, str):
                continue  # the docstring
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            bound |= {(a.asname or a.name).split(".")[0] for a in node.names}
            continue
        if (
            isinstance(node, ast.Assign)
            and [getattr(t, "id", None) for t in node.targets] == ["__all__"]
            and isinstance(node.value, (ast.List, ast.Tuple))
            and all(
                isinstance(e, ast.Constant) and isinstance(e.value, str) for e in node.value.elts
            )
        ):
            exported = [e.value for e in node.value.elts]
            continue
        problems.append(f"{_where(package, node)}: {type(node).__name__} is not a re-export")
    if exported is None:
        problems.append(f"{MODULES[package].relative_to(PACKAGE.parent)}: no literal __all__")
    else:
        for name in exported:
            if name not in bound:
                problems.append(
                    f"{MODULES[package].relative_to(PACKAGE.parent)}: __all__ names {name!r}, "
                    "which it does not import"
                )
    return problems


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_package_init_only_re_exports(package):
    problems = init_problems(package)
    assert not problems, "\n".join(problems)


# -- the checks themselves ------------------------------------------------------------------
def test_the_structure_checks_can_fail(monkeypatch):
    """Each check finds a planted violation: a cycle through a package's
    __init__ (a submodule importing its own package back), a cycle between
    subpackages made by a function-level import, a private name from another
    subpackage, a long function, code in an __init__."""
    planted = {
        f"{ROOT}.plant._probe": "from ..plant import simulate\n"
        "def long():\n" + "    x = 1\n" * MAX_FUNCTION_LINES,
        f"{ROOT}.control._probe": "def f():\n    from ..identification import _hidden\n",
    }
    trees = dict(TREES)
    modules = dict(MODULES)
    for name, src in planted.items():
        trees[name] = ast.parse(src)
        modules[name] = PACKAGE / (name.split(".", 1)[1].replace(".", "/") + ".py")
    init = ast.parse(MODULES[f"{ROOT}.plant"].read_text())
    init.body += ast.parse("from ._probe import long\nX = 1\n").body
    trees[f"{ROOT}.plant"] = init
    # identification's estimator calling into analysis, which imports identification
    estimator = ast.parse(MODULES[f"{ROOT}.identification._estimator"].read_text())
    estimator.body += ast.parse("def probe():\n    from ..analysis import predict\n").body
    trees[f"{ROOT}.identification._estimator"] = estimator
    monkeypatch.setattr(sys.modules[__name__], "TREES", trees)
    monkeypatch.setattr(sys.modules[__name__], "MODULES", modules)
    cycles = _cycles(import_graph())
    assert any(f"{ROOT}.plant._probe" in c and f"{ROOT}.plant ->" in c for c in cycles), cycles
    assert any(f"{ROOT}.identification._estimator -> {ROOT}.analysis" in c for c in cycles), cycles
    assert any("_hidden" in f for f in private_imports())
    assert any("long has" in f for f in long_functions())
    assert any("Assign is not a re-export" in p for p in init_problems(f"{ROOT}.plant"))
