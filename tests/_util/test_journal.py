"""dqi._util.journal: the journals of the resumable commands survive a kill mid-write; other settings are refused."""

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


def test_a_journal_without_a_header_line(tmp_path):
    """`dqi artifacts`' flavour: records only, the settings in a manifest beside them."""
    path = tmp_path / "frames.jsonl"
    assert journal.read_records(path) == []
    with journal.open_append(path, None) as handle:
        journal.append(handle, [{"frame": 0}])
    path.write_text(path.read_text() + '{"frame": 1, "dq')  # killed in the middle of a line
    with journal.open_append(path, None) as handle:
        journal.append(handle, [{"frame": 1}])
    assert path.read_text() == '{"frame": 0}\n{"frame": 1}\n'
    assert journal.read_records(path) == [(1, {"frame": 0}), (2, {"frame": 1})]
    path.write_text('{"frame": 0}\n"text"\n')
    with pytest.raises(DataError, match=r"not a JSON object\); start over") as error:
        journal.read_records(path, fix="start over")
    assert error.value.line == 2


def test_manifests_are_written_once_and_refuse_other_settings(tmp_path):
    path = tmp_path / "run" / "settings.json"
    journal.check_manifest(path, {"seed": 1, "size": (4, 2)}, "choose another --out", write=False)
    assert not path.exists()  # only checked
    journal.check_manifest(path, {"seed": 1, "size": (4, 2)}, "choose another --out")
    assert journal.read_manifest(path) == {"seed": 1, "size": [4, 2]}
    journal.check_manifest(path, {"seed": 1, "size": [4, 2]})  # the same settings, as JSON reads them back
    with pytest.raises(ConfigError, match=r"settings.json was written with other settings \(seed, size: "
                                          r"\[1, \[4, 2\]\] now \[2, \[4, 2, 1\]\]\); choose another --out"):
        journal.check_manifest(path, {"seed": 2, "size": [4, 2, 1]}, "choose another --out")
    path.write_text("{not json")
    with pytest.raises(DataError, match="unreadable settings file") as error:
        journal.check_manifest(path, {"seed": 1})
    assert error.value.path == str(path)


def test_chunk_journal_keeps_whole_chunks_in_order(tmp_path):
    pd = pytest.importorskip("pandas")
    chunks = journal.ChunkJournal(tmp_path / "labels.parquet.partial", fix="use --overwrite")
    chunks.check({"settings_hash": "a"})  # nothing there yet: nothing to refuse, nothing written
    assert not chunks.folder.exists() and chunks.read() == []
    chunks.start({"settings_hash": "a"})
    chunks.append(pd.DataFrame({"frame_id": ["0", "1"], "dqi": [1.5, 2.5]}))
    chunks.append(pd.DataFrame({"frame_id": [], "dqi": []}))  # nothing to write
    chunks.append(pd.DataFrame({"frame_id": ["2"], "dqi": [3.5]}))
    (chunks.folder / ".rows-000003.parquet.99.ab.tmp").write_bytes(b"half a chunk")  # a kill mid-write
    assert [p.name for p in chunks.chunks()] == ["rows-000001.parquet", "rows-000002.parquet"]
    assert chunks.read() == [{"frame_id": "0", "dqi": 1.5}, {"frame_id": "1", "dqi": 2.5},
                             {"frame_id": "2", "dqi": 3.5}]
    with pytest.raises(ConfigError, match=r"other settings \(settings_hash: \['a'\] now \['b'\]\); use --overwrite"):
        chunks.check({"settings_hash": "b"})
    (chunks.folder / "rows-000002.parquet").write_bytes(b"not parquet")
    with pytest.raises(DataError, match="unreadable journal chunk") as error:
        chunks.read()
    assert error.value.path.endswith("rows-000002.parquet")
    chunks.remove()
    assert not chunks.folder.exists()
