"""Files written so that a kill never leaves one half written: a temporary file beside it, then `os.replace`.

    with atomic_path(out) as temp:      # temp: a fresh path in out's folder
        table.to_parquet(temp)          # out appears whole when the block ends, and not at all on an error
    write_atomic(out, text)             # the same for str or bytes
    write_csv(out, table)               # a pandas DataFrame as CSV, without its index

Every output file of every command is written this way (a live stream such as `dqi monitor`'s records
aside); a command's "done" marker (`summary.json`, `eval.json`, `study.json`, ...) goes last, so a
killed run never leaves a folder that looks finished.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

from dqi.errors import DataError

__all__ = ["atomic_path", "resolve_checkpoint", "write_atomic", "write_csv"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, durable: bool = False, suffix: str = "") -> Iterator[Path]:
    """A temporary path beside `path` to write to; moved onto `path` when the block ends without error.

    On an error (or KeyboardInterrupt) the temporary file is removed and `path` is left as it was.
    `durable`: fsync the file before the rename (checkpoints), so a power cut cannot leave it empty.
    `suffix`: end the temporary name with it, for a writer that picks its format by the name
    (`cv2.VideoWriter`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a name no other process or thread picks; not created here (mkstemp would make it 0600), so the
    # writer creates it with the umask's permissions, as a plain open() of `path` would
    temp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp{suffix}")
    try:
        yield temp
        if durable:
            with open(temp, "rb") as written:
                os.fsync(written.fileno())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def write_atomic(path: str | os.PathLike, data: str | bytes) -> None:
    """Write text (UTF-8) or bytes to `path` through `atomic_path`."""
    with atomic_path(path) as temp:
        if isinstance(data, bytes):
            temp.write_bytes(data)
        else:
            temp.write_text(data, encoding="utf-8")


def write_csv(path: str | os.PathLike, table, **to_csv) -> None:
    """Write a pandas DataFrame as CSV (no index column; `to_csv` options such as `float_format`) through
    `atomic_path`."""
    with atomic_path(path) as temp:
        table.to_csv(temp, index=False, **to_csv)


def resolve_checkpoint(path_or_run_dir: str | os.PathLike) -> Path:
    """A checkpoint file, or RUN/best.pt for a run directory; DataError when missing. (Here, not in
    `dqi.models.checkpoint`, so the torch-free paths can resolve a run folder too.)"""
    path = Path(path_or_run_dir)
    if path.is_dir():
        path = path / "best.pt"
    if not path.is_file():
        raise DataError("checkpoint not found (a run directory must hold best.pt)", path)
    return path
