"""Block functions the parallel tests run in worker processes (sent to Ray by value, see conftest)."""

from __future__ import annotations

import os
import signal
from pathlib import Path


def kill_once_mid_block(marker: str, fn, block):
    """fn on the first half of the block; the first time, SIGKILL this worker process before the rest."""
    half = len(block) // 2
    first = fn(block[:half])
    if not Path(marker).exists() and half:
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)  # as the OOM killer would
    return first + fn(block[half:])


def records_despite_a_kill(fn, items, marker: Path, *, block_size: int) -> list:
    """Every record `fn` returns over `items` on Ray while one worker is killed mid-block.

    Collected here as the commands do it (one writer, in this process); asserts that a kill happened.
    """
    from functools import partial

    from dqi._util.parallel import map_blocks

    written = []
    for records in map_blocks(partial(kill_once_mid_block, str(marker), fn), items, backend="ray",
                              block_size=block_size):
        written.extend(records)
    assert marker.exists(), "a worker was killed in the middle of a block"
    return written
