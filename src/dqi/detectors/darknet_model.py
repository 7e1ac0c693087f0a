"""A Darknet network in PyTorch, built from a parsed cfg (`darknet_cfg.Network`), and its `.weights` loader.

Layer semantics follow Darknet (AlexeyAB's fork, which trained YOLOv4):
- convolutional: conv (no bias with batch_normalize) -> batch norm (eps 1e-5 inside the square root) ->
  activation; leaky is LeakyReLU(0.1).
- route: the inputs' channels, each cut into `groups` equal parts of which part `group_id` is kept, concatenated.
- shortcut: previous output + output of layer `from`, then the activation.
- maxpool: a window of `size` with `padding` total (default size - 1), `padding // 2` of it before; padded
  cells never win (size 2 stride 1, in YOLOv3-tiny, pads one column right and one row below).
- upsample: nearest neighbour by `stride`.
- yolo: decodes its input (`YoloHead`).

`forward_taps` also returns chosen layers' outputs from the same pass (the pooled insides of
`DarknetDetector.detect_insides`); `levels` says where each [yolo] layer's rows lie among the decoded rows.

`.weights`: int32 major, minor, revision; the images seen as int64 when major * 10 + minor >= 2 (else
int32); then float32 parameters for every convolutional layer in order: biases, and with batch norm its
scales, rolling means and rolling variances (filters each), then the kernel (filters, channels / groups,
size, size). The file must hold exactly what the cfg's layers take.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from dqi.detectors.darknet_cfg import (
    LIMITS,
    ConvSpec,
    MaxPoolSpec,
    Network,
    RouteSpec,
    ShortcutSpec,
    UpsampleSpec,
    YoloSpec,
)
from dqi.errors import ConfigError, DataError

BATCH_NORM_EPS = 1e-5
# Checked on the cfg before any allocation (docs/reliability.md): YOLOv4 holds 64 M parameters and its largest
# activation at 608x608 is 64 x 608 x 608 = 23.7 M values a frame.
MAX_PARAMETERS = 500_000_000  # 2 GB of float32
MAX_ACTIVATION = 256 * 1024 * 1024  # values of one layer's output for one frame: 1 GiB of float32


def activation_module(name: str) -> nn.Module:
    return {"leaky": lambda: nn.LeakyReLU(0.1), "mish": nn.Mish, "linear": nn.Identity, "relu": nn.ReLU,
            "logistic": nn.Sigmoid, "swish": nn.SiLU}[name]()


class MaxPool(nn.Module):
    """Darknet's max pool: asymmetric padding that never wins the max."""

    def __init__(self, spec: MaxPoolSpec) -> None:
        super().__init__()
        self.size, self.stride = spec.size, spec.stride
        before = spec.padding // 2
        self.pad = (before, spec.padding - before, before, spec.padding - before)  # left right top bottom

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if any(self.pad):
            x = nn.functional.pad(x, self.pad, value=float("-inf"))
        return nn.functional.max_pool2d(x, self.size, self.stride)


class YoloHead(nn.Module):
    """Decodes a [yolo] layer's input (B, A * (5 + C), H, W) into (B, A * H * W, 5 + C) rows.

    Row: centre x, centre y, width, height in pixels of the network input, objectness, C class
    probabilities. Darknet: x = (i + sigmoid(tx) * s - (s - 1) / 2) / W (s = scale_x_y), w = anchor_w *
    exp(tw) / net_width; objectness and classes are sigmoids. Rows run anchor-major, then y, then x.
    """

    def __init__(self, spec: YoloSpec, net_width: int, net_height: int) -> None:
        super().__init__()
        self.classes = spec.classes
        self.scale_x_y = spec.scale_x_y
        self.net_width, self.net_height = net_width, net_height
        self.register_buffer("anchors", torch.tensor(spec.anchors, dtype=torch.float32).view(1, -1, 1, 1, 2),
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, _, height, width = x.shape
        anchors = self.anchors.shape[1]
        x = x.view(batch, anchors, 5 + self.classes, height, width).permute(0, 1, 3, 4, 2)  # b a h w (5+c)
        ys, xs = torch.meshgrid(torch.arange(height, device=x.device, dtype=x.dtype),
                                torch.arange(width, device=x.device, dtype=x.dtype), indexing="ij")
        offset = torch.sigmoid(x[..., :2]) * self.scale_x_y - 0.5 * (self.scale_x_y - 1.0)
        centre_x = (offset[..., 0] + xs) * (self.net_width / width)
        centre_y = (offset[..., 1] + ys) * (self.net_height / height)
        size = torch.exp(x[..., 2:4]) * self.anchors
        rows = torch.cat([centre_x[..., None], centre_y[..., None], size, torch.sigmoid(x[..., 4:])], dim=-1)
        return rows.reshape(batch, anchors * height * width, 5 + self.classes)


class Level(NamedTuple):
    """One [yolo] layer's place in `DarknetModel`'s output: rows[:, start:stop] viewed (A, height, width, 5 + C)."""

    index: int  # the [yolo] layer's cfg index
    anchors: int
    height: int
    width: int
    start: int
    stop: int


class DarknetModel(nn.Module):
    """The network of a cfg at one input size; `forward` gives the decoded rows of every [yolo] layer.

    Args:
        network: the parsed cfg.
        width, height: input size in pixels (default: the cfg's [net] size).
    Raises:
        DataError naming the cfg line of a layer whose inputs do not fit (channels, sizes, groups).
    """

    def __init__(self, network: Network, width: int | None = None, height: int | None = None) -> None:
        super().__init__()
        self.network = network
        self.width = network.net.width if width is None else int(width)
        self.height = network.net.height if height is None else int(height)
        self.layers = nn.ModuleList()
        if not (1 <= self.width <= LIMITS["width"] and 1 <= self.height <= LIMITS["height"]):
            raise DataError(f"input size {self.width}x{self.height} is outside 1..{LIMITS['width']} pixels a side",
                            network.path)
        # A dry pass first: shapes and parameter counts from the specs alone, checked before any allocation.
        self._plan(network)
        shapes: list[tuple[int, int, int]] = []  # (channels, height, width) of each layer's output
        shape = (network.net.channels, self.height, self.width)
        for index, spec in enumerate(network.layers):
            module, shape = self._build(spec, index, shape, shapes)
            self.layers.append(module)
            shapes.append(shape)
        self.shapes = tuple(shapes)
        referenced = set()
        for spec in network.layers:
            referenced.update(spec.layers if isinstance(spec, RouteSpec) else
                              (spec.source,) if isinstance(spec, ShortcutSpec) else ())
        self._keep = frozenset(referenced)
        levels, start = [], 0
        for index, spec in enumerate(network.layers):
            if isinstance(spec, YoloSpec):
                _, height, width = shapes[index]
                stop = start + len(spec.mask) * height * width
                levels.append(Level(index, len(spec.mask), height, width, start, stop))
                start = stop
        self.levels = tuple(levels)

    def head_inputs(self) -> tuple[int, ...]:
        """Per [yolo] layer, the cfg index whose output the convolution feeding it reads: the feature map the
        head sees (in every published YOLO a 1x1 conv; without a conv before the [yolo], that layer itself)."""
        taps = []
        for level in self.levels:
            feeding = level.index - 1
            tap = feeding - 1 if isinstance(self.network.layers[feeding], ConvSpec) and feeding >= 1 else feeding
            while isinstance(self.network.layers[tap], YoloSpec):  # a [yolo]'s output stays its input
                tap -= 1
            taps.append(tap)
        return tuple(taps)

    def check_taps(self, taps: Sequence[int]) -> tuple[int, ...]:
        """The cfg indices of `taps` as ints; ConfigError naming the index and the valid range otherwise."""
        count = len(self.network.layers)
        heads = [level.index for level in self.levels]
        checked = []
        for tap in taps:
            if isinstance(tap, bool) or not isinstance(tap, int | np.integer):
                raise ConfigError(f"layer {tap!r} is not a cfg layer index: give integers 0..{count - 1}")
            if not 0 <= tap < count:
                raise ConfigError(f"layer {tap} is out of range: {self.network.path.name} has layers 0..{count - 1}")
            if tap in heads:
                raise ConfigError(f"layer {tap} is a [yolo] layer, not a feature map: choose from 0..{count - 1} "
                                  f"other than the [yolo] layers {heads}")
            checked.append(int(tap))
        return tuple(checked)

    def _plan(self, network: Network) -> None:
        """DataError naming the cfg line where the parameters or one frame's activations pass their limit."""
        shapes: list[tuple[int, int, int]] = []
        shape, parameters = (network.net.channels, self.height, self.width), 0
        for index, spec in enumerate(network.layers):
            if isinstance(spec, ConvSpec):
                parameters += spec.filters * (shape[0] // max(spec.groups, 1)) * spec.size ** 2 + 2 * spec.filters
                if parameters > MAX_PARAMETERS:
                    raise self._error(spec, index, f"the cfg's layers up to here hold {parameters:,} parameters, "
                                                   f"above this reader's limit {MAX_PARAMETERS:,} (a corrupt or "
                                                   "hostile cfg?)")
            _, shape = self._build(spec, index, shape, shapes, allocate=False)
            if shape[0] * shape[1] * shape[2] > MAX_ACTIVATION:
                raise self._error(spec, index, f"its output {shape} (channels, height, width) holds "
                                               f"{shape[0] * shape[1] * shape[2]:,} values a frame, above this "
                                               f"reader's limit {MAX_ACTIVATION:,} (a smaller --input-size?)")
            shapes.append(shape)

    def _error(self, spec, index: int, message: str) -> DataError:
        return DataError(f"layer {index} ({type(spec).__name__.removesuffix('Spec').lower()}): {message}",
                         self.network.path, spec.line)

    def _build(self, spec, index: int, shape: tuple[int, int, int], shapes: list[tuple[int, int, int]],
               allocate: bool = True) -> tuple[nn.Module | None, tuple[int, int, int]]:
        channels, height, width = shape
        if isinstance(spec, ConvSpec):
            if channels % spec.groups or spec.filters % spec.groups:
                raise self._error(spec, index, f"groups={spec.groups} must divide the {channels} input channels "
                                               f"and the {spec.filters} filters")
            out_h = (height + 2 * spec.padding - spec.size) // spec.stride + 1
            out_w = (width + 2 * spec.padding - spec.size) // spec.stride + 1
            if out_h < 1 or out_w < 1:
                raise self._error(spec, index, f"a {spec.size}x{spec.size} kernel does not fit the {width}x{height} "
                                               "input (use a larger --input-size)")
            if not allocate:
                return None, (spec.filters, out_h, out_w)
            parts: list[nn.Module] = [nn.Conv2d(channels, spec.filters, spec.size, spec.stride, spec.padding,
                                                groups=spec.groups, bias=not spec.batch_normalize)]
            if spec.batch_normalize:
                parts.append(nn.BatchNorm2d(spec.filters, eps=BATCH_NORM_EPS))
            parts.append(activation_module(spec.activation))
            return nn.Sequential(*parts), (spec.filters, out_h, out_w)
        if isinstance(spec, RouteSpec):
            sizes = {shapes[i][1:] for i in spec.layers}
            if len(sizes) != 1:
                raise self._error(spec, index, f"layers {list(spec.layers)} have different sizes "
                                               f"{[shapes[i][1:] for i in spec.layers]} (height, width)")
            for i in spec.layers:
                if shapes[i][0] % spec.groups:
                    raise self._error(spec, index, f"groups={spec.groups} does not divide the {shapes[i][0]} "
                                                   f"channels of layer {i}")
            out_c = sum(shapes[i][0] // spec.groups for i in spec.layers)
            return nn.Identity(), (out_c, *sizes.pop())
        if isinstance(spec, ShortcutSpec):
            if shapes[spec.source] != shape:
                raise self._error(spec, index, f"layer {spec.source} gives {shapes[spec.source]} but the previous "
                                               f"layer gives {shape} (channels, height, width)")
            return activation_module(spec.activation), shape
        if isinstance(spec, MaxPoolSpec):
            out_h = (height + spec.padding - spec.size) // spec.stride + 1
            out_w = (width + spec.padding - spec.size) // spec.stride + 1
            if out_h < 1 or out_w < 1:
                raise self._error(spec, index, f"a {spec.size}x{spec.size} window does not fit {width}x{height}")
            return MaxPool(spec), (channels, out_h, out_w)
        if isinstance(spec, UpsampleSpec):
            return nn.Upsample(scale_factor=spec.stride, mode="nearest"), (channels, height * spec.stride,
                                                                           width * spec.stride)
        assert isinstance(spec, YoloSpec), spec
        expected = len(spec.mask) * (5 + spec.classes)
        if channels != expected:
            raise self._error(spec, index, f"gets {channels} channels, but {len(spec.mask)} anchors x (5 + "
                                           f"{spec.classes} classes) need {expected}: filters= of the layer before")
        return (YoloHead(spec, self.width, self.height) if allocate else None), shape

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, N, 5 + C) rows of all [yolo] layers (`YoloHead`), in cfg order."""
        return self.forward_taps(x, ())[0]

    def forward_taps(self, x: torch.Tensor, taps: Sequence[int]) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
        """`forward`'s rows and, from the same pass, the outputs (B, C, h, w) of the cfg layers `taps`
        (`shapes` gives each layer's (C, h, w)); ConfigError for an index out of range or a [yolo] layer."""
        wanted = frozenset(self.check_taps(taps))
        outputs: dict[int, torch.Tensor] = {}
        tapped: dict[int, torch.Tensor] = {}
        heads = []
        for index, (spec, module) in enumerate(zip(self.network.layers, self.layers)):
            if isinstance(spec, RouteSpec):
                x = torch.cat([_group(outputs[i], spec.groups, spec.group_id) for i in spec.layers], dim=1)
            elif isinstance(spec, ShortcutSpec):
                x = module(x + outputs[spec.source])
            elif isinstance(spec, YoloSpec):
                heads.append(module(x))  # the layer's output, for later layers, stays its input
            else:
                x = module(x)
            if index in self._keep:
                outputs[index] = x
            if index in wanted:
                tapped[index] = x
        return torch.cat(heads, dim=1), tapped


def _group(x: torch.Tensor, groups: int, group_id: int) -> torch.Tensor:
    if groups == 1:
        return x
    step = x.shape[1] // groups
    return x[:, group_id * step:(group_id + 1) * step]


def read_weights_file(path: str | Path) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """((major, minor, revision, seen), float32 parameters) of a Darknet `.weights` file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError("Darknet weights file not found", path) from None
    except OSError as error:
        raise DataError(f"cannot read the Darknet weights file: {error.strerror or error}", path) from None
    major, minor, revision = (int(v) for v in np.frombuffer(data[:12].ljust(12, b"\0"), "<i4", 3))
    wide = major * 10 + minor >= 2  # Darknet: `seen` became 64-bit in format 0.2
    header = 12 + (8 if wide else 4)
    if len(data) < header:
        raise DataError(f"not a Darknet weights file: {len(data)} bytes, shorter than its header", path)
    seen = int(np.frombuffer(data, "<u8" if wide else "<u4", 1, 12)[0])
    if (len(data) - header) % 4:
        raise DataError(f"not a Darknet weights file: {len(data) - header} bytes after the {header}-byte header "
                        f"(version {major}.{minor}.{revision}) is not a whole number of float32 values", path)
    return (major, minor, revision, seen), np.frombuffer(data, "<f4", offset=header)


def load_weights(model: DarknetModel, path: str | Path) -> tuple[int, int, int, int]:
    """Copy a `.weights` file into the model's convolutional layers; returns (major, minor, revision, seen).

    Raises:
        DataError naming the file when it is shorter or longer than the cfg's layers need.
    """
    path = Path(path)
    header, values = read_weights_file(path)
    finite = np.isfinite(values)
    if not finite.all():
        raise DataError(f"weights file holds {int((~finite).sum()):,} values that are NaN or infinite (of "
                        f"{values.size:,}): a corrupt file", path)
    needed = sum(_conv_size(module) for spec, module in zip(model.network.layers, model.layers)
                 if isinstance(spec, ConvSpec))
    if values.size != needed:
        where = "short" if values.size < needed else "long"
        raise DataError(f"weights file too {where} for {model.network.path.name}: it holds {values.size:,} float32 "
                        f"values, the cfg's convolutional layers take {needed:,} (another network's weights?)", path)
    offset = 0
    with torch.no_grad():
        for spec, module in zip(model.network.layers, model.layers):
            if not isinstance(spec, ConvSpec):
                continue
            conv = module[0]
            targets = [conv.bias] if conv.bias is not None else [module[1].bias]
            if spec.batch_normalize:
                norm = module[1]
                targets += [norm.weight, norm.running_mean, norm.running_var]
            targets.append(conv.weight)
            for target in targets:
                count = target.numel()
                target.copy_(torch.from_numpy(values[offset:offset + count].copy()).view_as(target))
                offset += count
    assert offset == values.size
    return header


def _conv_size(module: nn.Sequential) -> int:
    conv = module[0]
    per_filter = 4 if isinstance(module[1], nn.BatchNorm2d) else 1  # bias [+ scale, mean, variance]
    return conv.out_channels * per_filter + conv.weight.numel()
