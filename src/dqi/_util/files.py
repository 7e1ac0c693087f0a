"""Files written so that a kill never leaves one half written: a temporary file beside it, then `os.replace`.

    with atomic_path(out) as temp:      # temp: a fresh path in out's folder
        table.to_parquet(temp)          # out appears whole when the block ends, and not at all on an error
    write_atomic(out, text)             # the same for str or bytes
    write_csv(out, table)               # a pandas DataFrame as CSV, without its index
    check_output(out, "file")           # before any work: writable, of the right kind, not in use (a lock)
    data = read_json(path)              # a user's JSON file: every problem one DataError naming it

Every output file of every command is written this way (a live stream such as `dqi monitor`'s records
aside); a command's "done" marker (`summary.json`, `eval.json`, `study.json`, ...) goes last, so a
killed run never leaves a folder that looks finished.

`check_output` is the one output check every command runs before it does any work: the folder the
output goes in exists or can be made and is writable, the path is of the kind the command writes (a
file, or a folder), and no other process writes it: each output is claimed with a lock file beside it,
`.NAME.lock`, holding the writer's PID under an exclusive `flock`. The kernel drops the flock when its
process dies, so a lock left by a killed run is taken over; a live one is refused as "output in use
by PID N". `dqi.cli.main` releases the locks when the command ends (and `atexit` when a library
caller's process does).
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import json
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

from dqi.errors import ConfigError, DataError

try:
    import fcntl
except ImportError:  # not POSIX: outputs are checked but not locked
    fcntl = None

__all__ = ["atomic_path", "check_output", "lock_path", "parse_json", "read_json", "release_outputs",
           "resolve_checkpoint", "write_atomic", "write_csv"]


# ------------------------------------------------------------------ reading a user's JSON

def read_json(path: str | os.PathLike):
    """Parse a JSON file; DataError names the file (and the line of a syntax error).

    The one reader of JSON files a user hands a command (detections, `study.json`, `eval.json`, an operating
    point, a model's `linear.json`): a file nested deeper than the interpreter's stack (`[[[[...`) is a
    DataError, not a RecursionError.
    """
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as handle:
            text = handle.read()
    except FileNotFoundError:
        raise DataError("file not found", path) from None
    except OSError as error:
        raise DataError(f"cannot read: {error.strerror or error}", path) from None
    except UnicodeDecodeError as error:
        raise DataError(f"not UTF-8 text: {error}", path) from None
    return parse_json(text, path)


def parse_json(text: str, where: str | os.PathLike | None = None):
    """`json.loads(text)`; DataError naming `where` (a file, or what the text is) when it is not JSON."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise DataError(f"not valid JSON: {error.msg} (column {error.colno})", where, error.lineno) from None
    except RecursionError:  # `[[[[...` deeper than Python's stack: no real file nests like that
        raise DataError("not valid JSON: nested too deeply", where) from None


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


# ------------------------------------------------------------------ the output check

_HELD: dict[Path, int] = {}  # lock file -> its open descriptor, held while this process writes the output


def lock_path(path: str | os.PathLike) -> Path:
    """The lock file of an output: `.NAME.lock` beside it (beside a folder too, not in it).

    Keyed on the resolved path: a symlinked alias of an output (`ln -s out alias`) has the same lock.
    """
    path = Path(os.path.realpath(path))
    return path.with_name(f".{path.name}.lock")


def check_output(path: str | os.PathLike, kind: str = "file", *, flag: str = "--out", lock: bool = True) -> Path:
    """Check an output path before any work, and claim it for this process; returns it as an absolute path.

    Args:
        path: the file or folder the command writes.
        kind: "file" (refused when `path` is a folder) or "dir" (refused when it is a file).
        flag: the flag that named it, for the message.
        lock: claim it with the lock file `lock_path(path)` (`release_outputs` gives it up).

    Raises:
        ConfigError: the path is of the other kind; its folder cannot be made (a file is in the way) or
            written; another live process holds its lock ("output in use by PID N").
    """
    assert kind in ("file", "dir"), kind
    path = Path(os.path.abspath(path))
    where = f"{flag} {path}"
    if kind == "file" and path.is_dir():
        raise ConfigError(f"{where} is a folder; this command writes a file there: name a file")
    if kind == "dir" and path.exists() and not path.is_dir():
        raise ConfigError(f"{where} is a file; this command writes a folder of files there: name a folder")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"{where}: its folder {parent} cannot be made, a file is in the way") from None
    except OSError as error:
        raise ConfigError(f"{where}: cannot create its folder {parent} ({error.strerror or error})") from None
    if lock:
        _claim(path, where)
    else:
        _probe(parent, where)
    if kind == "dir" and path.is_dir():
        _probe(path, where)  # the command writes inside it, which the parent's permissions do not tell
    return path


def _probe(folder: Path, where: str) -> None:
    # A real write, not os.access: access() says yes to root on a read-only mount, and to no one else's rules.
    probe = folder / f".dqi-probe.{os.getpid()}.{secrets.token_hex(4)}"
    try:
        probe.touch(exist_ok=False)
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"{where}: cannot write in {folder} ({error.strerror or error})") from None


def _claim(path: Path, where: str) -> None:
    lock = lock_path(path)
    if lock in _HELD:  # this process claimed it already
        return
    for _ in range(8):  # another process may replace the lock file between our open and our flock
        try:
            descriptor = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as error:
            raise ConfigError(f"{where}: cannot write in {lock.parent} ({error.strerror or error})") from None
        if fcntl is None:
            break
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            os.close(descriptor)
            if error.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise ConfigError(f"{where}: cannot lock {lock} ({error.strerror or error})") from None
            owner = _owner(lock)
            raise ConfigError(f"{where}: output in use by {f'PID {owner}' if owner else 'another process'} "
                              f"(lock {lock}); wait for that run to end, or give another output") from None
        try:
            same = os.fstat(descriptor).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:  # its holder removed it as we locked it: take the new one
            same = False
        if same:
            break
        os.close(descriptor)
    else:
        raise ConfigError(f"{where}: cannot claim the lock {lock}: it keeps changing")
    os.ftruncate(descriptor, 0)
    os.write(descriptor, f"{os.getpid()}\n".encode())
    if not _HELD:
        atexit.register(release_outputs)
    _HELD[lock] = descriptor


def _owner(lock: Path) -> int | None:
    try:
        return int(lock.read_text(encoding="utf-8").split()[0])
    except (OSError, ValueError, IndexError):
        return None


def release_outputs() -> None:
    """Give up every output this process claimed: remove its lock files (those still holding our PID)."""
    for lock, descriptor in list(_HELD.items()):
        if _owner(lock) == os.getpid():
            lock.unlink(missing_ok=True)
        os.close(descriptor)  # after the unlink: a waiting writer then locks a file no longer there, sees, retries
        del _HELD[lock]


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes, read in 1 MiB blocks (weights, exports, checkpoints)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
