"""Does a predictor flag the frames where the detector fails? The self-assessment benchmark (docs/self_assessment.md).

    nice -n 15 .venv/bin/python benchmarks/self_assessment.py --out runs/selfassess          # the real run
    nice -n 5 .venv/bin/python benchmarks/self_assessment.py --out /tmp/sa-quick --quick      # smoke test
    .venv/bin/python benchmarks/self_assessment.py --out runs/selfassess --keep benchmarks/results/NAME

A *failing frame* is fixed before any result: per-frame F1 < 0.5 of the default detector at the
`yolov4` preset's thresholds (score >= 0.4, NMS IoU 0.5); recall < 0.5 is reported beside it.

Stages, each skipped when its output is complete (a killed run picks up where it was; the library's
own journals resume inside a stage):

1. world: `dqi synth` training frames (seed S) and test frames (seed S + 1000, never trained on);
2. augment: half of the training frames through `dqi augment` (fog, darken, noise, brighten); the test
   frames three ways: clean, every frame degraded the same way, every frame degraded with artifacts no
   model saw (speed, rain, jpeg, low_light); the three test sets are the same scenes;
3. detect each of the four datasets once, keeping boxes down to score 0.05 (`dqi detect --preset yolov4
   --score-threshold 0.05`: the preset's NMS), keep the preset's boxes (score >= 0.4) and label those
   (`dqi label`);
4. train every predictor of `PREDICTORS` on the same training frames (80 % train / 20 % validation,
   split seed 0; the validation frames choose the best epoch);
5. predict every test set with every predictor (`dqi eval --split all --predictions`);
6. score: OUT/results.csv, one row per predictor and test set, OUT/results.md, and one ROC figure per
   test set (OUT/roc/SET/roc_compare.png, the `dqi operating-points` comparison: `dqi report OUT`
   shows it); OUT/target_fit.csv, how each predictor follows its own target (R2, SRCC, PLCC with
   bootstrap intervals: the paper's Table 2 view).

`--keep DEST` copies what a repository keeps of a finished run (results, test labels, every predictor's test
predictions; no model) so that `benchmarks/paired_fit.py --run DEST` compares predictors after the run is gone.
Into a DEST that already holds a kept run of the same world it adds the run's predictors and scores DEST again.

Not a `bench_*` script: `make bench` does not run it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

TRAIN_ARTIFACTS = ("fog", "darken", "noise", "brighten")
UNSEEN_ARTIFACTS = ("speed", "rain", "jpeg", "low_light")
FAILING, ALSO_FAILING = "f1<0.5", "recall<0.5"
DETECTOR_PRESET = "yolov4"
RAW_SCORE = 0.05  # the detector's output is kept down to this score (OUT/data/SET.raw.detections.json)
TEST_SETS = ("clean", "degraded", "unseen")
TEST_SEED_OFFSET = 1000  # the test world's seed: S + 1000, a world no model trains on
# Table 4's superpixel counts beside `small`'s own 128: the paper's 100-500 by 100 and the 50
TABLE4_COUNTS = (50, 100, 200, 300, 400, 500)
# Training seeds beyond the run's own (--seed): the rows that decide the ablations' reading (the pixel branch alone,
# `small` at its 128 superpixels and at 300, Table 4's best row; `small` without position encoding, Table 5;
# `hybrid`, Table 2's best image-only row), retrained with another initialisation, dropout and data order on the
# same frames and split, so that a difference between two rows can be told from one run's luck
# (benchmarks/paired_fit.py's seed_sweep.csv). The rows are NAME_seedS (training seed S).
SEED_SWEEP = ("vit_small", "spanet_small", "spanet_small_sp300", "spanet_small_no_pe", "hybrid")
SWEEP_SEEDS = (1, 2)


@dataclass(frozen=True)
class Predictor:
    """One row group of the results: a model `dqi train` fits, or a label column taken as it is.

    Attributes:
        name: the row's name (and its run folder).
        target: the label column it learns (and is scored against as `srcc_target`).
        train: TrainConfig fields beside the shared recipe (model, preset, ...).
        neural: gets the recipe (epochs, batch, learning rate, image size); closed-form models do not.
        detections: trained and evaluated with the detector's output on the frames.
        raw: that output down to score `RAW_SCORE` (OUT/data/SET.raw.detections.json) instead of the preset's
            boxes: the uncertain boxes the preset drops, which a vehicle's detector computes anyway.
        oracle: no model: the test frames' own `target` label (it needs ground truth).
    """

    name: str
    target: str
    train: dict = field(default_factory=dict)
    neural: bool = True
    detections: bool = False
    raw: bool = False
    oracle: bool = False


# the SPA-NET presets of the paper's size (width 1024, patches of 32, about 20 M parameters): `--paper-epochs` is theirs
PAPER_SCALE_PRESETS = ("paper", "paper+")

# One entry per predictor. One this checkout cannot build (a model or a TrainConfig field it lacks, e.g. a
# user's entry for an older dqi) is listed as skipped with the reason, and the others run.
PREDICTORS = (
    Predictor("spanet_paper", "dqi", {"model": "spanet", "preset": "paper"}),
    # `paper` with the convolution stem and contrast channel that `small` adopted (docs/spanet.md)
    Predictor("spanet_paper_plus", "dqi", {"model": "spanet", "preset": "paper+"}),
    Predictor("spanet_small", "dqi", {"model": "spanet", "preset": "small"}),
    Predictor("spanet_small_f1", "f1", {"model": "spanet", "preset": "small"}),
    Predictor("hybrid", "dqi", {"model": "hybrid", "preset": "small"}),
    Predictor("hybrid_detections", "dqi", {"model": "hybrid", "preset": "small", "inputs": "image+detections"},
              detections=True),
    # image+detections is a hybrid input: the line of the detection features plus SPA-NET small learning the rest
    Predictor("image_detections_f1", "f1", {"model": "hybrid", "preset": "small", "inputs": "image+detections"},
              detections=True),
    Predictor("saliency", "dqi", {"model": "saliency"}, neural=False),
    Predictor("online_dqi", "dqi", {"model": "online-dqi"}, neural=False, detections=True),
    Predictor("online_dqi_f1", "f1", {"model": "online-dqi"}, neural=False, detections=True),
    Predictor("confidence", "f1", {"model": "confidence"}, neural=False, detections=True),
    Predictor("confidence_raw", "f1", {"model": "confidence"}, neural=False, detections=True, raw=True),
    Predictor("detection_summary_f1", "f1", {"model": "detection-summary"}, neural=False, detections=True),
    Predictor("detection_summary_raw_f1", "f1", {"model": "detection-summary"}, neural=False, detections=True,
              raw=True),
    Predictor("image_detections_raw_f1", "f1", {"model": "hybrid", "preset": "small", "inputs": "image+detections"},
              detections=True, raw=True),
    Predictor("iqa_f1", "f1", {"model": "tres"}),  # the best IQA baseline of Table 2 (--iqa)
    # the rest of the paper's Table 2 against DQI (target_fit.csv): same frames, split, recipe and budget
    Predictor("vit_small", "dqi", {"model": "vit", "preset": "small"}),
    Predictor("hyperiqa", "dqi", {"model": "hyperiqa"}),
    Predictor("dbcnn", "dqi", {"model": "dbcnn"}),
    Predictor("tres", "dqi", {"model": "tres"}),
    # the paper's Table 5 at this budget and split: `spanet_small` without the superpixels' position encoding
    # (Table 4's "no superpixels" is `vit_small`, the same pixel branch alone)
    Predictor("spanet_small_no_pe", "dqi", {"model": "spanet", "preset": "small", "position_encoding": False}),
    # Table 4 at this budget and split: `small` (128 segments) at the other counts
    *(Predictor(f"spanet_small_sp{n}", "dqi", {"model": "spanet", "preset": "small", "n_superpixels": n})
      for n in TABLE4_COUNTS),
    Predictor("oracle_dqi", "dqi", neural=False, oracle=True),
)
PREDICTORS += tuple(dataclasses.replace(p, name=f"{p.name}_seed{s}", train={**p.train, "seed": s})
                    for p in PREDICTORS if p.name in SEED_SWEEP for s in SWEEP_SEEDS)


def unavailable(predictor: Predictor) -> str | None:
    """Why this checkout cannot train `predictor` (None: it can)."""
    if predictor.oracle:
        return None
    from dqi.inference.linear import CLOSED_FORM
    from dqi.models import MODEL_NAMES
    from dqi.training.config import TrainConfig

    model = predictor.train.get("model", "spanet")
    if model not in (*MODEL_NAMES, *CLOSED_FORM):
        return f"model {model!r} is not in this checkout"
    missing = sorted(set(predictor.train) - {item.name for item in dataclasses.fields(TrainConfig)})
    return f"TrainConfig has no {', '.join(missing)}" if missing else None


@dataclass(frozen=True)
class Settings:
    """What the benchmark runs; the world settings go to OUT/self_assessment.json (a rerun must match)."""

    out: str
    train_frames: int = 2000
    test_frames: int = 500
    size: str = "621x188"
    seed: int = 0
    detector: str = "default"
    levels: str = "0.2:1"
    epochs: int = 20
    paper_epochs: int | None = None
    batch_size: int = 16
    lr: float = 5e-4
    lr_min: float = 1e-5
    image_size: int = 192
    iqa: str = "tres"
    recipe: str | None = None
    predictors: str = ""
    resamples: int = 1000
    workers: int = 2
    loader_workers: int = 1
    device: str = "cpu"

    def world(self) -> dict:
        """The settings every label depends on. The default detector is named by its weights' sha256
        (`default` and `default:FILE` of the same file are the same world; a new asset is another)."""
        digest = detector_digest(self.detector)
        return {key: getattr(self, key) for key in ("train_frames", "test_frames", "size", "seed", "levels")} | {
            "detector": "default" if digest else self.detector, "detector_sha256": digest, "failing": FAILING,
            "preset": DETECTOR_PRESET, "raw_score": RAW_SCORE}


def detector_digest(spec: str) -> str:
    """sha256 of the default detector's weights for `default` and `default:FILE`; "" for other specs."""
    if spec != "default" and not spec.startswith("default:"):
        return ""
    from dqi.detectors.default_model import DEFAULT_WEIGHTS
    from dqi.detectors.training import file_sha256

    path = DEFAULT_WEIGHTS if spec == "default" else Path(spec.split(":", 1)[1])
    return file_sha256(path) if path.is_file() else ""


QUICK = {"train_frames": 40, "test_frames": 32, "epochs": 1, "image_size": 64, "batch_size": 8, "resamples": 200}


class Stages:
    """Runs named stages, each skipped when its `done()` holds; prints progress and keeps the timings."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.timings: list[tuple[str, float]] = []

    def run(self, name: str, done: Callable[[], bool], call: Callable[[], object]) -> None:
        if done():
            print(f"[self-assessment] {name}: done before, skipped", flush=True)
            return
        print(f"[self-assessment] {name} ...", flush=True)
        start = time.perf_counter()
        call()
        seconds = time.perf_counter() - start
        if not done():
            raise SystemExit(f"[self-assessment] {name} did not finish its output; rerun to go on")
        self.timings.append((name, seconds))
        print(f"[self-assessment] {name}: {seconds:.1f} s", flush=True)


def merged_timings(path: Path, timings: list[tuple[str, float]], total: float):
    """OUT/timings.csv after this invocation: the stages of earlier ones it did not run again, then its own,
    then its total ("total this session"); a killed and resumed run keeps every stage's seconds."""
    import pandas as pd

    new = pd.DataFrame([*timings, ("total this session", total)], columns=["stage", "seconds"])
    if not path.is_file():
        return new
    old = pd.read_csv(path)
    old = old[~old["stage"].isin(set(new["stage"]) | {"total this session"})]
    return pd.concat([old, new], ignore_index=True)


# -- the data -----------------------------------------------------------------------------------------
def datasets(out: Path) -> dict[str, Path]:
    """The four datasets: the (half-augmented) training frames and the three test sets."""
    world = out / "world"
    return {"train": world / "train", "clean": world / "test_clean", "degraded": world / "test_degraded",
            "unseen": world / "test_unseen"}


def build_data(settings: Settings, stages: Stages) -> None:
    from dqi._util.images import parse_size
    from dqi.studies.augment import AugmentSettings, augment_dataset, parse_levels
    from dqi.synth import generate, is_generated

    out = Path(settings.out)
    size = parse_size(settings.size)
    levels = parse_levels(settings.levels)
    train_clean, sets = out / "world" / "train_clean", datasets(out)
    for world, n, seed in ((train_clean, settings.train_frames, settings.seed),
                           (sets["clean"], settings.test_frames, settings.seed + TEST_SEED_OFFSET)):
        stages.run(f"synth {world.name} ({n} frames, seed {seed})", lambda w=world, n=n: is_generated(w, n),
                   lambda w=world, n=n, s=seed: generate(w, n, s, size=size, workers=settings.workers, progress=False))
    augments = (("train", train_clean, TRAIN_ARTIFACTS, 0.5, settings.seed),
                ("degraded", sets["clean"], TRAIN_ARTIFACTS, 1.0, settings.seed + 1),
                ("unseen", sets["clean"], UNSEEN_ARTIFACTS, 1.0, settings.seed + 2))
    for name, source, artifacts, fraction, seed in augments:
        augmented = AugmentSettings(artifacts, levels, fraction, seed)
        stages.run(f"augment {name} ({', '.join(artifacts)}, {fraction:.0%} of frames)",
                   lambda d=sets[name]: (d / "augment.json").is_file(),
                   lambda s=source, d=sets[name], a=augmented: augment_dataset(f"kitti:{s}", d, a, progress=False))
    for name, folder in sets.items():
        raw, detections, labels = raw_detection_path(out, name), detection_path(out, name), label_path(out, name)
        stages.run(f"detect {name} (score > {RAW_SCORE})", raw.is_file,
                   lambda f=folder, r=raw: _detect(settings, f, r))
        stages.run(f"threshold {name} at the {DETECTOR_PRESET} preset", detections.is_file,
                   lambda f=folder, r=raw, d=detections: _threshold(f, r, d))
        stages.run(f"label {name}", labels.is_file, lambda f=folder, d=detections, p=labels: _label(settings, f, d, p))


def detection_path(out: Path, name: str) -> Path:
    return out / "data" / f"{name}.detections.json"


def raw_detection_path(out: Path, name: str) -> Path:
    """The detector's output down to `RAW_SCORE`, at the preset's NMS: what an online predictor may read."""
    return out / "data" / f"{name}.raw.detections.json"


def predictor_detections(out: Path, predictor: Predictor, name: str) -> Path:
    """The detections file a predictor reads on a dataset: the raw output or the preset's boxes."""
    return raw_detection_path(out, name) if predictor.raw else detection_path(out, name)


def label_path(out: Path, name: str) -> Path:
    return out / "data" / f"{name}.labels.parquet"


def _detect(settings: Settings, folder: Path, detections: Path) -> None:
    from dqi.detectors.command import detect_dataset

    result = detect_dataset(f"kitti:{folder}", detections, detector=settings.detector, batch_size=8,
                            preset=DETECTOR_PRESET, score_threshold=RAW_SCORE, device=settings.device)
    if result.failed:
        raise SystemExit(f"[self-assessment] {result.failed} frames of {folder} could not be read")


def at_preset(raw: dict, score: float) -> dict:
    """The preset's detections from the raw ones: the boxes scoring at least `score`.

    The same boxes as detecting at the preset's threshold: NMS (class-wise, then across classes) only lets
    a box suppress lower-scored ones, so dropping the boxes under `score` first or after gives the same
    survivors (`tests/test_self_assessment.py` checks it on the default detector); the detector keeps its
    100 best boxes a frame either way.
    """
    from dqi.types import Boxes

    kept = {}
    for frame_id, boxes in raw.items():
        keep = boxes.scores >= score
        kept[frame_id] = Boxes(boxes.xyxy[keep], boxes.scores[keep],
                               tuple(label for label, k in zip(boxes.labels, keep, strict=True) if k))
    return kept


def _threshold(folder: Path, raw: Path, detections: Path) -> None:
    from dqi.datasets import open_dataset, read_detections, write_coco_results
    from dqi.detectors import get_preset

    dataset = open_dataset(f"kitti:{folder}")
    kept = at_preset(read_detections(raw, dataset), get_preset(DETECTOR_PRESET).score_threshold)
    write_coco_results(detections, kept, dataset)


def _label(settings: Settings, folder: Path, detections: Path, labels: Path) -> None:
    from dqi.quality.labeling import label_dataset

    result = label_dataset(f"kitti:{folder}", detections, labels, workers=settings.workers, progress=False)
    if result.errors:
        raise SystemExit(f"[self-assessment] {len(result.errors)} frames of {folder} could not be labelled")


# -- the predictors -----------------------------------------------------------------------------------
def chosen(settings: Settings) -> list[Predictor]:
    """The predictors of this run: `--predictors` (comma list, in the order given: the order they run) or every
    one, the IQA row set to `--iqa`."""
    table = [dataclasses.replace(p, train={**p.train, "model": settings.iqa}) if p.name == "iqa_f1" else p
             for p in PREDICTORS]
    if not settings.predictors:
        return table
    wanted = [name.strip() for name in settings.predictors.split(",") if name.strip()]
    unknown = sorted(set(wanted) - {p.name for p in table})
    if unknown:
        raise SystemExit(f"unknown --predictors {unknown}; known: {', '.join(p.name for p in table)}")
    by_name = {p.name: p for p in table}
    return [by_name[name] for name in dict.fromkeys(wanted)]


def train_config(settings: Settings, predictor: Predictor):
    """The TrainConfig of `predictor` on the training frames (the same split and recipe for every model)."""
    from dqi.training.config import TrainConfig

    out = Path(settings.out)
    values = {"labels": str(label_path(out, "train")), "out": str(out / "runs" / predictor.name),
              "target": predictor.target, "seed": settings.seed, "val_fraction": 0.2, "test_fraction": 0.0,
              "split_seed": 0, "workers": settings.loader_workers, "device": settings.device, "resume": True,
              **predictor.train}
    if predictor.neural:
        paper_scale = predictor.train.get("preset") in PAPER_SCALE_PRESETS
        epochs = settings.paper_epochs if paper_scale and settings.paper_epochs else settings.epochs
        values.update(epochs=epochs, batch_size=settings.batch_size, lr=settings.lr, lr_min=settings.lr_min,
                      image_size=settings.image_size)
        if paper_scale and settings.image_size // 32 < 4:
            values["overrides"] = {"patch_size": 16}  # at least 4x4 tokens at a small input (as table2.py)
        if settings.recipe is not None:
            values["recipe"] = settings.recipe
    if predictor.detections:
        values.update(detections=str(predictor_detections(out, predictor, "train")),
                      dataset=f"kitti:{datasets(out)['train']}")
    return TrainConfig.from_dict(values)


def _trained(config) -> bool:
    """The run folder holds a finished run of these settings; a finished network of other settings is an error.

    The settings are compared as `dqi train --resume` compares them (`TrainConfig.changes_from`). A closed-form
    run of other settings is simply fitted again (deterministic, seconds).
    """
    import yaml

    run = Path(config.out)
    if not (run / "summary.json").is_file():
        return False
    if (run / "linear.json").is_file():
        found = json.loads((run / "summary.json").read_text(encoding="utf-8")).get("train_config", {})
        return not config.changes_from(found)
    found = (yaml.safe_load((run / "config.yaml").read_text(encoding="utf-8")) or {}).get("train", {})
    differ = sorted(config.changes_from(found))
    if differ:
        raise SystemExit(f"[self-assessment] {run} finished with other settings ({', '.join(differ)}); delete the "
                         "folder to train it again")
    return True


def _train(config) -> None:
    from dqi.training.train import train

    train(config)


def prediction_path(out: Path, predictor: Predictor, test_set: str) -> Path:
    return out / "runs" / predictor.name / f"pred_{test_set}.csv"


def eval_path(out: Path, predictor: Predictor, test_set: str) -> Path:
    """The predictions' metrics, written last: the marker that predicting `test_set` finished."""
    return prediction_path(out, predictor, test_set).with_name(f"eval_{test_set}.json")


def _predict(settings: Settings, predictor: Predictor, test_set: str) -> None:
    """Predictions of every frame of a test set (frame_id, target, pred), then eval_SET.json (the done marker)."""
    import pandas as pd

    from dqi._util.files import write_atomic, write_csv
    from dqi.quality.labels import read_labels, target_values

    out = Path(settings.out)
    labels, predictions = label_path(out, test_set), prediction_path(out, predictor, test_set)
    done = eval_path(out, predictor, test_set)
    if predictor.oracle:
        table = read_labels(labels)
        values = target_values(table, predictor.target, labels)
        write_csv(predictions, pd.DataFrame({"frame_id": table["frame_id"], predictor.target: values, "pred": values}))
        write_atomic(done, json.dumps({"oracle": predictor.target, "n": len(table)}) + "\n")
        return
    from dqi.training.evaluate import write_eval

    write_eval(out / "runs" / predictor.name, labels, done, split="all", predictions=predictions, batch_size=16,
               workers=0, device=settings.device, detections=str(predictor_detections(out, predictor, test_set)),
               dataset=f"kitti:{datasets(out)[test_set]}")


def run_predictors(settings: Settings, stages: Stages, scored: Callable[[list[Predictor]], object]) -> list[Predictor]:
    """Train and predict every chosen predictor this checkout can build, `scored(those done)` after each."""
    ran = []
    for predictor in chosen(settings):
        reason = unavailable(predictor)
        if reason:
            print(f"[self-assessment] {predictor.name}: skipped, {reason}", flush=True)
            continue
        if not predictor.oracle:
            config = train_config(settings, predictor)
            stages.run(f"train {predictor.name}", lambda c=config: _trained(c), lambda c=config: _train(c))
        for test_set in TEST_SETS:
            marker = eval_path(Path(settings.out), predictor, test_set)
            stages.run(f"predict {predictor.name} on {test_set}", marker.is_file,
                       lambda p=predictor, t=test_set: _predict(settings, p, t))
        ran.append(predictor)
        scored(ran)  # the results so far: a run stopped later still leaves them
    return ran


# -- the scores -----------------------------------------------------------------------------------------
RESULT_COLUMNS = ("predictor", "target", "test_set", "n", "n_failing", "srcc_target", "srcc_f1", "auroc", "auroc_lo",
                  "auroc_hi", "auprc", "fpr_at_95tpr")


FIT_COLUMNS = ("predictor", "target", "test_set", "n", "r2", "r2_lo", "r2_hi", "srcc", "srcc_lo", "srcc_hi", "plcc",
               "plcc_lo", "plcc_hi")


def score(settings: Settings, predictors: list[Predictor], cache: dict | None = None, *, figures: bool = True):
    """Scores every prediction file; returns (results, fit) and writes them with the ROC figures.

    OUT/results.csv: RESULT_COLUMNS first, then the rest of `dqi.monitor.flagging.assess`: how well each
    predictor flags the failing frames. OUT/target_fit.csv (FIT_COLUMNS): how each predictor follows its own
    target label (the paper's Table 2 view), R2, SRCC and PLCC (`dqi.metrics`) each with a 95 % percentile
    bootstrap interval over the test frames (`--resamples`, seeded).
    `cache`: rows scored before, by (predictor, test set, the prediction file's mtime); filled here.
    `figures=False` writes no ROC figure (a kept folder holds none).
    """
    import numpy as np
    import pandas as pd

    from dqi._util.files import write_csv
    from dqi.metrics import evaluate, intervals
    from dqi.monitor.flagging import assess
    from dqi.monitor.operating_points import compare_predictors, parse_condition
    from dqi.quality.labels import read_labels
    from dqi.studies import write_study_json

    out = Path(settings.out)
    cache = {} if cache is None else cache
    failing, also = parse_condition(FAILING), parse_condition(ALSO_FAILING)
    rows, fits = [], []
    for test_set in TEST_SETS:
        labels = read_labels(label_path(out, test_set), required=("frame_id", "image_path", "f1", "recall"))
        by_id = labels.set_index("frame_id")
        files, scores = {}, {}
        for predictor in predictors:
            path = prediction_path(out, predictor, test_set)
            files[predictor.name] = str(path)
            key = (predictor.name, predictor.target, test_set, path.stat().st_mtime_ns)
            if key not in cache:
                preds = pd.read_csv(path, dtype={"frame_id": str})
                truth = by_id.loc[preds["frame_id"]]
                pred, f1 = preds["pred"].to_numpy(np.float64), truth["f1"].to_numpy(np.float64)
                target = truth[predictor.target].to_numpy(np.float64)
                row = assess(pred, target, f1,
                             {"f1": failing.apply(f1), "recall": also.apply(truth["recall"].to_numpy(np.float64))},
                             resamples=settings.resamples, seed=settings.seed)
                fit = {"predictor": predictor.name, "target": predictor.target, "test_set": test_set, "n": len(pred)}
                metrics = evaluate(pred, target)
                bounds = intervals(pred, target, names=("r2", "srcc", "plcc"), resamples=settings.resamples,
                                   seed=settings.seed)
                for name in ("r2", "srcc", "plcc"):
                    fit[name], (fit[f"{name}_lo"], fit[f"{name}_hi"]) = metrics[name], bounds[name]
                cache[key] = ({"predictor": predictor.name, "target": predictor.target, "test_set": test_set, **row},
                              fit)
            row, fit = cache[key]
            rows.append(row)
            fits.append(fit)
            scores[predictor.name] = (key, path)
        rows[len(rows) - len(scores):] = _with_gains(rows[len(rows) - len(scores):], scores, by_id, failing,
                                                     settings, cache)
        bad = failing.apply(labels["f1"].to_numpy(np.float64))
        if figures and files and bad.any() and not bad.all():
            folder = out / "roc" / test_set
            compare_predictors(labels, failing, files, folder, resamples=0)
            write_study_json(folder, "self-assessment", {"test_set": test_set, "failing": FAILING},
                             f"test set {test_set}: {int(bad.sum())} failing of {len(bad)} frames ({FAILING})")
    table, fit = pd.DataFrame(rows), pd.DataFrame(fits, columns=list(FIT_COLUMNS))
    if table.empty:
        return table, fit
    for column in ("n", "n_failing", "n_failing_recall"):
        table[column] = table[column].astype(int)
    table = table[[*RESULT_COLUMNS, *(c for c in table.columns if c not in RESULT_COLUMNS)]]
    write_csv(out / "results.csv", table, float_format="%.4f")
    write_csv(out / "target_fit.csv", fit, float_format="%.4f")
    return table, fit


BASELINE = "confidence"  # the flag to beat: `auroc_gain` of every other predictor is measured against it


def _with_gains(rows: list[dict], scores: dict, by_id, failing, settings: Settings, cache: dict) -> list[dict]:
    """The rows of one test set with `auroc_gain` (`_lo`, `_hi`): AUROC minus the baseline's on the same frames,
    a paired bootstrap (`dqi.monitor.flagging.auroc_gain`); NaN without the baseline or a ROC."""
    import numpy as np
    import pandas as pd

    from dqi.monitor.flagging import auroc_gain

    def read(path):
        preds = pd.read_csv(path, dtype={"frame_id": str})
        return pd.Series(preds["pred"].to_numpy(np.float64), index=preds["frame_id"])

    out = []
    for row in rows:
        gain = {"auroc_gain": float("nan"), "auroc_gain_lo": float("nan"), "auroc_gain_hi": float("nan")}
        if BASELINE in scores and row["predictor"] != BASELINE:
            key = ("gain", scores[row["predictor"]][0], scores[BASELINE][0])
            if key not in cache:
                mine, base = read(scores[row["predictor"]][1]), read(scores[BASELINE][1])
                common = mine.index.intersection(base.index)
                bad = failing.apply(by_id.loc[common, "f1"].to_numpy(np.float64))
                cache[key] = auroc_gain(mine[common].to_numpy(), base[common].to_numpy(), bad,
                                        resamples=settings.resamples, seed=settings.seed) \
                    if bad.any() and not bad.all() else gain
            gain = cache[key]
        out.append({**row, **gain})
    return out


def markdown(table) -> str:
    """The results as a markdown table: AUROC with its interval, AUPRC, false alarms at 95 % caught, SRCC."""
    lines = ["| predictor | target | test set | n | failing | SRCC target | SRCC F1 | AUROC [95% CI] | "
             f"AUROC - {BASELINE} [paired 95% CI] | AUPRC | FPR@95%TPR | TPR@5%FPR | AUROC recall<0.5 |",
             "|---" * 13 + "|"]
    for r in table.itertuples():
        gain = "" if r.auroc_gain != r.auroc_gain else \
            f"{r.auroc_gain:+.3f} [{r.auroc_gain_lo:+.3f}, {r.auroc_gain_hi:+.3f}]"  # NaN: the baseline itself
        lines.append(f"| {r.predictor} | {r.target} | {r.test_set} | {r.n} | {r.n_failing} | {r.srcc_target:.3f} | "
                     f"{r.srcc_f1:.3f} | {r.auroc:.3f} [{r.auroc_lo:.3f}, {r.auroc_hi:.3f}] | {gain} | "
                     f"{r.auprc:.3f} | {r.fpr_at_95tpr:.3f} | {r.tpr_at_5fpr:.3f} | {r.auroc_recall:.3f} |")
    return "\n".join(lines)


# What the repository keeps of a run (--keep): everything paired_fit.py and the scores read, no model.
KEPT_FILES = ("self_assessment.json", "results.csv", "results.md", "target_fit.csv", "timings.csv", "paired_fit.csv",
              "paired_fit.md", "seed_sweep.csv", "seed_sweep.md")
KEPT_RUN_FILES = ("config.yaml", "summary.json", "metrics.csv", "linear.json")  # beside each test set's pred and eval


def keep(run: Path, dest: Path, settings: Settings | None = None) -> list[Path]:
    """Copy a run's results, its test sets' labels and every predictor's test predictions into `dest`.

    `dest` is then a run folder for `benchmarks/paired_fit.py --run` and for `score()`: a pair of predictors
    can be compared on the same frames after the run's models (hundreds of megabytes, never committed) are
    gone. The training world, detections and checkpoints stay behind. Returns the files written.

    A `dest` that already holds a kept run gains the run's predictors instead (a later session's run of the
    same world, e.g. one predictor trained after the first run's folder was lost): its world settings and
    test labels must equal the run's, the run's predictors are copied in (one of the same name is replaced),
    the stages new to `dest` are appended to its timings.csv, and its results.csv, results.md and
    target_fit.csv are scored again over every predictor it then holds that either results.csv names (its
    target comes from there; `settings`' resamples and seed).
    paired_fit.* and seed_sweep.* are left to `benchmarks/paired_fit.py --run DEST`.
    """
    import shutil

    run, dest = Path(run), Path(dest)
    if not (run / "self_assessment.json").is_file():
        raise SystemExit(f"[self-assessment] --keep: {run} is not a self-assessment folder (no self_assessment.json)")
    if dest.resolve() == run.resolve() or run.resolve() in dest.resolve().parents:
        raise SystemExit(f"[self-assessment] --keep: {dest} is inside the run {run}; choose a folder outside it")
    merging = (dest / "self_assessment.json").is_file()
    if merging:
        _check_same_world(run, dest)
    sources = [] if merging else [run / name for name in KEPT_FILES if (run / name).is_file()]
    sources += [] if merging else [label_path(run, s) for s in TEST_SETS if label_path(run, s).is_file()]
    for folder in sorted(p for p in (run / "runs").glob("*") if p.is_dir()):
        predictor = Predictor(folder.name, "dqi")  # only its name names its files
        if not any(prediction_path(run, predictor, s).is_file() for s in TEST_SETS):
            continue  # it never reached its test sets: nothing to pair
        files = [*(folder / name for name in KEPT_RUN_FILES),
                 *(path(run, predictor, s) for s in TEST_SETS for path in (prediction_path, eval_path))]
        sources += [path for path in files if path.is_file()]
    written = []
    for source in sources:
        target = dest / source.relative_to(run)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
        written.append(target)
    if merging:
        written += _rescore_kept(run, dest, settings or Settings(out=str(dest)))
    print(f"[self-assessment] kept {len(written)} files of {run} in {dest}"
          + (" (merged into the kept run there)" if merging else ""), flush=True)
    return written


def _check_same_world(run: Path, dest: Path) -> None:
    """SystemExit unless `dest` (a kept run) is of the same world as `run`: settings and test labels equal."""
    import pandas as pd

    mine, theirs = (json.loads((folder / "self_assessment.json").read_text()) for folder in (run, dest))
    if mine != theirs:
        differ = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
        raise SystemExit(f"[self-assessment] --keep: {dest} holds another world ({', '.join(differ)} differ "
                         f"from {run / 'self_assessment.json'}); keep into a new folder")
    for test_set in TEST_SETS:
        a, b = label_path(run, test_set), label_path(dest, test_set)
        if not a.is_file() or not b.is_file():
            raise SystemExit(f"[self-assessment] --keep: {a if not a.is_file() else b} is missing")
        columns = ("frame_id", "dqi", "f1", "recall")
        left, right = (pd.read_parquet(path).reindex(columns=columns) for path in (a, b))
        if not left.equals(right):
            raise SystemExit(f"[self-assessment] --keep: the labels of {b} differ from {a}: the same settings "
                             "made another world; keep into a new folder")


def _rescore_kept(run: Path, dest: Path, settings: Settings) -> list[Path]:
    """After a merge: timings appended, results scored again over every predictor `dest` holds."""
    import pandas as pd

    from dqi._util.files import write_atomic, write_csv

    targets: dict[str, str] = {}
    for folder in (dest, run):  # dest's order first, then the predictors new to it
        if (folder / "results.csv").is_file():
            for name, target in pd.read_csv(folder / "results.csv")[["predictor", "target"]].itertuples(index=False):
                targets.setdefault(name, target)
    held = [p for p in targets if all(prediction_path(dest, Predictor(p, "dqi"), s).is_file() for s in TEST_SETS)]
    table, _ = score(dataclasses.replace(settings, out=str(dest)), [Predictor(p, targets[p]) for p in held],
                     figures=False)
    write_atomic(dest / "results.md", markdown(table) + "\n")
    old, new = (pd.read_csv(folder / "timings.csv") if (folder / "timings.csv").is_file()
                else pd.DataFrame(columns=["stage", "seconds"]) for folder in (dest, run))
    new = new[~new["stage"].isin(set(old["stage"]) | {"total this session"})]
    if len(new):
        total = old["stage"] == "total this session"
        timings = pd.concat([old[~total], new, old[total]], ignore_index=True)
        write_csv(dest / "timings.csv", timings, float_format="%.1f")
    return [dest / name for name in ("results.csv", "results.md", "target_fit.csv", "timings.csv")]


def run(settings: Settings) -> int:

    from dqi._util.files import write_atomic, write_csv
    from dqi._util.journal import check_manifest

    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    check_manifest(out / "self_assessment.json", settings.world(), "choose another --out or delete the folder")
    stages = Stages(out)
    start = time.perf_counter()
    build_data(settings, stages)
    texts, cache = ["(no predictor finished)"], {}

    def scored(predictors: list[Predictor]) -> None:
        table, _ = score(settings, predictors, cache)
        texts.append(markdown(table) if len(table) else texts[0])
        write_atomic(out / "results.md", texts[-1] + "\n")
        write_csv(out / "timings.csv", merged_timings(out / "timings.csv", stages.timings,
                                                      time.perf_counter() - start), float_format="%.1f")
        print(f"[self-assessment] scored {len(predictors)} predictors: {out / 'results.csv'}", flush=True)

    run_predictors(settings, stages, scored)
    total = time.perf_counter() - start
    print(texts[-1])
    print(f"[self-assessment] {total / 60:.1f} min this session; wrote {out / 'results.csv'}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    defaults = Settings(out="runs/selfassess")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=defaults.out, help="output folder; a rerun resumes")
    parser.add_argument("--keep", type=Path, metavar="DEST",
                        help="copy the results, test labels and test predictions of --out into DEST (no model; "
                             "paired_fit.py --run DEST reads it) and stop; a DEST holding a kept run of the same "
                             "world gains --out's predictors and is scored again")
    parser.add_argument("--quick", action="store_true",
                        help=f"a tiny world for a smoke test ({', '.join(f'{k} {v}' for k, v in QUICK.items())}); "
                             "its figures mean nothing")
    for name, value in dataclasses.asdict(defaults).items():
        if name == "out":
            continue
        kind = {"paper_epochs": int, "recipe": str}.get(name, type(value))
        parser.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None,
                            help=f"default {value!r}" + (" (quick: " + str(QUICK[name]) + ")" if name in QUICK else ""))
    args = parser.parse_args(argv)
    values = {name: getattr(args, name) for name in dataclasses.asdict(defaults) if name != "out"}
    base = {**dataclasses.asdict(defaults), **(QUICK if args.quick else {})}
    settings = Settings(**{**base, "out": args.out, **{k: v for k, v in values.items() if v is not None}})
    if args.keep is not None:
        keep(Path(args.out), args.keep, settings)
        return 0
    print(f"[self-assessment] {platform.machine()}, python {sys.version.split()[0]}; {settings}", flush=True)
    return run(settings)


if __name__ == "__main__":
    sys.exit(main())
