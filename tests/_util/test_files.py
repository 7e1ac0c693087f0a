"""dqi.files: a file appears whole or not at all, with the permissions a plain write would give."""

from __future__ import annotations

import os
import stat

import pytest

from dqi._util.files import atomic_path, write_atomic


def test_written_whole_with_plain_permissions(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    out = tmp_path / "sub" / "out.txt"
    write_atomic(out, "first")
    write_atomic(out, b"second")  # replaces
    assert out.read_bytes() == b"second"
    assert stat.S_IMODE(out.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)
    assert sorted(os.listdir(out.parent)) == ["out.txt"], "no temporary file left behind"


def test_an_error_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "out.csv"
    out.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(out, durable=True) as temp:
        temp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert out.read_text() == "old"
    assert os.listdir(tmp_path) == ["out.csv"]
