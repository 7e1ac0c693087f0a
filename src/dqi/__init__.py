"""dqi: the Detection Quality Index and SPA-NET (Zhang & Eskandarian), and the studies around them."""

from __future__ import annotations

# The versions live in `dqi.version` so that modules low in the layer order read them without importing this
# module, the package's face (which re-exports `compute_dqi` from `dqi.quality`).
from dqi.version import DQI_DEFINITION_VERSION, __version__

__all__ = ["compute_dqi", "__version__", "DQI_DEFINITION_VERSION"]


def __getattr__(name: str):
    # Lazy so that `import dqi` stays light (no torch, no OpenCV) until something is used.
    if name == "compute_dqi":
        from dqi.quality.index import compute_dqi

        return compute_dqi
    raise AttributeError(f"module 'dqi' has no attribute {name!r}")
