"""dqi: the Detection Quality Index and SPA-NET (Zhang & Eskandarian), and the studies around them."""

from __future__ import annotations

__version__ = "0.1.0"

# Version of the DQI definition (saliency port, matching rule, crop saliency); stored in every
# label file and exported model so results made under another definition are never mixed.
DQI_DEFINITION_VERSION = "1"

__all__ = ["compute_dqi", "__version__", "DQI_DEFINITION_VERSION"]


def __getattr__(name: str):
    # Lazy so that `import dqi` stays light (no torch, no OpenCV) until something is used.
    if name == "compute_dqi":
        from dqi.quality.index import compute_dqi

        return compute_dqi
    raise AttributeError(f"module 'dqi' has no attribute {name!r}")
