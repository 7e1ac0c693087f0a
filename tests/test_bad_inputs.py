"""The bad-input catalogue (issue 16): every command fed missing, malformed, hostile and conflicting input.

One table, `CASES`: per case the command line, the exit status, a fragment of the one-line message and
the files the case folder may hold afterwards. Every case runs `dqi.cli.main` in this process (the tiny
inputs are built once, `world`), and every case asserts that no traceback is printed and that nothing
partial looks complete: a failed run leaves no output file but those its row allows (journals where
docs/reliability.md says so), and the files that were there before are left as they were. The cases
that need another process (two writers of one output, a user who may not write) run in a subprocess
at the end. docs/reliability.md says what each command promises.
"""

from __future__ import annotations

import fcntl
import fnmatch
import json
import os
import pwd
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from dqi.cli import COMMANDS, main
from tests.helpers import png_claiming, tiny_config, write_dataset, write_image, write_toy_labels

SRC = Path(__file__).resolve().parents[1] / "src"


@dataclass(frozen=True)
class Case:
    """One row: `argv` is formatted with the world's paths and `case` (this case's own folder)."""

    id: str
    argv: str
    status: int
    fragment: str
    may: tuple[str, ...] = ()  # globs (relative to the case folder) of files that may exist afterwards
    must: tuple[str, ...] = ()  # ... and that must
    setup: Callable[[Path, dict], None] | None = None
    absent: tuple[str, ...] = ()  # words the output must not contain


# -- set-ups of the case folder ------------------------------------------------------------------------
def a_file(name: str) -> Callable[[Path, dict], None]:
    return lambda case, world: (case / name).write_text("not a folder\n")


def a_folder(name: str) -> Callable[[Path, dict], None]:
    return lambda case, world: (case / name).mkdir(parents=True)


_HELD: list[int] = []


def locked(name: str, pid_of: str = "parent") -> Callable[[Path, dict], None]:
    """The output `name` claimed by a live writer: its lock file flocked (by this test, for PID os.getppid())."""
    def setup(case: Path, world: dict) -> None:
        descriptor = os.open(case / f".{name}.lock", os.O_RDWR | os.O_CREAT)
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.write(descriptor, f"{os.getppid()}\n".encode())
        _HELD.append(descriptor)
    return setup


def stale_lock(name: str) -> Callable[[Path, dict], None]:
    """A lock file left by a killed run: a PID, no flock."""
    return lambda case, world: (case / f".{name}.lock").write_text("999999\n")


def foreign_images(case: Path, world: dict) -> None:
    shutil.copytree(Path(world["kitti"]) / "image_2", case / "mine" / "image_2")


def report_links_out(case: Path, world: dict) -> None:
    """A report folder whose PNG and ablation CSV are links to files outside it (issue 40, row 2)."""
    (case / "r" / "runs").mkdir(parents=True)
    (case / "r" / "x.png").symlink_to(world["secret"])
    (case / "r" / "runs" / "s_ablation.csv").symlink_to(world["predictions"])


def report_looping_png(case: Path, world: dict) -> None:
    (case / "r").mkdir()
    (case / "r" / "loop.png").symlink_to("loop.png")


def report_nested_study(case: Path, world: dict) -> None:
    (case / "r" / "s").mkdir(parents=True)
    (case / "r" / "s" / "study.json").write_text("[" * 100_000)


def synth_with_extra_frame(case: Path, world: dict) -> None:
    assert main(["synth", "--out", str(case / "s"), "--n", "2", "--size", "64x32", "--workers", "1",
                 "--no-progress"]) == 0
    shutil.copy(case / "s" / "image_2" / "000000.png", case / "s" / "image_2" / "000007.png")


# -- the table -------------------------------------------------------------------------------------------
K = "--dataset kitti:{kitti}"
LABEL = f"label {K} --detections {{results}} --workers 1 --no-progress"
TRAIN = "train --labels {toy_labels} --preset small --epochs 1 --image-size 32 --loader-workers 0"
EVAL = "eval --run {run} --labels {toy_labels}"
PREDICT = "predict --run {run} {video}"
MONITOR = "monitor --run {run} {video}"
OPS = "operating-points --labels {labels} --predictions {predictions} --bad f1<0.5"
ARTIFACTS = f"artifacts {K} --detector file:{{results}} --artifacts fog --levels 0:1:0.5 --workers 1"
AUGMENT = f"augment {K} --artifacts fog --no-progress"
DETECT = f"detect {K} --detector file:{{results}} --workers 1"
SYNTH = "synth --n 2 --size 64x32 --workers 1 --no-progress"
TRAIN_DETECTOR = "train-detector --scenes 2 --size 64x32 --steps 1 --eval-scenes 0"
ABLATE = "ablate --labels {toy_labels} --preset small --epochs 1 --image-size 32"

# A command line of each writing command with its output left to the case: `--out` a FILE or a DIR.
WRITERS = {
    "label": (LABEL, "FILE", "l.parquet"), "detect": (DETECT, "FILE", "d.json"), "synth": (SYNTH, "DIR", "s"),
    "train-detector": (TRAIN_DETECTOR, "DIR", "td"), "train": (TRAIN, "DIR", "r"), "eval": (EVAL, "FILE", "e.json"),
    "ablate": (ABLATE, "DIR", "a"), "predict": (PREDICT, "FILE", "p.csv"), "export": ("export --run {run}", "FILE",
                                                                                   "m.onnx"),
    "augment": (AUGMENT, "DIR", "au"), "artifacts": (ARTIFACTS, "DIR", "ar"),
    "stats": ("stats --labels {labels}", "DIR", "st"), "show": ("show --labels {labels}", "DIR", "sh"),
    "validate": ("validate --labels {labels}", "DIR", "v"), "report": ("report {run}", "FILE", "r.html"),
    "demo": ("demo --scenes 2", "DIR", "dm"), "monitor": (MONITOR, "FILE", "m.jsonl"),
    "operating-points": (OPS, "DIR", "op"),
}

OUTPUT_CASES = []
for _name, (_line, _kind, _out) in WRITERS.items():
    # the output check runs before any work: each refusal is immediate and leaves nothing behind
    OUTPUT_CASES += [
        Case(f"{_name}-out-under-a-file", f"{_line} --out {{case}}/afile/{_out}", 2, "a file is in the way",
             setup=a_file("afile")),
        Case(f"{_name}-out-in-use", f"{_line} --out {{case}}/{_out}", 2, "output in use by PID {ppid}",
             setup=locked(_out)),
        Case(f"{_name}-out-in-proc", f"{_line} --out /proc/dqi-catalogue/{_out}", 2, "cannot create its folder"),
        Case(f"{_name}-out-wrong-kind", f"{_line} --out {{case}}/{_out}", 2,
             "is a folder; this command writes a file" if _kind == "FILE" else "is a file; this command writes a "
                                                                               "folder",
             setup=a_folder(_out) if _kind == "FILE" else a_file(_out)),
    ]
    OUTPUT_CASES.append(Case(f"{_name}-unknown-flag", f"{_line} --out {{case}}/{_out} --bogus", 2,
                             f"dqi {_name}: error: unrecognized arguments: --bogus"))

ROW_CASES = [
    # synth: someone else's images are refused, nothing deleted
    Case("synth-foreign-folder", f"{SYNTH} --out {{case}}/mine", 2, "no synth.json", setup=foreign_images,
         may=("mine/image_2/*.png",)),
    Case("synth-more-frames-than-listed", f"{SYNTH} --out {{case}}/s", 2, "does not list",
         setup=synth_with_extra_frame, may=("s/*", "s/*/*")),
    Case("synth-negative-n", "synth --n -1 --out {case}/s", 2, "n must be a non-negative integer"),
    Case("synth-bad-size", "synth --n 1 --size 0x9 --out {case}/s", 2, "size"),
    Case("synth-bad-weather", "synth --n 1 --size 64x32 --weather snowstorm --out {case}/s", 2, "weather must be"),
    # issue 40, row 6: a count past the format's limit is refused before anything is written
    Case("synth-a-billion-frames", "synth --n 1000000000 --size 64x32 --out {case}/s", 2,
         "n must be at most 1,000,000"),
    Case("synth-fresh", f"{SYNTH} --out {{case}}/s", 0, "", may=("s/*", "s/*/*"), must=("s/synth.json",)),
    # detect
    Case("detect-no-output", DETECT, 2, "give --out FILE"),
    Case("detect-kitti-out-a-file", f"{DETECT} --kitti-out {{case}}/k", 2, "--kitti-out", setup=a_file("k")),
    Case("detect-cuda", f"detect {K} --device cuda --out {{case}}/d.json", 2,
         "CUDA is not available"),
    Case("detect-cuda-9", f"detect {K} --device cuda:9 --out {{case}}/d.json", 2, "cuda:9"),
    Case("detect-device-name", f"detect {K} --device tpu --out {{case}}/d.json", 2,
         "must be auto, cpu, cuda or cuda:N"),
    Case("detect-unknown-detector", f"detect {K} --detector bogus:x --out {{case}}/d.json", 2, "bogus"),
    Case("detect-missing-dataset", "detect --dataset kitti:{case}/nothing --out {case}/d.json", 2, "nothing"),
    Case("detect-batch-0", f"{DETECT} --batch-size 0 --out {{case}}/d.json", 2, "must be at least 1"),
    Case("detect-stale-lock-taken-over", f"{DETECT} --out {{case}}/d.json", 0, "", setup=stale_lock("d.json"),
         may=("d.json*",), must=("d.json",)),
    # label
    Case("label-nested-json", f"label {K} --detections {{nested}} --out {{case}}/l.parquet --workers 1", 2,
         "nested too deeply"),
    Case("label-not-json", f"label {K} --detections {{not_json}} --out {{case}}/l.parquet --workers 1", 2,
         "not valid JSON"),
    Case("label-no-result-files", f"label {K} --detections {{empty_dir}} --out {{case}}/l.parquet --workers 1", 2,
         "no KITTI result files"),
    Case("label-unknown-classes", f"label {K} --detections {{zebras}} --out {{case}}/l.parquet --workers 1", 2,
         "none of the"),
    Case("label-missing-detections", f"label {K} --detections {{case}}/none.json --out {{case}}/l.parquet", 2,
         "detections not found"),
    Case("label-json-a-folder", f"{LABEL} --out {{case}}/l.parquet --json {{case}}/j", 2, "--json",
         setup=a_folder("j")),
    Case("label-coco-path-escape", "label --dataset coco:{coco_escape} --detections {coco_results} "
         "--out {case}/l.parquet --workers 1", 2, "lies outside the image folder"),
    Case("label-hostile-class-map", f"{LABEL} --class-map {{hostile_yaml}} --out {{case}}/l.parquet", 2,
         "hostile.yaml"),
    Case("label-bomb-frame-fails-alone", "label --dataset kitti:{bomb} --detections {bomb_results} "
         "--out {case}/l.parquet --workers 1 --no-progress", 1, "failed frames are listed in",
         may=("l.parquet", "l.errors.csv"), must=("l.parquet", "l.errors.csv")),
    Case("label-truncation-out-of-range", "label --dataset kitti:{truncated} --detections {results} "
         "--out {case}/l.parquet --workers 1 --no-progress", 1, "failed frames are listed in",
         may=("l.parquet", "l.errors.csv"), must=("l.errors.csv",)),
    Case("label-no-failures-no-errors-file", f"{LABEL} --out {{case}}/l.parquet", 0, "", may=("l.parquet",),
         must=("l.parquet",)),
    Case("label-dataset-missing", "label --dataset kitti:{case}/none --detections {results} --out {case}/l.parquet",
         2, "none"),
    Case("label-bad-format", "label --dataset pascal:{kitti} --detections {results} --out {case}/l.parquet", 2,
         "pascal"),
    # train
    Case("train-hostile-config", f"{TRAIN} --config {{hostile_yaml}} --out {{case}}/r", 2, "hostile.yaml"),
    Case("train-epochs-a-word", f"{TRAIN} --config {{epochs_three}} --out {{case}}/r", 2, "epochs"),
    Case("train-lds-a-string", f"{TRAIN} --config {{lds_string}} --out {{case}}/r", 2, "lds"),
    Case("train-labels-missing", "train --labels {case}/none.parquet --out {case}/r", 2, "none.parquet"),
    Case("train-cuda", f"{TRAIN} --device cuda --out {{case}}/r", 2, "CUDA is not available"),
    Case("train-cuda-9", f"{TRAIN} --device cuda:9 --out {{case}}/r", 2, "cuda:9"),
    Case("train-loader-workers-negative", f"{TRAIN} --loader-workers -1 --out {{case}}/r", 2, "must be at least 0"),
    # issue 40, rows 10 and 12: meaningless targets and configs that say two things or set nothing
    Case("train-constant-target", "train --labels {const_labels} --model saliency --target const --out {case}/r", 2,
         "const is 1 on all"),
    Case("train-frame-id-target", "train --labels {labels} --model saliency --target frame_id --out {case}/r", 2,
         "frame_id names the frames"),
    Case("train-confidence-of-no-detections", "train --labels {labels} --model confidence --detections "
         "{coco_results} --dataset kitti:{kitti} --out {case}/r", 2, "0 matched"),
    Case("train-duplicate-yaml-key", f"{TRAIN} --config {{duplicate_yaml}} --out {{case}}/r", 2, "twice"),
    Case("train-closed-form-overrides", "train --labels {labels} --model saliency --config {overrides_yaml} "
         "--out {case}/r", 2, "closed form with no network"),
    # issue 38, item 2: too few frames for a model says how many it needs and what fits meanwhile
    Case("train-too-few-frames-for-detection-summary", "train --labels {labels} --model detection-summary "
         "--detections {results} --out {case}/r", 2, "labelled frames (ten times that to fit well); or fit "
         "--model confidence"),
    # issue 40, item 5 (found by tests/test_fuzz_inputs.py): YAML nested past PyYAML's recursion was a RecursionError
    Case("train-nested-yaml-config", f"{TRAIN} --config {{nested_yaml}} --out {{case}}/r", 2, "nested too deeply"),
    Case("label-nested-yaml-class-map", f"{LABEL} --class-map {{nested_yaml}} --out {{case}}/l.parquet", 2,
         "nested too deeply"),
    Case("operating-points-nan-prediction", "operating-points --labels {labels} --predictions {nan_predictions} "
         "--bad f1<0.5 --out {case}/op", 2, "predicted dqi is not a finite number: empty"),
    Case("label-class-map-duplicate-key", f"{LABEL} --class-map {{duplicate_yaml}} --out {{case}}/l.parquet", 2,
         "twice"),
    # eval: every refusal before anything is computed
    Case("eval-batch-0", f"{EVAL} --batch-size 0 --out {{case}}/e.json", 2, "must be at least 1"),
    Case("eval-loader-workers-negative", f"{EVAL} --loader-workers -1 --out {{case}}/e.json", 2,
         "must be at least 0"),
    Case("eval-cuda", f"{EVAL} --device cuda --out {{case}}/e.json", 2, "CUDA is not available"),
    Case("eval-cuda-9", f"{EVAL} --device cuda:9 --out {{case}}/e.json", 2, "cuda:9"),
    Case("eval-run-missing", "eval --run {case}/none --labels {toy_labels} --out {case}/e.json", 2, "none"),
    Case("eval-predictions-a-folder", f"{EVAL} --out {{case}}/e.json --predictions {{case}}/p", 2,
         "--predictions", setup=a_folder("p")),
    Case("eval-code-carrying-checkpoint", "eval --run {pickle_run} --labels {toy_labels} --out {case}/e.json", 2,
         "not a plain-weights checkpoint", absent=("weights_only",)),
    # predict
    Case("predict-zero-byte-video", "predict --run {run} {empty_video} --out {case}/p.csv", 2, "could be read"),
    Case("predict-code-carrying-checkpoint", "predict --run {pickle_pt} {video} --out {case}/p.csv", 2,
         "not a plain-weights checkpoint", absent=("weights_only", "will likely succeed")),
    Case("predict-garbage-checkpoint", "predict --run {garbage_pt} {video} --out {case}/p.csv", 2,
         "not a readable checkpoint"),
    Case("predict-garbage-onnx", "predict --run {garbage_onnx} {video} --out {case}/p.csv", 2, "garbage.onnx"),
    Case("predict-input-missing", "predict --run {run} {case}/none.avi --out {case}/p.csv", 2, "none.avi"),
    Case("predict-batch-0", f"{PREDICT} --batch-size 0 --out {{case}}/p.csv", 2, "must be at least 1"),
    Case("predict-run-missing", "predict --run {case}/none {video} --out {case}/p.csv", 2, "model not found"),
    # export
    Case("export-opset-3", "export --run {run} --opset 3 --out {case}/m.onnx", 2, "give 13 to 20"),
    Case("export-opset-99", "export --run {run} --opset 99 --out {case}/m.onnx", 2, "give 13 to 20"),
    Case("export-not-onnx", "export --run {run} --out {case}/m.txt", 2, "must name a .onnx file"),
    Case("export-code-carrying-checkpoint", "export --run {pickle_pt} --out {case}/m.onnx", 2,
         "not a plain-weights checkpoint", absent=("weights_only",)),
    # artifacts and augment
    Case("artifacts-million-levels", f"{ARTIFACTS.replace('0:1:0.5', '0:1:0.000001')} --out {{case}}/ar", 2,
         "at most 1000"),
    Case("artifacts-level-outside", f"{ARTIFACTS.replace('0:1:0.5', '0,2')} --out {{case}}/ar", 2,
         "must lie in [0, 1]"),
    Case("artifacts-unknown-artifact", f"{ARTIFACTS.replace('fog', 'smog')} --out {{case}}/ar", 2, "smog"),
    Case("artifacts-cuda", f"{ARTIFACTS.replace('file:{results}', 'default')} --device cuda --out {{case}}/ar", 2,
         "cuda"),
    Case("augment-bad-levels", f"{AUGMENT} --levels low:high --out {{case}}/au", 2, "LOW:HIGH"),
    Case("augment-unknown-artifact", f"augment {K} --artifacts smog --out {{case}}/au", 2, "smog"),
    Case("augment-dataset-missing", "augment --dataset kitti:{case}/none --artifacts fog --out {case}/au", 2, "none"),
    # issue 40, rows 3, 7 and 12
    Case("artifacts-unreadable-frames", "artifacts --dataset images:{mixed} --detector file:{mixed_results} "
         "--artifacts fog --levels 0,1 --workers 1 --out {case}/ar", 1, "2 of 3 frames could not be studied",
         may=("ar/*",), must=("ar/errors.csv", "ar/study.json")),
    Case("augment-unlabelled-images", "augment --dataset images:{mixed} --artifacts fog --no-progress "
         "--out {case}/au", 2, "has no labels"),
    Case("augment-out-inside-the-dataset", f"{AUGMENT} --out {{kitti}}/au", 2, "lies inside the source dataset"),
    # studies and the report
    Case("stats-zero-rows", "stats --labels {empty_labels} --out {case}/st", 2, "no rows"),
    Case("stats-labels-missing", "stats --labels {case}/none.parquet --out {case}/st", 2, "none.parquet"),
    Case("stats-not-parquet", "stats --labels {not_json} --out {case}/st", 2, "not_json.json"),
    Case("stats-bins-0", "stats --labels {labels} --bins 0 --out {case}/st", 2, "--bins must be at least 1"),
    Case("stats-stale-lock-taken-over", "stats --labels {labels} --out {case}/st", 0, "", setup=stale_lock("st"),
         may=("st/*",), must=("st/summary.csv",)),
    Case("validate-unknown-column", "validate --labels {labels} --against nonsense --out {case}/v", 2, "nonsense"),
    Case("validate-missing-columns", "validate --labels {toy_labels} --out {case}/v", 2, "toy"),
    Case("show-nested-detections", "show --labels {labels} --detections {nested} --dataset kitti:{kitti} "
         "--out {case}/sh", 2, "nested too deeply"),
    Case("show-labels-missing", "show --labels {case}/none.parquet --out {case}/sh", 2, "none.parquet"),
    # issue 38, item 7: a COCO results file (keyed by image id) without the dataset would draw no box, silently
    Case("show-coco-detections-without-dataset", "show --labels {labels} --detections {detect_json} --out {case}/sh",
         2, "0 of 4 label frames matched"),
    Case("report-folder-missing", "report {case}/none --out {case}/r.html", 2, "none"),
    # issue 40: the report reads only what lies inside the folders given, and a bad study.json is one line
    Case("report-links-out", "report {case}/r --out {case}/r.html", 2, "outside the folder given",
         setup=report_links_out),
    Case("report-looping-png", "report {case}/r --out {case}/r.html", 2, "symlink that loops",
         setup=report_looping_png),
    Case("report-nested-study-json", "report {case}/r --out {case}/r.html", 2, "nested too deeply",
         setup=report_nested_study),
    # monitor and operating points
    Case("monitor-video-out-xyz", f"{MONITOR} --video-out {{case}}/x.xyz --out {{case}}/m.jsonl", 2, ".mp4 or .avi"),
    Case("monitor-video-out-a-folder", f"{MONITOR} --video-out {{case}}/v.mp4", 2, "--video-out",
         setup=a_folder("v.mp4")),
    Case("monitor-source-missing", "monitor --run {run} {case}/none.avi --out {case}/m.jsonl", 2, "none.avi"),
    Case("monitor-lag-0", f"{MONITOR} --lag 0 --out {{case}}/m.jsonl", 2, "--lag must be >= 1"),
    Case("monitor-garbage-model", "monitor --run {garbage_onnx} {video} --out {case}/m.jsonl", 2, "garbage.onnx"),
    Case("operating-points-bad-condition", f"{OPS.replace('f1<0.5', 'f1<<')} --out {{case}}/op", 2, "f1<<"),
    Case("operating-points-far-2", f"{OPS} --target-far 2 --out {{case}}/op", 2, "--target-far must be in [0, 1]"),
    Case("operating-points-predictions-missing", "operating-points --labels {labels} --predictions "
         "{case}/none.csv --bad f1<0.5 --out {case}/op", 2, "none.csv"),
    # issue 40, rows 7 and 9: a predictions CSV of a header only, first or second: one line, nothing written
    Case("operating-points-header-only", "operating-points --labels {labels} --predictions {header_only} "
         "--bad f1<0.5 --out {case}/op", 2, "no rows"),
    Case("operating-points-second-file-bad", f"{OPS} --predictions {{header_only}} --out {{case}}/op", 2, "no rows"),
    # issue 40, row 1: a detections file that names none of the frames is an error naming the count
    Case("predict-detections-of-no-frame", "predict --run {flag} {kitti}/image_2 --detections {coco_results} "
         "--out {case}/p.csv", 2, "0 of 4 frames matched"),
    Case("monitor-detections-of-no-frame", "monitor --run {flag} {kitti}/image_2 --detections {coco_results} "
         "--out {case}/m.jsonl", 2, "0 of 4 frames matched"),
    Case("predict-dataset-without-detections", "predict --run {flag} {kitti}/image_2 --detector file:{results} "
         "--dataset kitti:{kitti} --out {case}/p.csv", 2, "no detections file is read here"),
    # issue 40, row 12: the skipped frames are listed beside the CSV; a negative camera index is named
    Case("predict-skipped-frames-listed", "predict --run {run} {mixed} --out {case}/p.csv", 1, "skipped",
         may=("p.csv", "p.csv.journal.jsonl", "p.csv.errors.csv"), must=("p.csv", "p.csv.errors.csv")),
    Case("monitor-negative-camera", "monitor --run {run} --out {case}/m.jsonl -- -1", 2, "camera index -1"),
    # train-detector, ablate, demo
    Case("train-detector-same-seeds", "train-detector --eval-seed 0 --out {case}/td", 2, "--eval-seed must differ"),
    Case("train-detector-negative-steps", "train-detector --steps -1 --out {case}/td", 2, "--steps must be >= 0"),
    Case("train-detector-bad-size", "train-detector --size 0x0 --out {case}/td", 2, "size"),
    Case("ablate-negative-superpixels", f"{ABLATE} --superpixels -1 --out {{case}}/a", 2,
         "--superpixels must be >= 0"),
    Case("ablate-bad-encoding", f"{ABLATE} --position-encoding maybe --out {{case}}/a", 2, "maybe"),
    # assess: a study of a folder that is not a run, options without their mode
    Case("assess-keep-not-a-run", "assess --out {case}/none --keep {case}/k", 2, "not a self-assessment folder"),
    Case("assess-flagger-without-export", "assess --out {case}/none --flagger confidence", 2,
         "--flagger is an option of --export-flagger"),
    Case("assess-export-untrained-flagger", "assess --out {case}/none --export-flagger {case}/f", 2,
         "no trained detection_summary_f1"),
    Case("demo-zero-scenes", "demo --scenes 0 --out {case}/dm", 2, "must be at least 1"),
    Case("demo-bad-levels", "demo --scenes 10 --levels 0:1:0.000001 --out {case}/dm", 2, "at most 1000"),
]

CASES = OUTPUT_CASES + ROW_CASES


# -- the inputs, built once --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    from dqi.training.train import train

    root = tmp_path_factory.mktemp("world")
    kitti, results, _ = write_dataset(root / "kitti", n=4)
    paths = {"kitti": kitti, "results": results, "ppid": os.getppid()}
    assert main(["label", "--dataset", f"kitti:{kitti}", "--detections", str(results), "--out",
                 str(root / "labels.parquet"), "--workers", "1", "--no-progress"]) == 0
    paths["labels"] = root / "labels.parquet"
    # the COCO results file `dqi detect` writes, keyed by image id (the frames' order), not by frame id
    assert main(["detect", "--dataset", f"kitti:{kitti}", "--detector", f"file:{results}", "--workers", "1",
                 "--out", str(root / "detect.json")]) == 0
    paths["detect_json"] = root / "detect.json"
    labels = pd.read_parquet(paths["labels"])
    labels.assign(const=1.0).to_parquet(root / "const.parquet")
    paths["const_labels"] = root / "const.parquet"
    # a model of the detector's output (an export of `confidence`), for predict and monitor --detections
    assert main(["train", "--labels", str(paths["labels"]), "--model", "confidence", "--detections", str(results),
                 "--dataset", f"kitti:{kitti}", "--out", str(root / "flag")]) == 0
    assert main(["export", "--run", str(root / "flag"), "--out", str(root / "flag.onnx")]) == 0
    paths["flag"] = root / "flag.onnx"
    # three frames, two of them not images, and the detections of the one that is
    (root / "mixed").mkdir()
    (root / "mixed_results").mkdir()
    for index in range(3):
        frame = f"{index:06d}"
        if index == 0:
            shutil.copy(kitti / "image_2" / f"{frame}.png", root / "mixed" / f"{frame}.png")
        else:
            (root / "mixed" / f"{frame}.png").write_text("not an image\n")
        shutil.copy(results / f"{frame}.txt", root / "mixed_results" / f"{frame}.txt")
    paths["mixed"], paths["mixed_results"] = root / "mixed", root / "mixed_results"
    pd.DataFrame({"source": labels["image_path"], "frame": 0, "timestamp": 0.0,
                  "dqi": np.linspace(0, 1, len(labels))}).to_csv(root / "predictions.csv", index=False)
    paths["predictions"] = root / "predictions.csv"
    (root / "header_only.csv").write_text("source,frame,timestamp,dqi\n")
    paths["header_only"] = root / "header_only.csv"
    labels.iloc[:0].to_parquet(root / "empty.parquet")
    paths["empty_labels"] = root / "empty.parquet"
    paths["toy_labels"] = write_toy_labels(root / "toy", n=12, seed=1)
    paths["run"] = train(tiny_config(paths["toy_labels"], root / "run", epochs=1))

    video = root / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(4):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    paths["video"] = video
    (root / "empty.avi").write_bytes(b"")
    paths["empty_video"] = root / "empty.avi"

    (root / "nested.json").write_text("[" * 100_000)
    paths["nested"] = root / "nested.json"
    (root / "not_json.json").write_text("{'single': quotes}")
    paths["not_json"] = root / "not_json.json"
    (root / "empty_results").mkdir()
    (root / "empty_results" / "README").write_text("no result files here\n")
    paths["empty_dir"] = root / "empty_results"
    zebras = root / "zebras"
    zebras.mkdir()
    for frame in sorted((kitti / "image_2").glob("*.png")):
        (zebras / f"{frame.stem}.txt").write_text("Zebra -1 -1 -10 1 1 20 20 -1 -1 -1 -1000 -1000 -1000 -10 0.9\n")
    paths["zebras"] = zebras
    (root / "hostile.yaml").write_text("epochs: !!python/object/apply:os.system ['touch /tmp/dqi-pwned']\n")
    paths["hostile_yaml"] = root / "hostile.yaml"
    (root / "epochs_three.yaml").write_text("epochs: three\n")
    paths["epochs_three"] = root / "epochs_three.yaml"
    (root / "lds_string.yaml").write_text("lds: 'false'\n")
    paths["lds_string"] = root / "lds_string.yaml"
    (root / "duplicate.yaml").write_text("epochs: 1\nlds: true\nepochs: 50\n")
    paths["duplicate_yaml"] = root / "duplicate.yaml"
    (root / "nested.yaml").write_text("[" * 3000)
    paths["nested_yaml"] = root / "nested.yaml"
    (root / "nan_predictions.csv").write_text("source,frame,timestamp,dqi\n" + "".join(
        f"{path},0,0.0,{'' if index == 1 else 50}\n" for index, path in enumerate(labels["image_path"])))
    paths["nan_predictions"] = root / "nan_predictions.csv"
    (root / "overrides.yaml").write_text("overrides:\n  dim: 64\n")
    paths["overrides_yaml"] = root / "overrides.yaml"

    import argparse

    import torch

    # a checkpoint that carries an object to rebuild (harmless here; a real one would run code)
    torch.save({"model_name": "spanet", "config": argparse.Namespace(x=1), "state_dict": {},
                "lr_schedule": argparse.Namespace()}, root / "pickle.pt")
    paths["pickle_pt"] = root / "pickle.pt"
    (root / "pickle_run").mkdir()
    shutil.copy(paths["run"] / "split.csv", root / "pickle_run" / "split.csv")
    shutil.copy(root / "pickle.pt", root / "pickle_run" / "best.pt")
    paths["pickle_run"] = root / "pickle_run"
    (root / "garbage.pt").write_bytes(os.urandom(256))
    paths["garbage_pt"] = root / "garbage.pt"
    (root / "garbage.onnx").write_bytes(os.urandom(256))
    paths["garbage_onnx"] = root / "garbage.onnx"

    from tests.datasets.test_coco import make_coco

    coco = make_coco(root / "coco", annotations=[], images=[{"id": 1, "file_name": "a.jpg", "width": 8, "height": 8}])
    data = json.loads(coco.read_text())
    data["images"].append({"id": 2, "file_name": "../../secret.png", "width": 8, "height": 8})
    coco.write_text(json.dumps(data))
    write_image(root / "secret.png", 8, 8)
    paths["secret"] = root / "secret.png"
    paths["coco_escape"] = root / "coco"
    (root / "coco_results.json").write_text("[]")
    paths["coco_results"] = root / "coco_results.json"

    bomb = shutil.copytree(kitti, root / "bomb", ignore=shutil.ignore_patterns("results", "*.json"))
    (bomb / "image_2" / "000001.png").write_bytes(png_claiming(40000, 40000))
    paths["bomb"], paths["bomb_results"] = bomb, results
    truncated = shutil.copytree(kitti, root / "truncated", ignore=shutil.ignore_patterns("results", "*.json"))
    label = truncated / "label_2" / "000002.txt"
    first, *rest = label.read_text().splitlines()
    label.write_text("\n".join([first.replace(" 0.00 0 ", " 5.00 7 ", 1), *rest]) + "\n")
    paths["truncated"] = truncated
    return paths


# -- the runner --------------------------------------------------------------------------------------------
def _files(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(path.relative_to(folder)): (path.stat().st_size, path.stat().st_mtime_ns)
            for path in folder.rglob("*") if path.is_file()}


@pytest.mark.parametrize("case", CASES, ids=[case.id for case in CASES])
def test_bad_input(case: Case, world, tmp_path, capsys):
    folder = tmp_path / "case"
    folder.mkdir()
    if case.setup is not None:
        case.setup(folder, world)
    before = _files(folder)
    capsys.readouterr()
    argv = case.argv.format(**world, case=folder).split()
    try:
        status = main(argv)
    except SystemExit as exit_:  # only argparse exits, and main() turns those into a status
        pytest.fail(f"{case.id}: SystemExit({exit_.code}) escaped main()")
    except Exception as error:  # noqa: BLE001 - the catalogue's point: nothing escapes as a traceback
        pytest.fail(f"{case.id}: {type(error).__name__} escaped main(): {error}")
    finally:
        while _HELD:
            os.close(_HELD.pop())
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    assert status == case.status, f"{case.id}: exit {status}\n{err[-2000:]}"
    fragment = case.fragment.format(ppid=world["ppid"])
    assert fragment in err, f"{case.id}: {fragment!r} not in\n{err[-2000:]}"
    for word in case.absent:
        assert word not in out + err, f"{case.id}: {word!r} printed"
    if status == 2:  # one line says what is wrong (argparse adds the usage above it)
        assert err.strip().splitlines()[-1].startswith(f"dqi {argv[0]}: error: "), err[-2000:]

    after = _files(folder)
    changed = {name for name in after if before.get(name) != after[name]}
    unexpected = {name for name in changed if not any(fnmatch.fnmatch(name, glob) for glob in case.may)}
    assert not unexpected, f"{case.id}: left {sorted(unexpected)}"
    removed = {name for name in set(before) - set(after) if not name.endswith(".lock")}  # a stale one is taken over
    assert not removed, f"{case.id}: removed {sorted(removed)}"
    for glob in case.must:
        assert any(fnmatch.fnmatch(name, glob) for name in after), f"{case.id}: no {glob}"
    assert not [name for name in after if name.endswith(".lock") and name not in before], "a lock left behind"


def test_every_command_is_in_the_catalogue():
    covered = {case.argv.split()[0] for case in CASES}
    assert covered == set(COMMANDS)
    assert len(CASES) >= 80


# -- the cases that need another process ---------------------------------------------------------------------
def _dqi(*args: str, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "dqi.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def test_a_second_label_run_on_the_same_out_names_the_first(world, tmp_path):
    out = tmp_path / "labels.parquet"
    args = ["label", "--dataset", f"kitti:{world['kitti']}", "--detections", str(world["results"]), "--out",
            str(out), "--workers", "1", "--no-progress", "--restart"]
    first = _dqi(*args)
    lock = tmp_path / ".labels.parquet.lock"
    deadline = time.monotonic() + 60
    while not (lock.exists() and lock.read_text().strip()) and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    os.kill(first.pid, signal.SIGSTOP)  # held mid-run, whatever the machine's speed
    try:
        assert lock.exists(), first.communicate()
        second = _dqi(*args)
        _, err = second.communicate(timeout=120)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    _, first_err = first.communicate(timeout=120)
    assert second.returncode == 2 and "Traceback" not in err
    assert f"output in use by PID {first.pid}" in err.strip().splitlines()[-1]
    assert first.returncode == 0, first_err
    assert out.is_file() and not lock.exists()


def _as_nobody(argv: list[str]) -> tuple[int, str]:
    """`main(argv)` in a forked child that gave up root for `nobody` (this interpreter: nobody may not be
    able to start the venv's, which lives under /root); (exit status, stderr)."""
    import contextlib
    import io

    nobody = pwd.getpwnam("nobody")
    read, write = os.pipe()
    child = os.fork()
    if child == 0:  # pragma: no cover - the child
        status, text = 99, ""
        try:
            os.close(read)
            os.setgid(nobody.pw_gid)
            os.setuid(nobody.pw_uid)
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                status = main(argv)
            text = err.getvalue()
        except BaseException as error:  # noqa: BLE001 - reported to the parent, which fails the test
            text = f"Traceback: {type(error).__name__}: {error}"
        finally:
            os.write(write, json.dumps([status, text]).encode())
            os._exit(0)
    os.close(write)
    with os.fdopen(read) as pipe:
        data = pipe.read()
    os.waitpid(child, 0)
    status, text = json.loads(data)
    return status, text


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a command as nobody")
def test_an_output_folder_the_user_may_not_write(world):
    """As `nobody` (root may write anywhere), --out in a folder of root's: one clean error, before any work."""
    folder = Path(tempfile.mkdtemp(prefix="dqi-readonly-"))
    try:
        os.chmod(folder, 0o755)
        for argv in (["stats", "--labels", str(world["labels"]), "--out", str(folder / "stats")],
                     ["eval", "--run", str(world["run"]), "--labels", str(world["toy_labels"]), "--out",
                      str(folder / "eval.json")]):
            status, err = _as_nobody(argv)
            assert status == 2 and "Traceback" not in err, err
            assert f"cannot write in {folder}" in err.strip().splitlines()[-1], err
        assert list(folder.iterdir()) == []
    finally:
        shutil.rmtree(folder)
