"""split_frames: train / val / test by frame; tested on its properties, not on how it draws."""

from __future__ import annotations

import math
import random

import pytest

from dqi.datasets import split_frames
from dqi.errors import ConfigError, DataError

IDS = [f"{i:06d}" for i in range(3000)]


def _side(split) -> dict[str, str]:
    return {frame_id: name for name, part in split._asdict().items() for frame_id in part}


def test_disjoint_complete_and_sorted():
    split = split_frames(IDS, seed=1)
    parts = [set(part) for part in split]
    assert sum(len(part) for part in parts) == len(IDS) and set.union(*parts) == set(IDS)
    assert all(a.isdisjoint(b) for i, a in enumerate(parts) for b in parts[i + 1:])
    assert all(list(part) == sorted(part) for part in split)
    train, val, test = split  # unpacks in this order
    assert (train, val, test) == (split.train, split.val, split.test)


@pytest.mark.parametrize("fractions", [(0.2, 0.2), (0.4, 0.0), (0.1, 0.3), (0.0, 0.5)])
def test_sizes_follow_the_fractions(fractions):
    val_fraction, test_fraction = fractions
    n = len(IDS)
    split = split_frames(IDS, val_fraction=val_fraction, test_fraction=test_fraction, seed=2)
    for part, fraction in zip(split, (1 - val_fraction - test_fraction, val_fraction, test_fraction)):
        # Binomial counts: within 4 standard deviations (a biased placement would be off by far more).
        spread = math.sqrt(n * fraction * (1 - fraction))
        assert abs(len(part) - n * fraction) <= 4 * spread + 1e-9, (fraction, len(part))
    if test_fraction == 0:
        assert split.test == ()


def test_seeded_and_independent_of_order():
    shuffled = IDS[:]
    random.Random(1).shuffle(shuffled)
    assert split_frames(IDS, seed=3) == split_frames(shuffled, seed=3) == split_frames(iter(IDS), seed=3)
    other = _side(split_frames(IDS, seed=4))
    moved = sum(side != other[frame_id] for frame_id, side in _side(split_frames(IDS, seed=3)).items())
    # Two independent draws at 0.6 / 0.2 / 0.2 disagree on 1 - (0.36 + 0.04 + 0.04) = 56 % of the frames.
    assert 0.5 * len(IDS) < moved < 0.62 * len(IDS), moved


def test_adding_frames_keeps_every_frame_on_its_side():
    before = _side(split_frames(IDS[:1000], seed=5))
    after = _side(split_frames(IDS[:1000] + [f"new{i}" for i in range(2000)], seed=5))
    assert all(after[frame_id] == side for frame_id, side in before.items())
    # Removing frames, the same: a subset keeps its sides.
    subset = _side(split_frames(IDS[::7], seed=5))
    assert all(before[frame_id] == side for frame_id, side in subset.items() if frame_id in before)


def test_validation_and_test_come_from_the_frames_train_leaves():
    # Moving share from train to test leaves test a superset: the parts are bands of one number per frame.
    small, large = split_frames(IDS, test_fraction=0.1), split_frames(IDS, test_fraction=0.3)
    assert set(small.test) < set(large.test) and set(large.train) < set(small.train)


def test_empty_and_all_in_one_part():
    assert split_frames([]) == ((), (), ())
    assert split_frames(IDS, val_fraction=0.0, test_fraction=0.0).train == tuple(IDS)
    assert split_frames(IDS, val_fraction=1.0, test_fraction=0.0).val == tuple(IDS)
    assert split_frames(IDS, val_fraction=0.0, test_fraction=1.0).test == tuple(IDS)


def test_bad_input():
    with pytest.raises(ConfigError, match="val_fraction must be a number in"):
        split_frames(["a"], val_fraction=1.5)
    with pytest.raises(ConfigError, match="test_fraction"):
        split_frames(["a"], test_fraction=-0.1)
    with pytest.raises(ConfigError, match="at most 1"):
        split_frames(["a"], val_fraction=0.6, test_fraction=0.6)
    with pytest.raises(TypeError):
        split_frames(["a"], 0.6)  # fractions are keyword-only: the old positional train_fraction would mislead
    with pytest.raises(DataError, match="'a' appears more than once"):
        split_frames(["a", "b", "a"])
