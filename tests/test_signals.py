"""A command killed or terminated leaves no process behind and loses nothing it finished."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from dqi.quality.labeling import label_dataset
from tests.helpers import write_dataset


def descendants(pid: int) -> set[int]:
    """Every process below `pid` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            children.setdefault(int(fields[1]), []).append(int(entry.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def label_command(root, results, out, workers):
    return [sys.executable, "-m", "dqi.cli", "label", "--dataset", f"kitti:{root}", "--detections", str(results),
            "--out", str(out), "--workers", str(workers), "--block-size", "1", "--journal-every", "1",
            "--no-progress"]


def wait_for_chunks(journal: Path, process, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not list(journal.glob("rows-*.parquet")) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert process.poll() is None, "the run ended before the signal; make the dataset larger"


def test_workers_exit_when_their_command_is_killed(tmp_path):
    root, results, _ = write_dataset(tmp_path / "kitti", n=60, size=(320, 240))
    out = tmp_path / "labels.parquet"
    process = subprocess.Popen(label_command(root, results, out, workers=2), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    wait_for_chunks(tmp_path / "labels.parquet.partial", process)
    below = descendants(process.pid)
    assert len(below) >= 3  # the forkserver, the resource tracker and the workers
    process.send_signal(signal.SIGKILL)
    process.wait()
    deadline = time.monotonic() + 15
    while any(alive(pid) for pid in below) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [pid for pid in below if alive(pid)]
    for pid in left:  # do not leave them to the rest of the suite
        os.kill(pid, signal.SIGKILL)
    assert not left, f"{len(left)} processes outlived the killed command"


def test_sigterm_stops_like_ctrl_c_and_the_run_resumes(tmp_path):
    root, results, _ = write_dataset(tmp_path / "kitti", n=24, size=(320, 240))
    out = tmp_path / "labels.parquet"
    process = subprocess.Popen(label_command(root, results, out, workers=1), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    wait_for_chunks(tmp_path / "labels.parquet.partial", process)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 143
    assert "terminated (SIGTERM); finished work is kept, run again to resume" in stderr
    assert "Traceback" not in stderr
    result = label_dataset(f"kitti:{root}", results, out, workers=1, progress=False)
    assert result.n_resumed >= 1 and result.n_resumed + result.n_computed == 24
    assert pd.read_parquet(out)["frame_id"].tolist() == [f"{i:06d}" for i in range(24)]
