"""The default detector's network as ONNX, for `dqi.detectors.default.runtime` (which runs it without torch).

The graph is the backbone, the FPN and the FCOS head of a checkpoint written by
`dqi.detectors.default.model.save_detector_checkpoint`: input `image` (B, 3, H, W), the padded normalised batch
(`runtime.preprocess`; H and W multiples of 32, any size), and per pyramid level l = 0..4 three
outputs: `cls{l}` (B, C, h, w) class logits, `reg{l}` (B, 4, h, w) box distances in anchor sizes (after the
head's ReLU) and `ctr{l}` (B, 1, h, w) centre-ness logits. Decoding, thresholds and NMS stay in numpy.

`quantize="int8"`: onnxruntime's static quantisation (QDQ, int8 weights per output channel, uint8
activations, ranges from calibration frames by min-max), for CPUs with VNNI. The metadata records the
checkpoint's config (`dqi.config`), its sha256 and the quantisation, so the file is self-describing.

The committed `src/dqi/assets/default_detector.int8.onnx` (`create_detector("default-fast")`) was made by
(8 scenes of seed 0 at each of 621x188 and 1242x375 as calibration frames, rendered into the folder given):

    python -m dqi.detectors.default.export src/dqi/assets/default_detector.pt \
        src/dqi/assets/default_detector.int8.onnx --quantize int8 --calibration runs/calibration

Another checkpoint (`dqi train-detector` writes `model.pt`): the same line with its path; run the result
as `default:<file.onnx>`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from dqi._util.files import file_sha256
from dqi.detectors.default.runtime import LEVELS, ONNX_FORMAT, network_size, preprocess
from dqi.errors import ConfigError, DQIError

QUANTIZE = ("none", "int8")
OPSET = 17
CALIBRATION_SEED = 0
CALIBRATION_SCENES = 8
CALIBRATION_SIZES = ((621, 188), (1242, 375))


def output_names() -> list[str]:
    return [f"{kind}{level}" for level in range(LEVELS) for kind in ("cls", "reg", "ctr")]


def _network(model):
    """The part of torchvision's FCOS the ONNX graph holds: backbone + FPN + head, raw per-level outputs."""
    import torch

    class Network(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone, self.head = model.backbone, model.head

        def forward(self, image):
            classify, regress = self.head.classification_head, self.head.regression_head
            outputs = []
            for features in self.backbone(image).values():
                shared = regress.conv(features)  # FCOSRegressionHead.forward, without its permute
                outputs += [classify.cls_logits(classify.conv(features)), torch.relu(regress.bbox_reg(shared)),
                            regress.bbox_ctrness(shared)]
            return tuple(outputs)

    return Network().eval()


def network_batches(images: Iterable[np.ndarray], config) -> Iterable[np.ndarray]:
    """One padded, normalised (1, 3, H, W) batch per BGR image, at the size the detector runs it."""
    for image in images:
        size = network_size(image.shape[0], image.shape[1], config.min_height, config.max_height,
                            (config.width, config.height))
        yield preprocess([image], [size])


def calibration_frames(folder: str | Path, n: int = CALIBRATION_SCENES,
                       seed: int = CALIBRATION_SEED) -> list[np.ndarray]:
    """BGR frames to set int8 ranges with: `n` `dqi synth` scenes of `seed` at each of 621x188 and 1242x375
    (rendered into `folder`, kept for a rerun). Seed 0 is the committed weights' training seed, never a test seed."""
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    frames = []
    for width, height in CALIBRATION_SIZES:
        frames += load_scenes(generate_scenes(Path(folder) / f"{seed}_{width}x{height}", n, seed, (width, height)))[0]
    return frames


def export_default_detector(checkpoint: str | Path, out: str | Path, *, quantize: str = "none",
                            calibration: Sequence[np.ndarray] = (), opset: int = OPSET) -> dict:
    """Write `checkpoint`'s network to `out` (atomically) with the metadata `DefaultOnnxDetector` reads.

    Args:
        quantize: "none" (float32 weights) or "int8" (static, needs `calibration`).
        calibration: BGR uint8 frames of the kind the detector will see (e.g. `dqi synth` scenes of a
            training seed at each size), run at the sizes the detector runs them to set int8 ranges.
    Returns:
        {"path", "bytes", "sha256" of the checkpoint, "quantized"}.
    """
    import onnx
    import torch

    from dqi._util.files import atomic_path
    from dqi.detectors.default.model import load_detector_checkpoint

    if quantize not in QUANTIZE:
        raise ConfigError(f"quantize must be one of {', '.join(QUANTIZE)}, got {quantize!r}")
    if quantize == "int8" and not calibration:
        raise ConfigError("int8 quantisation needs calibration frames")
    model, config = load_detector_checkpoint(checkpoint)
    names = output_names()
    axes = {"image": {0: "batch", 2: "height", 3: "width"}}
    axes.update({name: {0: "batch", 2: f"{name}_h", 3: f"{name}_w"} for name in names})
    with tempfile.TemporaryDirectory() as folder:
        fp32 = Path(folder) / "fp32.onnx"
        example = torch.zeros(1, 3, 2 * 128, 3 * 128)
        # the TorchScript exporter (dynamo=False), as dqi.models.export: the other needs onnxscript
        torch.onnx.export(_network(model), (example,), str(fp32), input_names=["image"], output_names=names,
                          dynamic_axes=axes, opset_version=opset, dynamo=False)
        final = fp32
        if quantize == "int8":
            final = Path(folder) / "int8.onnx"
            _quantize_static(fp32, final, list(network_batches(calibration, config)))
        graph = onnx.load(str(final))
        source = file_sha256(checkpoint)
        metadata = {"dqi.format": ONNX_FORMAT, "dqi.config": json.dumps(config.to_dict()),
                    "dqi.source_sha256": source, "dqi.source": Path(checkpoint).name,
                    "dqi.quantized": "" if quantize == "none" else "int8-static-qdq"}
        del graph.metadata_props[:]
        for key, value in metadata.items():
            graph.metadata_props.add(key=key, value=value)
        with atomic_path(out) as temp:
            onnx.save(graph, str(temp))
    return {"path": str(out), "bytes": Path(out).stat().st_size, "sha256": source, "quantized": quantize}


def _quantize_static(fp32: Path, out: Path, batches: list[np.ndarray]) -> None:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.batches = iter(batches)

        def get_next(self):
            batch = next(self.batches, None)
            return None if batch is None else {"image": batch}

    prepared = fp32.with_name("prepared.onnx")
    with _quiet_root_logger():  # one harmless warning per GroupNorm reshape constant ("Axis 1 is out-of-range")
        quant_pre_process(str(fp32), str(prepared), skip_symbolic_shape=True)
        quantize_static(str(prepared), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)


@contextlib.contextmanager
def _quiet_root_logger():
    root = logging.getLogger()
    before = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(before)


def main(argv: Sequence[str] | None = None) -> None:
    """`python -m dqi.detectors.default.export CHECKPOINT OUT [--quantize int8 --calibration DIR]`."""
    parser = argparse.ArgumentParser(prog="python -m dqi.detectors.default.export",
                                     description="Export a default-detector checkpoint to ONNX (run it as "
                                                 "default:OUT).")
    parser.add_argument("checkpoint", type=Path, help="a default-detector checkpoint (.pt)")
    parser.add_argument("out", type=Path, help="the .onnx file to write")
    parser.add_argument("--quantize", choices=QUANTIZE, default="none", help="int8: static quantisation")
    parser.add_argument("--calibration", type=Path, default=None, metavar="DIR",
                        help=f"int8: render {CALIBRATION_SCENES} scenes of seed {CALIBRATION_SEED} per size "
                             f"here as calibration frames (kept for a rerun)")
    args = parser.parse_args(argv)
    if args.quantize == "int8" and args.calibration is None:
        parser.error("--quantize int8 needs --calibration DIR")
    try:
        calibration = calibration_frames(args.calibration) if args.quantize == "int8" else ()
        result = export_default_detector(args.checkpoint, args.out, quantize=args.quantize, calibration=calibration)
    except DQIError as error:
        parser.exit(1, f"{parser.prog}: {error}\n")
    print(f"{result['path']}: {result['bytes'] / 1e6:.1f} MB, {args.quantize}, from {args.checkpoint} "
          f"(sha256 {result['sha256'][:12]}...)")


if __name__ == "__main__":
    main()
