"""The one journal of the resumable commands, and the one check of the settings a run was made with.

A journal keeps the finished work of a run that may be killed, so the next run does only the rest.
Two flavours, one set of rules (a kill loses at most the block in flight; a journal of other settings
is refused with the keys that changed, in one message shape, by `check_settings`):

- JSON Lines (`dqi detect`, `dqi predict`, `dqi artifacts`): one record per line. The settings are
  either the first line (a dict with the command's `kind` key, e.g. `"dqi_detect_journal": 1`), or a
  manifest beside the journal (`header=None`: `dqi artifacts` keeps them in `settings.json`). A run
  appends each finished block, flushed and fsynced. A kill can cut the last line short: reading drops
  it and `open_append` cuts it off before appending, so it never glues onto the next record.
- Parquet chunks (`ChunkJournal`, `dqi label`): a folder holding the manifest `settings.json` and
  `rows-000001.parquet`, ... , each chunk written to a temporary name, fsynced and renamed
  (`dqi._util.files.atomic_path`), so a kill leaves whole chunks only.

A manifest (`check_manifest`) is a JSON object file of the settings that made a folder's contents:
`synth.json`, `demo.json`, a study's `settings.json`, a chunk journal's `settings.json`.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import IO, Any

from dqi._util.files import atomic_path, write_atomic
from dqi.errors import ConfigError, DataError

__all__ = ["FIX", "ChunkJournal", "append", "check_manifest", "check_settings", "open_append", "read",
           "read_manifest", "read_records"]

FIX = "delete it or pass --restart"


def check_settings(where: str | os.PathLike, found: dict, expected: dict, fix: str = FIX) -> None:
    """The one settings check: ConfigError naming the keys whose values differ between `found` and `expected`.

    The message reads `WHERE was written with other settings (KEY, ...: [OLD, ...] now [NEW, ...]); FIX`.
    """
    changed = sorted(k for k in set(found) | set(expected) if found.get(k) != expected.get(k))
    if changed:
        raise ConfigError(f"{where} was written with other settings ({', '.join(changed)}: "
                          f"{[found.get(k) for k in changed]} now {[expected.get(k) for k in changed]}); {fix}")


# ------------------------------------------------------------------ manifests

def read_manifest(path: str | os.PathLike, fix: str = FIX) -> dict | None:
    """The settings in the manifest `path`, None when there is none; DataError when it is not a JSON object."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        found = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise DataError(f"unreadable settings file ({error}); {fix}", path) from None
    if not isinstance(found, dict):
        raise DataError(f"unreadable settings file (not a JSON object); {fix}", path)
    return found


def check_manifest(path: str | os.PathLike, settings: dict[str, Any], fix: str = FIX, *, write: bool = True) -> None:
    """Refuse a manifest of other settings (`check_settings`); write `settings` there when there is none.

    `settings` are compared as JSON reads them back (tuples as lists). `write=False` only checks, for a
    command that must check something else before it may leave a manifest behind.
    """
    path = Path(path)
    expected = json.loads(json.dumps(settings))
    found = read_manifest(path, fix)
    if found is not None:
        check_settings(path, found, expected, fix)
    elif write:
        write_atomic(path, json.dumps(settings, indent=2) + "\n")


# ------------------------------------------------------------------ JSON Lines

def read(path: Path, header: dict, kind: str) -> list[tuple[int, dict]]:
    """(line number, record) of every complete line after the header, which must equal `header`.

    Raises:
        DataError naming the journal and line: a header or record that is not a JSON object, a header
        without `kind`. ConfigError: a header of other settings.
    """
    complete = _complete_lines(path)
    if not complete:
        return []
    try:
        found = json.loads(complete[0])
    except json.JSONDecodeError:
        raise DataError(f"journal header is not JSON; {FIX}", path, 1) from None
    if not isinstance(found, dict) or kind not in found:
        raise DataError(f"not a {kind.removesuffix('_journal').replace('_', ' ')} journal; {FIX}", path, 1)
    check_settings(path, found, header)
    return _records(path, complete[1:], first=2, fix=FIX)


def read_records(path: Path, fix: str = FIX) -> list[tuple[int, dict]]:
    """(line number, record) of every complete line of a journal without a header line (`header=None`)."""
    return _records(path, _complete_lines(path), first=1, fix=fix) if path.is_file() else []


def _complete_lines(path: Path) -> list[str]:
    # what follows the last newline is "" or a line a kill cut short
    return path.read_text(encoding="utf-8").split("\n")[:-1]


def _records(path: Path, lines: list[str], *, first: int, fix: str) -> list[tuple[int, dict]]:
    records = []
    for number, line in enumerate(lines, start=first):
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            raise DataError(f"malformed journal line ({error}); {fix}", path, number) from None
        if not isinstance(record, dict):
            raise DataError(f"malformed journal line (not a JSON object); {fix}", path, number)
        records.append((number, record))
    return records


def open_append(path: Path, header: dict | None) -> IO[str]:
    """The journal opened for appending: a cut last line removed, the header (if any) written to a new one."""
    if path.exists():
        with open(path, "r+b") as raw:
            raw.truncate(_end_of_last_line(raw))
    handle = open(path, "a", encoding="utf-8")
    if handle.tell() == 0 and header is not None:
        append(handle, [header])
    return handle


def _end_of_last_line(raw) -> int:
    """Offset just past the last newline of a binary file (0 if it has none), reading back from its end."""
    position = raw.seek(0, os.SEEK_END)
    while position > 0:
        start = max(0, position - (1 << 16))
        raw.seek(start)
        newline = raw.read(position - start).rfind(b"\n")
        if newline >= 0:
            return start + newline + 1
        position = start
    return 0


def append(handle: IO[str], records: list[dict]) -> None:
    """Write records as JSON lines and make them durable (flush + fsync)."""
    if records:
        handle.write("".join(json.dumps(record) + "\n" for record in records))
        handle.flush()
        os.fsync(handle.fileno())


# ------------------------------------------------------------------ Parquet chunks

class ChunkJournal:
    """Finished table rows of an unfinished run: `FOLDER/settings.json` + `FOLDER/rows-<n>.parquet` chunks.

    Args:
        folder: the journal's folder (`dqi label`: `<out>.partial/`).
        fix: what the user can do about a journal of other settings, or an unreadable one.
    """

    def __init__(self, folder: str | os.PathLike, fix: str = FIX) -> None:
        self.folder = Path(folder)
        self.fix = fix

    @property
    def manifest(self) -> Path:
        return self.folder / "settings.json"

    def check(self, settings: dict) -> None:
        """ConfigError when the journal was begun with other settings (`check_settings`); writes nothing."""
        check_manifest(self.manifest, settings, self.fix, write=False)

    def start(self, settings: dict) -> None:
        """Check the settings and record them, so that the chunks appended next are known by them."""
        check_manifest(self.manifest, settings, self.fix)

    def chunks(self) -> list[Path]:
        return sorted(self.folder.glob("rows-*.parquet")) if self.folder.is_dir() else []

    def read(self) -> list[dict]:
        """The rows of every chunk, in the order they were appended."""
        import pandas as pd

        rows: list[dict] = []
        for chunk in self.chunks():
            try:
                rows.extend(pd.read_parquet(chunk).to_dict("records"))
            except (OSError, ValueError) as error:
                raise DataError(f"unreadable journal chunk ({error}); remove it to recompute its rows",
                                chunk) from None
        return rows

    def append(self, table) -> None:
        """Write a pandas DataFrame as the next chunk (nothing for an empty one): whole and fsynced, or not at all."""
        if len(table) == 0:
            return
        numbers = [int(path.stem.split("-")[1]) for path in self.chunks()]
        with atomic_path(self.folder / f"rows-{max(numbers, default=0) + 1:06d}.parquet", durable=True) as temp:
            table.to_parquet(temp, index=False)

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
