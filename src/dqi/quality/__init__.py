"""The Detection Quality Index: exact fine-grained saliency, the DQI of a frame, labelling a dataset.

`saliency` (paper eq. 2-5), `index` (eq. 1 and the matching of detections to ground truth),
`labeling` (`dqi label`: a dataset and its detections -> one Parquet row per frame), `labels` (the one
reader of those files). Torch-free.
"""

from __future__ import annotations

__all__ = ["compute_dqi"]


def __getattr__(name: str):
    if name == "compute_dqi":
        from dqi.quality.index import compute_dqi

        return compute_dqi
    raise AttributeError(f"module 'dqi.quality' has no attribute {name!r}")
