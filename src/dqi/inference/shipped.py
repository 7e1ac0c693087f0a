"""The flagger that ships with the package: `src/dqi/assets/flagger.onnx` and its manifest `flagger.json`.

`dqi assess --export-flagger DIR` writes both (`dqi.experiments.flagger`): a closed-form predictor of the
default detector's output as an ONNX graph, and what it needs to run: the detector it was fitted on (spec,
preset, the weights' sha256), its operating point (the threshold at 5 % false alarms on the training world's
validation frames) and its AUROC on the test sets. `dqi monitor SOURCE` and `dqi predict INPUT` without
`--run` run it with that detector (`load_flagger()`); `--run DIR` of a folder holding a `flagger.json` runs
that one.

    flagger = load_flagger()                      # the package's; load_flagger("runs/flagger") another's
    predictor = flagger.predictor()               # dqi.inference.runtime.Predictor of flagger.onnx
    detector = flagger.detector_spec, flagger.detector_options()   # for dqi.detectors.create_detector
    flagger.threshold                             # alarm when the predicted F1 falls under this
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from dqi.errors import ConfigError, DataError

__all__ = ["ASSETS", "MANIFEST", "GRAPH", "ShippedFlagger", "load_flagger", "is_flagger_folder", "flagger_of",
           "flagger_detector", "flagger_note"]

ASSETS = Path(__file__).resolve().parents[1] / "assets"
MANIFEST = "flagger.json"
GRAPH = "flagger.onnx"
_HOW = "dqi assess --export-flagger DIR writes it"


def is_flagger_folder(path: str | Path) -> bool:
    """Whether `path` is a folder holding a flagger manifest (what `--run DIR` of monitor and predict checks)."""
    return Path(path).is_dir() and (Path(path) / MANIFEST).is_file()


@dataclass(frozen=True)
class ShippedFlagger:
    """A flagger's manifest, checked: what to run and at which threshold.

    Attributes:
        folder: where flagger.json and flagger.onnx are.
        name: the predictor row it was exported from (`detection_summary_f1`).
        target: the label column it predicts ("f1"): its scores are predicted F1, low is bad.
        threshold: its operating point: alarm when the (smoothed) score is under it.
        detector_spec, detector_preset, score_threshold: the detector whose boxes it reads, as fitted
            (`dqi.detectors.create_detector(spec, preset=..., score_threshold=...)`; None: the preset's).
        detector_sha256: sha256 of the default detector's weights it was fitted on ("" for another detector).
        test_auroc: its AUROC of failing frames (F1 < 0.5) on each test set.
        manifest: the whole flagger.json.
    """

    folder: Path
    name: str
    target: str
    threshold: float
    detector_spec: str
    detector_preset: str | None
    score_threshold: float | None
    detector_sha256: str
    test_auroc: dict[str, float] = field(default_factory=dict)
    manifest: dict = field(default_factory=dict, repr=False)

    @property
    def graph(self) -> Path:
        return self.folder / GRAPH

    @property
    def manifest_path(self) -> Path:
        return self.folder / MANIFEST

    def detector_options(self) -> dict:
        """`preset` and `score_threshold` of the detector it was fitted on (keyword arguments of create_detector)."""
        return {"preset": self.detector_preset, "score_threshold": self.score_threshold}

    def predictor(self, *, threads: int | None = None):
        """The `dqi.inference.runtime.Predictor` of flagger.onnx (onnxruntime; torch is not imported).

        Raises:
            DataError naming flagger.onnx: it is not a readable dqi export, or predicts another target than
                the manifest says.
        """
        from dqi.inference.runtime import Predictor

        predictor = Predictor(self.graph, threads=threads)
        if predictor.target != self.target:
            raise DataError(f"the graph predicts {predictor.target}, its manifest {self.manifest_path} says "
                            f"{self.target}: export the flagger again ({_HOW})", self.graph)
        if not predictor.needs_detections:
            raise DataError("the graph reads no detections: a flagger is a predictor of the detector's output",
                            self.graph)
        return predictor

    def check_detector(self, spec: str | None = None) -> None:
        """Refuse to run on another default detector than the one it was fitted on (its weights' sha256).

        `spec`: the detector to run (None: the manifest's). A flagger fitted on `default` may run on
        `default-fast`, the ONNX export of the same weights (its metadata `dqi.source_sha256`); one fitted on
        `default-fast` (the shipped one) checks the sha256 of the export file itself.

        Raises:
            DataError naming the detector's weights (or export) when their sha256 is not the manifest's.
        """
        spec = self.detector_spec if spec is None else spec
        if not self.detector_sha256 or (self.detector_spec, spec) not in _DETECTOR_CHECKS:
            return
        from dqi.detectors.default.model import DEFAULT_WEIGHTS
        from dqi.detectors.default.runtime import DEFAULT_ONNX

        files = {"weights": DEFAULT_WEIGHTS, "export": DEFAULT_ONNX, "export's source": DEFAULT_ONNX}
        for what, wanted in _DETECTOR_CHECKS[(self.detector_spec, spec)]:
            digest = _export_source(DEFAULT_ONNX) if what == "export's source" else \
                _file_sha256(files[what], f"the default detector's {what}")
            if wanted == "manifest" and digest != self.detector_sha256:
                raise DataError(f"the flagger {self.manifest_path} was fitted on the default detector with sha256 "
                                f"{self.detector_sha256[:12]}..., this {spec}'s is {digest[:12]}...: its scores mean "
                                f"nothing on another detector's boxes; export it again for this detector ({_HOW})",
                                files[what])
            if wanted == "export's source" and digest != _export_source(DEFAULT_ONNX):
                raise DataError(f"the flagger {self.manifest_path} was fitted on the int8 export of other weights "
                                f"than these: run it with --detector default-fast ({_HOW})", files[what])


# (fitted on, run on) -> what must match, in order: (the file whose sha256 is taken, what it must equal: the
# manifest's detector sha256 or the sha256 of the checkpoint the ONNX export was made from, its metadata)
_DETECTOR_CHECKS = {
    ("default-fast", "default-fast"): (("export", "manifest"),),
    ("default-fast", "default"): (("export", "manifest"), ("weights", "export's source")),  # the torch twin
    ("default", "default-fast"): (("export's source", "manifest"),),  # the export of the weights fitted on
    ("default", "default"): (("weights", "manifest"),),
}


def _file_sha256(path: Path, what: str) -> str:
    """`dqi._util.files.file_sha256`, a missing file one DataError naming `what`."""
    from dqi._util.files import file_sha256

    if not path.is_file():
        raise DataError(f"{what} is missing (a broken install?)", path)
    return file_sha256(path)


def _export_source(path: Path) -> str:
    """The sha256 of the checkpoint an ONNX export of the default detector was made from (its metadata)."""
    import onnx

    if not path.is_file():
        raise DataError("the default detector's ONNX export is missing (a broken install?)", path)
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as error:  # noqa: BLE001 - onnx raises several kinds for a file that is not a graph
        raise DataError(f"not a readable ONNX file: {error}", path) from None
    return {prop.key: prop.value for prop in model.metadata_props}.get("dqi.source_sha256", "")


def _number(value, what: str, path: Path) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise DataError(f"{what} must be a finite number, got {value!r} ({_HOW})", path)
    return float(value)


def load_flagger(folder: str | Path | None = None) -> ShippedFlagger:
    """The flagger of `folder` (None: the package's assets), its manifest checked.

    Raises:
        DataError naming the file: flagger.json or flagger.onnx missing, the manifest not JSON or lacking a key
            (predictor, target, detector.spec, operating_point.threshold), a threshold that is not a number.
    """
    folder = ASSETS if folder is None else Path(folder)
    path = folder / MANIFEST
    where = "this package has no shipped flagger" if folder == ASSETS else "no flagger here"
    if not path.is_file():
        raise DataError(f"{where}: {MANIFEST} is missing ({_HOW}); or give --run MODEL", path)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise DataError(f"not a readable flagger manifest: {error}", path) from None
    if not isinstance(manifest, dict):
        raise DataError("a flagger manifest is a JSON object", path)
    detector = manifest.get("detector")
    point = manifest.get("operating_point")
    missing = [key for key, ok in (("predictor", isinstance(manifest.get("predictor"), str)),
                                   ("target", isinstance(manifest.get("target"), str) and manifest.get("target")),
                                   ("detector.spec", isinstance(detector, dict)
                                    and isinstance(detector.get("spec"), str) and detector.get("spec")),
                                   ("operating_point.threshold", isinstance(point, dict) and "threshold" in point))
               if not ok]
    if missing:
        raise DataError(f"the flagger manifest lacks {', '.join(missing)} ({_HOW})", path)
    threshold = _number(point["threshold"], "operating_point.threshold", path)
    score = detector.get("score_threshold")
    if score is None and "_raw" in manifest["predictor"]:  # a row of the raw output: the world's raw score
        score = (manifest.get("world") or {}).get("raw_score")
        if score is None:
            raise DataError(f"{manifest['predictor']} reads the detector's raw output and the manifest says "
                            "at which score (detector.score_threshold) nowhere", path)
    if score is not None:
        score = _number(score, "detector.score_threshold", path)
    if not (folder / GRAPH).is_file():
        raise DataError(f"{where}: {GRAPH} is missing beside its manifest ({_HOW})", folder / GRAPH)
    auroc = manifest.get("test_auroc") if isinstance(manifest.get("test_auroc"), dict) else {}
    return ShippedFlagger(folder=folder, name=manifest["predictor"], target=manifest["target"], threshold=threshold,
                          detector_spec=detector["spec"], detector_preset=detector.get("preset") or None,
                          score_threshold=score, detector_sha256=str(detector.get("sha256") or ""),
                          test_auroc={str(k): float(v) for k, v in auroc.items() if isinstance(v, (int, float))},
                          manifest=manifest)


# -- what `dqi monitor` and `dqi predict` do with `--run` (the same rule in both) --------------------------------

def flagger_of(run: str | Path | None) -> ShippedFlagger | None:
    """The flagger `--run` names: None names the package's; a folder with a flagger.json, that one; else None (a
    model of another kind)."""
    if run is None:
        return load_flagger()
    return load_flagger(run) if is_flagger_folder(run) else None


def flagger_detector(flagger: ShippedFlagger, *, detector: str | None = None, detections=None,
                     preset: str | None = None, score: float | None = None) -> dict:
    """`--detector`, `--detector-preset` and `--detector-score` of a flagger's run: the manifest's spec, preset and
    score threshold where not given; none of them with `--detections` (its boxes are read instead). A flagger of
    `default` also runs on `--detector default-fast`, the int8 ONNX export of the same weights, and one of
    `default-fast` (the shipped one) on `--detector default` (near the same boxes, not bit for bit: its scores
    may move a little).

    Raises:
        ConfigError: `--detector` names another detector than the one it was fitted on.
        DataError: the default detector is not the one it was fitted on (`check_detector`).
    """
    if detections is not None:
        return {"detector": detector, "preset": preset, "score": score}
    twins = {"default": "default-fast", "default-fast": "default"}  # one set of weights, torch and int8 ONNX
    same = {flagger.detector_spec} | ({twins[flagger.detector_spec]} if flagger.detector_spec in twins else set())
    if detector is not None and detector not in same:
        raise ConfigError(f"the flagger {flagger.name} was fitted on the boxes of --detector {flagger.detector_spec}; "
                          f"another detector's mean nothing to it: give --run MODEL, one trained on {detector}'s")
    spec = detector or flagger.detector_spec
    flagger.check_detector(spec)
    return {"detector": spec, "preset": preset if preset is not None else flagger.detector_preset,
            "score": score if score is not None else flagger.score_threshold}


def flagger_note(flagger: ShippedFlagger, threshold: float | None, command: str, detector: str | None = None) -> str:
    """The line that says which flagger runs on which detector's boxes (None: the manifest's), at which threshold."""
    from dqi.registry import score_label, target_info

    where = "the package's flagger" if _is_package(flagger) else f"the flagger of {flagger.folder}"
    preset = f", preset {flagger.detector_preset}" if flagger.detector_preset else ""
    detector = detector or flagger.detector_spec
    fitted = "" if detector == flagger.detector_spec else f" (it was fitted on {flagger.detector_spec}'s)"
    line = (f"{command}: {where} ({flagger.name}, {score_label(flagger.target)}) on the {detector} "
            f"detector's boxes{preset}{fitted}")
    if threshold is None:
        return line
    point = flagger.manifest.get("operating_point", {})
    line += f"; alarm when it stays under {threshold:.{target_info(flagger.target).digits}f}"
    if threshold == flagger.threshold and isinstance(point.get("target_far"), (int, float)):
        line += f", its {100 * point['target_far']:g} % false-alarm point on validation frames"
    return line


def _is_package(flagger: ShippedFlagger) -> bool:
    return Path(flagger.folder).resolve() == ASSETS.resolve()
