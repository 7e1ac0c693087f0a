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
