"""The README's and the docs' examples, run: a fenced example that breaks fails here.

README: every fenced block runs for real in a temporary folder (the quick start on a tiny generated world,
then the Python examples in that folder), but the block of the two `make` commands, which CI itself runs.
docs/*.md: every Python block runs, in the order of its page, in one folder holding a tiny generated world
(`data/synth`: 12 frames; a block may read what an earlier block of its page wrote), and every `dqi ...` line of a
shell block parses with the real command line (flags, choices and types; an elided line, one with `...`,
is skipped, and optional groups in `[...]` are dropped).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))
FENCE = re.compile(r"^```(\w*)\n(.*?)^```$", re.S | re.M)
# The quick start at a size a test affords: the world's and the drive's frame counts (the only change).
QUICK_START_SIZES = {"--n 400": "--n 80", "--n 20": "--n 8"}


def blocks(path: Path, language: str) -> list[tuple[int, str]]:
    """(line number, text) of each fenced block of `language` in `path`."""
    text = path.read_text(encoding="utf-8")
    return [(text[:m.start()].count("\n") + 1, m.group(2)) for m in FENCE.finditer(text) if m.group(1) == language]


def _env() -> dict:
    return {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}


def _run_python(code: str, cwd: Path, name: str) -> subprocess.CompletedProcess:
    script = cwd / f"{name}.py"
    script.write_text(code, encoding="utf-8")
    return subprocess.run([sys.executable, script.name], cwd=cwd, capture_output=True, text=True, timeout=600,
                          env=_env())


def _video_of(frames: Path, video: Path) -> None:
    import cv2

    images = [cv2.imread(str(p)) for p in sorted(frames.glob("*.png"))]
    height, width = images[0].shape[:2]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (width, height))
    for image in images:
        writer.write(image)
    writer.release()


@pytest.mark.slow
def test_the_readme_runs(tmp_path):
    from dqi.synth import generate

    shell = blocks(ROOT / "README.md", "bash")
    python = blocks(ROOT / "README.md", "python")
    makes = [b for b in shell if b[1].lstrip().startswith("make demo")]
    quick = [b for b in shell if "dqi synth --out world" in b[1]]
    shipped = [b for b in shell if "dqi monitor drive/image_2 --out" in b[1]]
    assert len(makes) == 1 and len(quick) == 1 and len(shipped) == 1 and len(shell) == 3, \
        "a README shell block this test does not run"
    # what ships: the packaged detector and flagger, no --run
    out = tmp_path / "shipped"
    out.mkdir()
    script = shipped[0][1].replace("--n 20", "--n 8")
    run = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=out, capture_output=True, text=True,
                         timeout=900, env=_env())
    assert run.returncode == 0, run.stderr[-3000:]
    frames = [line for line in (out / "records.jsonl").read_text(encoding="utf-8").splitlines()
              if '"type": "frame"' in line]
    assert len(frames) == 8 and (out / "annotated.mp4").is_file()
    assert len((out / "scores.csv").read_text(encoding="utf-8").splitlines()) == 9  # a header and 8 frames
    # the whole pipeline on a detector's own flagger
    script = quick[0][1]
    for old, new in QUICK_START_SIZES.items():
        assert old in script, f"the quick start no longer has {old!r}: update QUICK_START_SIZES"
        script = script.replace(old, new)
    run = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                         timeout=900, env=_env())
    assert run.returncode == 0, run.stderr[-3000:]
    for made in ("labels.parquet", "runs/flagger/linear.json", "preds.csv", "op/operating_point.json",
                 "flagger.onnx", "records.jsonl", "annotated.mp4"):
        assert (tmp_path / made).is_file(), made
    records = (tmp_path / "records.jsonl").read_text(encoding="utf-8").splitlines()
    assert sum('"type": "frame"' in line for line in records) == 8

    # the Python examples, in the same folder: the quick start's flagger, a video of its drive, a tiny world
    _video_of(tmp_path / "drive" / "image_2", tmp_path / "drive.avi")
    generate(tmp_path / "data" / "synth", 3, seed=0, size=(320, 96), progress=False)
    assert len(python) == 3, "a README Python block this test does not check"
    outputs = []
    for i, (line, code) in enumerate(python):
        run = _run_python(code, tmp_path, f"readme_{i}")
        assert run.returncode == 0, f"README.md:{line}: {run.stderr[-3000:]}"
        outputs.append(run.stdout)
    assert outputs[0].startswith("DQI ") and "3 frames labelled, 0 failed" in outputs[0]
    assert outputs[1].rstrip().endswith("]")  # the events list printed at the end
    assert "brighten" in outputs[2] and "low_light" in outputs[2]


def _logical_lines(block: str) -> list[tuple[int, str]]:
    """(line offset, text) of each shell line, backslash continuations joined."""
    lines, current, start = [], "", 0
    for offset, raw in enumerate(block.splitlines()):
        if not current:
            start = offset
        if raw.rstrip().endswith("\\"):
            current += raw.rstrip()[:-1] + " "
            continue
        lines.append((start, current + raw))
        current = ""
    return lines


def dqi_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, argv after `dqi`) of every `dqi` command in the shell blocks of `path`."""
    found = []
    for first, block in blocks(path, "bash"):
        for offset, line in _logical_lines(block):
            line = re.sub(r"\[[^\]]*\]", " ", line)  # optional groups: "[--limit N]"
            for command in re.split(r"\s(?:;|&&|\|\|)\s", line):
                try:
                    words = shlex.split(command, comments=True)
                except ValueError:
                    continue
                while words and (words[0] in ("nice", "-n", "time", "env") or words[0].lstrip("-").isdigit()
                                 or "=" in words[0]):
                    words = words[1:]
                if words[:3] == ["python", "-m", "dqi.cli"] or words[:3] == [".venv/bin/python", "-m", "dqi.cli"]:
                    words = ["dqi", *words[3:]]
                if not words or Path(words[0]).name != "dqi" or "..." in words:
                    continue
                found.append((first + 1 + offset, words[1:]))
    return found


def test_every_dqi_line_of_the_docs_parses():
    from dqi.cli import COMMANDS, command_parser

    failures, checked = [], 0
    for path in DOCS:
        for line, argv in dqi_lines(path):
            if not argv or argv[0] in ("--help", "--version"):
                continue
            name = argv[0]
            where = f"{path.relative_to(ROOT)}:{line}: dqi {' '.join(argv)}"
            if name not in COMMANDS:
                failures.append(f"{where}: no command {name!r}")
                continue
            try:
                command_parser(name).parse_args(argv[1:])
            except SystemExit:
                failures.append(f"{where}: does not parse")
            checked += 1
    assert checked >= 40  # the walk finds the docs' commands
    assert not failures, "\n".join(failures)


def test_the_line_walk_sees_continuations_comments_prefixes_and_elisions(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("text\n```bash\nnice -n 10 .venv/bin/dqi label --dataset kitti:a \\\n    --out b.parquet  # c\n"
                    "dqi detect ... --workers 2\nX=1 dqi synth --out w [--n 5] && dqi stats --labels l --out s\n"
                    "```\n", encoding="utf-8")
    assert dqi_lines(page) == [(3, ["label", "--dataset", "kitti:a", "--out", "b.parquet"]),
                               (6, ["synth", "--out", "w"]), (6, ["stats", "--labels", "l", "--out", "s"])]


def test_every_python_block_of_the_docs_runs(tmp_path):
    from dqi.synth import generate

    generate(tmp_path / "data" / "synth", 12, seed=0, size=(320, 96), progress=False)
    failures = []
    for path in DOCS[1:]:
        for line, code in blocks(path, "python"):
            run = _run_python(code, tmp_path, f"{path.stem}_{line}")
            if run.returncode != 0:
                failures.append(f"{path.relative_to(ROOT)}:{line}: {run.stderr.strip().splitlines()[-1:]}")
    assert not failures, "\n".join(failures)
