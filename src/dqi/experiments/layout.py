"""`RunLayout`: every file of a `dqi assess` run folder, named once.

```
ROOT/self_assessment.json            the world's settings (a rerun must match)
ROOT/world/train_clean/              the training frames before augmenting (`dqi synth`, seed S)
ROOT/world/train/, test_clean/, test_degraded/, test_unseen/     the four datasets (KITTI layout)
ROOT/data/SET.raw.detections.json    the detector's output down to score 0.05
ROOT/data/SET.detections.json        ... cut at the preset's score (the boxes the labels are computed from)
ROOT/data/SET.labels.parquet         `dqi label` of SET
ROOT/runs/NAME/                      a predictor's `dqi train` run folder; pred_SET.csv, eval_SET.json (the marker),
                                     replay.yaml (its TrainConfig values no `dqi train` flag gives: commands.txt)
ROOT/results.csv, results.md, target_fit.csv, timings.csv, commands.txt
ROOT/manifest.json                   a kept folder's provenance: code commit, detector sha256, commands
ROOT/roc/SET/                        the ROC comparison of a test set (`dqi operating-points`)
ROOT/ceiling/, failure_kinds/, flip/, second/   the studies: results.csv, results.md (and their caches)
ROOT/paired_fit.csv, .md, seed_sweep.csv, .md   the paired differences and the seed sweep
```

SET is `train` or one of `TEST_SETS`. A kept folder (`dqi assess --keep`) has the same layout, with only
`kept_files()` and each predictor's `run_files()`, test predictions and their markers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

TEST_SETS = ("clean", "degraded", "unseen")
SETS = ("train", *TEST_SETS)
# the folder of each dataset under ROOT/world
_WORLDS = {"train": "train", "clean": "test_clean", "degraded": "test_degraded", "unseen": "test_unseen"}
# what `dqi train` leaves in a run folder that a kept folder keeps (no checkpoint), beside the test predictions
_KEPT_RUN_FILES = ("config.yaml", "summary.json", "metrics.csv", "linear.json")
# the studies' folders, each with results.csv and results.md
STUDIES = ("ceiling", "failure_kinds", "flip", "second")


@dataclass(frozen=True)
class RunLayout:
    """The paths of one run folder (`root`); nothing is created or read here."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # -- the world and its data ---------------------------------------------------------------------
    @property
    def manifest(self) -> Path:
        return self.root / "self_assessment.json"

    @property
    def train_clean(self) -> Path:
        """The synthetic training frames before half of them are augmented into `dataset("train")`."""
        return self.root / "world" / "train_clean"

    def dataset(self, name: str) -> Path:
        """The dataset folder of SET `name` (KITTI layout)."""
        return self.root / "world" / _WORLDS[name]

    def spec(self, name: str) -> str:
        """The dataset spec of SET `name` (`kitti:PATH`)."""
        return f"kitti:{self.dataset(name)}"

    def detections(self, name: str, *, raw: bool = False) -> Path:
        """The preset's boxes on SET `name`, or with `raw` the detector's output down to the raw score."""
        return self.root / "data" / (f"{name}.raw.detections.json" if raw else f"{name}.detections.json")

    def labels(self, name: str) -> Path:
        return self.root / "data" / f"{name}.labels.parquet"

    # -- the predictors -----------------------------------------------------------------------------
    def run(self, predictor: str) -> Path:
        """The `dqi train` run folder of a predictor."""
        return self.root / "runs" / predictor

    def runs(self) -> list[Path]:
        """The predictors' run folders that exist, by name."""
        folder = self.root / "runs"
        return sorted(p for p in folder.glob("*") if p.is_dir()) if folder.is_dir() else []

    def predictions(self, predictor: str, test_set: str) -> Path:
        """Every frame of a test set: frame_id, the target, pred."""
        return self.run(predictor) / f"pred_{test_set}.csv"

    def eval(self, predictor: str, test_set: str) -> Path:
        """The predictions' metrics, written last: the marker that predicting `test_set` finished."""
        return self.run(predictor) / f"eval_{test_set}.json"

    def run_files(self, predictor: str) -> list[Path]:
        """What a kept folder keeps of a run folder: its settings, summary and metrics, and its test predictions."""
        return [*(self.run(predictor) / name for name in _KEPT_RUN_FILES),
                *(path for s in TEST_SETS for path in (self.predictions(predictor, s), self.eval(predictor, s)))]

    def train_config(self, predictor: str) -> Path:
        """The TrainConfig values of a predictor that no `dqi train` flag gives: its commands.txt line's --config."""
        return self.run(predictor) / "replay.yaml"

    # -- the tables -----------------------------------------------------------------------------------
    @property
    def results(self) -> Path:
        return self.root / "results.csv"

    @property
    def results_md(self) -> Path:
        return self.root / "results.md"

    @property
    def target_fit(self) -> Path:
        return self.root / "target_fit.csv"

    @property
    def timings(self) -> Path:
        return self.root / "timings.csv"

    @property
    def commands(self) -> Path:
        return self.root / "commands.txt"

    @property
    def provenance(self) -> Path:
        """A kept folder's manifest.json: per `--keep`, the code commit, the predictors and their commands."""
        return self.root / "manifest.json"

    def roc(self, test_set: str) -> Path:
        return self.root / "roc" / test_set

    def table(self, stem: str) -> tuple[Path, Path]:
        """ROOT/STEM.csv and ROOT/STEM.md: `paired_fit` or `seed_sweep`."""
        assert stem in ("paired_fit", "seed_sweep"), stem
        return self.root / f"{stem}.csv", self.root / f"{stem}.md"

    def study(self, name: str) -> Path:
        """The folder of a study (`STUDIES`)."""
        assert name in STUDIES, name
        return self.root / name

    def study_tables(self, name: str) -> tuple[Path, Path]:
        """A study's results.csv and results.md."""
        return self.study(name) / "results.csv", self.study(name) / "results.md"

    def ceiling_features(self, name: str) -> Path:
        """The ceiling study's per-frame features of SET `name` (a cache)."""
        return self.study("ceiling") / f"features_{name}.parquet"

    def look_journal(self, look: str, name: str) -> Path:
        """The second look's journal of SET `name` (`look`: flip or second), one line per frame."""
        assert look in ("flip", "second"), look
        return self.study(look) / f"{name}.jsonl"

    def kept_files(self) -> list[Path]:
        """The top-level files a kept folder keeps (beside the test labels and the run files)."""
        return [self.manifest, self.results, self.results_md, self.target_fit, self.timings,
                *self.table("paired_fit"), *self.table("seed_sweep")]
