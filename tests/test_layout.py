"""The package's shape: the torch-free packages import with torch made unimportable."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import dqi

TORCH_FREE = ("dqi.quality", "dqi.inference", "dqi.monitor", "dqi.datasets", "dqi.synth", "dqi.studies", "dqi._util")
TORCH_FREE_MODULES = ("dqi", "dqi.types", "dqi.errors", "dqi.metrics", "dqi.cli", "dqi.detectors",
                      "dqi.detectors.metrics")


def modules_of(package: str) -> list[str]:
    path = Path(dqi.__file__).parent.joinpath(*package.split(".")[1:])
    return [package] + [f"{package}.{info.name}" for info in pkgutil.iter_modules([str(path)])]


def test_torch_free_packages_import_without_torch():
    names = [*TORCH_FREE_MODULES, *(name for package in TORCH_FREE for name in modules_of(package))]
    assert "dqi.inference.runtime" in names and "dqi.monitor.command" in names  # the walk finds modules
    # A finder that refuses torch: `sys.modules["torch"] = None` would also break scipy, which looks
    # torch up in sys.modules to recognise its arrays.
    code = ("import importlib, sys\n"
            "class NoTorch:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'torch' or name.startswith('torch.'):\n"
            "            raise ImportError('torch is blocked in this test')\n"
            "sys.meta_path.insert(0, NoTorch())\n"
            f"for name in {names!r}:\n    importlib.import_module(name)\n"
            "assert 'torch' not in sys.modules\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def import_graph() -> dict[str, set[str]]:
    """dqi module -> the dqi modules it imports anywhere in its source (function-level imports included).

    `from package import submodule` depends on the submodule, not on the package's __init__.
    """
    import ast

    root = Path(dqi.__file__).parent
    modules = {}
    for path in root.rglob("*.py"):
        name = ".".join(("dqi", *path.relative_to(root).with_suffix("").parts)).removesuffix(".__init__")
        modules[name] = path
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "dqi":
                subs = {f"{node.module}.{alias.name}" for alias in node.names} & set(modules)
                found |= subs if len(subs) == len(node.names) else subs | {node.module}
            elif isinstance(node, ast.Import):
                found |= {alias.name for alias in node.names} & set(modules)
        graph[name] = found & set(modules) - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, found, counter = {}, {}, set(), [], [], 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_import_cycles():
    graph = import_graph()
    assert "dqi.quality.index" in graph["dqi.quality.labeling"]  # the graph sees imports
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]  # and finds cycles
    assert cycles(graph) == []
