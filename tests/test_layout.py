"""The package's layout rules, read from the source: they hold for every module.

* no import cycles among asap's modules;
* no private name (leading underscore) imported from another module;
* imports at the top of a module, except of optional dependencies;
* one concept per module: none over about 500 lines but the few that are one concept;
* the project speaks of itself only: no history of its development in the text.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = SRC / "asap"

LOCAL_IMPORTS_ALLOWED = {
    # optional dependency: the NMPC baseline needs CasADi, an extra
    ("asap.baselines.nmpc", "casadi"),
    # JAX's own record of whether its backend has started: asked only when needed
    ("asap.compilation", "jax._src"),
    # the Agg backend is chosen when a figure is first drawn, not when asap is imported
    ("asap.plotting", "matplotlib"),
    ("asap.plotting", "matplotlib.pyplot"),
}
"""(module, imported module) pairs that may be imported inside a function."""

LONG_MODULES_ALLOWED = {
    "asap.controller": "one concept: SAC, with its plan, state and the controller protocol",
    "asap.baselines.nmpc": "one concept: the NMPC baseline and its closed loop",
    "asap.studies.fish": "one study: its constants, model, spec and reading of results",
}
"""Modules over the size limit, each one concept."""

SIZE_LIMIT = 520


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def top_level_imports(tree: ast.Module, type_checking: bool = False):
    """Import nodes at a module's top level: those executed when it is imported, and
    with ``type_checking`` also those under ``if TYPE_CHECKING:`` (never executed)."""
    stack = list(tree.body)
    while stack:
        node = stack.pop(0)
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif isinstance(node, ast.If) and (type_checking or not _is_type_checking(node)):
            stack[:0] = node.body + node.orelse
        elif isinstance(node, ast.Try):
            stack[:0] = node.body + node.orelse + node.finalbody


def absolute(node: ast.ImportFrom, name: str, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = name.split(".") if is_package else name.split(".")[:-1]
    base = base[: len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    graph: dict[str, set[str]] = {name: set() for name in mods}
    for name, path in mods.items():
        tree = ast.parse(path.read_text())
        is_package = path.name == "__init__.py"
        for node in top_level_imports(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = absolute(node, name, is_package)
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            for target in targets:
                if target in mods and target != name:
                    graph[name].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    colour: dict[str, int] = {}
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if colour.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in colour:
                found = visit(nxt)
                if found:
                    return found
        colour[node] = 2
        path.pop()
        return None

    for node in sorted(graph):
        if node not in colour:
            found = visit(node)
            if found:
                return found
    return None


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_importing_asap_loads_no_module_that_imports_it_back():
    loaded = subprocess.run(
        [sys.executable, "-c",
         "import sys, asap; print('\\n'.join(m for m in sys.modules if m.startswith('asap')))"],
        capture_output=True, text=True, check=True, cwd=ROOT,
    ).stdout.split()
    graph = import_graph()
    sub = {m: graph[m] & set(loaded) for m in loaded if m in graph}
    assert find_cycle(sub) is None


def test_importing_asap_starts_no_computation():
    """JAX fixes its CPU settings when its backend starts (asap.compilation.configure_cpu
    must come before): importing any of asap, the command line included, must not."""
    names = [n for n in modules() if n not in ("asap.baselines.nmpc", "asap.__main__")]
    code = (
        "import importlib, sys\n"
        f"for name in {names!r}:\n"
        "    importlib.import_module(name)\n"
        "from asap.compilation import backend_started\n"
        "print(backend_started())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout.split()
    assert out[-1] == "False"


def test_no_private_name_is_imported_from_another_module():
    offences = []
    for name, path in modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                for alias in node.names:
                    private = alias.name.startswith("_") and not alias.name.endswith("__")
                    if private:
                        offences.append(f"{name}: from {node.module} import {alias.name}")
    assert not offences, offences


def test_imports_are_at_the_top_of_their_modules():
    offences = []
    for name, path in modules().items():
        tree = ast.parse(path.read_text())
        top = set(map(id, top_level_imports(tree, type_checking=True)))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom) and id(node) not in top:
                targets = [a.name for a in node.names] if isinstance(node, ast.Import) else [
                    node.module or ""
                ]
                if isinstance(node, ast.ImportFrom) and node.level:
                    targets = [absolute(node, name, path.name == "__init__.py")]
                for target in targets:
                    if (name, target) not in LOCAL_IMPORTS_ALLOWED and not any(
                        (name, t) in LOCAL_IMPORTS_ALLOWED for t in _parents(target)
                    ):
                        offences.append(f"{name}:{node.lineno} imports {target}")
    assert not offences, offences


def _parents(dotted: str) -> list[str]:
    parts = dotted.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def test_modules_are_small_unless_one_concept():
    long = {
        name: len(path.read_text().splitlines())
        for name, path in modules().items()
        if len(path.read_text().splitlines()) > SIZE_LIMIT
    }
    unexplained = {name: n for name, n in long.items() if name not in LONG_MODULES_ALLOWED}
    assert not unexplained, unexplained


HISTORY = re.compile(r"\bsessions?\b", re.IGNORECASE)


@pytest.mark.parametrize("where", ["README.md", "docs", "src", "benchmarks", "examples"])
def test_the_project_speaks_of_itself_only(where):
    """No text tells the history of the code's development: the git log does."""
    target = ROOT / where
    files = [target] if target.is_file() else [
        p for p in target.rglob("*") if p.is_file() and p.suffix in (".md", ".py", ".toml")
    ]
    hits = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in files
        for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
        if HISTORY.search(line)
    ]
    assert not hits, hits
