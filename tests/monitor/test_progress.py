"""`dqi monitor`'s progress line: drawn on a terminal's stderr when the records go elsewhere, never into a pipe."""

from __future__ import annotations

import json
import os
import pty
import subprocess
import sys

import cv2
import numpy as np
import pytest

from dqi.inference.linear import LINEAR_FILE, LinearPredictor


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from dqi.models.export import export_linear

    root = tmp_path_factory.mktemp("progress")
    run = root / "run"
    run.mkdir()
    # a torch-free closed form of the frame's pixels alone: the monitor's cheapest real model
    (run / LINEAR_FILE).write_text(json.dumps(LinearPredictor("saliency", ("saliency_term",), (1.0,), 0.0).to_dict()))
    export_linear(run, root / "saliency.onnx")
    frames = root / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        cv2.imwrite(str(frames / f"{i:03d}.png"), rng.integers(0, 256, (48, 160, 3), np.uint8))
    return root


def _monitor(root, *extra, terminal: bool) -> tuple[int, str]:
    command = [sys.executable, "-m", "dqi.cli", "monitor", "--run", str(root / "saliency.onnx"), str(root / "frames"),
               *extra]
    if not terminal:
        result = subprocess.run(command, capture_output=True, text=True, timeout=120)
        return result.returncode, result.stderr
    controller, terminal_end = pty.openpty()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=terminal_end)
    os.close(terminal_end)
    chunks = []
    while True:
        try:
            chunk = os.read(controller, 4096)
        except OSError:  # the other end closed
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(controller)
    return process.wait(timeout=120), b"".join(chunks).decode("utf-8", "replace")


def test_progress_on_a_terminal_and_none_in_a_pipe(setup):
    status, err = _monitor(setup, "--out", str(setup / "records.jsonl"), terminal=True)
    assert status == 0, err
    assert "\rframe 4/5 " in err and "frames/s" in err  # the line redrawn in place, of how many frames
    assert err.strip().splitlines()[-1].startswith("dqi monitor: 5 frames (0 dropped), no threshold, no alarms, ")
    status, err = _monitor(setup, "--out", str(setup / "records2.jsonl"), terminal=False)
    assert status == 0 and "\r" not in err and "frame 4/5" not in err
    assert err.strip().splitlines()[-1].startswith("dqi monitor: 5 frames (0 dropped)")
