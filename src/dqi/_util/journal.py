"""JSON Lines journals of the resumable commands (`dqi detect`, `dqi predict`).

The first line is the settings header (a dict with the command's `kind` key, e.g.
`"dqi_detect_journal": 1`); every later line is one record. A run appends each finished block, flushed
and fsynced, so a kill loses at most the block in flight. A kill can cut the last line short: reading
drops it and `open_append` cuts it off before appending, so it never glues onto the next record. A
journal of other settings is refused with the keys that changed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO

from dqi.errors import ConfigError, DataError

FIX = "delete it or pass --restart"


def check_settings(where: str | Path, found: dict, expected: dict, fix: str = FIX) -> None:
    """ConfigError naming the keys whose values differ between `found` and `expected`."""
    changed = sorted(k for k in set(found) | set(expected) if found.get(k) != expected.get(k))
    if changed:
        raise ConfigError(f"{where} was written with other settings ({', '.join(changed)}: "
                          f"{[found.get(k) for k in changed]} now {[expected.get(k) for k in changed]}); {fix}")


def read(path: Path, header: dict, kind: str) -> list[tuple[int, dict]]:
    """(line number, record) of every complete line after the header, which must equal `header`.

    Raises:
        DataError naming the journal and line: a header or record that is not a JSON object, a header
        without `kind`. ConfigError: a header of other settings.
    """
    complete = path.read_text(encoding="utf-8").split("\n")[:-1]  # after the last newline: "" or a cut line
    if not complete:
        return []
    try:
        found = json.loads(complete[0])
    except json.JSONDecodeError:
        raise DataError(f"journal header is not JSON; {FIX}", path, 1) from None
    if not isinstance(found, dict) or kind not in found:
        raise DataError(f"not a {kind.removesuffix('_journal').replace('_', ' ')} journal; {FIX}", path, 1)
    check_settings(path, found, header)
    records = []
    for number, line in enumerate(complete[1:], start=2):
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            raise DataError(f"malformed journal line ({error}); {FIX}", path, number) from None
        if not isinstance(record, dict):
            raise DataError(f"malformed journal line (not a JSON object); {FIX}", path, number)
        records.append((number, record))
    return records


def open_append(path: Path, header: dict) -> IO[str]:
    """The journal opened for appending: a cut last line removed, the header written to a new one."""
    if path.exists():
        with open(path, "r+b") as raw:
            raw.truncate(_end_of_last_line(raw))
    handle = open(path, "a", encoding="utf-8")
    if handle.tell() == 0:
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
