"""The paper's split (its Table 1): the official validation set divided into DQI-train and DQI-val."""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable

from dqi.errors import ConfigError, DataError


def split_frames(frame_ids: Iterable[str], train_fraction: float = 0.6,
                 seed: int = 0) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Divide frame ids into (DQI-train, DQI-val), each sorted.

    round(n * train_fraction) ids go to DQI-train (the paper's 60/40: 4,486 KITTI validation frames give
    2,692 + 1,794). Which ones is decided by SHA-256 of f"{seed}:{frame_id}", so the split depends only on
    the ids and the seed: not on their order, nor on the numpy version.
    """
    if not isinstance(train_fraction, (int, float)) or not 0.0 <= train_fraction <= 1.0:
        raise ConfigError(f"train_fraction must be in [0, 1], got {train_fraction!r}")
    ids = [str(frame_id) for frame_id in frame_ids]
    if len(set(ids)) != len(ids):
        seen: set[str] = set()
        repeated = next(frame_id for frame_id in ids if frame_id in seen or seen.add(frame_id))
        raise DataError(f"frame id {repeated!r} appears more than once; a split needs unique ids")
    n_train = math.floor(len(ids) * train_fraction + 0.5)

    def key(frame_id: str) -> bytes:
        return hashlib.sha256(f"{seed}:{frame_id}".encode()).digest()

    ordered = sorted(ids, key=lambda frame_id: (key(frame_id), frame_id))
    return tuple(sorted(ordered[:n_train])), tuple(sorted(ordered[n_train:]))
