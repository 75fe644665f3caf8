"""Issue 12: the modules of ``modem.demos`` import alone and without cycles, and the library
layers (agent, envs, demos, config) never import the application layer (trainer, cli, ...).

Imports are read with ``ast`` from every ``Import`` / ``ImportFrom`` node, including those
inside functions and ``if TYPE_CHECKING:`` blocks, so a lazy import cannot hide a cycle.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
DEMOS = SRC / "modem" / "demos"
LIBRARY_LAYERS = ("agent", "envs", "demos", "config")
APPLICATION = ("trainer", "runner", "baselines", "cli", "sweep", "entry", "diagnose")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, module: str | None = None) -> set[str]:
    """Every module ``path`` (the module ``module``) imports anywhere in it: ``import a.b``
    gives a.b, ``from a import b`` gives a and a.b (b may be a submodule), relative imports
    resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = (module or module_name(path)).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join([*base, *(node.module.split(".") if node.module else [])])
            else:
                target = node.module or ""
            out.add(target)
            out.update(f"{target}.{alias.name}" for alias in node.names if alias.name != "*")
    return out


def demos_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(DEMOS.glob("*.py"))}


def import_graph() -> dict[str, set[str]]:
    """Edges between modem.demos modules (the package ``modem.demos`` is its __init__)."""
    nodes = demos_modules()
    return {name: imported_modules(path) & set(nodes) - {name} for name, path in nodes.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_scanner_sees_lazy_relative_and_package_imports(tmp_path):
    # the scanner itself: an import inside a function, a relative import and `from pkg import
    # submodule` are all edges, so the cycle check cannot be dodged by importing lazily
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.b import thing\n")
    (pkg / "b.py").write_text("def f():\n    from . import c\n")
    (pkg / "c.py").write_text("class C:\n    def m(self):\n        import pkg.a\n")
    nodes = {f"pkg.{n}": pkg / f"{n}.py" for n in "abc"}
    graph = {m: imported_modules(p, m) & set(nodes) for m, p in nodes.items()}
    assert graph == {"pkg.a": {"pkg.b"}, "pkg.b": {"pkg.c"}, "pkg.c": {"pkg.a"}}
    assert find_cycle(graph) == ["pkg.a", "pkg.b", "pkg.c", "pkg.a"]
    assert find_cycle({"pkg.a": {"pkg.b"}, "pkg.b": set()}) is None


def test_demos_import_graph_is_acyclic():
    graph = import_graph()
    assert "modem.demos.format" in graph and "modem.demos.check" in graph
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle among modem.demos modules: " + " -> ".join(cycle or [])


@pytest.mark.parametrize("module", sorted(demos_modules()))
def test_each_demos_module_imports_alone(module):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(SRC)}
    result = subprocess.run(
        [sys.executable, "-c", f"import {module}"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert result.returncode == 0, f"import {module} failed:\n{result.stderr[-2000:]}"


def test_library_layers_do_not_import_the_application():
    forbidden = tuple(f"modem.{name}" for name in APPLICATION)
    found = []
    for layer in LIBRARY_LAYERS:
        for path in sorted((SRC / "modem" / layer).rglob("*.py")):
            for target in sorted(imported_modules(path)):
                if any(target == f or target.startswith(f + ".") for f in forbidden):
                    found.append(f"{path.relative_to(SRC)} imports {target}")
    assert not found, "\n".join(found)
