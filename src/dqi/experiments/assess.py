"""Does a predictor flag the frames where the detector fails? The self-assessment benchmark (docs/self_assessment.md).

`dqi assess --out OUT` runs it; `run(settings)` is the same from Python. The failing frame and the world's
constants are `dqi.experiments.settings`'; the predictors `dqi.experiments.predictors`'; the paths
`RunLayout`'s. Stages, each skipped when its output is complete (a killed run picks up where it was; the
library's own journals resume inside a stage), each a line of OUT/commands.txt where it is a `dqi` command:

1. world: `dqi synth` training frames (seed S) and test frames (seed S + 1000, never trained on);
2. augment: half of the training frames through `dqi augment` (fog, darken, noise, brighten); the test
   frames three ways: clean, every frame degraded the same way, every frame degraded with artifacts no
   model saw (speed, rain, jpeg, low_light); the three test sets are the same scenes;
3. detect each of the four datasets once, keeping boxes down to score 0.05 (`dqi detect --preset yolov4
   --score-threshold 0.05`: the preset's NMS), keep the preset's boxes (score >= 0.4) and label those
   (`dqi label`); `--backend ray` detects and labels on a Ray cluster;
4. train every predictor on the same training frames (`dqi train`);
5. predict every test set with every predictor (`dqi eval --split all --predictions`);
6. score (`dqi.experiments.scoring`): OUT/results.csv and results.md, one row per predictor and test set,
   one ROC figure per test set (OUT/roc/SET/roc_compare.png: `dqi report OUT` shows it), and
   OUT/target_fit.csv, how each predictor follows its own target (the paper's Table 2 view).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from dqi.experiments import steps
from dqi.experiments.layout import RunLayout
from dqi.experiments.predictors import Predictor, chosen, detections_of, train_config, trained, unavailable
from dqi.experiments.settings import (
    DETECTOR_PRESET,
    RAW_SCORE,
    TEST_SEED_OFFSET,
    TEST_SETS,
    TRAIN_ARTIFACTS,
    UNSEEN_ARTIFACTS,
    Settings,
)
from dqi.experiments.stages import Stages, merged_timings, train_options

__all__ = ["at_preset", "build_data", "run", "run_predictors"]


def build_data(settings: Settings, stages: Stages) -> None:
    """Stages 1-3: the four datasets, detected and labelled."""
    from dqi.synth import is_generated

    layout = RunLayout(settings.out)
    for world, n, seed in ((layout.train_clean, settings.train_frames, settings.seed),
                           (layout.dataset("clean"), settings.test_frames, settings.seed + TEST_SEED_OFFSET)):
        stages.run(f"synth {world.name} ({n} frames, seed {seed})", lambda w=world, n=n: is_generated(w, n),
                   steps.synth, command="synth", options={"out": world, "n": n, "seed": seed, "size": settings.size,
                                                          "workers": settings.workers, "no_progress": True})
    augments = (("train", layout.train_clean, TRAIN_ARTIFACTS, 0.5, settings.seed),
                ("degraded", layout.dataset("clean"), TRAIN_ARTIFACTS, 1.0, settings.seed + 1),
                ("unseen", layout.dataset("clean"), UNSEEN_ARTIFACTS, 1.0, settings.seed + 2))
    for name, source, artifacts, fraction, seed in augments:
        stages.run(f"augment {name} ({', '.join(artifacts)}, {fraction:.0%} of frames)",
                   lambda d=layout.dataset(name): (d / "augment.json").is_file(), steps.augment, command="augment",
                   options={"dataset": f"kitti:{source}", "out": layout.dataset(name), "artifacts": ",".join(artifacts),
                            "levels": settings.levels, "fraction": fraction, "seed": seed, "no_progress": True})
    backend = {"backend": settings.backend, "ray_address": settings.ray_address}
    for name in ("train", *TEST_SETS):
        raw, detections, labels = layout.detections(name, raw=True), layout.detections(name), layout.labels(name)
        stages.run(f"detect {name} (score > {RAW_SCORE})", raw.is_file, steps.detect, command="detect",
                   options={"dataset": layout.spec(name), "out": raw, "detector": settings.detector, "batch_size": 8,
                            "preset": DETECTOR_PRESET, "score_threshold": RAW_SCORE, "device": settings.device,
                            **backend})
        stages.run(f"threshold {name} at the {DETECTOR_PRESET} preset", detections.is_file,
                   lambda f=layout.dataset(name), r=raw, d=detections: _threshold(f, r, d))
        stages.run(f"label {name}", labels.is_file, steps.label, command="label",
                   options={"dataset": layout.spec(name), "detections": detections, "out": labels,
                            "workers": settings.workers, **backend, "no_progress": True})


def at_preset(raw: dict, score: float) -> dict:
    """The preset's detections from the raw ones: the boxes scoring at least `score`.

    The same boxes as detecting at the preset's threshold: NMS (class-wise, then across classes) only lets
    a box suppress lower-scored ones, so dropping the boxes under `score` first or after gives the same
    survivors (`tests/experiments/test_assess.py` checks it on the default detector); the detector keeps its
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


def _oracle(layout: RunLayout, predictor: Predictor, test_set: str) -> None:
    """The oracle's "predictions": the test set's own target label, then eval_SET.json (the done marker)."""
    import json

    import pandas as pd

    from dqi._util.files import write_atomic, write_csv
    from dqi.quality.labels import read_labels, target_values

    labels = layout.labels(test_set)
    table = read_labels(labels)
    values = target_values(table, predictor.target, labels)
    write_csv(layout.predictions(predictor.name, test_set),
              pd.DataFrame({"frame_id": table["frame_id"], predictor.target: values, "pred": values}))
    write_atomic(layout.eval(predictor.name, test_set),
                 json.dumps({"oracle": predictor.target, "n": len(table)}) + "\n")


def run_predictors(settings: Settings, stages: Stages, scored: Callable[[list[Predictor]], object]) -> list[Predictor]:
    """Stages 4-5: train and predict every chosen predictor this checkout can build, `scored(those done)` after
    each."""
    from dqi.training.train import train

    layout = RunLayout(settings.out)
    ran = []
    for predictor in chosen(settings):
        reason = unavailable(predictor)
        if reason:
            print(f"[{stages.prefix}] {predictor.name}: skipped, {reason}", flush=True)
            continue
        if not predictor.oracle:
            config = train_config(settings, predictor)
            stages.run(f"train {predictor.name}", lambda c=config: trained(c), lambda _, c=config: train(c),
                       command="train", options=train_options(config, layout.train_config(predictor.name)))
        for test_set in TEST_SETS:
            marker, name = layout.eval(predictor.name, test_set), f"predict {predictor.name} on {test_set}"
            if predictor.oracle:
                stages.run(name, marker.is_file, lambda p=predictor, t=test_set: _oracle(layout, p, t))
                continue
            stages.run(name, marker.is_file, steps.evaluate, command="eval",
                       options={"run": layout.run(predictor.name), "labels": layout.labels(test_set), "out": marker,
                                "split": "all", "predictions": layout.predictions(predictor.name, test_set),
                                "batch_size": 16, "loader_workers": 0, "device": settings.device,
                                "detections": detections_of(layout, predictor, test_set),
                                "dataset": layout.spec(test_set)})
        ran.append(predictor)
        scored(ran)  # the results so far: a run stopped later still leaves them
    return ran


def run(settings: Settings) -> int:
    """Run (or resume) the benchmark into `settings.out`; a folder of another world is refused."""
    from dqi._util.files import write_atomic, write_csv
    from dqi._util.journal import check_manifest
    from dqi.experiments.scoring import markdown, score

    layout = RunLayout(settings.out)
    layout.root.mkdir(parents=True, exist_ok=True)
    check_manifest(layout.manifest, settings.world(), "choose another --out or delete the folder")
    stages = Stages(layout.root, "assess", "dqi assess")
    start = time.perf_counter()
    build_data(settings, stages)
    texts, cache = ["(no predictor finished)"], {}

    def scored(predictors: list[Predictor]) -> None:
        table, _ = score(settings, predictors, cache)
        texts.append(markdown(table) if len(table) else texts[0])
        write_atomic(layout.results_md, texts[-1] + "\n")
        write_csv(layout.timings, merged_timings(layout.timings, stages.ran, time.perf_counter() - start),
                  float_format="%.1f")
        print(f"[assess] scored {len(predictors)} predictors: {layout.results}", flush=True)

    run_predictors(settings, stages, scored)
    total = time.perf_counter() - start
    print(texts[-1])
    print(f"[assess] {total / 60:.1f} min this session; wrote {layout.results}", flush=True)
    return 0
