"""Darknet `.cfg` files: parsed into typed layer records, with every error naming the file and line.

A cfg is a list of `[section]`s of `key=value` lines (`#` and `;` start comments; Darknet strips all
whitespace from a line before reading it, so `layers = -1, 61` is `layers=-1,61`). The first section
is `[net]`; each later one is a layer whose index (from 0) `[route]` and `[shortcut]` refer to. This
module knows the layers YOLOv3, YOLOv3-tiny, YOLOv4 and YOLOv4-tiny use, with Darknet's defaults
(AlexeyAB's fork, `src/parser.c`); anything else is a DataError rather than a silently wrong network.
Keys Darknet reads only for training (learning rate, jitter, iou_loss, ...) are accepted and unused.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dqi.errors import DataError

ACTIVATIONS = ("leaky", "mish", "linear", "relu", "logistic", "swish")
_ALIASES = {"network": "net", "conv": "convolutional", "max": "maxpool", "shortcut": "shortcut",
            "route": "route", "upsample": "upsample", "yolo": "yolo"}


@dataclass(frozen=True)
class Section:
    """One `[kind]` block of a cfg: its options as written and the line of each (1-based)."""

    kind: str
    line: int
    options: dict[str, str]
    option_lines: dict[str, int]


@dataclass(frozen=True)
class NetSpec:
    """`[net]`: the input size the network was trained at and how images are fitted to it."""

    width: int
    height: int
    channels: int
    letter_box: bool


@dataclass(frozen=True)
class ConvSpec:
    filters: int
    size: int
    stride: int
    padding: int  # pixels on every side: size // 2 with pad=1 (Darknet), else `padding`
    groups: int
    batch_normalize: bool
    activation: str
    line: int


@dataclass(frozen=True)
class RouteSpec:
    layers: tuple[int, ...]  # absolute layer indices
    groups: int
    group_id: int
    line: int


@dataclass(frozen=True)
class ShortcutSpec:
    source: int  # absolute layer index added to the previous layer's output
    activation: str
    line: int


@dataclass(frozen=True)
class MaxPoolSpec:
    size: int
    stride: int
    padding: int  # total padding per axis: padding // 2 before, the rest after (Darknet's offset -padding/2)
    line: int


@dataclass(frozen=True)
class UpsampleSpec:
    stride: int
    line: int


@dataclass(frozen=True)
class YoloSpec:
    mask: tuple[int, ...]
    anchors: tuple[tuple[float, float], ...]  # (w, h) in pixels of the network input, of the masked anchors
    classes: int
    scale_x_y: float
    line: int


LayerSpec = ConvSpec | RouteSpec | ShortcutSpec | MaxPoolSpec | UpsampleSpec | YoloSpec


@dataclass(frozen=True)
class Network:
    """A parsed cfg: its `[net]` section and its layers in order."""

    path: Path
    net: NetSpec
    layers: tuple[LayerSpec, ...]

    @property
    def classes(self) -> int:
        return self.heads[0].classes

    @property
    def heads(self) -> tuple[YoloSpec, ...]:
        return tuple(layer for layer in self.layers if isinstance(layer, YoloSpec))


def read_sections(path: str | Path) -> list[Section]:
    """The sections of a cfg file, as written; DataError for a line that is neither a section nor key=value."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise DataError("Darknet cfg file not found", path) from None
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"cannot read the Darknet cfg file: {error}", path) from None
    sections: list[Section] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = "".join(raw.split())
        if not line or line[0] in "#;":
            continue
        if line[0] == "[":
            if not line.endswith("]") or len(line) < 3:
                raise DataError(f"malformed section header {raw.strip()!r}", path, number)
            kind = line[1:-1].lower()
            sections.append(Section(_ALIASES.get(kind, kind), number, {}, {}))
            continue
        key, sep, value = line.partition("=")
        if not sep or not key:
            raise DataError(f"expected [section] or key=value, got {raw.strip()!r}", path, number)
        if not sections:
            raise DataError(f"option {key!r} before the first [section]", path, number)
        sections[-1].options[key] = value
        sections[-1].option_lines[key] = number
    if not sections:
        raise DataError("empty Darknet cfg file (no [net] section)", path)
    return sections


# Sizes read from a cfg are checked against these before anything is allocated (docs/reliability.md). The
# largest published YOLOv3/v4 cfgs use 2048 filters, 7x7 kernels, 1024-pixel inputs and 80 classes.
LIMITS = {"width": 8192, "height": 8192, "channels": 64, "filters": 16384, "size": 63, "stride": 64,
          "groups": 16384, "padding": 63, "classes": 100_000, "num": 1000}


class _Reader:
    """Typed access to one section's options, errors naming the option's line."""

    def __init__(self, path: Path, section: Section) -> None:
        self.path, self.section = path, section

    def error(self, message: str, key: str | None = None) -> DataError:
        line = self.section.option_lines.get(key, self.section.line) if key else self.section.line
        return DataError(f"[{self.section.kind}] {message}", self.path, line)

    def int(self, key: str, default: int | None = None, *, minimum: int | None = None) -> int:
        text = self.section.options.get(key)
        if text is None:
            if default is None:
                raise self.error(f"needs {key}=")
            return default
        try:
            value = int(text)
        except ValueError:
            raise self.error(f"{key} is not an integer: {text!r}", key) from None
        if minimum is not None and value < minimum:
            raise self.error(f"{key} must be at least {minimum}, got {value}", key)
        if key in LIMITS and value > LIMITS[key]:
            raise self.error(f"{key}={value} is above this reader's limit {LIMITS[key]} (a corrupt or hostile cfg?)",
                             key)
        return value

    def float(self, key: str, default: float) -> float:
        text = self.section.options.get(key)
        if text is None:
            return default
        try:
            return float(text)
        except ValueError:
            raise self.error(f"{key} is not a number: {text!r}", key) from None

    def ints(self, key: str) -> tuple[int, ...]:
        text = self.section.options.get(key)
        if text is None:
            raise self.error(f"needs {key}=")
        try:
            return tuple(int(part) for part in text.split(",") if part)
        except ValueError:
            raise self.error(f"{key} must be a comma-separated list of integers: {text!r}", key) from None

    def floats(self, key: str) -> tuple[float, ...]:
        text = self.section.options.get(key)
        if text is None:
            raise self.error(f"needs {key}=")
        try:
            return tuple(float(part) for part in text.split(",") if part)
        except ValueError:
            raise self.error(f"{key} must be a comma-separated list of numbers: {text!r}", key) from None

    def activation(self, default: str) -> str:
        value = self.section.options.get("activation", default).lower()
        if value not in ACTIVATIONS:
            raise self.error(f"unsupported activation {value!r} (supported: {', '.join(ACTIVATIONS)})",
                             "activation")
        return value


def parse_cfg(path: str | Path) -> Network:
    """Parse a Darknet cfg into a `Network`; DataError naming the file and line of anything malformed."""
    path = Path(path)
    sections = read_sections(path)
    if sections[0].kind != "net":
        raise DataError(f"the first section must be [net], got [{sections[0].kind}]", path, sections[0].line)
    head = _Reader(path, sections[0])
    net = NetSpec(width=head.int("width", 416, minimum=1), height=head.int("height", 416, minimum=1),
                  channels=head.int("channels", 3, minimum=1), letter_box=head.int("letter_box", 0) != 0)
    layers: list[LayerSpec] = []
    for section in sections[1:]:
        layers.append(_layer(_Reader(path, section), len(layers)))
    if not any(isinstance(layer, YoloSpec) for layer in layers):
        raise DataError("the cfg has no [yolo] layer (only YOLO detection networks are supported)", path)
    classes = {layer.classes for layer in layers if isinstance(layer, YoloSpec)}
    if len(classes) != 1:
        raise DataError(f"the [yolo] layers disagree on classes= ({sorted(classes)})", path)
    return Network(path, net, tuple(layers))


def _layer(reader: _Reader, index: int) -> LayerSpec:
    kind, line = reader.section.kind, reader.section.line
    if kind == "net":
        raise reader.error("a second [net] section")
    if kind == "convolutional":
        size = reader.int("size", 1, minimum=1)
        padding = size // 2 if reader.int("pad", 0) else reader.int("padding", 0, minimum=0)
        return ConvSpec(filters=reader.int("filters", 1, minimum=1), size=size,
                        stride=reader.int("stride", 1, minimum=1), padding=padding,
                        groups=reader.int("groups", 1, minimum=1),
                        batch_normalize=reader.int("batch_normalize", 0) != 0,
                        activation=reader.activation("logistic"), line=line)
    if kind == "route":
        layers = tuple(_absolute(reader, "layers", value, index) for value in reader.ints("layers"))
        if not layers:
            raise reader.error("layers= is empty", "layers")
        groups = reader.int("groups", 1, minimum=1)
        group_id = reader.int("group_id", 0, minimum=0)
        if group_id >= groups:
            raise reader.error(f"group_id {group_id} must be below groups {groups}", "group_id")
        return RouteSpec(layers, groups, group_id, line)
    if kind == "shortcut":
        sources = reader.ints("from")
        if len(sources) != 1:
            raise reader.error(f"from= must name one layer (multi-input shortcuts are not supported): {sources}",
                               "from")
        if reader.section.options.get("weights_type", "none") != "none":
            raise reader.error("weighted shortcuts (weights_type) are not supported", "weights_type")
        return ShortcutSpec(_absolute(reader, "from", sources[0], index), reader.activation("linear"), line)
    if kind == "maxpool":
        stride = reader.int("stride", 1, minimum=1)
        size = reader.int("size", stride, minimum=1)
        return MaxPoolSpec(size, stride, reader.int("padding", size - 1, minimum=0), line)
    if kind == "upsample":
        stride = reader.int("stride", 2)
        if stride < 1:
            raise reader.error(f"stride must be a positive integer (downsampling is not supported), got {stride}",
                               "stride")
        return UpsampleSpec(stride, line)
    if kind == "yolo":
        return _yolo(reader, line)
    raise reader.error(f"unsupported layer type [{kind}] (supported: convolutional, route, shortcut, maxpool, "
                       f"upsample, yolo)")


def _absolute(reader: _Reader, key: str, value: int, index: int) -> int:
    """A layer reference as Darknet reads it: negative is relative to this layer, else absolute."""
    absolute = index + value if value < 0 else value
    if not 0 <= absolute < index:
        raise reader.error(f"{key}={value} refers to layer {absolute}, but only layers 0..{index - 1} come before "
                           f"this one (layer {index})", key)
    return absolute


def _yolo(reader: _Reader, line: int) -> YoloSpec:
    classes = reader.int("classes", 20, minimum=1)
    values = reader.floats("anchors")
    if len(values) % 2:
        raise reader.error(f"anchors= needs (w, h) pairs, got {len(values)} numbers", "anchors")
    anchors = tuple(zip(values[0::2], values[1::2]))
    count = reader.int("num", len(anchors), minimum=1)
    if count != len(anchors):
        raise reader.error(f"num={count} but anchors= gives {len(anchors)} pairs", "num")
    mask = reader.ints("mask") if "mask" in reader.section.options else tuple(range(count))
    if not mask or any(not 0 <= m < count for m in mask):
        raise reader.error(f"mask {list(mask)} must pick anchors 0..{count - 1}", "mask")
    if reader.int("new_coords", 0):
        raise reader.error("new_coords=1 (Scaled-YOLOv4) is not supported", "new_coords")
    return YoloSpec(mask=mask, anchors=tuple(anchors[m] for m in mask), classes=classes,
                    scale_x_y=reader.float("scale_x_y", 1.0), line=line)
