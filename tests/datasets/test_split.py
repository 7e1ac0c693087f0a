"""split_frames: the paper's Table 1 protocol, seeded and independent of order."""

from __future__ import annotations

import hashlib
import random

import pytest

from dqi.datasets import split_frames
from dqi.errors import ConfigError, DataError


def test_table_1_sizes():
    for n_val, n_train in ((4486, 2692), (16445, 9867), (10000, 6000)):
        train, val = split_frames([f"{i:06d}" for i in range(n_val)])
        assert (len(train), len(val)) == (n_train, n_val - n_train)
        assert set(train).isdisjoint(val) and len(set(train) | set(val)) == n_val


def test_matches_a_plain_hash_ordering():
    ids = [f"frame{i}" for i in range(50)]
    ranked = sorted(ids, key=lambda i: hashlib.sha256(f"7:{i}".encode()).hexdigest())
    train, val = split_frames(ids, 0.6, seed=7)
    assert train == tuple(sorted(ranked[:30])) and val == tuple(sorted(ranked[30:]))


def test_deterministic_order_free_and_seeded():
    ids = [str(i) for i in range(200)]
    shuffled = ids[:]
    random.Random(1).shuffle(shuffled)
    assert split_frames(ids, seed=3) == split_frames(shuffled, seed=3)
    assert split_frames(ids, seed=3) != split_frames(ids, seed=4)
    assert split_frames([], 0.6) == ((), ())
    assert split_frames(ids, 0.0)[0] == () and split_frames(ids, 1.0)[1] == ()


def test_bad_input():
    with pytest.raises(ConfigError, match="train_fraction"):
        split_frames(["a"], 1.5)
    with pytest.raises(DataError, match="'a' appears more than once"):
        split_frames(["a", "b", "a"])
