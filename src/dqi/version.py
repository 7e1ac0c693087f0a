"""The package's version and the version of the DQI definition, low in the layer order so that any module reads them.

`DQI_DEFINITION_VERSION` is the version of the DQI definition (saliency port, matching rule, crop saliency);
it is stored in every label file and exported model so that results made under another definition are never
mixed. Both are re-exported by `dqi` itself.
"""

from __future__ import annotations

__version__ = "0.1.0"
DQI_DEFINITION_VERSION = "1"

__all__ = ["__version__", "DQI_DEFINITION_VERSION"]
