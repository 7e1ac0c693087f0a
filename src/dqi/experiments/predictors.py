"""The predictors of `dqi assess`: one `Predictor` per row group of the results, and their training settings.

Every predictor trains on the same frames (80 % train / 20 % validation, split seed 0; the validation
frames choose the best epoch) with the same recipe, so that only the model differs between two rows.
The paper's Table 2 (R2, SRCC, PLCC against DQI) is the `target_fit.csv` view of its rows here
(`spanet_paper`, `spanet_small`, `vit_small`, `hyperiqa`, `dbcnn`, `tres`), on the benchmark's world.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from dqi.errors import ConfigError
from dqi.experiments.layout import RunLayout
from dqi.experiments.settings import Settings

# Table 4's superpixel counts beside `small`'s own 128: the paper's 100-500 by 100 and the 50
TABLE4_COUNTS = (50, 100, 200, 300, 400, 500)
# Training seeds beyond the run's own (--seed): the rows that decide the ablations' reading (the pixel branch alone,
# `small` at its 128 superpixels and at 300, Table 4's best row; `small` without position encoding, Table 5;
# `hybrid`, Table 2's best image-only row), retrained with another initialisation, dropout and data order on the
# same frames and split, so that a difference between two rows can be told from one run's luck
# (`dqi.experiments.paired.seed_sweep`). The rows are NAME_seedS (training seed S).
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
        raw: that output down to score `RAW_SCORE` (RunLayout.detections(SET, raw=True)) instead of the preset's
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
        raise ConfigError(f"unknown --predictors {unknown}; known: {', '.join(p.name for p in table)}")
    by_name = {p.name: p for p in table}
    return [by_name[name] for name in dict.fromkeys(wanted)]


def detections_of(layout: RunLayout, predictor: Predictor, name: str) -> Path:
    """The detections file a predictor reads on SET `name`: the raw output or the preset's boxes."""
    return layout.detections(name, raw=predictor.raw)


def train_config(settings: Settings, predictor: Predictor):
    """The TrainConfig of `predictor` on the training frames (the same split and recipe for every model)."""
    from dqi.training.config import TrainConfig

    layout = RunLayout(settings.out)
    values = {"labels": str(layout.labels("train")), "out": str(layout.run(predictor.name)),
              "target": predictor.target, "seed": settings.seed, "val_fraction": 0.2, "test_fraction": 0.0,
              "split_seed": 0, "workers": settings.loader_workers, "device": settings.device, "resume": True,
              **predictor.train}
    if predictor.neural:
        paper_scale = predictor.train.get("preset") in PAPER_SCALE_PRESETS
        epochs = settings.paper_epochs if paper_scale and settings.paper_epochs else settings.epochs
        values.update(epochs=epochs, batch_size=settings.batch_size, lr=settings.lr, lr_min=settings.lr_min,
                      image_size=settings.image_size)
        if paper_scale and settings.image_size // 32 < 4:
            values["overrides"] = {"patch_size": 16}  # at least 4x4 tokens at a small input
        if settings.recipe is not None:
            values["recipe"] = settings.recipe
    if predictor.detections:
        values.update(detections=str(detections_of(layout, predictor, "train")), dataset=layout.spec("train"))
    return TrainConfig.from_dict(values)


def trained(config) -> bool:
    """The run folder holds a finished run of these settings; a finished network of other settings is an error.

    The settings are compared as `dqi train` compares them when it resumes (`TrainConfig.changes_from`). A
    closed-form run of other settings is simply fitted again (deterministic, seconds).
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
        raise ConfigError(f"{run} finished with other settings ({', '.join(differ)}); delete the folder to train it "
                          "again")
    return True
