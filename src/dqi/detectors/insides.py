"""The default detector's insides, pooled per frame: backbone and FPN activations and the head's score maps.

Monitors that read a detector's activations rather than its final boxes (Rahman, Dayoub and Sünderhauf,
WACV workshops 2021; Yatbaz et al., arXiv 2403.01172) pool chosen layers into a fixed-length vector per
frame. Here, from the same ONNX pass as the boxes (`DefaultOnnxDetector.detect_insides`):

- `LAYERS`: backbone C3-C5 (the last ReLU of ResNet layers 2-4) and FPN P3-P7, exposed as extra outputs of
  the export's graph (`insides_graph`; for the int8 export the uint8 tensors its QuantizeLinear nodes
  already produce, dequantised here, so the network runs as it does without them);
- pooled three ways: over the whole map (`pool_global`: mean, max, std per channel), per cell of a grid of
  image regions (`pool_regions`: mean per channel) and under each detected box (`pool_boxes`: mean per
  channel of the cells whose locations the box holds, then mean and std over the frame's boxes);
- `head_statistics`: the head's own per-level score maps (FCOS's sqrt(sigmoid(class) * sigmoid(centre-ness)),
  best class per location) summarised globally and per region of P3 and P4.

Maps are (C, h, w) float32 cropped to the locations the image covers (the batch's padding left out);
boxes are xyxy in the network's pixels; cell (i, j) of a map of stride s sits at (j * s, i * s), where
FCOS places its anchor (`runtime.decode_candidates`). Torch-free, numpy and onnx only.

The Darknet backend's insides (`DarknetDetector.detect_insides`, `DARKNET_FAMILIES`) use the same pooling on
the layers it taps, YOLO's cells centred at ((j + 0.5) * s, (i + 0.5) * s) (`crop_to_image`,
`darknet_pool_families`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dqi.errors import DataError

__all__ = ["BACKBONE", "DARKNET_FAMILIES", "FAMILIES", "FPN", "LAYERS", "aggregate_boxes", "crop_to_image",
           "darknet_family_lengths", "darknet_pool_families", "family_lengths", "head_statistics", "insides_graph",
           "pool_boxes", "pool_families", "pool_global", "pool_regions", "read_layer", "region_edges",
           "score_map_statistics", "valid_cells"]

# name -> the float tensor of torchvision's FCOS ResNet + FPN that `dqi.detectors.default.export` writes
LAYERS = {
    "C3": "/backbone/body/layer2/layer2.1/relu_1/Relu_output_0",
    "C4": "/backbone/body/layer3/layer3.1/relu_1/Relu_output_0",
    "C5": "/backbone/body/layer4/layer4.1/relu_1/Relu_output_0",
    "P3": "/backbone/fpn/layer_blocks.0/layer_blocks.0.0/Conv_output_0",
    "P4": "/backbone/fpn/layer_blocks.1/layer_blocks.1.0/Conv_output_0",
    "P5": "/backbone/fpn/layer_blocks.2/layer_blocks.2.0/Conv_output_0",
    "P6": "/backbone/fpn/extra_blocks/p6/Conv_output_0",
    "P7": "/backbone/fpn/extra_blocks/p7/Conv_output_0",
}
BACKBONE = ("C3", "C4", "C5")
FPN = ("P3", "P4", "P5", "P6", "P7")
REGION_LAYERS = ("C3", "C4", "C5", "P3", "P4", "P5")  # P6, P7 have too few cells for a grid
BOX_LAYERS = ("C3", "C4", "C5", "P3", "P4", "P5")
# what `DefaultOnnxDetector.detect_insides` returns per image, family -> how it is made
FAMILIES = {
    "head": "the head's score maps: per level mean, max, std, share >= 0.05 and >= 0.3 of the best class's "
            "score, mean and max centre-ness; per region of P3 and P4 the best and the mean score",
    "backbone_global": "C3-C5 pooled over the map: mean, max, std per channel",
    "backbone_regions": "C3-C5 pooled per region: mean per channel per cell",
    "backbone_boxes": "C3-C5 pooled under each box: mean and std over the boxes of each channel's mean",
    "fpn_global": "P3-P7 pooled over the map: mean, max, std per channel",
    "fpn_regions": "P3-P5 pooled per region: mean per channel per cell",
    "fpn_boxes": "P3-P5 pooled under each box: mean and std over the boxes of each channel's mean",
}
HEAD_SCORES = (0.05, 0.3)
HEAD_LEVEL_STATISTICS = 7  # mean, max, std, a share per HEAD_SCORES, centre-ness mean and max
HEAD_REGION_LEVELS = 2  # P3, P4
# what `DarknetDetector.detect_insides` returns per image, family -> how it is made
DARKNET_FAMILIES = {
    "head": "the [yolo] layers' score maps (objectness x best class probability, the best of a cell's anchors): "
            "per level mean, max, std, share >= 0.05 and >= 0.3, mean and max objectness (the best of a cell's "
            "anchors); per region of the first two levels the best and the mean score",
    "neck_global": "the tapped layers pooled over the map: mean, max, std per channel",
    "neck_regions": "the tapped layers pooled per region: mean per channel per cell",
    "neck_boxes": "the tapped layers pooled under each box: mean and std over the boxes of each channel's mean",
}


def family_lengths(channels: dict[str, int], grid: tuple[int, int] = (3, 3), levels: int = 5) -> dict[str, int]:
    """family -> the length of its vector, for a network whose `LAYERS` have `channels` (layer -> C).

    The committed default detector (ResNet-18, a 128-channel FPN) at the 3 x 3 grid: head 71, backbone_global
    2688, backbone_regions 8064, backbone_boxes 1792, fpn_global 1920, fpn_regions 3456, fpn_boxes 768.
    """
    cells = grid[0] * grid[1]

    def total(names) -> int:
        return sum(channels[name] for name in names)

    return {
        "head": HEAD_LEVEL_STATISTICS * levels + 2 * HEAD_REGION_LEVELS * cells,
        "backbone_global": 3 * total(BACKBONE),
        "backbone_regions": cells * total(n for n in BACKBONE if n in REGION_LAYERS),
        "backbone_boxes": 2 * total(n for n in BACKBONE if n in BOX_LAYERS),
        "fpn_global": 3 * total(FPN),
        "fpn_regions": cells * total(n for n in FPN if n in REGION_LAYERS),
        "fpn_boxes": 2 * total(n for n in FPN if n in BOX_LAYERS),
    }


def insides_graph(model) -> tuple[object, dict[str, tuple[str, float | None, int | None]]]:
    """The export's graph with `LAYERS` as extra outputs, and how to read each.

    Args:
        model: an `onnx.ModelProto` of `dqi.detectors.default.export` (fp32 or int8 QDQ); changed in place.
    Returns:
        (model, layer -> (output name, scale, zero point)): for an int8 graph the output is the uint8
        tensor of the layer's QuantizeLinear node (value = (q - zero point) * scale); for an fp32 graph the
        float tensor itself (scale and zero point None).
    Raises:
        DataError: a layer's tensor is not in the graph (not an export of the default detector's network).
    """
    import onnx
    from onnx import numpy_helper

    initializers = {tensor.name: tensor for tensor in model.graph.initializer}
    produced = {name for node in model.graph.node for name in node.output}
    quantizers = {node.input[0]: node for node in model.graph.node if node.op_type == "QuantizeLinear"}
    existing = {output.name for output in model.graph.output}
    reads = {}
    for layer, tensor in LAYERS.items():
        if tensor in quantizers:
            node = quantizers[tensor]
            scale = float(numpy_helper.to_array(initializers[node.input[1]]))
            zero = int(numpy_helper.to_array(initializers[node.input[2]])) if len(node.input) > 2 else 0
            reads[layer] = (node.output[0], scale, zero)
        elif tensor in produced:
            reads[layer] = (tensor, None, None)
        else:
            raise DataError(f"the ONNX graph has no tensor {tensor!r} ({layer}): not an export of the default "
                            "detector's ResNet + FPN network")
        if reads[layer][0] not in existing:
            model.graph.output.append(onnx.ValueInfoProto(name=reads[layer][0]))
    return model, reads


def read_layer(array: np.ndarray, scale: float | None, zero: int | None) -> np.ndarray:
    """An extra output of `insides_graph` as float32 values."""
    if scale is None:
        return np.asarray(array, np.float32)
    return (array.astype(np.float32) - np.float32(zero)) * np.float32(scale)


def valid_cells(grid: tuple[int, int], padded: tuple[int, int], size: tuple[int, int]) -> tuple[int, int, int, int]:
    """(rows, cols, stride_y, stride_x) of a (grid_h, grid_w) map the image covers.

    padded: the batch's (H, W); size: the image's (h, w) at the network. Strides as FCOS's anchors take
    them (padded // grid); a cell counts when its top-left corner is inside the image.
    """
    stride_y, stride_x = max(padded[0] // grid[0], 1), max(padded[1] // grid[1], 1)
    rows = min(grid[0], max(-(-size[0] // stride_y), 1))
    cols = min(grid[1], max(-(-size[1] // stride_x), 1))
    return rows, cols, stride_y, stride_x


def pool_global(fmap: np.ndarray) -> np.ndarray:
    """(C, h, w) -> (3 C,): each channel's mean, then max, then (population) std over the map."""
    flat = fmap.reshape(fmap.shape[0], -1).astype(np.float64)
    return np.concatenate([flat.mean(1), flat.max(1), flat.std(1)])


def region_edges(n: int, parts: int) -> np.ndarray:
    """(parts + 1,) integer edges splitting n cells into `parts` runs as equal as may be, none empty."""
    if n < parts:
        raise ValueError(f"a map of {n} cells cannot be split into {parts} regions")
    return np.floor(np.arange(parts + 1) * n / parts).astype(np.int64)


def pool_regions(fmap: np.ndarray, grid: tuple[int, int] = (3, 3)) -> np.ndarray:
    """(C, h, w) -> (rows * cols * C,): each channel's mean over each cell of a rows x cols grid of the map,
    ordered region-major (row, then column), then channel."""
    rows, cols = region_edges(fmap.shape[1], grid[0]), region_edges(fmap.shape[2], grid[1])
    out = [fmap[:, rows[r]:rows[r + 1], cols[c]:cols[c + 1]].astype(np.float64).mean(axis=(1, 2))
           for r in range(grid[0]) for c in range(grid[1])]
    return np.concatenate(out)


def pool_boxes(fmap: np.ndarray, xyxy: np.ndarray, stride: tuple[int, int], offset: float = 0.0) -> np.ndarray:
    """(C, h, w) and boxes (N, 4) xyxy in network pixels -> (N, C): each channel's mean under each box.

    `stride`: (stride_y, stride_x) in pixels. A box holds cell (i, j) when the cell's location
    ((j + offset) * stride_x, (i + offset) * stride_y) is inside it (edges included): offset 0 is FCOS's
    anchor, 0.5 a YOLO cell's centre. Along an axis where it holds none (a box thinner than a cell) it reads
    the one cell nearest its centre.
    """
    channels, height, width = fmap.shape
    boxes = np.asarray(xyxy, np.float64).reshape(-1, 4)
    out = np.zeros((len(boxes), channels), np.float64)
    at_x = (np.arange(width, dtype=np.float64) + offset) * stride[1]
    at_y = (np.arange(height, dtype=np.float64) + offset) * stride[0]
    for index, (x1, y1, x2, y2) in enumerate(boxes):
        cols = np.flatnonzero((at_x >= x1) & (at_x <= x2))
        rows = np.flatnonzero((at_y >= y1) & (at_y <= y2))
        if len(cols) == 0:
            cols = np.array([min(max(int(np.floor((x1 + x2) / 2 / stride[1] - offset + 0.5)), 0), width - 1)])
        if len(rows) == 0:
            rows = np.array([min(max(int(np.floor((y1 + y2) / 2 / stride[0] - offset + 0.5)), 0), height - 1)])
        out[index] = fmap[:, rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].astype(np.float64).mean(axis=(1, 2))
    return out


def aggregate_boxes(pooled: np.ndarray) -> np.ndarray:
    """(N, C) per-box means -> (2 C,): their mean over the boxes, then their std; zeros without boxes."""
    if len(pooled) == 0:
        return np.zeros(2 * pooled.shape[1])
    return np.concatenate([pooled.mean(0), pooled.std(0)])


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x.astype(np.float64)))


def score_map_statistics(scores: Sequence[np.ndarray], second: Sequence[np.ndarray],
                         grid: tuple[int, int] = (3, 3)) -> np.ndarray:
    """Per-frame statistics of a head's per-level score maps, shared by FCOS's and YOLO's heads.

    Args:
        scores: per level, the best class's score per location (h, w) in [0, 1]; second: per level, the
            map whose mean and max follow (h, w): FCOS's centre-ness, YOLO's objectness. Both cropped to the
            image's cells; the first HEAD_REGION_LEVELS levels also get the per-region figures.
    Returns:
        (7 * levels + 2 * min(levels, 2) * rows * cols,): per level the mean, max and std of the score, the
        shares of locations scoring >= each of HEAD_SCORES, the mean and max of `second`; then for the first
        two levels each region's best score and mean score (region-major, row then column).
    """
    values = []
    for score, other in zip(scores, second):
        values += [score.mean(), score.max(), score.std(), *((score >= t).mean() for t in HEAD_SCORES),
                   other.mean(), other.max()]
    for score in scores[:HEAD_REGION_LEVELS]:
        rows, cols = region_edges(score.shape[0], grid[0]), region_edges(score.shape[1], grid[1])
        cells = [score[rows[r]:rows[r + 1], cols[c]:cols[c + 1]] for r in range(grid[0]) for c in range(grid[1])]
        values += [cell.max() for cell in cells] + [cell.mean() for cell in cells]
    return np.asarray(values, np.float64)


def head_statistics(logits: Sequence[np.ndarray], ctrness: Sequence[np.ndarray],
                    grid: tuple[int, int] = (3, 3)) -> np.ndarray:
    """Per-frame statistics of FCOS's score maps (`score_map_statistics`).

    Args:
        logits: per level, class logits (C, h, w); ctrness: per level, centre-ness logits (1, h, w); both
            cropped to the image's cells. The first two levels (P3, P4) also get the per-region figures.
    Returns:
        (7 * levels + 2 * 2 * rows * cols,): per level the mean, max and std of the best class's score,
        the shares of locations scoring >= each of HEAD_SCORES, the mean and max centre-ness; then for P3
        and P4 each region's best score and mean score.
    """
    scores, centres = [], []
    for level_logits, level_ctr in zip(logits, ctrness):
        centre = _sigmoid(level_ctr[0])
        scores.append(np.sqrt(_sigmoid(level_logits).max(0) * centre))  # the best class: sqrt is monotone
        centres.append(centre)
    return score_map_statistics(scores, centres, grid)


def pool_families(maps: dict[str, np.ndarray], strides: dict[str, tuple[int, int]], logits: Sequence[np.ndarray],
                  ctrness: Sequence[np.ndarray], xyxy: np.ndarray, grid: tuple[int, int] = (3, 3)) \
        -> dict[str, np.ndarray]:
    """One image's `FAMILIES`, each a 1-D float64 vector (`family_lengths`).

    Args:
        maps: layer of `LAYERS` -> (C, h, w) float32, cropped to the image's cells; strides: layer ->
            (stride_y, stride_x) pixels; logits, ctrness: the head's per-level maps (`head_statistics`);
        xyxy: (N, 4) the boxes to pool under, network pixels (N may be 0: the box families are zeros).
    """
    def family(names, pool) -> np.ndarray:
        return np.concatenate([pool(maps[name]) for name in names])

    def boxes(fmap_name: str) -> np.ndarray:
        return aggregate_boxes(pool_boxes(maps[fmap_name], xyxy, strides[fmap_name]))

    return {
        "head": head_statistics(logits, ctrness, grid),
        "backbone_global": family(BACKBONE, pool_global),
        "backbone_regions": family([n for n in BACKBONE if n in REGION_LAYERS], lambda m: pool_regions(m, grid)),
        "backbone_boxes": np.concatenate([boxes(n) for n in BACKBONE if n in BOX_LAYERS]),
        "fpn_global": family(FPN, pool_global),
        "fpn_regions": family([n for n in FPN if n in REGION_LAYERS], lambda m: pool_regions(m, grid)),
        "fpn_boxes": np.concatenate([boxes(n) for n in FPN if n in BOX_LAYERS]),
    }


def darknet_family_lengths(channels: Sequence[int], levels: int, grid: tuple[int, int] = (3, 3)) -> dict[str, int]:
    """`DARKNET_FAMILIES` -> the length of its vector, for tapped layers of `channels` and `levels` [yolo] layers.

    COCO YOLOv4-tiny with its default taps (layers 28 and 35, 512 and 256 channels; 2 levels) at the 3 x 3
    grid: head 50, neck_global 2304, neck_regions 6912, neck_boxes 1536.
    """
    cells, total = grid[0] * grid[1], sum(channels)
    return {"head": HEAD_LEVEL_STATISTICS * levels + 2 * min(levels, HEAD_REGION_LEVELS) * cells,
            "neck_global": 3 * total, "neck_regions": cells * total, "neck_boxes": 2 * total}


def crop_to_image(fmap: np.ndarray, region: tuple[float, float, float, float], network: tuple[int, int],
                  least: tuple[int, int] = (1, 1)) -> tuple[np.ndarray, tuple[int, int], tuple[float, float]]:
    """The cells of a YOLO map (..., h, w) whose centres lie in the image, and where the crop starts.

    Args:
        region: (x1, y1, x2, y2) network pixels the image covers (a letterbox's picture; all of it after a plain
            resize); network: the network's (H, W); least: (rows, cols) the crop keeps at the least, widened
            around the covered cells (as evenly as the map allows) where the image covers fewer.
    Returns:
        (the crop (..., rows, cols), (first row, first column), (stride_y, stride_x) = network / map pixels).
        Cell (i, j) of the map is centred at ((j + 0.5) * stride_x, (i + 0.5) * stride_y).
    """
    height, width = fmap.shape[-2:]
    stride = (network[0] / height, network[1] / width)
    spans = []
    for cells, step, low, high, keep in ((height, stride[0], region[1], region[3], least[0]),
                                         (width, stride[1], region[0], region[2], least[1])):
        # centre (k + 0.5) * step in [low, high): k from ceil(low / step - 0.5) to before ceil(high / step - 0.5)
        first = min(max(int(np.ceil(low / step - 0.5)), 0), cells)
        last = min(max(int(np.ceil(high / step - 0.5)), first), cells)
        if last - first < keep:
            if keep > cells:
                raise ValueError(f"a map of {cells} cells cannot keep {keep}")
            first = min(max(first - (keep - (last - first)) // 2, 0), cells - keep)
            last = first + keep
        spans.append((first, last))
    (top, bottom), (left, right) = spans
    return fmap[..., top:bottom, left:right], (top, left), stride


def darknet_pool_families(maps: Sequence[np.ndarray], scores: Sequence[np.ndarray], objectness: Sequence[np.ndarray],
                          xyxy: np.ndarray, region: tuple[float, float, float, float], network: tuple[int, int],
                          grid: tuple[int, int] = (3, 3)) -> dict[str, np.ndarray]:
    """One image's `DARKNET_FAMILIES`, each a 1-D float64 vector (`darknet_family_lengths`).

    Args:
        maps: per tapped layer (C, h, w), the whole map; scores, objectness: per [yolo] layer (h, w), per cell
            the best over its anchors of objectness x best class probability, and of objectness;
        xyxy: (N, 4) boxes to pool under, network pixels (N may be 0: neck_boxes is zeros);
        region, network: as `crop_to_image`, which crops every map to the image's cells.
    """
    crops = [crop_to_image(fmap, region, network, grid) for fmap in maps]
    xyxy = np.asarray(xyxy, np.float64).reshape(-1, 4)
    boxes = []
    for fmap, (top, left), stride in crops:
        shift = np.array([left * stride[1], top * stride[0]] * 2)  # network pixels -> the crop's
        boxes.append(aggregate_boxes(pool_boxes(fmap, xyxy - shift, stride, offset=0.5)))
    head_scores, head_objectness = [], []
    for level, (score, obj) in enumerate(zip(scores, objectness)):
        least = grid if level < HEAD_REGION_LEVELS else (1, 1)
        both = crop_to_image(np.stack([score, obj]).astype(np.float64), region, network, least)[0]  # one crop
        head_scores.append(both[0])
        head_objectness.append(both[1])
    return {
        "head": score_map_statistics(head_scores, head_objectness, grid),
        "neck_global": np.concatenate([pool_global(fmap) for fmap, _, _ in crops]),
        "neck_regions": np.concatenate([pool_regions(fmap, grid) for fmap, _, _ in crops]),
        "neck_boxes": np.concatenate(boxes),
    }
