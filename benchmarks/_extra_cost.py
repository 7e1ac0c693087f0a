"""What the extra-cost benchmarks share (bench_candidates.py, bench_insides.py, bench_darknet_insides.py): a
detector call timed against its variant that returns more from the same pass, on the same frames.

`interleaved_ms` runs the calls in turn, repeat by repeat, so load hits them alike, and gives each one's median
ms per frame; `extra_row` is the table's row; `timed_attribute` times a module function the detector calls
(the pooling alone, a figure less noisy than a difference of two loaded passes); `cpu_name` (also
bench_detector_runtime.py's) and `load_state` say on what and how loaded. Imported by the scripts from
their own folder (`python benchmarks/X.py`).
"""

from __future__ import annotations

import contextlib
import os
import platform
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_state(load: float) -> str:
    """LOADED when the load average passes the CPU count (the figures are a shared machine's), else alone."""
    return "LOADED" if load > (os.cpu_count() or 1) else "alone"


def interleaved_ms(calls: dict[str, Callable[[list], object]], images: Sequence, batch: int,
                   repeats: int) -> dict[str, float]:
    """name -> the median ms per frame of `calls[name](chunk)` over chunks of `batch` images, `repeats` times,
    the calls taking turns each repeat."""
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            for first in range(0, len(images), batch):
                chunk = list(images[first:first + batch])
                began = time.perf_counter()
                call(chunk)
                times[name].append((time.perf_counter() - began) * 1000 / len(chunk))
    return {name: float(np.median(values)) for name, values in times.items()}


def extra_row(cells: Sequence, plain: float, extra: float) -> str:
    """A markdown row: the setting's `cells`, then plain ms, extra ms, the difference and its share."""
    lead = "".join(f"| {cell} " for cell in cells)
    return f"{lead}| {plain:.1f} | {extra:.1f} | {extra - plain:+.1f} | {100 * (extra - plain) / plain:+.1f} |"


@contextlib.contextmanager
def timed_attribute(module, name: str, into: list[float]) -> Iterator[None]:
    """Within the block, every call of `module.name` (looked up there at call time) appends its ms to `into`."""
    original = getattr(module, name)

    def timed(*args, **kwargs):
        began = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            into.append((time.perf_counter() - began) * 1000)

    setattr(module, name, timed)
    try:
        yield
    finally:
        setattr(module, name, original)
