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


# -- the output check ------------------------------------------------------------------------------------
def test_an_output_is_claimed_once_and_released(tmp_path):
    import fcntl

    from dqi._util.files import check_output, lock_path, release_outputs
    from dqi.errors import ConfigError

    out = tmp_path / "sub" / "out.json"
    assert check_output(out, "file") == out and out.parent.is_dir() and not out.exists()
    lock = lock_path(out)
    assert lock == tmp_path / "sub" / ".out.json.lock" and lock.read_text() == f"{os.getpid()}\n"
    check_output(out, "file")  # this process holds it already: no error
    other = os.open(lock, os.O_RDWR)  # what another process's open sees: the lock is taken
    with pytest.raises(OSError):
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.close(other)
    release_outputs()
    assert not lock.exists()
    # a stale lock (its PID dead, no flock held) is taken over
    lock.write_text("999999\n")
    check_output(out, "file")
    assert lock.read_text() == f"{os.getpid()}\n"
    release_outputs()
    # held by another open file (as by another process): refused with that PID
    held = os.open(lock, os.O_RDWR | os.O_CREAT)
    fcntl.flock(held, fcntl.LOCK_EX)
    os.write(held, b"4242\n")
    try:
        with pytest.raises(ConfigError, match="output in use by PID 4242"):
            check_output(out, "file")
    finally:
        os.close(held)
    lock.unlink()


def test_a_symlinked_alias_of_an_output_has_the_same_lock(tmp_path):
    """Two runs through `out` and a link to it write one folder: the second is refused (issue 40, row 8)."""
    import fcntl

    from dqi._util.files import check_output, lock_path
    from dqi.errors import ConfigError

    (tmp_path / "xa").mkdir()
    (tmp_path / "xb").symlink_to(tmp_path / "xa")
    assert lock_path(tmp_path / "xb") == lock_path(tmp_path / "xa") == tmp_path / ".xa.lock"
    held = os.open(lock_path(tmp_path / "xa"), os.O_RDWR | os.O_CREAT)  # as another process's run on xa
    fcntl.flock(held, fcntl.LOCK_EX)
    os.write(held, b"4243\n")
    try:
        with pytest.raises(ConfigError, match="output in use by PID 4243"):
            check_output(tmp_path / "xb", "dir")
    finally:
        os.close(held)


def test_the_kind_and_the_folder_of_an_output_are_checked(tmp_path):
    from dqi._util.files import check_output
    from dqi.errors import ConfigError

    (tmp_path / "folder").mkdir()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="is a folder; this command writes a file"):
        check_output(tmp_path / "folder", "file", lock=False)
    with pytest.raises(ConfigError, match="is a file; this command writes a folder"):
        check_output(tmp_path / "file", "dir", lock=False)
    with pytest.raises(ConfigError, match="a file is in the way"):
        check_output(tmp_path / "file" / "out.csv", "file", lock=False)
    with pytest.raises(ConfigError, match="cannot create its folder"):
        check_output("/proc/dqi-no/out.csv", "file", lock=False)
    assert sorted(os.listdir(tmp_path)) == ["file", "folder"]
