"""The paper's split (its Table 1), with a held-out test part: frames into DQI-train, DQI-val and DQI-test.

The paper divides each dataset's official validation set 60/40 into the frames SPA-NET trains on and
the frames it is evaluated on, and picks nothing on a third set: its figures come from the frames the
best epoch was chosen on. Here the 40 % is divided again (by default 20 % validation, on which the best
epoch is chosen, and 20 % test, on which `dqi eval` reports).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from typing import NamedTuple

from dqi.errors import ConfigError, DataError

__all__ = ["Split", "split_frames"]


class Split(NamedTuple):
    """Frame ids of each part, sorted: `train, val, test = split_frames(...)` unpacks it."""

    train: tuple[str, ...]
    val: tuple[str, ...]
    test: tuple[str, ...]


def _position(seed: int, frame_id: str) -> float:
    """A number in [0, 1) fixed by the seed and the frame id alone: the first 8 bytes of a SHA-256."""
    digest = hashlib.sha256(f"{seed}:{frame_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0 ** 64


def split_frames(frame_ids: Iterable[str], *, val_fraction: float = 0.2, test_fraction: float = 0.2,
                 seed: int = 0) -> Split:
    """Divide frame ids into DQI-train, DQI-val and DQI-test.

    Each frame is placed by its own position in [0, 1) (SHA-256 of f"{seed}:{frame_id}"): train below
    `1 - val_fraction - test_fraction`, test from `1 - test_fraction` on, val between. So the split
    depends only on the ids and the seed (not on their order, nor on any library version), and adding
    frames never moves a frame that was already placed. The sizes are binomial around the fractions,
    not exact: 4,486 KITTI frames at 0.6 / 0.2 / 0.2 give 2,692 +- 33 train frames (one standard deviation).

    Args:
        frame_ids: unique ids.
        val_fraction, test_fraction: expected shares of validation and test frames, each in [0, 1],
            their sum at most 1; `test_fraction=0` is the paper's two-way split.
        seed: another seed, another split.

    Raises:
        ConfigError: fractions outside those bounds.
        DataError: an id that appears twice.
    """
    for name, value in (("val_fraction", val_fraction), ("test_fraction", test_fraction)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
            raise ConfigError(f"{name} must be a number in [0, 1], got {value!r}")
    if val_fraction + test_fraction > 1.0:
        raise ConfigError(f"val_fraction + test_fraction must be at most 1, got {val_fraction} + {test_fraction}")
    ids = [str(frame_id) for frame_id in frame_ids]
    if len(set(ids)) != len(ids):
        seen: set[str] = set()
        repeated = next(frame_id for frame_id in ids if frame_id in seen or seen.add(frame_id))
        raise DataError(f"frame id {repeated!r} appears more than once; a split needs unique ids")
    train_end, val_end = 1.0 - val_fraction - test_fraction, 1.0 - test_fraction
    parts: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for frame_id in ids:
        position = _position(seed, frame_id)
        part = "train" if position < train_end else "val" if position < val_end else "test"
        parts[part].append(frame_id)
    return Split(*(tuple(sorted(parts[name])) for name in ("train", "val", "test")))
