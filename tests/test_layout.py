"""The package's shape: the torch-free packages import with torch made unimportable."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import dqi

TORCH_FREE = ("dqi.quality", "dqi.inference", "dqi.monitor", "dqi.datasets", "dqi.synth", "dqi.studies", "dqi._util")
TORCH_FREE_MODULES = ("dqi", "dqi.types", "dqi.errors", "dqi.metrics", "dqi.version", "dqi.registry", "dqi.cli",
                      "dqi.detectors", "dqi.detectors.metrics")

# The layer order, lowest first (test_no_module_imports_a_higher_layer). The bottom is what every layer may read:
# plain records, errors, the versions, the metrics, the registry of predictors, the helpers. Then the flowchart:
# readers give frames (datasets); the built-in world renders them and its artifacts degrade them (synth);
# detectors give boxes (the default detector trains on synth scenes); quality gives a frame's DQI from its
# boxes (the matching is detectors'); inference runs an exported predictor, torch-free (preprocessing,
# superpixels, the online features of quality); models are the torch networks, which take inference's
# preprocessed arrays; training fits them. report draws (its plots serve studies and the operating points);
# studies run the paper's studies on a predictor's output; monitor runs one online and picks its threshold
# (written as a study). On top: the experiments, the demo, the command table and the package's face
# (`dqi/__init__.py` re-exports `compute_dqi` from quality). A module may import its own layer and those
# below it, never one above; the one exception is by name, not by import: the torch runner of a .pt run,
# which the inference runtime looks up through `dqi.registry.CHECKPOINT_RUNNER` only when given one.
LAYERS = (
    ("dqi.types", "dqi.errors", "dqi.version", "dqi.metrics", "dqi.registry", "dqi._util"),
    ("dqi.datasets",),
    ("dqi.synth",),
    ("dqi.detectors",),
    ("dqi.quality",),
    ("dqi.inference",),
    ("dqi.models",),
    ("dqi.training",),
    ("dqi.report",),
    ("dqi.studies",),
    ("dqi.monitor",),
    ("dqi.experiments", "dqi.demo", "dqi.cli", "dqi"),
)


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


def layer_of(module: str) -> int | None:
    """The index in `LAYERS` of a dqi module (its package's), None for a module of no layer."""
    for index, layer in enumerate(LAYERS):
        if any(module == name or (name != "dqi" and module.startswith(name + ".")) for name in layer):
            return index
    return None


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """"module -> imported" for every import of a higher layer than the module's own."""
    return sorted(f"{module} -> {imported}" for module, imports in graph.items() for imported in imports
                  if layer_of(imported) > layer_of(module))


def test_no_module_imports_a_higher_layer():
    graph = import_graph()
    assert [module for module in graph if layer_of(module) is None] == []  # a new package: give it a layer
    assert upward_imports({"dqi.inference.runtime": {"dqi.models.checkpoint"}, "dqi.models": {"dqi.inference"}}) \
        == ["dqi.inference.runtime -> dqi.models.checkpoint"]  # the check sees one
    assert upward_imports(graph) == []
