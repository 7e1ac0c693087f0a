"""dqi.journal: the JSON Lines journal of `dqi detect` and `dqi predict` survives a kill mid-line."""

from __future__ import annotations

import json

import pytest

from dqi._util import journal
from dqi.errors import ConfigError, DataError

HEADER = {"dqi_test_journal": 1, "model": "a.onnx", "batch": 4}


def test_append_after_a_cut_line_and_read_back(tmp_path):
    path = tmp_path / "j.jsonl"
    with journal.open_append(path, HEADER) as handle:
        journal.append(handle, [{"frame": 0}, {"frame": 1}])
    path.write_text(path.read_text() + '{"frame": 2, "dq')  # killed in the middle of a line
    assert [record for _, record in journal.read(path, HEADER, "dqi_test_journal")] == [{"frame": 0}, {"frame": 1}]
    with journal.open_append(path, HEADER) as handle:  # the cut line goes, the header is not written twice
        journal.append(handle, [{"frame": 2}])
    assert path.read_text().splitlines() == [json.dumps(HEADER), '{"frame": 0}', '{"frame": 1}', '{"frame": 2}']
    assert [number for number, _ in journal.read(path, HEADER, "dqi_test_journal")] == [2, 3, 4]


def test_a_cut_header_and_long_lines(tmp_path):
    path = tmp_path / "j.jsonl"
    path.write_text('{"dqi_test_jou')  # killed while writing the header: an empty journal
    assert journal.read(path, HEADER, "dqi_test_journal") == []
    long = {"frame": 0, "boxes": [[float(i)] * 4 for i in range(40_000)]}  # one line longer than a read-back chunk
    with journal.open_append(path, HEADER) as handle:
        journal.append(handle, [long])
    path.write_text(path.read_text() + json.dumps(long)[:100_000])
    with journal.open_append(path, HEADER):
        pass
    assert [record for _, record in journal.read(path, HEADER, "dqi_test_journal")] == [long]


def test_bad_journals_are_refused_with_the_line(tmp_path):
    path = tmp_path / "j.jsonl"
    path.write_text(json.dumps({**HEADER, "batch": 8}) + "\n")
    with pytest.raises(ConfigError, match=r"other settings \(batch: \[8\] now \[4\]\); delete it or pass --restart"):
        journal.read(path, HEADER, "dqi_test_journal")
    path.write_text(json.dumps({"something": 1}) + "\n")
    with pytest.raises(DataError, match="not a dqi test journal") as error:
        journal.read(path, HEADER, "dqi_test_journal")
    assert error.value.line == 1
    path.write_text(json.dumps(HEADER) + '\n{"frame": 0}\n[1, 2]\n{"frame": 2}\n')
    with pytest.raises(DataError, match="not a JSON object") as error:
        journal.read(path, HEADER, "dqi_test_journal")
    assert (error.value.path, error.value.line) == (str(path), 3)
    path.write_text(json.dumps(HEADER) + '\n{"frame": 0\n{"frame": 2}\n')
    with pytest.raises(DataError, match="malformed journal line") as error:
        journal.read(path, HEADER, "dqi_test_journal")
    assert error.value.line == 2
