"""The default detector's pooled insides (`dqi.detectors.insides`): each pooling against small arrays worked
out by hand, the extra outputs of `insides_graph` on a toy graph, and `DefaultOnnxDetector.detect_insides`
on the committed default-fast export (boxes byte-identical to `detect`, families of the documented lengths)."""

from __future__ import annotations

import numpy as np
import pytest

from dqi.detectors.insides import (
    FAMILIES,
    LAYERS,
    aggregate_boxes,
    family_lengths,
    head_statistics,
    insides_graph,
    pool_boxes,
    pool_global,
    pool_regions,
    read_layer,
    region_edges,
    valid_cells,
)
from dqi.errors import DataError

# the committed detector: ResNet-18 C3-C5 and a 128-channel FPN; at the 3 x 3 grid (family_lengths' docstring)
CHANNELS = {"C3": 128, "C4": 256, "C5": 512, "P3": 128, "P4": 128, "P5": 128, "P6": 128, "P7": 128}
LENGTHS = {"head": 71, "backbone_global": 2688, "backbone_regions": 8064, "backbone_boxes": 1792,
           "fpn_global": 1920, "fpn_regions": 3456, "fpn_boxes": 768}


def test_pool_global_is_mean_then_max_then_std_per_channel():
    fmap = np.array([[[1, 2], [3, 6]], [[-1, -1], [-1, -1]]], np.float32)  # (2, 2, 2)
    # channel 0: mean 3, max 6, std sqrt(((1-3)^2 + (2-3)^2 + 0 + (6-3)^2) / 4) = sqrt(14 / 4)
    np.testing.assert_allclose(pool_global(fmap), [3, -1, 6, -1, np.sqrt(3.5), 0])


def test_region_edges_and_pool_regions_by_hand():
    np.testing.assert_array_equal(region_edges(5, 3), [0, 1, 3, 5])
    np.testing.assert_array_equal(region_edges(4, 2), [0, 2, 4])
    with pytest.raises(ValueError, match="2 cells"):
        region_edges(2, 3)
    fmap = np.arange(24, dtype=np.float32).reshape(2, 3, 4)  # channel 1 is channel 0 + 12
    # a 3 x 2 grid: rows [0], [1], [2]; columns [0, 1], [2, 3]; region-major, then channel
    expected = []
    for row in range(3):
        for left in (0, 2):
            value = 4 * row + left + 0.5  # the mean of two neighbours in a row of channel 0
            expected += [value, value + 12]
    np.testing.assert_allclose(pool_regions(fmap, (3, 2)), expected)


def test_pool_boxes_reads_the_cells_whose_locations_the_box_holds():
    fmap = np.arange(12, dtype=np.float32).reshape(1, 3, 4)  # cell (i, j) sits at (8 j, 8 i)
    boxes = np.array([[4, 0, 17, 9],      # columns at x 8, 16 and rows at y 0, 8: cells (0..1, 1..2)
                      [9, 2, 12, 5],      # no location inside: the cell nearest its centre (10.5, 3.5) -> (0, 1)
                      [0, 0, 24, 16],     # every cell, edges included
                      [30, 20, 40, 30]])  # past the map: the last cell
    pooled = pool_boxes(fmap, boxes, (8, 8))
    np.testing.assert_allclose(pooled[:, 0], [np.mean([1, 2, 5, 6]), 1, np.mean(np.arange(12)), 11])
    assert pool_boxes(fmap, np.zeros((0, 4)), (8, 8)).shape == (0, 1)


def test_aggregate_boxes_mean_and_std_over_boxes_and_zeros_without_boxes():
    pooled = np.array([[1.0, 10.0], [3.0, 10.0]])
    np.testing.assert_allclose(aggregate_boxes(pooled), [2, 10, 1, 0])
    np.testing.assert_array_equal(aggregate_boxes(np.zeros((0, 3))), np.zeros(6))


def test_head_statistics_by_hand():
    # level 0 (3 x 3), centre-ness logit 0 (sigmoid 0.5): the best class scores sqrt(1 * 0.5) at (2, 0),
    # sqrt(0.5 * 0.5) at (0, 1), sqrt(0.02 * 0.5) = 0.1 at (1, 1), about 0 elsewhere
    logits0 = np.full((2, 3, 3), -50.0)
    logits0[1, 2, 0], logits0[0, 0, 1], logits0[1, 1, 1] = 50.0, 0.0, np.log(0.02 / 0.98)
    ctr0 = np.zeros((1, 3, 3))
    logits1, ctr1 = np.full((2, 3, 3), -50.0), np.full((1, 3, 3), 50.0)  # scores about 0, centre-ness 1
    values = head_statistics([logits0, logits1], [ctr0, ctr1], (3, 3))
    assert values.shape == (7 * 2 + 2 * 2 * 9,)
    scores0 = np.zeros((3, 3))
    scores0[2, 0], scores0[0, 1], scores0[1, 1] = np.sqrt(0.5), 0.5, 0.1
    np.testing.assert_allclose(values[:7], [scores0.mean(), np.sqrt(0.5), scores0.std(), 3 / 9, 2 / 9, 0.5, 0.5],
                               atol=1e-9)
    np.testing.assert_allclose(values[7:14], [0, 0, 0, 0, 0, 1, 1], atol=1e-9)
    # one cell per region: each region's best and mean score are its one score, row-major
    np.testing.assert_allclose(values[14:23], scores0.reshape(-1), atol=1e-9)
    np.testing.assert_allclose(values[23:32], scores0.reshape(-1), atol=1e-9)
    np.testing.assert_allclose(values[32:], 0, atol=1e-9)


def test_valid_cells_crop_the_padding():
    # 621x188 runs at 932x282, padded to 960x288: P3 (36 x 120) at stride 8 covers 36 rows and 117 columns
    assert valid_cells((36, 120), (288, 960), (282, 932)) == (36, 117, 8, 8)
    # P7 (3 x 8): torchvision's strides padded // grid (96, 120); every row holds image
    assert valid_cells((3, 8), (288, 960), (282, 932)) == (3, 8, 96, 120)
    np.testing.assert_allclose(read_layer(np.array([0, 10, 255], np.uint8), 0.5, 10), [-5, 0, 122.5])


def test_family_lengths_of_the_committed_detector():
    assert family_lengths(CHANNELS) == LENGTHS and set(LENGTHS) == set(FAMILIES)


def _toy_graph(names):
    """An fp32 graph whose tensors `names` are Identity copies of its input x (1, 2, 2, 2)."""
    import onnx
    from onnx import TensorProto, helper

    nodes = [helper.make_node("Identity", ["x"], [name]) for name in names]
    nodes.append(helper.make_node("Relu", ["x"], ["y"]))
    graph = helper.make_graph(nodes, "toy", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 2, 2])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 2, 2])])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=onnx.IR_VERSION)


def test_insides_graph_exposes_the_layers_of_an_fp32_graph():
    import onnxruntime as ort

    model, reads = insides_graph(_toy_graph(LAYERS.values()))
    assert reads == {layer: (tensor, None, None) for layer, tensor in LAYERS.items()}
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    x = np.arange(8, dtype=np.float32).reshape(1, 2, 2, 2) - 4
    outputs = session.run(["y", *(read[0] for read in reads.values())], {"x": x})
    np.testing.assert_array_equal(outputs[0], np.maximum(x, 0))  # the graph's own output is unchanged
    for output in outputs[1:]:
        np.testing.assert_array_equal(output, x)


def test_insides_graph_refuses_a_graph_of_another_network():
    with pytest.raises(DataError, match="C5"):
        insides_graph(_toy_graph([tensor for layer, tensor in LAYERS.items() if layer != "C5"]))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Two 621x188 frames of seed 7 (a seed no detector trained on) and a black one (no box >= 0.4)."""
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    images = load_scenes(generate_scenes(tmp_path_factory.mktemp("scenes"), 2, 7, (621, 188)))[0]
    return [*images, np.zeros((188, 621, 3), np.uint8)]


@pytest.fixture(scope="module")
def detector():
    from dqi.detectors.default.runtime import DEFAULT_ONNX, DefaultOnnxDetector

    return DefaultOnnxDetector(DEFAULT_ONNX, score_threshold=0.05, threads=1)


def test_default_fast_boxes_unchanged_with_insides(scenes, detector):
    plain = detector.detect(scenes)
    paired = detector.detect_insides(scenes, box_score=0.4)
    assert sum(len(b) for b in plain[:2]) > 10 and plain[2].scores.max(initial=0) < 0.4
    for boxes, (same, values) in zip(plain, paired):
        assert boxes.xyxy.tobytes() == same.xyxy.tobytes() and boxes.scores.tobytes() == same.scores.tobytes()
        assert boxes.labels == same.labels
        assert {family: vector.shape for family, vector in values.items()} == \
            {family: (length,) for family, length in LENGTHS.items()}
        assert all(np.isfinite(vector).all() for vector in values.values())
        # C3-C5 are ReLU outputs: every channel's mean, max and std >= 0, some > 0
        assert (values["backbone_global"] >= 0).all() and values["backbone_global"].max() > 0
    # nothing to pool under in the black frame: its box families are zeros, the others are not
    black = paired[2][1]
    assert not black["backbone_boxes"].any() and not black["fpn_boxes"].any() and black["fpn_global"].any()
    assert paired[0][1]["fpn_boxes"].any()


def test_default_fast_insides_of_an_image_do_not_depend_on_its_batch(scenes, detector):
    together = detector.detect_insides(scenes[:2], box_score=0.4)
    alone = detector.detect_insides(scenes[1:2], box_score=0.4)[0]
    for family, vector in alone[1].items():
        np.testing.assert_allclose(together[1][1][family], vector, rtol=1e-6, atol=1e-9)
    # pooling under no box (none scores 0.999) changes the box families only
    strict = detector.detect_insides(scenes[1:2], box_score=0.999)[0][1]
    assert not strict["fpn_boxes"].any() and not strict["backbone_boxes"].any()
    for family in ("head", "backbone_global", "backbone_regions", "fpn_global", "fpn_regions"):
        np.testing.assert_array_equal(strict[family], alone[1][family])
