"""The shipped flagger's loader (`dqi.inference.shipped`): what it gives, and one clear error per broken file."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dqi.errors import ConfigError, DataError
from dqi.inference.shipped import ASSETS, flagger_detector, load_flagger
from dqi.types import Boxes
from tests.inference.flagger_fixture import THRESHOLD, make_flagger


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_flagger(tmp_path_factory.mktemp("flagger"))


def _copy(folder, tmp_path):
    return shutil.copytree(folder, tmp_path / "copy", ignore=shutil.ignore_patterns("run"))


def test_the_manifest_gives_the_predictor_its_threshold_and_the_detector(folder):
    flagger = load_flagger(folder)
    assert flagger.name == "detection_summary_f1" and flagger.target == "f1" and flagger.threshold == THRESHOLD
    assert (flagger.detector_spec, flagger.detector_options()) == ("default", {"preset": "yolov4",
                                                                               "score_threshold": None})
    assert flagger.test_auroc == {"clean": 0.8, "degraded": 0.75, "unseen": 0.7}
    predictor = flagger.predictor(threads=1)
    assert predictor.target == "f1" and predictor.needs_detections
    frame = np.zeros((94, 310, 3), np.uint8)
    boxes = Boxes(np.array([[10, 10, 60, 50], [100, 20, 140, 80]], np.float32), np.array([0.9, 0.5], np.float32),
                  ("car", "pedestrian"))
    none = Boxes(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), ())
    # the fixture's graph predicts the mean detection score (0 with no boxes)
    np.testing.assert_allclose(predictor.predict([frame, frame], detections=[boxes, none]), [0.7, 0.0], atol=1e-6)
    flagger.check_detector()  # fitted on this checkout's default detector
    flagger.check_detector("default-fast")  # whose int8 export was made from the same weights


def test_missing_manifest_and_missing_graph_name_the_file(folder, tmp_path):
    with pytest.raises(DataError, match=r"flagger\.json is missing") as error:
        load_flagger(tmp_path)
    assert str(tmp_path / "flagger.json") in str(error.value)
    copy = _copy(folder, tmp_path)
    (copy / "flagger.onnx").unlink()
    with pytest.raises(DataError, match=r"flagger\.onnx is missing") as error:
        load_flagger(copy)
    assert str(copy / "flagger.onnx") in str(error.value)


@pytest.mark.parametrize("edit, message", [
    (lambda m: "{not json", "not a readable flagger manifest"),
    (lambda m: json.dumps([m]), "a JSON object"),
    (lambda m: json.dumps({k: v for k, v in m.items() if k != "detector"}), "lacks detector.spec"),
    (lambda m: json.dumps({**m, "operating_point": {}}), "lacks operating_point.threshold"),
    (lambda m: json.dumps({**m, "operating_point": {"threshold": "low"}}), "must be a finite number"),
    (lambda m: json.dumps({**m, "predictor": "detection_summary_raw_f1", "world": {}}), "score_threshold"),
])
def test_a_broken_manifest_is_one_error_naming_it(folder, tmp_path, edit, message):
    copy = _copy(folder, tmp_path)
    manifest = json.loads((copy / "flagger.json").read_text())
    (copy / "flagger.json").write_text(edit(manifest))
    with pytest.raises(DataError, match=message) as error:
        load_flagger(copy)
    assert str(copy / "flagger.json") in str(error.value)


def test_a_raw_predictor_runs_the_detector_at_the_worlds_raw_score(folder, tmp_path):
    copy = _copy(folder, tmp_path)
    manifest = json.loads((copy / "flagger.json").read_text())
    (copy / "flagger.json").write_text(json.dumps({**manifest, "predictor": "detection_summary_raw_f1"}))
    assert load_flagger(copy).detector_options() == {"preset": "yolov4", "score_threshold": 0.05}


def test_a_corrupt_graph_or_another_target_is_refused_naming_the_graph(folder, tmp_path):
    copy = _copy(folder, tmp_path)
    manifest = json.loads((copy / "flagger.json").read_text())
    (copy / "flagger.json").write_text(json.dumps({**manifest, "target": "recall"}))
    with pytest.raises(DataError, match="the graph predicts f1") as error:
        load_flagger(copy).predictor()
    assert str(copy / "flagger.onnx") in str(error.value)
    (copy / "flagger.onnx").write_bytes(b"\x00not an onnx graph")
    with pytest.raises(DataError) as error:
        load_flagger(copy).predictor()
    assert str(copy / "flagger.onnx") in str(error.value)


def test_another_default_detector_is_refused(folder, tmp_path):
    copy = _copy(folder, tmp_path)
    manifest = json.loads((copy / "flagger.json").read_text())
    (copy / "flagger.json").write_text(json.dumps({**manifest, "detector": {**manifest["detector"],
                                                                           "sha256": "0" * 64}}))
    with pytest.raises(DataError, match="fitted on the default detector with sha256 000000000000") as error:
        load_flagger(copy).check_detector()
    assert "default_detector.pt" in str(error.value)
    with pytest.raises(DataError, match="this default-fast's is e93") as error:
        load_flagger(copy).check_detector("default-fast")
    assert "default_detector.int8.onnx" in str(error.value)


def test_the_torch_twin_of_the_shipped_flaggers_detector_must_be_the_weights_its_export_was_made_of(
        tmp_path, monkeypatch):
    from dqi.detectors.default import model

    flagger = load_flagger()  # fitted on default-fast's boxes
    flagger.check_detector("default")  # the committed weights are those the export was made of
    other = tmp_path / "other_detector.pt"
    other.write_bytes(b"other weights")
    monkeypatch.setattr(model, "DEFAULT_WEIGHTS", other)
    with pytest.raises(DataError, match="fitted on the int8 export of other weights than these") as error:
        flagger.check_detector("default")
    assert "other_detector.pt" in str(error.value)
    flagger.check_detector("default-fast")  # the export itself is still the one


def test_the_packaged_flagger_loads():
    flagger = load_flagger()
    assert flagger.folder == ASSETS and flagger.detector_spec == "default-fast" and 0.0 < flagger.threshold < 1.0
    flagger.check_detector()  # the committed flagger was fitted on the committed int8 export's own boxes
    # its torch twin (the weights the export was made of) may run it; another detector may not
    assert flagger_detector(flagger, detector="default")["detector"] == "default"
    with pytest.raises(ConfigError, match="fitted on the boxes of --detector default-fast"):
        flagger_detector(flagger, detector="torchvision:fcos")
    predictor = flagger.predictor(threads=1)
    assert predictor.target == flagger.target and predictor.needs_detections
    assert set(flagger.test_auroc) == {"clean", "degraded", "unseen"}
