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
