"""The packages' layers and their import graph, read from the source with ``ast``.

Layer order: ``core`` < ``hardware`` < ``console`` < ``bench`` (tests may import anything).

* **No upward import.** No module imports a module of a higher layer: not at the top,
  not inside a function, not under ``if TYPE_CHECKING:`` (a type-only import still ties
  the lower layer to the higher one's names).
* **No import cycle.** No two modules import each other, directly or through others,
  counting imports inside functions (a lazy import only moves the cycle to run time) and
  leaving out those under ``if TYPE_CHECKING:`` (never executed). A module's edge goes to
  the module it names (``from hardware.sim import world`` → ``hardware.sim.world``;
  ``from hardware.sim import SimWorld`` → ``hardware.sim``), not to the parent packages
  Python also initialises: a package's ``__init__`` that re-exports its submodules is
  not a cycle with them.

And the tests' own rule: **no test module imports another.** A helper shared by test
modules lives in ``tests/conftest.py`` or a ``tests/helpers_*.py`` module, never in a
``test_*.py`` that others import (pytest would then collect and run its tests twice, and
a rename there breaks modules nobody looked at).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
#: the project's packages, lowest layer first
LAYERS = ("core", "hardware", "console", "bench")


@dataclass(frozen=True)
class Import:
    """One import statement's target in the project: who imports what, where."""

    source: str  # the importing module (dotted)
    target: str  # the imported module of the project (dotted)
    line: int
    type_checking: bool  # under ``if TYPE_CHECKING:``


def module_names(root: Path, packages=LAYERS) -> dict[str, Path]:
    """Dotted name → file of every module under ``packages`` of ``root``."""
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    """``TYPE_CHECKING`` or ``typing.TYPE_CHECKING`` (the test of an ``if``)."""
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    """The deepest module of the project that ``name`` (dotted) names, or None."""
    parts = name.split(".")
    while parts:
        if ".".join(parts) in known:
            return ".".join(parts)
        parts.pop()
    return None


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def imports_of(module: str, path: Path, known: dict[str, Path]) -> list[Import]:
    """Every import in ``path`` (at any depth: functions, classes, ``if`` and ``try``
    blocks) that names a module of the project."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[Import] = []

    def add(name: str, line: int, tc: bool) -> None:
        target = _resolve(name, known)
        if target is not None and target != module:
            found.append(Import(module, target, line, tc))

    def visit(node: ast.AST, tc: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, True)
            for child in node.orelse:
                visit(child, tc)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno, tc)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the importing module's package
                pkg = _package_of(module, path).split(".")
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join([*pkg, base] if base else pkg)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                add(sub if sub in known else base, node.lineno, tc)
        for child in ast.iter_child_nodes(node):
            visit(child, tc)

    visit(tree, False)
    return found


def import_graph(root: Path = ROOT) -> list[Import]:
    known = module_names(root)
    return [imp for mod, path in known.items() for imp in imports_of(mod, path, known)]


def layer_of(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def upward_imports(imports: list[Import]) -> list[Import]:
    """The imports of a module of a higher layer (type-only ones included)."""
    return [i for i in imports if layer_of(i.target) > layer_of(i.source)]


def import_cycles(imports: list[Import]) -> list[list[str]]:
    """One cycle (``[a, b, …, a]``) per strongly connected component of the executed
    imports (``TYPE_CHECKING`` ones left out) that has more than one module; sorted."""
    graph: dict[str, set[str]] = {}
    for i in imports:
        if not i.type_checking:
            graph.setdefault(i.source, set()).add(i.target)
            graph.setdefault(i.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def connect(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return sorted(_cycle_in(graph, comp) for comp in components)


def _cycle_in(graph: dict[str, set[str]], comp: set[str]) -> list[str]:
    """A shortest cycle through the component's first module (breadth first)."""
    start = min(comp)
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle in the component {sorted(comp)}")


def _where(imp: Import, known: dict[str, Path], root: Path) -> str:
    return f"{known[imp.source].relative_to(root)}:{imp.line}"


def _names_a_test_module(name: str) -> bool:
    """``test_x``, ``test_x.y``, ``tests.test_x`` (dotted): a test module of tests/."""
    parts = name.split(".")
    if parts[0] == "tests":
        parts = parts[1:]
    return bool(parts) and parts[0].startswith("test_")


def _imported_names(node: ast.AST) -> list[str]:
    """The dotted names an import statement, or an ``importlib.import_module``/
    ``__import__`` call of a literal, may bring in (a relative import's names as if
    from tests/ itself, the folder being flat)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if isinstance(node, ast.ImportFrom):
        base = node.module or ""
        subs = [f"{base}.{a.name}" if base else a.name for a in node.names]
        return [base, *subs] if base else subs
    if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
        if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
            return [node.args[0].value]
    return []


def imports_of_test_modules(folder: Path) -> list[str]:
    """``file:line: imports name`` for every import, at any depth, of a test module
    (``test_*``) by a module of ``folder`` (test modules, conftest, helpers)."""
    found = []
    for path in sorted(folder.glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            for name in _imported_names(node):
                if _names_a_test_module(name):
                    found.append(f"{path.name}:{node.lineno}: imports {name}")
                    break
    return sorted(found, key=lambda w: (w.split(":")[0], int(w.split(":")[1])))


# ---------------------------------------------------------------------------
# the project
# ---------------------------------------------------------------------------


def test_every_layer_is_a_package_of_the_project():
    known = module_names(ROOT)
    assert set(LAYERS) <= set(known), "a layer's package (its __init__.py) is missing"
    assert len(known) > 100  # the walk found the modules, not just the packages


def test_no_module_imports_a_higher_layer():
    known = module_names(ROOT)
    bad = upward_imports(import_graph(ROOT))
    assert not bad, "upward imports (layers: " + " < ".join(LAYERS) + "):\n" + "\n".join(
        f"  {_where(i, known, ROOT)}: {i.source} imports {i.target}"
        + (" (under TYPE_CHECKING)" if i.type_checking else "") for i in bad)


def test_no_import_cycles():
    cycles = import_cycles(import_graph(ROOT))
    assert not cycles, "import cycles:\n" + "\n".join(
        "  " + " -> ".join(c) for c in cycles)


def test_no_test_module_imports_another():
    assert len(list(TESTS.glob("test_*.py"))) > 40  # the walk found the suite
    bad = imports_of_test_modules(TESTS)
    assert not bad, ("test modules imported (move the helper to tests/conftest.py or a "
                     "tests/helpers_*.py):\n" + "\n".join("  " + b for b in bad))


# ---------------------------------------------------------------------------
# the checker itself, on small made-up packages
# ---------------------------------------------------------------------------


def _tree(root: Path, files: dict[str, str]) -> Path:
    for pkg in LAYERS:
        (root / pkg).mkdir(parents=True, exist_ok=True)
        (root / pkg / "__init__.py").touch()
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_the_checker_finds_a_cycle_through_function_level_imports(tmp_path):
    root = _tree(tmp_path, {
        "bench/a.py": "def f():\n    from bench.b import g\n",
        "bench/b.py": "from bench import c\n",
        "bench/c.py": "def h():\n    import bench.a\n",
        "bench/d.py": "from bench.a import f\n",  # into the cycle, not in it
    })
    assert import_cycles(import_graph(root)) == [["bench.a", "bench.b", "bench.c", "bench.a"]]


def test_the_checker_leaves_type_checking_imports_out_of_cycles_not_out_of_layers(tmp_path):
    root = _tree(tmp_path, {
        "hardware/x.py": ("from typing import TYPE_CHECKING\n"
                          "if TYPE_CHECKING:\n    from hardware.y import Y\n"
                          "    from console.view import View\n"),
        "hardware/y.py": "from hardware import x\n",
        "console/view.py": "import typing\nif typing.TYPE_CHECKING:\n    import core.m\n",
        "core/m.py": "",
    })
    imports = import_graph(root)
    assert import_cycles(imports) == []
    up = upward_imports(imports)
    assert [(i.source, i.target, i.type_checking) for i in up] == [
        ("hardware.x", "console.view", True)]


def test_the_checker_resolves_relative_and_package_imports(tmp_path):
    root = _tree(tmp_path, {
        "hardware/sim/__init__.py": "from .world import World\n",
        "hardware/sim/world.py": "from ..base import Base\nfrom . import tubes\n",
        "hardware/sim/tubes.py": "from hardware.sim import World\n",  # the package: no edge back
        "hardware/base.py": "def f():\n    from bench.cli import main\n",
        "bench/cli.py": "",
    })
    imports = {(i.source, i.target) for i in import_graph(root)}
    assert imports == {("hardware.sim", "hardware.sim.world"),
                       ("hardware.sim.world", "hardware.base"),
                       ("hardware.sim.world", "hardware.sim.tubes"),
                       ("hardware.sim.tubes", "hardware.sim"),
                       ("hardware.base", "bench.cli")}
    # hardware.sim → world → tubes → hardware.sim is a real cycle at import time
    assert import_cycles(import_graph(root)) == [
        ["hardware.sim", "hardware.sim.world", "hardware.sim.tubes", "hardware.sim"]]
    assert [i.target for i in upward_imports(import_graph(root))] == ["bench.cli"]


@pytest.mark.parametrize("layer", LAYERS)
def test_layer_of_names_the_top_package(layer):
    assert LAYERS[layer_of(f"{layer}.some.module")] == layer


def test_the_checker_finds_a_test_module_imported_in_every_form(tmp_path):
    files = {
        "test_a.py": "def f():\n    from test_b import make\n",
        "test_b.py": "try:\n    from tests.test_c import X\nexcept ImportError:\n    pass\n",
        "test_c.py": "import test_a as a\nfrom tests import test_b\n",
        "test_d.py": "from . import test_a\nimport importlib\nimportlib.import_module('test_c')\n",
        "helpers_x.py": "from test_a import f\n",
        "test_ok.py": ("from conftest import wait_for\nfrom helpers_x import make\n"
                       "from core.selfcal import test_statistic\nimport pytest\n"),
    }
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    assert imports_of_test_modules(tmp_path) == [
        "helpers_x.py:1: imports test_a",
        "test_a.py:2: imports test_b",
        "test_b.py:2: imports tests.test_c",
        "test_c.py:1: imports test_a",
        "test_c.py:2: imports tests.test_b",
        "test_d.py:1: imports test_a",
        "test_d.py:3: imports test_c",
    ]
