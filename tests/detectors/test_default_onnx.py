"""The default detector through ONNX Runtime (`dqi.detectors.default.runtime`) against the torch path it replaces.

The fp32 export of the committed weights is made once for the module (about 10-20 s); the int8 one is the
committed `default-fast` asset. Scenes are a few `dqi synth` frames of seed 7, a seed no detector trained on.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dqi.detectors import create_detector
from dqi.detectors.default.model import DEFAULT_WEIGHTS, DefaultDetectorConfig, read_detector_checkpoint
from dqi.detectors.default.runtime import DEFAULT_ONNX, DefaultOnnxDetector
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Three 621x188 frames (run at 1.5x, the resize path) and one 1242x375 (its own size, the lookup path)."""
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    root = tmp_path_factory.mktemp("scenes")
    small = load_scenes(generate_scenes(root / "small", 3, 7, (621, 188)))[0]
    large = load_scenes(generate_scenes(root / "large", 1, 7, (1242, 375)))[0]
    return small + large


@pytest.fixture(scope="module")
def fp32_export(tmp_path_factory):
    from dqi.detectors.default.export import export_default_detector

    path = tmp_path_factory.mktemp("export") / "default_detector.fp32.onnx"
    result = export_default_detector(DEFAULT_WEIGHTS, path)
    assert result["path"] == str(path) and result["quantized"] == "none"
    return path


@pytest.fixture(scope="module")
def torch_detector():
    from dqi.detectors.torchvision_backend import DefaultDetector

    return DefaultDetector(score_threshold=0.05)


@pytest.fixture(scope="module")
def torch_boxes(scenes, torch_detector):
    """The torch detector's boxes of each scene from score 0.05, one image at a time."""
    return [torch_detector.detect([image])[0] for image in scenes]


def _above(boxes: Boxes, threshold: float) -> Boxes:
    """The boxes scoring >= `threshold`: what the detector gives at that threshold (FCOS's candidate cut,
    NMS and the 100-box cap keep every box a higher threshold keeps)."""
    keep = np.flatnonzero(boxes.scores >= threshold)
    return Boxes(boxes.xyxy[keep], boxes.scores[keep], tuple(boxes.labels[i] for i in keep))


def test_fp32_onnx_boxes_equal_the_torch_detectors(scenes, fp32_export, torch_detector, torch_boxes):
    """Same boxes, labels and order as torch's from score 0.05 (tens of boxes a frame): coordinates within
    0.01 px, scores within 1e-4 (measured: 2e-4 px and 3e-6); one image at a time and as one padded batch."""
    onnx = DefaultOnnxDetector(fp32_export, score_threshold=0.05, threads=1)
    singles = [onnx.detect([image])[0] for image in scenes]
    batch = onnx.detect(scenes[2:])  # a 621x188 and a 1242x375 frame padded into one input
    torch_batch = torch_detector.detect(scenes[2:])
    pairs = list(zip(torch_boxes, singles))
    pairs += list(zip(torch_batch, batch))
    assert sum(len(want) for want, _ in pairs) > 100
    for want, got in pairs:
        assert got.labels == want.labels
        np.testing.assert_allclose(got.xyxy, want.xyxy, rtol=0, atol=0.01)
        np.testing.assert_allclose(got.scores, want.scores, rtol=0, atol=1e-4)


@pytest.mark.parametrize("heights", [{}, {"min_height": 48, "max_height": 80}], ids=["fit-to-size", "height-range"])
def test_fp32_onnx_follows_both_resize_rules(tmp_path, heights):
    """A tiny random checkpoint of each kind (old: fit into width x height; multi-scale: a height range),
    images scaled up, down and kept: the same boxes as torch from score 0.01 (measured: 2e-4 px, 3e-7)."""
    import torch

    from dqi.detectors.default.export import export_default_detector
    from dqi.detectors.default.model import build_detector_model, save_detector_checkpoint
    from dqi.detectors.torchvision_backend import DefaultDetector

    torch.manual_seed(0)
    config = DefaultDetectorConfig(classes=("car", "van"), width=192, height=64, fpn_channels=64, head_convs=1,
                                   **heights)
    checkpoint = tmp_path / "model.pt"
    save_detector_checkpoint(checkpoint, build_detector_model(config), config)
    export_default_detector(checkpoint, tmp_path / "model.onnx")
    reference = DefaultDetector(checkpoint, score_threshold=0.01)
    onnx = DefaultOnnxDetector(tmp_path / "model.onnx", score_threshold=0.01)
    rng = np.random.default_rng(0)
    total = 0
    for shape in ((100, 300, 3), (64, 192, 3), (30, 90, 3), (150, 200, 3)):
        image = rng.integers(0, 256, shape, dtype=np.uint8)
        want, got = reference.detect([image])[0], onnx.detect([image])[0]
        assert got.labels == want.labels, shape
        np.testing.assert_allclose(got.xyxy, want.xyxy, rtol=0, atol=0.01)
        np.testing.assert_allclose(got.scores, want.scores, rtol=0, atol=1e-4)
        total += len(want)
    assert total >= 40


def _matched(reference, other, iou: float) -> tuple[int, list[float]]:
    """How many boxes of `reference` have a box of `other` with the same label at IoU >= `iou`, and the
    score differences of those pairs."""
    from dqi.detectors.metrics import box_iou

    if not len(reference) or not len(other):
        return 0, []
    overlap = box_iou(reference.xyxy, other.xyxy)
    overlap *= np.array([[a == b for b in other.labels] for a in reference.labels])
    best = overlap.argmax(axis=1)
    found = overlap[np.arange(len(reference)), best] >= iou
    return int(found.sum()), [abs(float(reference.scores[i] - other.scores[best[i]])) for i in np.flatnonzero(found)]


def test_the_committed_int8_export_finds_nearly_the_same_boxes(scenes, torch_boxes):
    """`default-fast` against `default` at its own threshold (0.5): >= 90 % of either's boxes have a box of
    the other with the same label at IoU >= 0.9, scores of those within 0.05 (measured: 26 of 27 / 26 of
    26 boxes, scores within 0.023)."""
    fast = create_detector("default-fast")
    assert fast.spec == "default-fast" and fast.score_threshold == 0.5
    total = {"torch": 0, "int8": 0}
    found = {"torch": 0, "int8": 0}
    differences = []
    for image, reference in zip(scenes, torch_boxes):
        want, got = _above(reference, 0.5), fast.detect([image])[0]
        for name, (a, b) in {"torch": (want, got), "int8": (got, want)}.items():
            count, diffs = _matched(a, b, 0.9)
            total[name] += len(a)
            found[name] += count
            differences += diffs
    assert total["torch"] >= 20
    assert found["torch"] >= 0.9 * total["torch"] and found["int8"] >= 0.9 * total["int8"], (found, total)
    assert max(differences) <= 0.05


def test_exports_carry_their_config_and_checkpoint_sha256(fp32_export):
    """Metadata read back: the checkpoint's config and its sha256, for the fp32 export and the committed int8."""
    from dqi._util.files import file_sha256 as sha256

    checkpoint = read_detector_checkpoint(DEFAULT_WEIGHTS)
    config = DefaultDetectorConfig.from_dict(checkpoint["config"])
    for path, quantized in ((fp32_export, ""), (DEFAULT_ONNX, "int8-static-qdq")):
        detector = DefaultOnnxDetector(path)
        assert detector.config == config
        assert detector.metadata["dqi.source_sha256"] == sha256(DEFAULT_WEIGHTS)  # int8: made from today's .pt
        assert detector.metadata["dqi.source"] == DEFAULT_WEIGHTS.name
        assert detector.metadata["dqi.quantized"] == quantized
    assert DEFAULT_ONNX.stat().st_size < 30e6


def test_int8_export_of_ones_own_checkpoint(tmp_path):
    """A tiny random checkpoint, quantised with two calibration frames: QDQ nodes, its config and sha256
    in the metadata, and `default:<file.onnx>` runs it at the checkpoint's settings."""
    import onnx

    from dqi._util.files import file_sha256 as sha256
    from dqi.detectors.default.export import export_default_detector
    from dqi.detectors.default.model import build_detector_model, save_detector_checkpoint

    config = DefaultDetectorConfig(classes=("car", "van"), width=192, height=64, fpn_channels=32, head_convs=1,
                                   score_threshold=0.2)
    checkpoint = tmp_path / "model.pt"
    save_detector_checkpoint(checkpoint, build_detector_model(config), config)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (64, 192, 3), dtype=np.uint8) for _ in range(2)]
    out = tmp_path / "mine.int8.onnx"
    with pytest.raises(ConfigError, match="calibration"):
        export_default_detector(checkpoint, out, quantize="int8")
    with pytest.raises(ConfigError, match="quantize"):
        export_default_detector(checkpoint, out, quantize="fp16")
    export_default_detector(checkpoint, out, quantize="int8", calibration=frames)
    ops = {node.op_type for node in onnx.load(str(out)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    detector = create_detector(f"default:{out}")
    assert isinstance(detector, DefaultOnnxDetector) and detector.spec == f"default:{out}"
    assert detector.config == config and detector.score_threshold == 0.2
    assert detector.metadata["dqi.source_sha256"] == sha256(checkpoint)
    boxes = detector.detect(frames)
    assert len(boxes) == 2 and all(set(b.labels) <= {"car", "van"} for b in boxes)


def test_a_bad_or_foreign_onnx_file_is_one_data_error_naming_it(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a protobuf at all" * 10)
    foreign = tmp_path / "yolo.onnx"  # a valid ONNX graph without the dqi metadata
    graph = helper.make_graph([helper.make_node("Identity", ["image"], ["out"])], "g",
                              [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 32, 32])],
                              [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 3, 32, 32])])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(foreign))
    config_only = tmp_path / "broken_config.onnx"
    model = onnx.load(str(foreign))
    model.metadata_props.add(key="dqi.format", value="dqi-default-detector-onnx")
    model.metadata_props.add(key="dqi.config", value="{not json")
    onnx.save(model, str(config_only))
    for path, message in ((garbage, "cannot load ONNX model"), (foreign, "not an ONNX export of the default"),
                          (config_only, "dqi.config"), (tmp_path / "missing.onnx", "not found")):
        with pytest.raises(DataError, match=message) as caught:
            create_detector(f"default:{path}")
        assert caught.value.path == str(path) and str(path) in str(caught.value)


def test_spec_names():
    """`default` stays the torch detector (its threshold is the checkpoint's 0.5, as default-fast's); a near
    miss of `default-fast` is suggested."""
    from dqi.detectors import runs_on_onnxruntime
    from dqi.detectors.torchvision_backend import DefaultDetector

    default = create_detector("default")
    assert isinstance(default, DefaultDetector) and default.score_threshold == 0.5
    assert [runs_on_onnxruntime(spec) for spec in ("default", "default:model.pt", "default-fast", "default:x.onnx",
                                                   "onnx:yolo.onnx", "torchvision:fcos_resnet50_fpn")] \
        == [False, False, True, True, True, False]
    with pytest.raises(ConfigError, match="did you mean default-fast"):
        create_detector("default-fats")


def test_dqi_detect_with_default_fast_needs_no_torch(tmp_path):
    """`dqi detect --detector default-fast` in a process where importing torch or torchvision fails."""
    from dqi.synth import generate

    generate(tmp_path / "world", 2, 3, size=(621, 188), workers=1)
    out = tmp_path / "detections.json"
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('torch', 'torchvision'):\n"
        "            raise ImportError('torch is blocked here: ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "from dqi.cli import main\n"
        f"code = main(['detect', '--dataset', 'kitti:{tmp_path / 'world'}', '--detector', 'default-fast',"
        f" '--out', '{out}'])\n"
        "assert 'torch' not in sys.modules\n"
        "sys.exit(code)\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    results = json.loads(out.read_text())
    assert results and {"image_id", "bbox", "score", "category_id"} <= set(results[0])
