"""The project's import rules, read from the source with ``ast``.

- ``algorithms/`` and ``envs/`` import nothing from the orchestration and the CLI (``robustbench_rl``),
  nor each other: an algorithm sees shapes and batches, an env knows no learner.
- No cycle among the project's modules.

Every ``import`` and ``from ... import`` statement counts, wherever it is: at module level, inside a
function (a lazy import), under ``if TYPE_CHECKING:``. Imports made by strings (``importlib``,
``__import__``) are not seen. A module's edges go to the most specific project module a statement
names (``from robustbench_rl import store`` is an edge to ``robustbench_rl.store``); the implicit
import of a module's parent packages is not an edge. ``algorithms`` and ``envs`` are recognised under
their own names and under ``robustbench_rl.algorithms`` / ``robustbench_rl.envs`` alike.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("robustbench_rl", "algorithms", "envs")  # the layer of a module is its folder
INDEPENDENT = ("algorithms", "envs")  # these import no other layer


def module_files(root: Path) -> dict[str, tuple[Path, str]]:
    """``{module name: (file, layer)}`` of every module under the project's folders of ``root``,
    each also under its name inside ``robustbench_rl`` for ``algorithms`` and ``envs``."""
    out = {}
    for folder in FOLDERS:
        for path in sorted((root / folder).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            name = ".".join(parts)
            out[name] = (path, folder)
            if folder in INDEPENDENT:
                out["robustbench_rl." + name] = (path, folder)
    return out


def _canonical(name: str, modules: dict[str, tuple[Path, str]]) -> str:
    """The one name of a module known under two (``robustbench_rl.envs.x`` -> ``envs.x``)."""
    for folder in INDEPENDENT:
        if name == f"robustbench_rl.{folder}" or name.startswith(f"robustbench_rl.{folder}."):
            return name[len("robustbench_rl."):]
    return name


def _project_module(name: str, modules) -> str | None:
    """The longest prefix of ``name`` that is a project module, or None."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return _canonical(candidate, modules)
    return None


def imports_of(name: str, path: Path, modules) -> set[str]:
    """The project modules that the source of module ``name`` imports, anywhere in it."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            # ``from pkg import sub`` names the module pkg.sub where there is one
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        for target in targets:
            module = _project_module(target, modules)
            if module is not None and module != name:
                found.add(module)
    return found


def import_graph(root: Path) -> tuple[dict[str, set[str]], dict[str, str]]:
    """``({module: the project modules it imports}, {module: its layer})``."""
    modules = module_files(root)
    graph, layers = {}, {}
    for name, (path, layer) in modules.items():
        if _canonical(name, modules) != name:
            continue
        graph[name] = imports_of(name, path, modules)
        layers[name] = layer
    return graph, layers


def layer_violations(graph: dict[str, set[str]], layers: dict[str, str]) -> list[str]:
    """'a -> b' for each import of an independent layer's module from another layer."""
    return sorted(f"{m} -> {t}" for m, targets in graph.items() for t in targets
                  if layers[m] in INDEPENDENT and layers[t] != layers[m])


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (each sorted), by Tarjan's algorithm."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_algorithms_and_envs_import_no_other_layer():
    graph, layers = import_graph(ROOT)
    assert {layers[m] for m in graph} == set(FOLDERS) and len(graph) > 30  # the whole project was read
    assert layer_violations(graph, layers) == []


def test_no_import_cycles():
    graph, _ = import_graph(ROOT)
    assert cycles(graph) == []


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text, encoding="utf-8")


def test_the_checks_fail_on_a_violation_and_on_cycles(tmp_path):
    """A source tree with one forbidden import inside a function, one between the independent
    layers, a relative-import cycle inside a package and a cycle through lazy imports."""
    _write(tmp_path, {
        "robustbench_rl/__init__.py": "",
        "robustbench_rl/cli.py": "from robustbench_rl import report\nimport algorithms.sac\n",
        "robustbench_rl/report.py": "def labels():\n    from robustbench_rl.cli import app\n",
        "robustbench_rl/store.py": "import json\n",
        "algorithms/__init__.py": "from .sac import SAC\n",
        "algorithms/common.py": "import torch\n",
        "algorithms/sac.py": ("from . import common\nfrom algorithms import ALGORITHMS\n"
                              "def f():\n    from robustbench_rl.store import x\n"),
        "envs/__init__.py": "",
        "envs/registry.py": "if False:\n    import robustbench_rl.algorithms.common\n",
    })
    graph, layers = import_graph(tmp_path)
    assert graph["algorithms.sac"] == {"algorithms", "algorithms.common", "robustbench_rl.store"}
    assert graph["robustbench_rl.cli"] == {"robustbench_rl.report", "algorithms.sac"}
    assert layer_violations(graph, layers) == ["algorithms.sac -> robustbench_rl.store",
                                               "envs.registry -> algorithms.common"]
    assert cycles(graph) == [["algorithms", "algorithms.sac"], ["robustbench_rl.cli", "robustbench_rl.report"]]


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, [["a", "b", "c"]]),
    ({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"c"}}, [["a", "b"], ["c", "d"]]),
])
def test_cycles_of_a_synthetic_graph(graph, expected):
    assert cycles(graph) == expected
